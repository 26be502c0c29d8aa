"""Probes: benchmark figures measured every step and written to diagnostics.csv.

A probe has a `name` and `figures(state)` (a dict with the same keys every step). Scenes turn
them on under [diagnostics]. Each works on any number of ranks (sums and maxima reduced).
"""

import math

import numpy as np
from mpi4py import MPI

from hybrid_mp.interface.phase import HALF_WIDTH, dual_air_fraction, heaviside_water


class BubbleMetrics:
    """The air bubble's benchmark figures (Hysing et al. 2009; Adelsberger et al. 2014).

    The bubble is the air phase, weighted by 1 - H(-phi) (smeared Heaviside): its centroid
    (vertical = y), mean rise velocity (the mean vertical velocity over the bubble), and
    circularity: the perimeter of the circle of equal area over the bubble's perimeter. In 2D
    the perimeter is the length of the zero contour by marching squares over the cell centres;
    in 3D (sphericity, with surface areas) it is the integral of delta(phi) |grad phi|.

    The same figures over the sharp bubble (suffix `_sharp`, the benchmarks' definition:
    integrals over the region phi > 0): the air fraction of each dual cell from phi
    interpolated linearly on simplices (`phase.dual_air_fraction`, second order in h), the
    vertical velocity at the dual cell's centre (the mean of the 2^(dim-1) y-faces there).
    The smeared indicator is 3 cells wide: at 8 cells a radius it weights the slower water
    around the bubble into the mean and moved the 3D bubble's u_max by 3% (docs/validation.md).
    """

    name = "bubble"

    def figures(self, state):
        g = state.grid
        phi = state.fields["phi"]
        own = g.cells.owned
        h = g.h
        air = 1.0 - heaviside_water(phi.owned, h)  # element by element: the owned cells only
        X, Y, Z = g.coordinates(g.cells, ghosted=False)
        v = state.velocity.cell_centered()[..., 1]
        if g.dim == 2:
            surf = contour_length(phi.data, g.cells.owned_offset, g.cells.own_shape, h) / h**2
        else:
            eps, p = HALF_WIDTH * h, phi.owned
            delta = np.where(np.abs(p) < eps, (1 + np.cos(np.pi * p / eps)) / (2 * eps), 0.0)
            surf = (delta * _gradient_norm(phi.data, h)[own]).sum()
        frac = dual_air_fraction(phi.data, g.cells.owned_offset, g.cells.own_shape, g.dim)
        v_dual = _dual_vertical_velocity(state.velocity, g)
        local = np.array([air.sum(), (air * Y).sum(), (air * v).sum(), surf, frac.sum(),
                          (frac * (Y + 0.5 * h)).sum(), (frac * v_dual).sum()])
        total = np.empty_like(local)
        g.comm.Allreduce(local, total, op=MPI.SUM)
        vol, ysum, vsum, surf, vol_s, ysum_s, vsum_s = total * g.cell_volume
        out = {}
        for suffix, (V, ys, vs) in (("", (vol, ysum, vsum)), ("_sharp", (vol_s, ysum_s, vsum_s))):
            if V <= 0:
                fig = {"volume": 0.0, "centroid_y": math.nan, "rise_velocity": math.nan,
                       "circularity": math.nan}
            else:
                if g.dim == 2:
                    round_ = 2.0 * math.sqrt(math.pi * V)
                else:
                    round_ = math.pi ** (1 / 3) * (6 * V) ** (2 / 3)
                fig = {"volume": V, "centroid_y": ys / V, "rise_velocity": vs / V,
                       "circularity": round_ / surf if surf > 0 else math.nan}
            out.update({k + suffix: x for k, x in fig.items()})
        return out


def _dual_vertical_velocity(velocity, g):
    """The vertical velocity at the centres of the owned dual cells (`dual_air_fraction`'s
    boxes, lower corner an owned cell centre): the mean of the 2^(dim-1) y-faces around the
    box's centre (the faces between its lower and upper row of cells)."""
    vf = velocity[1]
    ox, oy, oz = vf.layout.owned_offset
    nx, ny, nz = g.cells.own_shape
    out = 0.0
    for dz in range(g.dim - 1):
        for dx in range(2):
            out = out + vf.data[oz + dz:oz + dz + nz, oy + 1:oy + 1 + ny, ox + dx:ox + dx + nx]
    return out / 2 ** (g.dim - 1)


def contour_length(a, offset, own, h):
    """Length of the zero contour of the 2D array a[0] by marching squares on the quads whose
    lower-left corner is an owned cell (each quad counted by one rank; ghosts give the rest)."""
    ox, oy, _ = offset
    nx, ny, _ = own
    q = a[0]
    p00 = q[oy:oy + ny, ox:ox + nx]
    p10 = q[oy:oy + ny, ox + 1:ox + nx + 1]
    p01 = q[oy + 1:oy + ny + 1, ox:ox + nx]
    p11 = q[oy + 1:oy + ny + 1, ox + 1:ox + nx + 1]
    # only the quads with corners on both sides (the others hold no contour): the same values
    # in the same order below, so the same sums, at the cost of the band instead of the block
    s00, s10, s01, s11 = p00 > 0, p10 > 0, p01 > 0, p11 > 0
    mixed = (s00 != s10) | (s10 != s11) | (s01 != s11) | (s00 != s01)
    p00, p10, p01, p11 = p00[mixed], p10[mixed], p01[mixed], p11[mixed]

    def cross(a0, a1):
        """Fraction along the edge a0 -> a1 of its zero crossing, nan if none."""
        hit = (a0 > 0) != (a1 > 0)
        return np.where(hit, a0 / np.where(hit, a0 - a1, 1.0), np.nan)

    # crossing points of the four edges in quad coordinates (units of h)
    b = cross(p00, p10)  # bottom: (t, 0)
    r = cross(p10, p11)  # right: (1, t)
    t = cross(p01, p11)  # top: (t, 1)
    lft = cross(p00, p01)  # left: (0, t)
    pts = {"b": (b, 0 * b), "r": (1 + 0 * r, r), "t": (t, 1 + 0 * t), "l": (0 * lft, lft)}

    def seg(e1, e2):
        (x1, y1), (x2, y2) = pts[e1], pts[e2]
        return np.nan_to_num(np.hypot(x1 - x2, y1 - y2))

    n = sum(~np.isnan(e) for e in (b, r, t, lft))
    two = n == 2
    total = 0.0
    # with two crossings exactly one pair of edges has both: sum over all pairs, nan-masked
    for e1, e2 in (("b", "r"), ("b", "t"), ("b", "l"), ("r", "t"), ("r", "l"), ("t", "l")):
        total += seg(e1, e2)[two].sum()
    saddle = n == 4
    if saddle.any():
        centre_air = (p00 + p10 + p01 + p11)[saddle] > 0
        corner_air = p00[saddle] > 0
        join = centre_air == corner_air  # the lower-left corner's region meets the centre
        s1 = seg("b", "r")[saddle] + seg("t", "l")[saddle]
        s2 = seg("b", "l")[saddle] + seg("t", "r")[saddle]
        total += np.where(join, s1, s2).sum()
    return total * h


def _gradient_norm(a, h):
    """|grad a| by central differences on the ghosted block (edge layer one-sided by np)."""
    axes = (0, 1, 2) if a.shape[0] > 1 else (1, 2)
    grads = np.gradient(a, h, axis=axes)
    return np.sqrt(sum(gr * gr for gr in grads))


class DamBreakFront:
    """The dam-break front: the largest x at which water touches the floor (y = lower wall),
    from the linear zero crossing of phi along the bottom row of cells."""

    name = "front"

    def figures(self, state):
        g = state.grid
        phi = state.fields["phi"]
        lay = g.cells
        front = -math.inf
        if lay.own_start[1] == 0:  # this rank holds the floor
            ox, oy, oz = lay.owned_offset
            nx, _, nz = lay.own_shape
            row = phi.data[oz:oz + nz, oy, ox:ox + nx + 1]  # one ghost beyond, for the crossing
            left, right = row[:, :-1], row[:, 1:]
            x = g.origin[0] + (lay.own_start[0] + np.arange(nx) + 0.5) * g.h
            crossing = (left <= 0) & (right > 0)
            t = np.divide(left, left - right, out=np.zeros_like(left), where=crossing)
            xs = np.where(crossing, x + t * g.h, -np.inf)
            wet_to_end = left[:, -1] <= 0  # water up to this rank's last owned cell
            if xs.size:
                front = float(xs.max())
            if lay.own_start[0] + nx == g.n[0] and wet_to_end.any():
                front = max(front, g.origin[0] + g.size[0])
        front = g.comm.allreduce(front, op=MPI.MAX)
        return {"x": front if math.isfinite(front) else math.nan}


PROBES = {"bubble": BubbleMetrics, "front": DamBreakFront}


def make_probes(config):
    return [cls() for key, cls in PROBES.items() if config["diagnostics"][key]]
