"""Phase indicators shared by every stage that reads the level set (phi <= 0 water): the
smeared Heaviside, the water volume and the projection's face coefficients 1/rho from phi."""

import numpy as np

from hybrid_mp.core.grid import pad_edge
from hybrid_mp.errors import UsageError
from hybrid_mp.kernels import phase as _kernels

# Half-width of the smeared Heaviside, in cells of the grid phi lives on.
HALF_WIDTH = 1.5


def heaviside_water(phi, h):
    """The smeared water indicator H(-phi) of half-width HALF_WIDTH h: 1 in water, 0 in air.

    The formula (`_smeared`, in kernels.phase with the same operations) is evaluated only on
    the cells of the smear, |phi| < HALF_WIDTH h (and NaN); the others take its value at the
    clip, p = +-1, computed by the same operations, so the result is the formula's everywhere
    bit for bit at the cost of a comparison for the cells away from the interface, which are
    most of a level set's cells."""
    phi = np.asarray(phi, dtype=float)
    if phi.ndim == 0:
        return _smeared(np.clip(phi / (HALF_WIDTH * h), -1.0, 1.0))
    flat = np.ascontiguousarray(phi).reshape(-1)
    out = np.empty(flat.shape)
    _kernels.heaviside_water(flat, out, HALF_WIDTH * h, _AT_CLIP[0], _AT_CLIP[1])
    return out.reshape(phi.shape)


def _smeared(p):
    return 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)


_AT_CLIP = _smeared(np.array([-1.0, 1.0]))  # full water, full air


def water_volume(phi):
    """Volume of phi <= 0 from the smeared Heaviside (sub-cell accurate)."""
    return phi.sum(heaviside_water(phi.owned, phi.grid.h)) * phi.grid.cell_volume


# pressure.density: the face rules
METHODS = ("ghost-fluid", "harmonic", "heaviside", "fraction", "film")


def _rows_beside(a, e):
    """The values of array `a` one row below and one above along axis e, same shape (rows
    missing at the block's edge repeat the edge)."""
    ax, n = 2 - e, a.shape[2 - e]
    pad = [(0, 0)] * 3
    pad[ax] = (1, 1)
    q = pad_edge(a, pad)
    below, above = [slice(None)] * 3, [slice(None)] * 3
    below[ax], above[ax] = slice(0, n), slice(2, n + 2)
    return q[tuple(below)], q[tuple(above)]


def dual_cell_fraction(grid, a, d):
    """The water fraction of each face's dual cell (the face's momentum control volume: half a
    cell either side of the face along d, one cell across) from the cell-centred level set `a`
    (ghosted array), in the index space of `grid.faces[d]`: phi interpolated (multilinearly,
    from the cell centres) to the 2^dim centres of the dual cell's sub-cubes of side h/2, each
    sub-cube's water fraction that of a plane normal to an axis at distance phi, clip(1/2 -
    2 phi / h, 0, 1), averaged. Exact for a plane normal to an axis: for one normal to d it is
    ghost-fluid's theta, for one along d the share of the dual cell beside it (ghost-fluid's
    two-sample estimate gives 0 or 1 there). Cells missing at the block's edge reuse their
    neighbour (as `cells_beside_faces`)."""
    lo, hi = grid.cells_beside_faces(a, d)
    points = [0.75 * lo + 0.25 * hi, 0.25 * lo + 0.75 * hi]
    for e in range(grid.dim):
        if e == d:
            continue
        points = [0.75 * p + 0.25 * q for p in points for q in _rows_beside(p, e)]
    return sum(np.clip(0.5 - 2.0 * p / grid.h, 0.0, 1.0) for p in points) / len(points)


def in_air_film(grid, a, d):
    """Faces of axis d inside an air film between two water surfaces: both cells air, and
    along some other axis the face's neighbours on both sides are water (the mean phi of
    their two cells <= 0), so the air there is less than about a cell thick. A face beside a
    single free surface (the jet's side) is not in a film."""
    lo, hi = grid.cells_beside_faces(a, d)
    mean = 0.5 * (lo + hi)
    film = np.zeros(mean.shape, dtype=bool)
    for e in range(grid.dim):
        if e == d:
            continue
        below, above = _rows_beside(mean, e)
        film |= (below <= 0) & (above <= 0)
    return film & (lo > 0) & (hi > 0)


def _segment_fraction(pl, pr):
    """Ghost fluid's theta: the water fraction of the segment between the two cell centres."""
    den = np.abs(pl) + np.abs(pr)
    wet = np.maximum(-pl, 0.0) + np.maximum(-pr, 0.0)
    return np.divide(wet, den, out=np.ones_like(den), where=den > 0)


def face_coefficients(grid, phi, rho_water, rho_air, method="ghost-fluid"):
    """1/rho on the faces of every axis from the cell-centred level set `phi` (ghosts valid).

    Returns a list of `grid.dim` ghosted arrays, shapes `grid.faces[d].array_shape`.
    ghost-fluid: theta = water fraction of the centre-to-centre segment across the face
        (phi <= 0 is water; theta = (max(-phi_L, 0) + max(-phi_R, 0)) / (|phi_L| + |phi_R|)),
        and the Liu-Fedkiw-Kang coefficient beta = 1 / (theta rho_water + (1 - theta) rho_air):
        the sharp density jump seen by a 1D flux across the face (resistances in series).
    harmonic: the harmonic mean of the two cells' sharp densities,
        rho_f = 2 rho_L rho_R / (rho_L + rho_R), i.e. beta = (1/rho_L + 1/rho_R) / 2.
    heaviside: the density smeared over the interface band, rho_f = rho_air + (rho_water -
        rho_air) (H_L + H_R) / 2 with H the smeared water indicator of each cell
        (`heaviside_water`, half-width HALF_WIDTH cells; Sussman, Smereka and Osher 1994):
        the density the kinetic energy, the viscous term (viscosity.density = "heaviside")
        and the water volume already use. Air within 1.5 cells of water gets a share of its
        inertia, so an air film thinner than the grid can resolve is not accelerated 1000x
        faster than the water beside it (docs/validation.md, "The pour's jet impact").
    fraction: rho_f = theta rho_water + (1 - theta) rho_air with theta the water fraction of
        the face's dual cell (`dual_cell_fraction`): the mass of the control volume the face's
        momentum lives in, as a finite-volume scheme has it (Basilisk's two-phase.h: the face
        density from the mean of the cells' volume fractions, Popinet 2009; the sub-cell rule
        `refinement.face_coefficients` uses with grid.levels > 0). Where the interface crosses
        the face's axis it is ghost-fluid's theta; a face beside an interface along its axis
        gets the share of water its dual cell holds, so an air film thinner than a cell
        between two water surfaces moves with them (docs/validation.md, "The pour's jet
        impact"); faces more than half a cell from the interface keep their phase's density.
    film: ghost-fluid, except on the faces of an air film between two water surfaces
        (`in_air_film`), which get the fraction rule's share: the film moves with the water
        around it, and the free surface of a jet keeps the sharp ghost-fluid density (the
        fraction rule there lets the pour's jet draw extra water through its inflow).
    Faces at the edge of the ghosted block that miss one neighbour cell use the other one.
    """
    if method not in METHODS:
        raise UsageError(f"face coefficient method {method!r}; allowed: {', '.join(METHODS)}")
    if not (rho_water > 0 and rho_air > 0):
        raise UsageError(f"densities must be > 0 (water {rho_water!r}, air {rho_air!r})")
    cl = grid.cells
    a = phi.data if hasattr(phi, "data") else np.asarray(phi)
    if a.shape != cl.array_shape:
        raise UsageError(f"phi has shape {a.shape}; expected the ghosted cell shape {cl.array_shape}")
    out = []
    for d in range(grid.dim):
        pl, pr = grid.cells_beside_faces(a, d)
        assert pl.shape == grid.faces[d].array_shape, (pl.shape, grid.faces[d].array_shape)
        if method in ("fraction", "film"):
            theta = dual_cell_fraction(grid, a, d)
            if method == "film":
                theta = np.where(in_air_film(grid, a, d), theta, _segment_fraction(pl, pr))
            beta = 1.0 / (theta * rho_water + (1.0 - theta) * rho_air)
        elif method == "heaviside":
            hl, hr = heaviside_water(pl, grid.h), heaviside_water(pr, grid.h)
            beta = 1.0 / (rho_air + (rho_water - rho_air) * 0.5 * (hl + hr))
        elif method == "ghost-fluid":
            theta = _segment_fraction(pl, pr)
            beta = 1.0 / (theta * rho_water + (1.0 - theta) * rho_air)
        else:
            bl = np.where(pl <= 0, 1.0 / rho_water, 1.0 / rho_air)
            br = np.where(pr <= 0, 1.0 / rho_water, 1.0 / rho_air)
            beta = 0.5 * (bl + br)
        out.append(np.ascontiguousarray(beta))
    return out


# Kuhn's triangulation of the unit square and cube: simplices along the main diagonal, their
# corners as (x, y, z) offsets (each simplex 1/2 resp. 1/6 of the box)
_KUHN = {
    2: (((0, 0, 0), (1, 0, 0), (1, 1, 0)), ((0, 0, 0), (0, 1, 0), (1, 1, 0))),
    3: tuple(((0, 0, 0),
              tuple(int(a == p[0]) for a in range(3)),
              tuple(int(a in p[:2]) for a in range(3)),
              (1, 1, 1))
             for p in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))),
}
_KUHN_ARRAY = {dim: np.array(_KUHN[dim], dtype=np.int64) for dim in _KUHN}  # for the kernel


def _simplex_positive(s, dim):
    """Fraction of a simplex where the linear function with vertex values s (sorted along
    the last axis, dim + 1 of them) is > 0; exact, and free of cancellation (the middle case
    of a tetrahedron in the closed form of its divided differences, every term >= 0). The
    numpy form of kernels.phase's, which tests/test_bubble_metrics.py holds it to, bit for bit."""
    k = (s > 0).sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        if dim == 2:
            s0, s1, s2 = s[..., 0], s[..., 1], s[..., 2]
            one = s2 * s2 / ((s2 - s0) * (s2 - s1))
            two = 1.0 - s0 * s0 / ((s1 - s0) * (s2 - s0))
            f = np.where(k == 1, one, np.where(k == 2, two, 0.0))
        else:
            s0, s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
            one = s3 ** 3 / ((s3 - s0) * (s3 - s1) * (s3 - s2))
            three = 1.0 - (-s0) ** 3 / ((s1 - s0) * (s2 - s0) * (s3 - s0))
            a, b, c, d = -s0, -s1, s2, s3
            two = (c * c * d * d + (a + b) * c * d * (c + d) + a * b * (c * c + c * d + d * d)) \
                / ((c + a) * (c + b) * (d + a) * (d + b))
            f = np.where(k == 1, one, np.where(k == 2, two, np.where(k == 3, three, 0.0)))
    return np.where(k == dim + 1, 1.0, f)


def dual_air_fraction(a, offset, own, dim):
    """Air fraction (phi > 0) of the dual cells whose lower corner is an owned cell centre
    (each dual cell is the box between 2^dim cell centres, counted by the rank owning its
    lower corner; the upper ones are ghosts): phi interpolated linearly on Kuhn's simplices
    of the box, each simplex's fraction exact. Second order in h for a smooth interface
    (the interface of the piecewise-linear interpolant is O(h^2) from phi's). `a`: ghosted
    (z, y, x) array (ghost width >= 1); returns an owned-shape (z, y, x) array. Boxes all in
    air or all in water take 1 and 0 without the simplices (which give those exactly)."""
    ox, oy, oz = offset
    nx, ny, nz = own
    out = np.empty((nz, ny, nx))
    _kernels.dual_air_fraction(a, ox, oy, oz, nx, ny, nz, _KUHN_ARRAY[dim], np.empty(dim + 1),
                               out)
    return out
