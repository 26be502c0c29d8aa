"""The grid level set: phi advected by the velocity and kept a signed distance.

Reads `velocity`; creates `state.interface` (`interface.Interface`: phi, phi_leaf, the leaf grid
and the mask) and advances it: writes `phi` (cell-centred, phi <= 0 water). Each step advects phi with the
configured scheme, adds the water of an inflow patch (a short cylinder of water inside the
patch while the inflow runs) and, every `levelset.reinit_every` steps, reinitialises phi by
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


def inflow_phi(config, grid, X, t):
    """The level set of the water an inflow patch adds at time t (a short cylinder inside the
    patch, 2 h deep) at points X = (X, Y, Z) (broadcastable), or None when no inflow runs."""
    inflow = config["inflow"]
    if inflow["face"] == "none" or not inflow["t_start"] <= t <= inflow["t_stop"]:
        return None
    d = "xyz".index(inflow["face"][0])
    wall = grid.origin[d] + (0.0 if inflow["face"].endswith("lower") else grid.size[d])
    depth = np.abs(X[d] - wall) - 2.0 * grid.h
    r = np.sqrt(sum((X[e] - inflow["center"][e]) ** 2 for e in range(grid.dim) if e != d))
    return np.maximum(r - inflow["radius"], depth)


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
        self._figures = self._measure(state)

    def step(self, state, dt):
        phi = self.interface.phi_leaf
        self.interface.update_mask()
        self.advect_phi(state, phi, dt)
        self._add_inflow_water(state, state.time + dt)
        reinit = self.reinit_every and (state.step + 1) % self.reinit_every == 0
        if reinit:
            # Advected phi is near a distance; rescaling its interface cells every step
            # would drift the interface (see reinit.py), so they keep their values.
            self.reinit_phi(phi)
        self.interface.finish()
        self._figures = self._measure(state)
        self._figures["reinit"] = int(bool(reinit))

    def _add_inflow_water(self, state, t):
        g, phi = self.grid, self.interface.phi_leaf
        X = g.coordinates(g.cells)
        water = inflow_phi(self.config, state.grid, X, t)
        if water is not None:
            np.minimum(phi.data, water, out=phi.data)
            if self.refinement is None and self.band_mask is not None:
                # the uniform grid's band mask was built before this water came in: rebuild
                # it, or the clamp of `finish` would take the water outside the old band away
                self.interface.update_mask()
        return water is not None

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
