"""Probes: benchmark figures measured every step and written to diagnostics.csv.

A probe has a `name` and `figures(state)` (a dict with the same keys every step). Scenes turn
them on under [diagnostics]. Each works on any number of ranks (sums and maxima reduced).
"""

import math

import numpy as np
from mpi4py import MPI

from hybrid_mp.interface.phase import HALF_WIDTH, dual_air_fraction, heaviside_water
from hybrid_mp.kernels import phase as _kernels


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
    lower-left corner is an owned cell (each quad counted by one rank; ghosts give the rest).
    The segments come from a kernel (kernels.phase.contour_segments); the sums are numpy's
    over the same arrays in the same order as the numpy form's, so the same bits."""
    ox, oy, _ = offset
    nx, ny, _ = own
    segs, saddle = np.empty((6, nx * ny)), np.empty(nx * ny)
    m, m4 = _kernels.contour_segments(a[0], ox, oy, nx, ny, segs, saddle)
    total = 0.0
    # with two crossings exactly one pair of edges has both: sum over all pairs, 0 elsewhere
    for pair in segs[:, :m]:
        total += pair.sum()
    if m4:
        total += saddle[:m4].sum()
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
