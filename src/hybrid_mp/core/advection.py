"""Advection of cell scalars and of the MAC velocity: semi-Lagrangian, BFECC, MacCormack.

- Semi-Lagrangian (Stam 1999): q^{n+1}(x) = q^n(x_b), x_b the RK2 (midpoint) back-trace of x in
  the frozen velocity, q^n interpolated multilinearly. First order at fixed CFL.
- BFECC (Kim et al. 2005): q_hat = SL(q, u); q_back = SL(q_hat, -u); q_corr = q + (q - q_back)/2;
  q^{n+1} = SL(q_corr, u). Three SL passes, second order.
- MacCormack (Selle et al. 2008): q^{n+1} = q_hat + (q - q_back)/2. Two passes, second order.
- Limiter (default on for BFECC and MacCormack): where the second-order value leaves
  [min, max] of the 2^d values of q^n that the forward SL interpolation at that point used,
  the plain SL value q_hat is taken instead (Selle et al. 2008).

Positions are clamped to the physical domain on walled axes; ghosts beyond walls hold the
mirror images `Field.update_ghosts` puts there. A back-trace (midpoint and stencils included)
must stay inside the rank's ghosted block: the kernels count the points where it does not, the
count is summed over the ranks, and every rank raises SolverError together if it is non-zero.
Build the grid with `Grid(..., ghost=ghost_width(cfl))` for the largest CFL number you use.
"""

import math

import numpy as np

from hybrid_mp.core.profiling import log_event
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.kernels import NO_MASK
from hybrid_mp.kernels import advect as K
from hybrid_mp.kernels import momentum as M

SCHEMES = ("semi-lagrangian", "bfecc", "maccormack")


def ghost_width(cfl):
    """DMDA ghost width a back-trace of CFL number `cfl` (max_d |u_d| dt / h) needs.

    The trace moves at most ceil(cfl) cells per axis; the interpolation stencil needs one more
    point, and the half-cell stagger between velocity components one more (kept as margin).
    """
    cfl = abs(float(cfl))
    if not math.isfinite(cfl):
        raise UsageError(f"CFL number {cfl} is not finite")
    return int(math.ceil(cfl)) + 2


class _Geometry:
    """Kernel arguments for advecting arrays of one layout in a velocity: offsets, bounds."""

    def __init__(self, grid, layout):
        off = lambda lay: np.array(  # noqa: E731  local index -> global cell coordinate offset
            [lay.ghost_start[d] + lay.stagger[d] for d in range(3)], dtype=float
        )
        oq = off(layout)
        self.dv = np.zeros((3, 3))
        for c in range(grid.dim):
            self.dv[c] = oq - off(grid.faces[c])
        self.lo = np.full(3, -np.inf)
        self.hi = np.full(3, np.inf)
        for d in range(grid.dim):
            if not grid.periodic[d]:
                self.lo[d] = 0.0 - oq[d]
                self.hi[d] = grid.n[d] - oq[d]
        o, n = layout.owned_offset, layout.own_shape
        self.own = np.array([o[0], o[0] + n[0], o[1], o[1] + n[1], o[2], o[2] + n[2]], dtype=np.int64)
        self.points = int(np.prod(n))


class Advector:
    """Advects fields in a frozen MAC velocity with one scheme; reusable across steps.

    `stats` holds figures of the last call: points, limited (points where the limiter fell
    back to SL), limited_fraction, scheme.
    """

    def __init__(self, grid, scheme="bfecc", limiter=True):
        if scheme not in SCHEMES:
            raise UsageError(f"advection scheme {scheme!r} is unknown; allowed: {', '.join(SCHEMES)}")
        if grid.ghost < 1:
            raise UsageError(f"advection needs a ghost width >= 1 (ghost_width(cfl)); the grid has {grid.ghost}")
        self.grid, self.scheme, self.limiter = grid, scheme, bool(limiter)
        self.stats = {}
        self._geometry = {}
        self._temps = {}
        self._kept_buffer = None
        self._dim3 = grid.dim == 3

    # -- public ------------------------------------------------------------------------------
    def advect_scalar(self, field, velocity, dt, active=None):
        """Advect `field` (on any layout of this grid, usually grid.cells) in place over dt.

        active (optional, the refinement mask): (fa, masks), masks a list of uint8 arrays
        indexed by [k // fa, j // fa, i // fa] of the field's local (ghosted) indices (see
        `kernels.advect`). Only the points of blocks active in masks[0] get new values (the
        others keep theirs); the scheme's earlier passes run on the wider masks[1], masks[2]
        (each the previous one dilated by the blocks a back-trace plus its stencil can reach),
        so every value the last pass reads was computed and the result on masks[0] is
        bit-identical to the unmasked one. Semi-Lagrangian needs 1 mask, MacCormack 2,
        BFECC 3. None (default): every point, as before.
        """
        with log_event("advect_scalar"):
            result, counts = self._advect(field, velocity, dt, 0, active)
            self._finish(counts, velocity, dt)
            if active is None:
                field.owned[...] = result.owned
            else:
                g = self._geom(field.layout)
                K.copy_active(result.data, field.data, g.own, active[1][0], active[0])
            field.update_ghosts()

    def advect_velocity(self, velocity, dt, density=None):
        """Self-advect every MAC component, each traced in the old (frozen) velocity.

        density (optional, `flow.transport = "momentum"`): (old, new), old one Field per
        component on its face layout holding the face density of the old time (ghosts
        valid), new one array per component (the face arrays' shape) of the new time. Where
        the old density varies over a point's interpolation stencil and the point is on the
        heavy side at the new time, the new value is the transported momentum over the
        transported mass, with the same trace and weights (`kernels.momentum`); the scheme's
        value everywhere else. stats["weighted"] counts those points.
        """
        with log_event("advect_velocity"):
            self._advect_velocity(velocity, dt, density)

    def _advect_velocity(self, velocity, dt, density):
        counts = np.zeros(4, dtype=np.int64)  # outside, limited, points, weighted
        results = []
        for d, comp in enumerate(velocity.components):
            result, c = self._advect(comp, velocity, dt, d)
            counts[:3] += c
            results.append(result)
        if density is not None:
            u, v, w = velocity.arrays()
            s = float(dt) / self.grid.h
            for comp, rho, rho_new, result in zip(velocity.components, *density, results):
                g = self._geom(comp.layout)
                outside, weighted = M.momentum_weighted(comp.data, rho.data, rho_new,
                                                        result.data, u, v, w, s, g.dv, g.lo,
                                                        g.hi, g.own, self._dim3)
                counts[0] += outside
                counts[3] += weighted
        self._finish(counts, velocity, dt)
        for comp, result in zip(velocity.components, results):
            comp.owned[...] = result.owned
            comp.update_ghosts()

    # -- internals ---------------------------------------------------------------------------
    def _geom(self, layout):
        key = id(layout)
        if key not in self._geometry:
            self._geometry[key] = (layout, _Geometry(self.grid, layout))
        return self._geometry[key][1]

    def _scratch(self, field, slot):
        """Two scratch Fields on `field`'s layout (slot: one pair per velocity component)."""
        key = (id(field.layout), slot)
        if key not in self._temps:
            self._temps[key] = tuple(
                self.grid.new_field(f"advect_tmp{n}", field.layout, field.bc) for n in range(2)
            )
        pair = self._temps[key]
        for t in pair:
            t.bc = field.bc  # ghosts are mirrored with the advected field's own rule,
            t.fixed_ghosts = field.fixed_ghosts  # and its boundary data (an inflow's water)
        return pair

    def _kept(self, shape):
        """Three arrays of `shape` for the forward trace's end points that BFECC's first pass
        keeps for the last; one buffer shared by every layout (the fields are advected one
        after the other)."""
        size = int(np.prod(shape))
        if self._kept_buffer is None or self._kept_buffer.shape[1] < size:
            self._kept_buffer = np.empty((3, size))
        return tuple(self._kept_buffer[n, :size].reshape(shape) for n in range(3))

    def _advect(self, field, velocity, dt, slot, active=None):
        """Run the scheme on `field`; returns (result Field with owned values, counts)."""
        g = self._geom(field.layout)
        a, b = self._scratch(field, slot)
        u, v, w = velocity.arrays()
        s = float(dt) / self.grid.h
        q = field.data
        args = (g.dv, g.lo, g.hi, g.own, self._dim3)
        passes = {"semi-lagrangian": 1, "maccormack": 2, "bfecc": 3}[self.scheme]
        if active is None:
            fa, m = 0, [NO_MASK] * passes
            points = g.points
        else:
            fa, m = int(active[0]), list(active[1])
            if len(m) < passes:
                raise UsageError(f"advection {self.scheme!r} needs {passes} nested masks, got {len(m)}")
            points = K.count_active(g.own, m[0], fa)
        outside = limited = 0
        if self.scheme == "semi-lagrangian":
            outside += K.sl_pass(q, a.data, u, v, w, s, *args, q, 1.0, 0.0, m[0], fa)
        elif self.scheme == "bfecc":
            # the first pass keeps the forward trace's end points (the last pass
            # interpolates there again)
            tx, ty, tz = self._kept(q.shape)
            outside += K.bfecc_forward(q, a.data, u, v, w, s, *args, m[2], fa, tx, ty,
                                       tz)  # q_hat -> a
            a.update_ghosts()
            outside += K.bfecc_backward(a.data, b.data, u, v, w, -s, *args, q, m[1],
                                        fa)  # q_corr -> b
            b.update_ghosts()
            o, n = K.bfecc_last(b.data, a.data, g.own, q, a.data, self.limiter, m[0], fa, tx,
                                ty, tz)
            outside, limited = outside + o, n
        else:  # maccormack
            outside += K.sl_pass(q, a.data, u, v, w, s, *args, q, 1.0, 0.0, m[1], fa)  # q_hat -> a
            a.update_ghosts()
            o, n = K.maccormack_pass(a.data, b.data, u, v, w, s, *args, q, self.limiter, m[0], fa)
            outside, limited = outside + o, n
            a = b
        return a, np.array([outside, limited, points], dtype=np.int64)

    def _finish(self, counts, velocity, dt):
        """Sum the counts over the ranks; every rank raises together if a trace left a block."""
        from mpi4py import MPI

        total = np.zeros_like(counts)
        self.grid.comm.Allreduce(counts, total, op=MPI.SUM)
        outside, limited, points = (int(x) for x in total[:3])
        if outside:
            cfl = velocity.max_component() * abs(float(dt)) / self.grid.h
            need = ghost_width(cfl) if math.isfinite(cfl) else "?"
            raise SolverError(
                f"advection back-trace left the ghost block at {outside} point(s): CFL {cfl:.3g} "
                f"(max |u_d| dt / h) needs ghost width {need}, the grid has {self.grid.ghost}; "
                f"reduce dt or build the Grid with ghost=ghost_width(cfl)"
            )
        self.stats = {
            "scheme": self.scheme,
            "points": points,
            "limited": limited,
            "limited_fraction": limited / points if points else 0.0,
        }
        if len(total) > 3:
            self.stats["weighted"] = int(total[3])
