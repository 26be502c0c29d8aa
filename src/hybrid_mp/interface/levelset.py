"""The grid level set: phi advected by the velocity and kept a signed distance.

Reads `velocity`; creates `state.interface` (`interface.Interface`: phi, phi_leaf, the leaf grid
and the mask) and advances it: writes `phi` (cell-centred, phi <= 0 water). Each step advects phi with the
configured scheme, takes the water of an inflow patch in across its face (the ghost cells
beyond the patch hold the water column it feeds, `InflowColumn`) and, every `levelset.reinit_every` steps, reinitialises phi by
fast sweeping.
Reports the volume (area in 2D) of phi <= 0 relative to the initial one.

Refinement (grid.levels = L > 0, `hybrid_mp.interface.refinement`): the level set lives on the
leaf grid (cells h / 2^L) as state field `phi_leaf`; `phi` stays the base-grid field (phi_leaf's value at
the base cell centres) for the other stages, probes and the output. Each step rebuilds the
mask of refined base cells from phi_leaf first, advects phi_leaf in the base velocity
prolonged to the leaf faces, reinitialises it, clamps it outside the mask to +-cap with its
sign and restricts it to `phi` (`Interface.update_mask` / `finish`); output `refinement` is
the mask. With L = 0 the leaf grid is
the base grid and `phi` is the level set; no prolongation or restriction runs.
The advection (and the prolongation it reads) and the reinitialisation only visit the leaf
cells of masked tiles (2 leaf cells per axis; `LevelSet.MASKED`; the nested masks of
`refinement.Refinement`), so their cost follows the interface, not the leaf grid. With L = 0
the same mask is built on the base grid with tiles of one cell (`Interface.mask`): phi is
advected and reinitialised in the band only and clamped to +-cap outside it, as phi_leaf is
at L > 0.
"""

import math

import numpy as np

from hybrid_mp.app.registry import initial_phi
from hybrid_mp.core.advection import Advector
from hybrid_mp.core.simulation import Stage
from hybrid_mp.interface.interface import Interface
from hybrid_mp.interface.reinit import Reinitializer


# levelset.reinit_interface -> Reinitializer.reinitialize's keep_interface
KEEP_INTERFACE = {"hold": True, "rescale": "rescale"}


class InflowColumn:
    """The water an inflow patch feeds, as the level set's boundary data: a column of water
    beyond the patch's face (the patch's radius, on its axis). While the inflow runs, the
    ghost cells beyond the face within REACH cells of the patch hold the signed distance of
    that column joined to the water inside (`Field.fixed_ghosts`, `set_ghosts`), so water
    comes in only by the advection across the face, where the flow prescribes the patch's
    velocity: the patch's volume flux. Inside the domain (`apply`), the rows within REACH
    cells of the face take min(phi, their distance to the column), which is > 0 there (no
    cell becomes water) and keeps phi a distance beside the ghost water for the mask and the
    reinitialisation. (The 2 h deep cylinder refilled with water every step that this
    replaces turned whatever the jet's sides drew into it into water: docs/validation.md,
    "The pour's jet impact".)"""

    REACH = 3  # cells: the ghost layers and interior rows it writes, and its lateral margin

    def __init__(self, config, fields):
        """fields: the level set the stage advances first (phi_leaf), then any other field
        of it that needs the boundary data in its ghosts (phi with grid.levels > 0)."""
        self.inflow = inflow = config["inflow"]
        self.on = (inflow["t_start"], inflow["t_stop"])
        self._ghosts, self._inside = [], None
        d = "xyz".index(inflow["face"][0])
        for n, field in enumerate(fields):
            g, lay = field.grid, field.layout
            s, r = np.broadcast_arrays(*self._axial(g, g.coordinates(lay)))
            R, reach = inflow["radius"], self.REACH * g.h
            near = r <= R + reach
            ghost = np.flatnonzero(near & (s > 0))
            # the row inside the face below each ghost cell (same position along the face)
            index = list(np.unravel_index(ghost, s.shape))
            index[2 - d][...] = (lay.global_shape[d] - 1 - lay.ghost_start[d]
                                 if inflow["face"].endswith("upper") else -lay.ghost_start[d])
            edge = np.ravel_multi_index(tuple(index), s.shape)
            rs, ss = r.reshape(-1)[ghost], s.reshape(-1)[ghost]
            self._ghosts.append((field, ghost, edge, rs, ss, g.h))
            if n == 0:  # the field the level set advances: its owned rows beside the face
                own = np.zeros(s.shape, dtype=bool)
                own[lay.owned] = True
                rows = own & near & (s >= -reach)
                dist = np.sqrt(np.maximum(r - R, 0.0) ** 2 + s ** 2)  # to the column, s < 0
                self._inside = (field, np.flatnonzero(rows), dist[rows].copy())

    def running(self, t):
        return self.on[0] <= t <= self.on[1]

    def apply(self, t):
        """Before a step ending at t: the rows beside the face lowered to their distance to
        the column, then `set_ghosts(t)`. Collective."""
        if self.running(t):
            field, index, dist = self._inside
            flat = field.data.reshape(-1)
            flat[index] = np.minimum(flat[index], dist)
        return self.set_ghosts(t)

    def set_ghosts(self, t):
        """While the inflow runs at t, the ghosts beyond the patch hold the distance of the
        column joined to the water inside: r - R beside the patch; within it -min(R - r, s +
        depth), s the ghost's distance beyond the face and depth = max(0, h/2 - phi) how far
        the water reaches in from the face (phi of the row inside, taken as a distance along
        the axis: a jet through the face gives the side's R - r, an empty domain the face's
        s). Held until the next call (mirrors once the inflow stopped); ghosts refreshed.
        Collective. Whether the inflow runs."""
        on = self.running(t)
        R = self.inflow["radius"]
        for field, ghost, edge, r, s, h in self._ghosts:
            field.fixed_ghosts = None
            field.update_ghosts()  # the row inside, and mirrors where nothing is fixed
            if on:
                depth = np.maximum(0.0, 0.5 * h - field.data.reshape(-1)[edge])
                value = np.where(r <= R, -np.minimum(R - r, s + depth), r - R)
                field.fixed_ghosts = (ghost, value)
                field.fill_wall_ghosts()
        return on

    def _axial(self, g, X):
        """(distance beyond the face, > 0 outside the domain; distance from the patch's axis)
        of points X = (X, Y, Z)."""
        d = "xyz".index(self.inflow["face"][0])
        r = np.sqrt(sum((X[e] - self.inflow["center"][e]) ** 2 for e in range(g.dim) if e != d))
        return self._beyond(g, X[d]), r

    def _beyond(self, g, x):
        """The distance beyond the face (> 0 outside the domain) of coordinates x along its
        axis."""
        face = self.inflow["face"]
        d, upper = "xyz".index(face[0]), face.endswith("upper")
        wall = g.origin[d] + (g.n[d] * g.h if upper else 0.0)
        return (x - wall) * (1.0 if upper else -1.0)

    def beside_face(self, g, pos):
        """Whether points pos (n, 3) are within 2 h of the patch's face or beyond it (the
        `entrance` test along the face's axis alone)."""
        return self._beyond(g, pos[:, "xyz".index(self.inflow["face"][0])]) >= -2.0 * g.h

    def entrance(self, g, X):
        """Whether points X = (X, Y, Z) are within the patch's radius and 2 h of its face."""
        s, r = self._axial(g, X)
        return (r <= self.inflow["radius"]) & (s >= -2.0 * g.h)


class LevelSet(Stage):
    """The plain level set (levelset.method = "plain"); `pls.ParticleLevelSet` extends it."""

    name = "levelset"

    def __init__(self, config):
        self.config = config
        self.reinit_every = config["levelset"]["reinit_every"]
        band = config["levelset"]["reinit_band"]
        self.band = band if band > 0 else None
        self.levels = config["grid"]["levels"]
        self._figures = {}

    # Mask band: tiles with |phi_leaf| below this many leaf cells somewhere inside.
    MASK_BAND = 3.0
    # Advect, prolong and reinitialise on the masked tiles only (False: the whole leaf grid,
    # as before the mask-restricted kernels, and with L = 0 no mask at all, as before the
    # band restriction of the uniform grid; kept for comparisons: bench/bench_levelset.py).
    MASKED = True
    PASSES = {"semi-lagrangian": 1, "maccormack": 2, "bfecc": 3}

    def _make_interface(self, state):
        """state.interface: phi (and with L > 0 phi_leaf, the leaf grid and the mask), built
        once; self.grid is the grid the level set lives on (the leaf grid)."""
        if state.interface is None:
            cfl = self.config["time"]["cfl"]
            passes = self.PASSES[self.config["advection"]["scheme"]]
            state.interface = Interface(state.grid, self.levels, band=self.MASK_BAND,
                                        dilate=max(1, math.ceil(cfl)), cap=self.band,
                                        nested=passes + 1, masked=self.MASKED)
            state.fields.update(state.interface.fields())
        self.interface = state.interface
        self.refinement = self.interface.refinement
        self.band_mask = self.interface.mask  # (pls.ParticleLevelSet has a `mask` of its own)
        self.grid = self.interface.leaf
        if self.refinement is not None:
            self.leaf_velocity = self.grid.new_velocity("velocity_leaf")

    def leaf_velocity_of(self, state):
        """The velocity the level set is advected in: the base velocity, prolonged to the
        leaf faces with L > 0."""
        if self.refinement is None:
            return state.velocity
        self.refinement.prolong(state.velocity, self.leaf_velocity, masked=self.MASKED)
        return self.leaf_velocity

    def advect_phi(self, state, phi, dt):
        """Advect the level set (on the mask's cells with MASKED)."""
        vel = self.leaf_velocity_of(state)
        active = None
        if self.band_mask is not None and self.MASKED:
            r = self.band_mask
            active = (r.tile, r.blocks[: self.PASSES[self.advector.scheme]])
        self.advector.advect_scalar(phi, vel, dt, active=active)

    def reinit_phi(self, phi):
        """Reinitialise, keeping interface values (on the mask's cells with MASKED)."""
        active = None
        if self.band_mask is not None and self.MASKED:
            active = (self.band_mask.tile, self.band_mask.blocks[0])
        self.reinit.reinitialize(phi, keep_interface=self.keep_interface, active=active)

    def setup(self, state, restart=False):
        self._make_interface(state)
        grid = self.grid
        self.advector = Advector(grid, self.config["advection"]["scheme"],
                                 self.config["advection"]["limiter"])
        self.reinit = Reinitializer(grid, band=self.band,
                                    order=self.config["levelset"]["reinit_order"])
        # interface cells: held, or their slope brought back to within 2% of 1 (reinit.py)
        self.keep_interface = KEEP_INTERFACE[self.config["levelset"]["reinit_interface"]]
        self.inflow = None
        if self.config["inflow"]["face"] != "none":
            fields = [self.interface.phi_leaf]
            if self.refinement is not None:
                fields.append(self.interface.phi)
            self.inflow = InflowColumn(self.config, fields)
        if not restart:
            phi = self.interface.phi_leaf
            X, Y, Z = grid.coordinates(grid.cells)
            phi.data[...] = initial_phi(self.config, X, Y, Z)
            phi.update_ghosts()
            # The initial shapes are signed distances: their interface cells keep those
            # values (the first-order estimate phi/|g| of an arbitrary input moved them by up
            # to 0.02 h, a curvature noise of O(1) that no refinement removes: the static
            # droplet's spurious currents did not fall with h; docs/validation.md)
            self.reinit.reinitialize(phi, keep_interface=True)
            self.interface.update_mask()
            self.interface.finish()
            state.meta["initial_volume"] = self.interface.water_volume()
        self.inflow_ghosts(state.time)
        self._figures = self._measure(state)

    def restored(self, state):
        """After a restart: the inflow's ghosts as the run had them at the restored time
        (before the flow rebuilds its face densities from phi)."""
        self.inflow_ghosts(state.time)

    def step(self, state, dt):
        phi = self.interface.phi_leaf
        self.apply_inflow(state.time + dt)
        self.interface.update_mask()
        self.advect_phi(state, phi, dt)
        reinit = self.reinit_every and (state.step + 1) % self.reinit_every == 0
        if reinit:
            # Advected phi is near a distance; rescaling its interface cells every step
            # would drift the interface (see reinit.py), so they keep their values.
            self.reinit_phi(phi)
        self.interface.finish()
        self.inflow_ghosts(state.time + dt)
        self._figures = self._measure(state)
        self._figures["reinit"] = int(bool(reinit))

    def apply_inflow(self, t):
        """The inflow's boundary data for the step ending at t (`InflowColumn`), before the
        mask is rebuilt (it covers the rows the column lowered). Whether the inflow runs."""
        return self.inflow is not None and self.inflow.apply(t)

    def inflow_ghosts(self, t):
        """At the end of a step: the inflow's ghosts from the new phi (what the flow reads,
        and what a restart rebuilds)."""
        if self.inflow is not None:
            self.inflow.set_ghosts(t)

    def _measure(self, state):
        vol = self.interface.water_volume()
        v0 = state.meta.get("initial_volume", vol)
        fig = {"volume": vol, "volume_ratio": vol / v0 if v0 else float("nan"),
               "limited_fraction": self.advector.stats.get("limited_fraction", 0.0)}
        if self.refinement is not None:
            fig["refined_cells"] = state.grid.comm.allreduce(self.refinement.active_cells)
        return fig

    def figures(self):
        return dict(self._figures)

    def cell_outputs(self, state):
        out = {"phi": self.interface.phi.owned}
        if self.refinement is not None:
            out["refinement"] = self.refinement.cell_output()
        return out
