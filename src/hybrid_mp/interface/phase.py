"""Phase indicators shared by every stage that reads the level set (phi <= 0 water): the
smeared Heaviside, the water volume and the projection's face coefficients 1/rho from phi."""

import numpy as np

from hybrid_mp.errors import UsageError

# Half-width of the smeared Heaviside, in cells of the grid phi lives on.
HALF_WIDTH = 1.5


def heaviside_water(phi, h):
    """The smeared water indicator H(-phi) of half-width HALF_WIDTH h: 1 in water, 0 in air.

    The formula (`_smeared`) is evaluated only on the cells of the smear, |phi| < HALF_WIDTH h
    (and NaN); the others take its value at the clip, p = +-1, computed by the same numpy
    operations, so the result is the formula's everywhere bit for bit (numpy's sin is applied
    element by element) at the cost of a few comparisons for the cells away from the
    interface, which are most of a level set's cells."""
    phi = np.asarray(phi, dtype=float)
    if phi.ndim == 0:
        return _smeared(np.clip(phi / (HALF_WIDTH * h), -1.0, 1.0))
    e = HALF_WIDTH * h
    out = np.where(phi > 0.0, _AT_CLIP[1], _AT_CLIP[0])
    band = ~(np.abs(phi) >= e)  # NaN included
    out[band] = _smeared(np.clip(phi[band] / e, -1.0, 1.0))
    return out


def _smeared(p):
    return 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)


_AT_CLIP = _smeared(np.array([-1.0, 1.0]))  # full water, full air


def water_volume(phi):
    """Volume of phi <= 0 from the smeared Heaviside (sub-cell accurate)."""
    return phi.sum(heaviside_water(phi.owned, phi.grid.h)) * phi.grid.cell_volume


METHODS = ("ghost-fluid", "harmonic", "heaviside")  # pressure.density: the face coefficient rules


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
        if method == "heaviside":
            hl, hr = heaviside_water(pl, grid.h), heaviside_water(pr, grid.h)
            beta = 1.0 / (rho_air + (rho_water - rho_air) * 0.5 * (hl + hr))
        elif method == "ghost-fluid":
            den = np.abs(pl) + np.abs(pr)
            wet = np.maximum(-pl, 0.0) + np.maximum(-pr, 0.0)
            theta = np.divide(wet, den, out=np.ones_like(den), where=den > 0)
            beta = 1.0 / (theta * rho_water + (1.0 - theta) * rho_air)
        else:
            bl = np.where(pl <= 0, 1.0 / rho_water, 1.0 / rho_air)
            br = np.where(pr <= 0, 1.0 / rho_water, 1.0 / rho_air)
            beta = 0.5 * (bl + br)
        out.append(np.ascontiguousarray(beta))
    return out
