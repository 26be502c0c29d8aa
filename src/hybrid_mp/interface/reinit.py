"""Level-set reinitialisation to a signed distance by parallel fast sweeping (Zhao 2005).

    r = Reinitializer(grid, band=None, tol=1e-12)
    r.reinitialize(phi_field)   # in place; owned values -> signed distance, ghosts refreshed
    r.stats                     # {"sweeps", "exchanges", "max_shift", ...}

Method
- Interface cells (a sign change to a face neighbour; phi <= 0 is water) are held fixed, at
  their own value (`keep_interface=True`, for a level set that is already near a distance:
  the map is then idempotent and repeated reinitialisation never moves the interface; cells
  whose |grad phi| left [0.5, 2], e.g. in a collapsing sheet, are rescaled) or at a
  first-order estimate phi / |g| (`keep_interface=False`, for an arbitrary input). Rescaling
  every step is not idempotent on curved interfaces: measured on the 3D deformation test at
  64^3, it moved the interface outwards by a fraction of a cell a step and grew the water
  volume 3.4x by t = T, where keeping the values lost 33% (the plain level-set baseline).
  For the estimate, g is taken per axis as the larger one-sided difference,
  g_a = max(|phi - phi_-|, |phi_+ - phi|) / h, so the estimate never exceeds the linear
  crossing distance along any axis (it is <= h) and stays sane at walls. It uses the input's
  face neighbours only, after a ghost refresh, so it is identical on any partition.
- Held interface cells keep the slope the advection gave them, and their neighbours are
  reset to slope 1 from them: where the flow strains the interface (a rising bubble's sides
  and poles) the held slope drifts from 1 step after step while the cells stay interface
  cells, and when the interface moves on into a reset neighbour, the crossing is
  interpolated between two slopes: the interface moves at the wrong speed. On Hysing's
  bubble (h = 1/40) that lost 2.5% of the air by t = 0.9; a disc in a steady strain gained
  1% in 25 steps (docs/validation.md, "The bubble's air"). `keep_interface="rescale"`
  (levelset.reinit_interface) divides an interface cell by its fourth-order central
  |grad phi| where that is off 1 by more than SLOPE_TOLERANCE (to the band's edge), holds it
  otherwise: the slope stays within 2% of 1, and the tolerance keeps the map idempotent on
  a curved distance (a reinitialised disc of radius 5 h has central slopes off 1 by more
  than that with second-order differences: rescaling them every step grew the disc by
  4.8% in 130 steps of translation, 1.8% with the 2% tolerance; fourth-order differences
  with it: +0.71%, as held). Both cells of a crossing are divided by nearly the same
  factor, so the crossing between them hardly moves. Cells whose 5-cell stencil changes
  sign twice (a sheet) are held. Not the default: at corners (Zalesak's slot) the central
  |grad phi| of a distance is not 1, and the disk lost 4.7% in `pls --quick` (1.1% held).
- Every other cell starts at sign * inf (sign * band * h with a band) and is min-updated by the
  Godunov upwind discretisation of |grad phi| = 1, in 2^d Gauss-Seidel sweep orders.
- Second order (order=2, the default; levelset.reinit_order): the first-order fixed point is
  then refined by Gauss-Seidel sweeps of the second-order upwind scheme of Zhang, Zhao and
  Qian (2006), one-sided differences (3 u - 4 u_1 + u_2) / 2h where the upwind pair is
  monotone, within SECOND_ORDER_BAND cells of the interface, until no value moves by more
  than tol * h (about two rounds). Its differences reach across the interface (signed
  values), so the cells next to the interface cells take their distance from the held
  interface values to second order. Why: with first order only, those cells carry an
  O(h^2 kappa) bias that the next advection interpolates into the interface, a drift that
  builds up step after step: a disc of radius 15 h rotated once with BFECC and
  reinitialisation every step lost 2.6% of its area (0.18 h of radius); with second order
  it keeps it to 0.01%, and Zalesak's disk loses 0.13% instead of 2.9%.
- Parallel: each rank sweeps its owned block with ghosts as boundary data, then the ghosts are
  exchanged (Field.update_ghosts), until the global largest decrease is <= tol * h. The
  first-order update is monotone and upwind (a value only depends on smaller neighbours), so
  the iteration reaches the unique discrete fixed point, which does not depend on the
  partition: 1-rank and n-rank results agree to rounding; the second-order sweeps are
  converged to tol * h. Walls are Neumann through the mirrored ghosts; periodic axes work
  through the periodic ghosts (information crosses a seam once per exchange).
- With a band, the result is min(band * h, distance) in magnitude: cells beyond the band stay
  clamped at +-band * h.

Signs never change, so the set of water cells (phi <= 0) is exactly preserved.
"""

import numpy as np

from hybrid_mp.core.profiling import log_event
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.kernels import NO_MASK, sweeping


class Reinitializer:
    """Fast-sweeping reinitialisation of a cell-centred level set on `grid`.

    band: distances are only needed within band * h of the interface; |phi| is clamped to
    band * h beyond it (None: the whole domain). tol: stop when no owned value anywhere moved
    by more than tol * h in one round of sweeps. order: 1 (first-order Godunov fast sweeping)
    or 2 (then second-order sweeps near the interface; needs ghost width >= 2). max_iterations
    bounds the rounds (sweeps plus
    exchange); running out raises SolverError on every rank.

    stats after a call: "iterations" (rounds), "sweeps" (2^d per round), "exchanges" (ghost
    refreshes, including the one on entry and the one after the initial values),
    "interface_cells" (global count of fixed cells) and "max_shift": the largest displacement,
    in length units, of a linear zero crossing between face neighbours (input vs output).
    """

    # Second-order sweeps run within this many cells of the interface (the whole band of the
    # level-set stage, 8 cells by default); farther, first order from the refined values
    # (the second-order sweeps converge slowly far from the interface, where nothing needs them).
    SECOND_ORDER_BAND = 8

    # keep_interface="rescale": interface cells whose central |grad phi| is within this of 1
    # are held (module docstring)
    SLOPE_TOLERANCE = 0.02

    def __init__(self, grid, band=None, tol=1e-12, max_iterations=None, order=2):
        if band is not None and not band > 0:
            raise UsageError(f"reinitialisation band = {band!r}; allowed: a number > 0 or none")
        if not tol >= 0:
            raise UsageError(f"reinitialisation tol = {tol!r}; allowed: a number >= 0")
        if grid.ghost < 1:
            raise UsageError("reinitialisation needs a grid ghost width >= 1")
        self.grid = grid
        self.band = None if band is None else float(band)
        self.tol = float(tol)
        self.cap = np.inf if band is None else float(band) * grid.h
        if max_iterations is None:
            # Serial fast sweeping of a distance needs a handful of rounds; every rank (or
            # periodic seam) a characteristic crosses can add one. This is a generous bound.
            max_iterations = 20 + 4 * sum(grid.proc_sizes) + 2 * sum(grid.periodic)
        self.max_iterations = int(max_iterations)
        if order not in (1, 2):
            raise UsageError(f"reinitialisation order = {order!r}; allowed: 1, 2")
        if order == 2 and grid.ghost < 2:
            raise UsageError("second-order reinitialisation needs a grid ghost width >= 2")
        self.order = int(order)

        self.stats = {"sweeps": 0, "exchanges": 0, "max_shift": 0.0, "iterations": 0,
                      "interface_cells": 0}

    def _sweeps(self, phi, fixed, mask, fa, rows, key, dims):
        """Rounds of 2^d first-order sweeps of the owned box `dims`, each followed by a ghost
        refresh, until no value moved by more than tol * h (collective), counted in
        stats[key]; SolverError when max_iterations run out."""
        from mpi4py import MPI

        g = self.grid
        ox, oy, oz, nx, ny, nz = dims
        for it in range(1, self.max_iterations + 1):
            change = sweeping.sweep(phi.data, fixed, ox, oy, oz, nx, ny, nz, g.dim, g.h, mask,
                                    fa, rows)
            self._refresh()
            change = g.comm.allreduce(float(change), op=MPI.MAX)
            if change <= self.tol * g.h:
                break
        else:
            raise SolverError(
                f"reinitialisation of {phi.name!r} did not converge in "
                f"{self.max_iterations} rounds of sweeps (last change {change / g.h:.3g} h > "
                f"tol {self.tol:g} h)")
        st = self.stats
        st["sweeps"] += it << g.dim
        st["exchanges"] += it
        st[key] = it

    def _second_order(self, phi, first, fixed, mask, fa, limit, dims):
        """Refine the converged first-order distance (copied in `first`, ghosts valid) to
        second order in the cells with |first| < limit (collective). The cells are visited
        in increasing |first|, the order of the upwind graph, so one pass is exact on a
        block; passes repeat after each ghost refresh until no value moves by more than
        tol * h (information from other ranks arrives one exchange per pass)."""
        from mpi4py import MPI

        g = self.grid
        ox, oy, oz, nx, ny, nz = dims
        cells = self._buffer("cells", (nx * ny * nz, 3), np.int64)
        keys = self._buffer("keys", (nx * ny * nz,), phi.data.dtype)
        n = sweeping.second_order_cells(first, fixed, ox, oy, oz, nx, ny, nz, limit, mask, fa,
                                        cells, keys)
        order = np.argsort(keys[:n], kind="stable")
        serial = g.comm.size == 1 and not any(g.periodic)
        for it in range(1, self.max_iterations + 1):
            change = sweeping.second_order_pass(phi.data, first, cells, order, g.dim, g.h,
                                                limit)
            self._refresh()
            if serial:  # no ghost carries another block's values: one pass is the answer
                break
            change = g.comm.allreduce(float(change), op=MPI.MAX)
            if it > 1 and change <= self.tol * g.h:
                break
        else:
            raise SolverError(
                f"second-order reinitialisation of {phi.name!r} did not converge in "
                f"{self.max_iterations} passes (last change {change / g.h:.3g} h)")
        self.stats["exchanges"] += it
        self.stats["iterations2"] = it

    def _refresher(self, phi, box):
        """The ghost refresh of a call: phi.update_ghosts, or with a box the parts of it that
        reach the box and the stencils' reach around it (the ghost width): the exchange with
        the other ranks (and across periodic seams) when the box meets such ghosts on any rank
        (collective: every rank decides the same), the wall mirrors when it meets a wall's on
        this rank; nothing else is read."""
        if box is None:
            return phi.update_ghosts
        g, lay = self.grid, phi.layout
        start, size = lay.owned_offset, lay.own_shape
        walls = exchange = False
        for d in range(g.dim if all(s.stop > s.start for s in box) else 0):
            s = box[2 - d]
            for side, reach in ((0, s.start - g.ghost < start[d]),
                                (1, s.stop + g.ghost > start[d] + size[d])):
                edge = (lay.own_start[d] + side * size[d]) == side * lay.global_shape[d]
                if not reach:
                    continue
                if edge and not g.periodic[d]:
                    walls = True
                else:
                    exchange = True
        from mpi4py import MPI

        if g.petsc_ghosts and g.comm.allreduce(int(exchange), op=MPI.MAX):
            return phi.update_ghosts
        return phi.fill_wall_ghosts if walls else (lambda: None)

    def _buffer(self, name, shape, dtype):
        """A reused scratch array (uninitialised; the kernels write what they read)."""
        if not hasattr(self, "_buffers"):
            self._buffers = {}
        a = self._buffers.get(name)
        if a is None or a.shape != tuple(shape) or a.dtype != dtype:
            a = self._buffers[name] = np.empty(shape, dtype=dtype)
        return a

    def _dims(self, layout, box=None, fa=0):
        """(ox, oy, oz, nx, ny, nz): the owned cells (ghosted indices of the first, sizes), or
        those of them in `box` ((z, y, x) slices of ghosted indices), widened to whole blocks
        of fa cells (the sweep visits whole blocks)."""
        ox, oy, oz = layout.owned_offset
        nx, ny, nz = layout.own_shape
        if box is None:
            return ox, oy, oz, nx, ny, nz
        f = max(fa, 1)
        lo, n = [ox, oy, oz], [nx, ny, nz]
        for d in range(3):
            s = box[2 - d]
            a = max(lo[d], (s.start // f) * f)
            b = max(min(lo[d] + n[d], -(-s.stop // f) * f), a)
            lo[d], n[d] = a, b - a
        return lo[0], lo[1], lo[2], n[0], n[1], n[2]

    def reinitialize(self, phi, keep_interface=False, active=None, box=None):
        """Turn the owned values of `phi` into a signed distance, in place; refresh its ghosts.

        keep_interface: True: hold interface cells at their value rather than rescale them;
        "rescale": bring their slope back to within SLOPE_TOLERANCE of 1 (module docstring).
        active (optional, the refinement mask): (fa, mask), mask a uint8 array indexed by
        [kk // fa, jj // fa, ii // fa] of phi's ghosted indices (`kernels.sweeping`): only
        cells of active blocks are initialised and swept, the others keep their values and
        are boundary data. None (default): every cell, as before.
        box (optional, with active): (z, y, x) slices of phi's ghosted indices that hold every
        active cell (ghosts included): the kernels and copies then visit that box only, and
        cells of phi outside it and more than the ghost width away are neither read nor
        written (they may hold anything), and ghosts are refreshed only where the box reaches
        them (`_refresher`). The result is the one without `box`, bit for bit:
        the same cells are visited in the same order (the conversion's eq. 14 redistances a
        cluster's box this way: the cost follows the box, not the block).
        """
        with log_event("reinitialize"):
            return self._reinitialize(phi, keep_interface, active, box)

    def _reinitialize(self, phi, keep_interface, active, box=None):
        g = self.grid
        if keep_interface == "rescale" and g.ghost < 2:
            raise UsageError("rescaling the interface cells needs a grid ghost width >= 2")
        lay = phi.layout
        if lay.array_shape != g.cells.array_shape or lay.stagger != g.cells.stagger:
            raise UsageError(f"field {phi.name!r} is not on the grid's cell layout")
        comm = g.comm
        from mpi4py import MPI

        if box is not None and active is None:
            raise UsageError("a reinitialisation box needs an active mask")
        dims = self._dims(lay, box, 0 if active is None else int(active[0]))
        ox, oy, oz, nx, ny, nz = dims
        dim, h = g.dim, g.h
        gz, gy, gx = phi.data.shape
        if box is None:
            whole = (slice(0, gz), slice(0, gy), slice(0, gx))
        else:  # the box and the stencils' reach around it (the ghost width)
            whole = tuple(slice(max(s.start - g.ghost, 0), min(s.stop + g.ghost, n))
                          for s, n in zip(box, phi.data.shape))
        if active is None:
            fa, mask, rows = 0, NO_MASK, sweeping.NO_ROWS
        else:
            fa, mask = int(active[0]), active[1]
            if box is None:
                rows = np.ascontiguousarray(mask.any(axis=2).astype(np.uint8))
            else:  # (rows outside the box are not visited)
                rows = self._buffer("rows", mask.shape[:2], np.uint8)
                bz, by, bx = (slice(s.start // fa, -(-s.stop // fa)) for s in box)
                rows[bz, by] = mask[bz, by, bx].any(axis=2)
        self._refresh = self._refresher(phi, box)  # (the sweeps' too)
        self._refresh()
        exchanges = 1
        if fa == 0:
            phi0 = phi.data.copy()  # the input with valid ghosts, for the zero-crossing diagnostic
        else:  # only active blocks (ghosts included) are read
            phi0 = self._buffer("phi0", phi.data.shape, phi.data.dtype)
            z, y, x = whole
            sweeping.copy_active(phi.data, phi0, x.start, y.start, z.start, x.stop - x.start,
                                 y.stop - y.start, z.stop - z.start, mask, fa)

        out = self._buffer("out", (nz, ny, nx), phi.data.dtype)
        fixed = self._buffer("fixed", (nz, ny, nx), np.uint8)
        n_iface, n_bad = sweeping.interface_init(
            phi.data, out, fixed, ox, oy, oz, nx, ny, nz, dim, h, self.cap,
            2 if keep_interface == "rescale" else int(bool(keep_interface)),
            mask, fa, self.SLOPE_TOLERANCE
        )
        counts = comm.allreduce(np.array([n_iface, n_bad], dtype=np.int64), op=MPI.SUM)
        n_iface, n_bad = int(counts[0]), int(counts[1])
        self.stats = {"sweeps": 0, "exchanges": exchanges, "max_shift": 0.0, "iterations": 0,
                      "interface_cells": int(n_iface)}
        if n_bad:
            raise SolverError(f"level set {phi.name!r} has {n_bad} non-finite value(s)")
        if n_iface == 0:
            # no interface anywhere: nothing to measure a distance from
            if self.band is not None:
                if fa == 0:
                    np.clip(phi.owned, -self.cap, self.cap, out=phi.owned)
                else:
                    sweeping.copy_active(np.clip(phi.data, -self.cap, self.cap), phi.data,
                                         ox, oy, oz, nx, ny, nz, mask, fa)
            self._refresh()
            self.stats["exchanges"] += 1
            return phi

        if fa == 0:
            phi.owned[...] = out
        else:
            sweeping.copy_active(out, phi.data, ox, oy, oz, nx, ny, nz, mask, fa)
        self._refresh()
        exchanges += 1
        self.stats["exchanges"] = exchanges
        self._sweeps(phi, fixed, mask, fa, rows, "iterations", dims)
        if self.order == 2:
            near = min(self.cap, self.SECOND_ORDER_BAND * h)
            # the whole array (or box and reach): cells beside the mask are read too (to
            # decide upwind)
            first = self._buffer("first", phi.data.shape, phi.data.dtype)
            first[whole] = phi.data[whole]
            self._second_order(phi, first, fixed, mask, fa, near, dims)
            if near < self.cap:
                # beyond the second-order band: first order again, from the refined values
                # (cells outside a mask hold +-cap, so they are left as they are)
                own = phi.data[oz:oz + nz, oy:oy + ny, ox:ox + nx]
                fixed |= np.abs(own) < near
                far = fixed == 0
                own[far] = np.where(own[far] <= 0.0, -self.cap, self.cap)
                self._refresh()
                self.stats["exchanges"] += 1
                self._sweeps(phi, fixed, mask, fa, rows, "iterations_far", dims)
        shift = sweeping.crossing_shift(phi0, phi.data, ox, oy, oz, nx, ny, nz, dim, mask, fa)
        self.stats["max_shift"] = comm.allreduce(float(shift), op=MPI.MAX) * h
        return phi

