"""The grid level set: phi advected by the velocity and kept a signed distance.

Reads `velocity`; writes `phi` (cell-centred, phi <= 0 water). Each step advects phi with the
configured scheme, adds the water of an inflow patch (a short cylinder of water inside the
patch while the inflow runs) and, every `levelset.reinit_every` steps, reinitialises phi by
fast sweeping.
Reports the volume (area in 2D) of phi <= 0 relative to the initial one.
"""

import numpy as np

from hybrid_mp.advection import Advector
from hybrid_mp.registry import initial_phi
from hybrid_mp.reinit import Reinitializer
from hybrid_mp.simulation import Stage


def heaviside_water(phi, h):
    """The smeared water indicator H(-phi) of half-width 1.5 h: 1 in water, 0 in air."""
    p = np.clip(phi / (1.5 * h), -1.0, 1.0)
    return 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)


def water_volume(phi):
    """Volume of phi <= 0 from the smeared Heaviside (sub-cell accurate)."""
    return phi.sum(heaviside_water(phi.owned, phi.grid.h)) * phi.grid.cell_volume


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
        self._figures = {}

    def setup(self, state, restart=False):
        grid = state.grid
        self.advector = Advector(grid, self.config["advection"]["scheme"],
                                 self.config["advection"]["limiter"])
        self.reinit = Reinitializer(grid, band=self.band)
        state.fields["phi"] = phi = grid.new_field("phi")
        if not restart:
            X, Y, Z = grid.coordinates(grid.cells)
            phi.data[...] = initial_phi(self.config, X, Y, Z)
            phi.update_ghosts()
            self.reinit.reinitialize(phi)
            state.meta["initial_volume"] = water_volume(phi)
        self._figures = self._measure(state)

    def step(self, state, dt):
        phi = state.fields["phi"]
        self.advector.advect_scalar(phi, state.velocity, dt)
        self._add_inflow_water(state, state.time + dt)
        reinit = self.reinit_every and (state.step + 1) % self.reinit_every == 0
        if reinit:
            # Advected phi is near a distance; rescaling its interface cells every step
            # would drift the interface (see reinit.py), so they keep their values.
            self.reinit.reinitialize(phi, keep_interface=True)
        self._figures = self._measure(state)
        self._figures["reinit"] = int(bool(reinit))

    def _add_inflow_water(self, state, t):
        g, phi = state.grid, state.fields["phi"]
        X = g.coordinates(g.cells)
        water = inflow_phi(self.config, g, X, t)
        if water is not None:
            np.minimum(phi.data, water, out=phi.data)
        return water is not None

    def _measure(self, state):
        vol = water_volume(state.fields["phi"])
        v0 = state.meta.get("initial_volume", vol)
        return {"volume": vol, "volume_ratio": vol / v0 if v0 else float("nan"),
                "limited_fraction": self.advector.stats.get("limited_fraction", 0.0)}

    def figures(self):
        return dict(self._figures)

    def cell_outputs(self, state):
        return {"phi": state.fields["phi"].owned}
