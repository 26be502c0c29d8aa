"""The particle level set (Enright, Fedkiw, Ferziger, Mitchell 2002): stage `levelset` with
levelset.method = "particle" (the default).

Reads `velocity`; advances `state.interface` (phi, phi_leaf and the markers, as the plain level
set, `levelset.LevelSet`) and hands the escaped air markers over (below). With grid.levels > 0
phi, the markers' band, radii and seeding are on the leaf grid (`phi_leaf`, see interface.py
and refinement.py); the marker container uses the base grid (same partition) and is advected
in the base velocity. Markers are a `particles.Particles` set named "markers" with attributes
`sign` (int8: +1 air, -1 water) and `radius`. Per step, in Enright's order:

1. advect phi (the configured advection scheme) and the markers (midpoint RK2 in the MAC
   velocity, `Particles.advect(migrate=True)`: markers cross rank boundaries there);
   an inflow patch's water comes in across its face (`levelset.InflowColumn`, set before
   the advection) and air markers in its entrance are dropped;
2. correct phi with the escaped markers (sign * phi(x_p) < -radius): every escaped marker
   gives phi_p = sign (r_p - |x - x_p|) at the cell centres of its interpolation stencil,
   phi+ = max(phi, phi_p) over air markers, phi- = min(phi, phi_p) over water markers, and
   phi = phi+ where |phi+| <= |phi-|, else phi-; other ranks' markers near a block come
   from `Particles.ghosts`;
3. reinitialise (keep_interface=True), correct again;
4. markers still escaped are taken out (`levelset.escape_rule`, threshold E = escape_cells h):
   rule "depth" (default) takes an air marker out when it is still beyond its radius after
   the last correction (phi(x_p) < -radius) and phi before that correction (kept by
   `kernels.pls.escaped`) puts it deeper than E in the water: the correction lifts phi at an
   escaped marker to within sqrt(d)/2 h - radius of the surface, so after it no marker is
   ever 1 h deep, and air carried into the water would only keep re-making a sub-cell pocket;
   water markers, and every marker under rule "distance", go when sign * phi(x_p) < -E after
   the last correction. Air markers taken out are HANDED OVER (below), water markers are
   counted and dropped; the others get radius = clamp(sign * phi(x_p), radius_min h,
   radius_max h);
5. every `levelset.reseed_every` steps: markers in cells outside the band |phi| < seed_band h
   and those beyond the per-cell count are deleted (the highest ids go), cells in the band
   with fewer markers get new ones (`kernels.pls.seed`: slot parity sets the sign, attraction
   to a random phi goal in the band, at most 15 iterations).

Random numbers come from the global cell index, the step and the marker's slot (a counter
based hash), and ids from `Particles.add(keys=cell * count + slot)`, so seeding does not depend
on the number of ranks. The markers are `state.particles["markers"]` (and
`state.interface.markers`): checkpoints hold them with their id counter and a restart loads
them back (the driver), so a restart continues the same run. `Interface.reseed(region, step)`
reseeds a region of leaf cells with the same seeding (`_reseed_region`).

Escaped-marker hand-over (the source of SPH bubbles)
----------------------------------------------------
Every step, on every rank, the air markers taken out in 4. are put on the state as hand-over
"escaped_air": `state.handover.take("escaped_air")` (local, by a stage after this one in the
same step) returns this rank's `frames.ParticleSet` of them (None if taken already), with

    id            the marker's id
    velocity (3)  the MAC velocity at the marker when it was handed over
    radius        its radius (length units, in [radius_min h, radius_max h])
    time          the simulated time at the end of the step it escaped in

and positions where it escaped (on the rank that owns that point). A stage that does not take
them leaves them "unclaimed": frames then show, as particle set `escaped`, every air marker
handed over since the previous frame and not taken (checkpoints keep those too, so a restarted
run writes the same frames); with a consumer (the SPH bubbles) `escaped` stays empty and the
bubbles show them. Counts per step are diagnostics `levelset.escaped_air` (handed over) and
`levelset.escaped_water` (water markers dropped in the air).
"""

import time

import numpy as np

from hybrid_mp.errors import SolverError
from hybrid_mp.interface.levelset import LevelSet
from hybrid_mp.io.frames import ParticleSet
from hybrid_mp.kernels import pls as K
from hybrid_mp.particles.container import Particles

HANDOVER = "escaped_air"  # the state.handover name of the escaped air markers
ESCAPE_RULES = {"distance": K.DISTANCE, "depth": K.DEPTH}  # levelset.escape_rule


class _Clock:
    """Wall seconds per phase of a step (`ParticleLevelSet.timings`, for the benchmark)."""

    def __init__(self):
        self.seconds = {}
        self.t = time.perf_counter()

    def __call__(self, phase):
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.t
        self.t = now


def markers_per_cell(config, dim):
    n = config["levelset"]["markers_per_cell"]
    return n if n > 0 else (16 if dim == 2 else 64)


class ParticleLevelSet(LevelSet):
    name = "levelset"

    def __init__(self, config):
        super().__init__(config)
        ls = config["levelset"]
        self.reseed_every = ls["reseed_every"]
        self.seed_band = ls["seed_band"]
        self.rmin_cells, self.rmax_cells = ls["radius_min"], ls["radius_max"]
        self._phip = self._phim = None  # phi+ / phi- of the corrections (reused)
        self._index = None  # the escaped markers' indices (reused scratch)
        self._samples = None  # phi at the markers, kept by the last correction of a step
        self._no_samples = np.empty(0)  # (writable: the kernels' `values` when none are kept)

    # -- setup / restart -------------------------------------------------------------------
    def setup(self, state, restart=False):
        self._make_interface(state)
        g = self.grid  # the leaf grid (the base grid at grid.levels = 0)
        self.target = markers_per_cell(self.config, g.dim)
        self.rmin, self.rmax = self.rmin_cells * g.h, self.rmax_cells * g.h
        self.escape = self.config["levelset"]["escape_cells"] * g.h
        self.rule = ESCAPE_RULES[self.config["levelset"]["escape_rule"]]
        # The container lives on the base grid (same partition as the leaf grid): markers
        # migrate by it and are advected in the base MAC velocity directly.
        self.markers = Particles(state.grid, {"sign": 1, "radius": 1}, {"sign": np.int8},
                                 name="markers", out_of_domain="remove")
        state.particles["markers"] = self.markers
        state.handover.declare(HANDOVER, output="escaped")
        self._geometry(g)
        self._counts = dict.fromkeys(("corrected", "escaped_air", "escaped_water", "seeded",
                                      "deleted", "markers", "band_cells"), 0)
        super().setup(state, restart)
        self.interface.attach_markers(self.markers, lambda region, step, corner:
                                      self._reseed_region(state, region, step, corner))
        if not restart:
            self._reseed(state, step=0)
        self._figures = self._measure_pls(state)

    def _geometry(self, g):
        lay = g.cells
        o, n = lay.owned_offset, lay.own_shape
        self.own = np.array([o[0], o[0] + n[0], o[1], o[1] + n[1], o[2], o[2] + n[2]],
                            dtype=np.int64)
        self.org = np.array(g.local_origin(lay), dtype=float)
        self.origin3 = np.zeros(3)
        self.origin3[: g.dim] = g.origin
        self.start = np.array(lay.own_start, dtype=np.int64)
        self.shape = np.array(lay.own_shape, dtype=np.int64)
        self.nglobal = np.array(g.n, dtype=np.int64)
        self.lo = np.full(3, -np.inf)
        self.hi = np.full(3, np.inf)
        for d in range(g.dim):
            if not g.periodic[d]:
                self.lo[d] = g.origin[d]
                self.hi[d] = g.origin[d] + g.n[d] * g.h
        self.mask = np.zeros(lay.own_shape[::-1], dtype=np.uint8)

    # -- one step --------------------------------------------------------------------------
    def step(self, state, dt):
        g, phi, vel = self.grid, self.interface.phi_leaf, state.velocity
        t_new = state.time + dt
        clock = _Clock()
        inflow = self.apply_inflow(t_new)
        self.interface.update_mask()
        self.advect_phi(state, phi, dt)
        clock("advect_phi")
        self.markers.advect(vel, dt, migrate=True)
        clock("advect_markers")
        if inflow:
            self._drop_air_in_inflow(state.grid)
        # other ranks' markers near the block (none on one rank without periodic axes)
        ghosts = self.markers.ghosts(2.0 * g.h) if g.petsc_ghosts else None
        reinit = self.reinit_every and (state.step + 1) % self.reinit_every == 0
        # the last correction keeps phi at the markers: the hand-over reuses it when that
        # correction changed phi nowhere (on no rank), instead of sampling phi again
        corrected, changed = self._correct(phi, ghosts, keep_samples=not reinit)
        clock("correct")
        if reinit:
            self.reinit_phi(phi)
            clock("reinit")
            more, changed = self._correct(phi, ghosts, keep_samples=True)
            corrected += more
            clock("correct")
        n_air, n_water = self._hand_over(state, vel, t_new, sampled=not changed)
        clock("hand_over")
        step = state.step + 1
        seeded = deleted = 0
        if self.reseed_every and step % self.reseed_every == 0:
            seeded, deleted = self._reseed(state, step)
        else:
            self._counts["band_cells"] = K.band_cells(phi.data, self.own, self.seed_band * g.h,
                                                      self.mask)
        clock("reseed")
        self.interface.finish()
        self.inflow_ghosts(t_new)
        self.timings = clock.seconds
        self._counts.update(corrected=corrected, escaped_air=n_air, escaped_water=n_water,
                            seeded=seeded, deleted=deleted)
        self._figures = self._measure_pls(state)
        self._figures["reinit"] = int(bool(reinit))

    def _correct(self, phi, ghosts, keep_samples=False):
        """One error correction of phi from own and ghost escaped markers. Collective.

        Returns (escaped markers used here, whether phi changed on any rank). phi's ghosts
        must be up to date on entry (advect and reinit leave them so). Only the owned cells
        of the escaped markers' interpolation stencils can change: one pass over the markers
        finds the escaped ones (`kernels.pls.escaped`: phi sampled, no per-marker
        temporaries; with keep_samples phi(x_p) of own markers is kept in self._samples),
        phi+ / phi- start as phi on the stencil cells of the escaped ones (sign phi(x_p) <
        -radius), `kernels.pls.correct` (given only those markers) updates them there and
        they are merged there. The result is that of the whole-array correction; the cost
        follows the markers, not the grid. When no rank found an escaped marker, phi is left
        as it is and its ghosts are not refreshed again."""
        from mpi4py import MPI

        g, d = phi.grid, phi.data
        if self._phip is None or self._phip.shape != d.shape:
            self._phip, self._phim = np.empty_like(d), np.empty_like(d)
        phip, phim = self._phip, self._phim
        n = self.markers.count
        if self._index is None or len(self._index) < max(n, ghosts.count if ghosts else 0):
            size = max(n, ghosts.count if ghosts else 0)
            self._index = np.empty(size + size // 4, dtype=np.int64)
        if keep_samples and (self._samples is None or len(self._samples) < n):
            self._samples = np.empty(n + n // 4)
        sets, cells = [], []
        for s in (self.markers, ghosts):
            if s is None or not s.count:
                continue
            store = keep_samples and s is self.markers
            m = K.escaped(d, self.org, g.h, s.positions, s["sign"], s["radius"], s.count,
                          self._index, self._samples if store else self._no_samples,
                          store)
            if m:
                esc = self._index[:m]
                pos = np.ascontiguousarray(s.positions[esc])
                sets.append((pos, s["sign"][esc], s["radius"][esc]))
                cells.append(self._stencil_cells(pos, g))
        if not phi.grid.comm.allreduce(1 if sets else 0, op=MPI.MAX):
            return 0, False
        used = 0
        if sets:
            idx = np.unique(np.concatenate(cells))
            phip.flat[idx] = phim.flat[idx] = d.flat[idx]
            for pos, sign, radius in sets:
                used += K.correct(d, self.org, g.h, g.dim, self.own, pos, sign, radius, len(pos),
                                  phip, phim)
            K.merge(d, phip, phim, idx)
        phi.update_ghosts()
        return int(used), True

    def _stencil_cells(self, pos, g):
        """Flat indices (into the ghosted array) of the owned cells of the 2^d interpolation
        stencils at pos, as `kernels.pls.correct` finds them."""
        nz, ny, nx = self._phip.shape
        base = [np.floor((pos[:, e] - self.org[e]) / g.h).astype(np.int64) for e in range(g.dim)]
        if g.dim == 2:
            base.append(np.zeros(len(pos), dtype=np.int64))
        out = []
        for dk in range(2 if g.dim == 3 else 1):
            for dj in range(2):
                for di in range(2):
                    i, j, k = base[0] + di, base[1] + dj, base[2] + dk
                    ok = ((i >= self.own[0]) & (i < self.own[1]) & (j >= self.own[2])
                          & (j < self.own[3]) & (k >= self.own[4]) & (k < self.own[5]))
                    out.append(((k * ny + j) * nx + i)[ok])
        return np.concatenate(out)

    def _hand_over(self, state, vel, t, sampled=False):
        """Take out markers still escaped; adjust the radii of the others. Collective.

        sampled: phi at the markers is self._samples (kept by the last correction, which
        left phi unchanged), so it is not sampled again (`kernels.pls.classify`)."""
        m, phi = self.markers, self.interface.phi_leaf
        out = np.empty(m.count, dtype=np.bool_)
        radius = m["radius"]
        kept = self._samples if m.count else self._no_samples  # phi before the last correction
        values = kept if sampled else self._no_samples
        n_air, n_water = K.classify(phi.data, self.org, phi.grid.h, m.positions, m["sign"], radius,
                                    m.count, self.rmin, self.rmax, self.escape, self.rule, out,
                                    values, bool(sampled), kept)
        air = out & (m["sign"] > 0) if n_air else None
        if air is None or not air.any():
            state.handover.put(HANDOVER, ParticleSet(np.zeros((0, 3))))
        else:
            pos = m.positions[air]
            state.handover.put(HANDOVER, ParticleSet(pos, {
                "id": np.array(m.ids[air]), "velocity": m.sample(vel, pos),
                "radius": radius[air].copy(), "time": np.full(int(air.sum()), float(t))}))
        if n_air + n_water:
            m.remove(out)
        return int(n_air), int(n_water)

    def _drop_air_in_inflow(self, g):
        """Air markers in the patch's entrance (its radius, 2 h from the face) are dropped:
        the water coming in there holds no air."""
        m = self.markers
        if m.count:  # the test on the markers within 2 h of the face only (one column read)
            pos = m.positions
            near = np.flatnonzero(self.inflow.beside_face(g, pos))
            drop = np.zeros(m.count, dtype=bool)
            p = pos[near]
            drop[near] = self.inflow.entrance(g, (p[:, 0], p[:, 1], p[:, 2]))
            m.remove(drop & (m["sign"] > 0))

    def _reseed(self, state, step):
        """Delete markers outside the band or beyond the per-cell count; fill band cells."""
        g, phi, m = self.grid, self.interface.phi_leaf, self.markers
        band = self.seed_band * g.h
        self._counts["band_cells"] = K.band_cells(phi.data, self.own, band, self.mask)
        counts = np.zeros(self.mask.shape, dtype=np.int64)
        delete = np.zeros(m.count, dtype=np.int8)
        K.count_cells(m.positions, m.count, g.dim, self.origin3, g.h, self.start, self.shape,
                      self.mask, self.target, counts, delete)
        deleted = m.remove(delete.astype(bool))
        return self._seed(phi, self.mask, counts, step), int(deleted)

    def _reseed_region(self, state, region, step, corner=(0, 0, 0)):
        """`Interface.reseed`: markers in the cells of `region` (bool [k, j, i] over a box of
        the owned leaf cells whose first cell is owned cell `corner`, (i, j, k)) deleted, the
        region's band cells seeded to the per-cell count. Only the box is visited (and the
        markers once, by a kernel): the cost follows the region, not the block. Collective;
        returns the number seeded."""
        g, phi, m = self.grid, self.interface.phi_leaf, self.markers
        region = np.ascontiguousarray(region, dtype=bool)
        corner = np.array(corner, dtype=np.int64)
        if m.count:
            inside = np.empty(m.count, dtype=np.uint8)
            if K.in_region(m.positions, m.count, g.dim, self.origin3, g.h, self.start,
                           self.shape, corner, region, inside):
                m.remove(inside.view(bool))
        nz, ny, nx = region.shape
        own = self.own[::2] + corner  # the box's first cell, local ghosted (i, j, k)
        box = np.array([own[0], own[0] + nx, own[1], own[1] + ny, own[2], own[2] + nz],
                       dtype=np.int64)
        mask = np.zeros(region.shape, dtype=np.uint8)
        K.band_cells(phi.data, box, self.seed_band * g.h, mask)
        mask &= region.astype(np.uint8)
        return self._seed(phi, mask, np.zeros(mask.shape, dtype=np.int64), step, box,
                          self.start + corner)

    def _seed(self, phi, mask, counts, step, own=None, start=None):
        """New markers in the cells of `mask` with counts below the target (mask, counts: the
        owned block, or the box `own` (local ghosted bounds) from global cell `start`).
        Collective."""
        g, m = self.grid, self.markers
        own = self.own if own is None else own
        start = self.start if start is None else start
        band = self.seed_band * g.h
        need = int(np.where(mask > 0, np.maximum(self.target - counts, 0), 0).sum())
        pos = np.zeros((need, 3))
        sign = np.zeros(need)
        radius = np.zeros(need)
        keys = np.zeros(need, dtype=np.int64)
        k = K.seed(phi.data, self.org, g.h, g.dim, own, start, self.nglobal, mask,
                   counts, self.target, step, band, self.rmin, self.rmax, self.origin3, self.lo,
                   self.hi, pos, sign, radius, keys)
        space = int(np.prod(self.nglobal)) * self.target
        before = m.count
        m.add(pos[:k], keys=keys[:k], key_space=space, sign=sign[:k].astype(np.int8),
              radius=radius[:k])
        # the markers there were are home (migrated by the step's advection, not moved since):
        # only the new ones may have left the block
        stats = m.migrate(first=before)
        if stats["removed"]:
            raise SolverError(f"pls: {stats['removed']} seeded markers fell outside the domain")
        return int(k)

    # -- diagnostics / output --------------------------------------------------------------
    def _measure_pls(self, state):
        fig = self._measure(state)
        c = self._counts
        local = np.array([self.markers.count, c["corrected"], c["escaped_air"], c["escaped_water"],
                          c["seeded"], c["deleted"], c["band_cells"]], dtype=np.int64)
        from mpi4py import MPI

        total = np.empty_like(local)
        state.grid.comm.Allreduce(local, total, op=MPI.SUM)
        names = ("markers", "corrected", "escaped_air", "escaped_water", "seeded", "deleted",
                 "band_cells")
        fig.update({k: int(v) for k, v in zip(names, total)})
        fig["reinit"] = 0
        return fig

    def cell_outputs(self, state):
        out = super().cell_outputs(state)
        if self.refinement is None:  # the band cells; with grid.levels > 0, the mask
            out["refinement"] = self.mask.astype(float)
        return out
