"""The water-air interface as one object: `state.interface`.

`Interface` owns the level set and everything that must stay consistent with it:

- `phi` (base cells, phi <= 0 water): what every other reader uses (curvature, probes,
  output); `phi_leaf` (leaf cells h / 2^L, `grid.levels` = L): what the level-set stages
  advance. With L = 0 the leaf grid is the base grid and `phi_leaf` IS `phi` (one Field).
- `leaf`: the leaf grid; `refinement` (`refinement.Refinement`, None with L = 0): the mask of
  refined tiles and the base <-> leaf transfers.
- `mask`: the mask the level-set kernels are restricted to: the refinement's with L > 0; with
  L = 0 (and `masked`) a `Refinement` of zero levels on the base grid itself, whose tiles are
  single cells: the same band, dilation, nested masks and clamp, without a leaf grid. None
  with L = 0 and not `masked` (the whole grid, as before the band restriction).
- `markers` (`particles.container.Particles`, None with the plain level set): the particle
  level set's markers, attached by `pls.ParticleLevelSet`; they are also `state.particles
  ["markers"]`, so checkpoints hold them.

Invariants, true between stages (after `finish`):
1. phi is the restriction of phi_leaf (its multilinear value at the base cell centres);
2. outside the mask phi_leaf is its clamped sign, +-cap;
3. the ghosts of phi and phi_leaf are valid.
The mask itself is rebuilt from phi_leaf (and the points `keep_refined` names) at the start of
every level-set step (`update_mask`): it covers |phi_leaf| < band, dilated by what a step can
move the interface.

Who uses what:
- the level-set stages (`levelset.LevelSet`, `pls.ParticleLevelSet`) advance phi_leaf and the
  markers: `update_mask()`, then their own work on `phi_leaf`, then `finish()`;
- the flow (`flow.navier_stokes`): `water_fraction()` and `face_coefficients(...)`, which
  take phi_leaf's sub-cell information when L > 0;
- the SPH <-> level-set conversion: `set_phi(cells, values)` (write phi_leaf in given leaf
  cells; invariants restored), `reseed(region, step)` (markers anew in a region of leaf
  cells), `keep_refined(name, positions)` (extra mask seeds, e.g. bubbles).

Collective methods (every rank calls them): `update_mask`, `finish`, `water_fraction`,
`face_coefficients`, `water_volume`, `set_phi`, `reseed`. `keep_refined` is local.
"""

import numpy as np

from hybrid_mp.interface.phase import face_coefficients, heaviside_water, water_volume
from hybrid_mp.interface.refinement import Refinement


class Interface:
    """phi, phi_leaf, the leaf grid, the refinement mask and the markers (module docstring).

    base: the base grid; levels: grid.levels (0: no refinement); band, dilate, cap, nested:
    the mask's parameters (`refinement.Refinement`); masked: with levels = 0, restrict the
    level set to the band too (`mask`).
    """

    def __init__(self, base, levels=0, band=3.0, dilate=1, cap=None, nested=1, masked=True):
        self.base, self.levels = base, int(levels)
        self.refinement = None
        self.leaf = base
        if self.levels:
            self.refinement = Refinement(base, self.levels, band=band, dilate=dilate, cap=cap,
                                         nested=nested)
            self.leaf = self.refinement.leaf
        self.mask = self.refinement
        if self.mask is None and masked:
            self.mask = Refinement(base, 0, band=band, dilate=dilate, cap=cap, nested=nested)
        self.phi = base.new_field("phi")
        self.phi_leaf = self.leaf.new_field("phi_leaf") if self.levels else self.phi
        self.markers = None
        self._reseed = None
        self._keep = {}
        self._beta, self._beta_key = None, None  # face_coefficients' cache

    def fields(self):
        """The state fields it owns, by name (checkpointed): phi, and phi_leaf when L > 0."""
        out = {"phi": self.phi}
        if self.levels:
            out["phi_leaf"] = self.phi_leaf
        return out

    # -- keeping the invariants ----------------------------------------------------------------
    def update_mask(self):
        """Rebuild the mask from phi_leaf and the `keep_refined` points (if there is a mask).
        Collective."""
        if self.mask is not None:
            points = [p for p in self._keep.values() if len(p)]
            self.mask.update(self.phi_leaf, np.concatenate(points) if points else None)

    def finish(self):
        """After phi_leaf changed (ghosts valid): clamp it outside the mask (if there is one)
        and, with L > 0, restrict it to phi; ghosts refreshed. Collective."""
        if self.mask is not None:
            self.mask.clamp(self.phi_leaf)
        if self.refinement is not None:
            self.refinement.restrict(self.phi_leaf, self.phi)

    # -- what the flow reads -------------------------------------------------------------------
    def water_fraction(self):
        """Ghosted base array: the smeared water indicator H(-phi), or with L > 0 the water
        fraction of each base cell from phi_leaf. Collective."""
        if self.refinement is None:
            return heaviside_water(self.phi.data, self.base.h)
        return self.refinement.water_fraction(self.phi_leaf)

    def face_coefficients(self, rho_water, rho_air, rule="ghost-fluid"):
        """1/rho on the base faces of every axis (`phase.face_coefficients`); with L > 0 and
        the ghost-fluid rule, the leaf's sub-cell water fraction of each face's dual cell
        (`refinement.face_coefficients`). Computed once per state of the level set: the
        arrays (read-only) are handed out again until the field they come from is written
        (its ghost refresh, `Field.version`), so the bubbles' coupling, the conversion and
        the flow of a step share one evaluation. Collective (every rank has the same cache
        state: the fields are refreshed collectively)."""
        ghost_fluid = self.refinement is not None and rule == "ghost-fluid"
        src = self.phi_leaf if ghost_fluid else self.phi
        key = (src.version, float(rho_water), float(rho_air), rule)
        if self._beta_key != key:
            if ghost_fluid:
                beta = self.refinement.face_coefficients(self.phi_leaf, rho_water, rho_air)
            else:
                beta = face_coefficients(self.base, self.phi, rho_water, rho_air, rule)
            for b in beta:
                b.setflags(write=False)
            self._beta, self._beta_key = beta, key
        return list(self._beta)

    def water_volume(self):
        """Global volume (area in 2D) of phi_leaf <= 0. Collective."""
        if self.refinement is None:
            return water_volume(self.phi)
        return self.refinement.water_volume(self.phi_leaf)

    # -- what the SPH <-> level-set conversion uses ----------------------------------------------
    def set_phi(self, cells, values):
        """Write phi_leaf = values in the leaf cells `cells` ((n, 3) GLOBAL leaf indices
        (i, j, k) of cells this rank owns; k = 0 in 2D), then restore the invariants: the
        mask redone where the written cells can change it (`Refinement.rewrite`: what a
        rebuild from phi_leaf gives, as long as phi_leaf changed nowhere else since the last
        `update_mask`; it covers every written cell with |value| < band), phi_leaf clamped
        outside it there, ghosts refreshed, phi restricted at the base cells that changed.
        The cost follows the written cells' tiles, not the leaf block. Collective (a rank
        may pass none)."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
        lay = self.leaf.cells
        local = cells - np.array(lay.own_start, dtype=np.int64)
        n = np.array(lay.own_shape, dtype=np.int64)
        if self.base.comm.allreduce(int(((local < 0) | (local >= n)).any())):  # on every rank
            raise ValueError("Interface.set_phi: a cell is not owned by the rank that passes it")
        self.phi_leaf.owned[local[:, 2], local[:, 1], local[:, 0]] = values
        tiles = self.mask.rewrite(self.phi_leaf, local) if self.mask is not None else None
        self.phi_leaf.update_ghosts()
        if self.refinement is not None:
            self.refinement.restrict(self.phi_leaf, self.phi, tiles)

    def keep_refined(self, name, positions):
        """Keep the tiles holding `positions` ((n, 3), on this rank's block) inside the mask
        from the next `update_mask` on, dilated like the interface band; replaces what `name`
        gave before (an empty array removes it). Local. No effect without a mask."""
        self._keep[name] = np.array(positions, dtype=float).reshape(-1, 3)

    def attach_markers(self, markers, reseed):
        """The particle level set gives its markers and its region reseeding,
        reseed(region, step)."""
        self.markers, self._reseed = markers, reseed

    def reseed(self, region, step, corner=(0, 0, 0)):
        """Markers anew in a region: every marker in a leaf cell where `region` (bool, (z, y,
        x), over a box of this rank's owned leaf cells whose first cell is the owned cell
        `corner`, (i, j, k); the default: the whole owned block) is True is deleted, and the
        region's band cells get new markers as the periodic reseeding seeds them (random
        numbers from the cell, `step` and the slot). Only the box is visited. Collective.
        Returns the markers seeded on this rank."""
        if self._reseed is None:
            raise ValueError("Interface.reseed: no markers (levelset.method = \"plain\")")
        return self._reseed(np.asarray(region, dtype=bool), step, corner)
