"""The refinement mask: the project's stand-in for the paper's octree (grid.levels, max 7).

`grid.resolution` is the base grid of velocity and pressure; with `grid.levels = L` the level
set (and its particle-level-set markers) lives on the LEAF grid `base.refined(L)`: cells of
h / f, f = 2^L, on the same partition (a rank's leaf block is f times its base block per
axis). Its ghost width is what the leaf kernels need (`Grid.refined`: a back-trace of CFL
<= ceil(CFL) base cells, about half the base ghost scaled by f), in whole tiles, and its
refreshes mirror two layers beyond walls. L = 0 is the uniform grid: the leaf grid is the
base grid and nothing here is used.

State fields with L > 0 (the design choice):
- `phi_leaf`: the leaf level set (leaf cells, phi <= 0 water): what the level-set stage
  advects, reinitialises and corrects with markers; it is checkpointed.
- `phi`: stays the BASE-grid field every other consumer reads (curvature, probes, output):
  the restriction of phi_leaf, its multilinear value at the base cell centres (the mean of
  the 2^d leaf cells around the centre).
- the base grid's water fraction (density, viscosity) and the projection's face
  coefficients come from phi_leaf (`water_fraction`, `face_coefficients`: computed on the
  owned base cells / faces, ghosts refreshed on the base grid).

The mask (`Refinement.update`, rebuilt every step before the level-set work) is made of
TILES of `tile` leaf cells per axis (`Refinement.TILE` = 2, at most a base cell; the tiles
are the cells of the grid `tiles` on the same partition): tiles with |phi_leaf| < `band`
leaf cells somewhere inside, dilated by the tiles a step can move the interface, D =
`dilate` (>= the CFL number, base cells) f leaf cells, so it never lags the interface in a
step. Outside it phi_leaf is only a clamped sign, +-cap (cap = the reinitialisation band,
default 8 leaf cells). `mask` is the refined BASE cells (those with a masked tile), written
to the output as `refinement` (1 inside, 0 outside) and counted in `active_cells`.

Mask-restricted work (`blocks`, `nested`): the level-set kernels visit only the leaf cells of
active tiles. `update` also builds the nested masks `blocks[p]`, p = 0 .. nested - 1:
blocks[0] is the mask, blocks[p] for 0 < p < nested - 1 the previous one dilated by `reach`
tiles (D + 1 leaf cells: a back-trace plus its interpolation stencil), the last one the
previous dilated by `vreach` tiles (D / 2 + 1: the velocity is sampled at a point and at its
trace's midpoint). They are uint8 arrays on the tiles of the ghosted block plus one upper
layer per axis (for the upper wall faces), indexed by a leaf array's local index // tile
(`kernels.advect`, `kernels.sweeping`, `kernels.refinement`). A scheme's last pass runs on
blocks[0], each earlier pass on the next wider mask, and the velocity is prolonged on the
last, so every value a pass reads was computed by the pass before: on the mask the result is
bit-identical to the unmasked computation of the same input. Outside the mask phi_leaf is
never written by the advection or the reinitialisation (it keeps its clamped sign value).

Every method is collective over the grid's communicator only through ghost refreshes (DMDA
scatters that every rank reaches, with or without interface).
"""

import numpy as np

from hybrid_mp.core.grid import pad_edge
from hybrid_mp.interface.phase import heaviside_water
from hybrid_mp.kernels import NO_MASK
from hybrid_mp.kernels import refinement as K

MAX_LEVELS = 7


def _blocks(a, f, dim):
    """View of a (z, y, x) array whose shape is f times a base shape as (z, fz, y, f, x, f)."""
    fz = f if dim == 3 else 1
    nz, ny, nx = a.shape
    return a.reshape(nz // fz, fz, ny // f, f, nx // f, f)


def _block_mean(a, f, dim):
    """_blocks(a, f, dim).mean(axis=(1, 3, 5)) bit for bit, without numpy's multi-axis
    reduction (its iterator is most of the cost): for f < 8 numpy sums each block as the
    rows along x (each from its first element on), added one after the other in (z, y) order,
    then divides by the block's size; f >= 8 (pairwise rows) takes numpy's mean."""
    b = _blocks(a, f, dim)
    if f >= 8:
        return b.mean(axis=(1, 3, 5))
    total = None
    for i in range(b.shape[1]):
        for j in range(f):
            row = b[:, i, :, j, :, 0]
            for k in range(1, f):
                row = row + b[:, i, :, j, :, k]
            total = row if total is None else total + row
    return total / (b.shape[1] * f * f)


class Refinement:
    """The mask of refined base cells and the transfers between the base and the leaf grid."""

    # Leaf cells per mask tile along each axis (a power of 2; at most 2^L: a base cell).
    TILE = 2

    def __init__(self, base, levels, band=3.0, dilate=1, cap=8.0, nested=1, tile=None):
        self.base, self.levels = base, int(levels)
        self.nested = max(1, int(nested))
        self.f = f = 1 << self.levels
        self.tile = t = min(int(tile or self.TILE), f)
        if t < 1 or t & (t - 1):
            raise ValueError(f"mask tile {t} is not a power of 2")
        # the leaf grid, its ghost width a whole number of tiles, and the tiles as the cells
        # of a grid on the same partition whose ghosted block is the leaf's, in tiles
        self.leaf = base.refined(self.levels, ghost=-(-base.leaf_ghost(self.levels) // t) * t)
        self.tiles = base.refined(self.levels - (t.bit_length() - 1), ghost=self.leaf.ghost // t)
        self.tiles.wall_depth = None  # the dilations read every ghost layer
        self.band = float(band) * self.leaf.h
        # Reaches in tiles. A step of CFL <= dilate (base cells) moves the interface by at
        # most D = dilate f leaf cells: the mask is the band dilated by D; a pass reads the
        # stencil of a back-trace (D + 1 leaf cells away); the velocity is sampled at the
        # point and at the trace's midpoint (D / 2, + 1 leaf cell for the face stencil).
        D = max(1, int(dilate)) * f
        self.dilate = -(-D // t)
        self.reach = -(-(D + 1) // t)
        self.vreach = -(-(D // 2 + 1) // t)
        self.cap = (float(cap) if cap else 8.0) * self.leaf.h  # cap: in leaf cells
        self.field = self.tiles.new_field("refinement")  # 1 inside the mask (tiles, ghosted)
        # the undilated mask of the last update, ghosted (what `rewrite` changes), and the
        # tiles of its points
        self._near_field = self.tiles.new_field("refinement_near")
        self._held = None
        self.tile_mask = np.zeros(self.tiles.cells.own_shape[::-1], dtype=np.uint8)
        self.mask = np.zeros(base.cells.own_shape[::-1], dtype=np.uint8)  # refined base cells
        self._near = np.zeros_like(self.tile_mask)
        self._off = np.array(self.leaf.cells.owned_offset, dtype=np.int64)
        self._n = np.array(self.leaf.cells.own_shape, dtype=np.int64)
        self._tz = t if base.dim == 3 else 1
        self.blocks = []
        self.active_cells = 0

    # -- the mask ----------------------------------------------------------------------------
    def update(self, phi_leaf, points=None):
        """Rebuild the mask from phi_leaf (ghosts valid) and the tiles holding `points`
        ((n, 3) positions on this rank's block, e.g. bubbles to keep refined; None: none),
        both dilated alike. Collective (ghost refreshes of the tile field). Returns the local
        number of refined base cells (base cells with a masked tile)."""
        K.near_blocks(phi_leaf.data, self._off, self.tile, self._tz, self.band, self._near)
        self._held = None
        if points is not None and len(points):
            self._held = self._tile_index(points)
            self._near[self._held] = 1
        near, m = self._near_field, self.field
        near.owned[...] = self._near
        near.update_ghosts()
        m.data[...] = near.data
        data = self._dilated(m, self.dilate)
        self.tile_mask[...] = m.owned > 0.5
        self.mask[...] = _blocks(self.tile_mask, self.f // self.tile,
                                 self.base.dim).max(axis=(1, 3, 5))
        self.active_cells = int(self.mask.sum())
        self.blocks = [self._block_array(data)]
        for p in range(1, self.nested):  # the last one: where the velocity is sampled
            reach = self.vreach if p == self.nested - 1 else self.reach
            self.blocks.append(self._block_array(self._dilated(m, reach)))
        return self.active_cells

    def rewrite(self, phi_leaf, cells):
        """After phi_leaf changed in the owned leaf cells `cells` ((n, 3) local owned (i, j,
        k)) and nowhere else since the last `update`: the mask rule applied again on the
        tiles holding them (with that update's points), the tile mask and the refined base
        cells redone where that can change them (up to `dilate` tiles away, on this rank or
        a neighbour), the leaf cells of tiles now outside the mask clamped (ghosts not
        refreshed). tile_mask, mask and active_cells are then `update`'s from the new
        phi_leaf bit for bit; the nested masks `blocks` are left to the next update (None
        until then). (Between a level-set step's update and a write, phi_leaf has moved:
        the rule is applied anew only on the written tiles, and a tile it would take out of
        the mask stays in while it holds |phi| < band, so no interface cell is clamped.) The cost follows the tiles, not the leaf block: one pass over the tile
        grid's bytes to find what changed. Collective (one ghost refresh of the tile field).
        Returns the owned tiles ((m, 3), (bi, bj, bk)) whose leaf cells changed (written or
        clamped), for `restrict`."""
        t, tz, dim = self.tile, self._tz, self.base.dim
        tiles = np.unique(np.asarray(cells, dtype=np.int64).reshape(-1, 3)
                          // np.array([t, t, tz]), axis=0)
        rule = np.empty(len(tiles), dtype=np.uint8)
        K.near_tiles(phi_leaf.data, self._off, t, tz, self.band, tiles, rule)
        at = (tiles[:, 2], tiles[:, 1], tiles[:, 0])
        self._near[at] = rule
        if self._held is not None:
            self._near[self._held] = 1
        near = self._near_field
        before = near.data > 0.5
        near.owned[at] = self._near[at]
        near.update_ghosts()
        now = near.data > 0.5
        self.blocks = None
        R = self.dilate
        ghost = self.tiles.ghost
        o = np.array(self.tiles.cells.owned_offset[::-1], dtype=np.int64)  # (z, y, x)
        n = np.array(self.tile_mask.shape, dtype=np.int64)
        reach = np.array([R if dim == 3 else 0, R, R], dtype=np.int64)
        if R > ghost:  # the dilation needs more than the ghosts: the whole tile grid's way
            m = self.field
            m.data[...] = near.data
            self._dilated(m, R)
            lo, hi, new = np.zeros(3, np.int64), n, m.owned > 0.5
        else:
            moved = np.argwhere(before != now)
            lo = np.maximum(moved.min(axis=0) - reach - o, 0) if len(moved) else n
            hi = np.minimum(moved.max(axis=0) + reach + 1 - o, n) if len(moved) else n
            if np.any(lo >= hi):
                lo = hi = n
            window = now[tuple(slice(o[a] + lo[a] - reach[a], o[a] + hi[a] + reach[a])
                               for a in range(3))]
            new = _box_dilated(window, reach)
        win = tuple(slice(a, b) for a, b in zip(lo, hi))
        old = self.tile_mask[win].copy()
        self.tile_mask[win] = new
        left = np.argwhere(old & ~new)[:, ::-1] + lo[::-1]  # tiles that left the mask
        # one that holds |phi| < band now stays in (the interface moved into it since the last
        # update: the rule sees phi_leaf anew only on the written tiles); its cells keep their
        # values. Never the case when phi_leaf changed nowhere else since that update.
        live = np.empty(len(left), dtype=np.uint8)
        K.near_tiles(phi_leaf.data, self._off, t, tz, self.band, left, live)
        held = left[live > 0]
        self.tile_mask[held[:, 2], held[:, 1], held[:, 0]] = 1
        left = left[live == 0]
        clamp = np.unique(np.concatenate([left, tiles[self.tile_mask[at] == 0]]), axis=0)
        K.clamp_tiles(phi_leaf.data, self._off, t, tz, clamp, self.cap)
        r = self.f // t  # tiles per base cell along an axis
        rz = r if dim == 3 else 1
        per = np.array([rz, r, r])
        blo, bhi = lo // per, -(-hi // per)
        bwin = tuple(slice(a, b) for a, b in zip(blo, bhi))
        twin = tuple(slice(a * p, b * p) for a, b, p in zip(blo, bhi, per))
        was = int(self.mask[bwin].sum())
        self.mask[bwin] = _blocks(self.tile_mask[twin], r, dim).max(axis=(1, 3, 5))
        self.active_cells += int(self.mask[bwin].sum()) - was
        return np.unique(np.concatenate([tiles, clamp]), axis=0)

    def _tile_index(self, points):
        """(z, y, x) index arrays of the owned tiles holding `points` (clipped to the block)."""
        g = self.tiles
        lay = g.cells
        idx = []
        for d in range(3):
            if d < g.dim:
                i = np.floor((points[:, d] - g.origin[d]) / g.h).astype(np.int64) - lay.own_start[d]
                idx.append(np.clip(i, 0, lay.own_shape[d] - 1))
            else:
                idx.append(np.zeros(len(points), dtype=np.int64))
        return tuple(idx[::-1])

    def _dilated(self, m, layers):
        """m (ghosts valid) dilated by `layers` tiles, in place, as its ghosted data (ghosts
        valid); up to `ghost` layers per ghost refresh (collective)."""
        g = self.tiles
        axes = (0, 1, 2) if g.dim == 3 else (1, 2)
        while layers > 0:
            t = min(layers, max(1, g.ghost))
            a = m.data > 0.5
            for _ in range(t):
                for ax in axes:  # a separable 3-point max filter (boolean or)
                    n = a.shape[ax]
                    lo, hi, mid = [slice(None)] * 3, [slice(None)] * 3, [slice(None)] * 3
                    lo[ax], mid[ax], hi[ax] = slice(0, n - 2), slice(1, n - 1), slice(2, n)
                    grown = a.copy()
                    grown[tuple(mid)] |= a[tuple(lo)]
                    grown[tuple(mid)] |= a[tuple(hi)]
                    a = grown
            m.owned[...] = a[g.cells.owned]
            m.update_ghosts()
            layers -= t
        return m.data

    def _block_array(self, data):
        """uint8 activity of the ghosted tiles plus one upper layer per axis."""
        a = pad_edge(data > 0.5, [(0, 1)] * 3)
        return np.ascontiguousarray(a.astype(np.uint8))

    def leaf_cells(self, p=0):
        """Local number of leaf cells in the owned tiles of blocks[p]."""
        own = self.tiles.cells.owned
        return int(self.blocks[p][:-1, :-1, :-1][own].sum()) * self.tile ** self.base.dim

    def clamp(self, phi_leaf):
        """Outside the mask phi_leaf becomes its clamped sign, +-cap; ghosts refreshed."""
        K.clamp_outside(phi_leaf.data, self._off, self.tile, self._tz, self.tile_mask, self.cap)
        phi_leaf.update_ghosts()

    def water_volume(self, phi_leaf):
        """Global volume of phi_leaf <= 0 (`levelset.water_volume`; H taken as exactly 1 / 0
        beyond its half-width, a difference below 1e-16 per cell). Collective."""
        local = K.water_sum(phi_leaf.data, self._off, self._n, self.leaf.h)
        return self.base.comm.allreduce(local) * self.leaf.cell_volume

    def cell_output(self):
        return self.mask.astype(float)

    # -- leaf -> base ------------------------------------------------------------------------
    def restrict(self, phi_leaf, phi_base, tiles=None):
        """phi_base (owned, then ghosts) = phi_leaf's multilinear value at the base centres;
        with `tiles` ((m, 3) owned mask tiles, (bi, bj, bk)) only at the base cells holding
        them, the same sums in the same order (numpy's mean over the 2^d leaf cells: each
        row along x summed, the rows added in (z, y) order), so bit for bit the whole
        restriction's values there."""
        f, dim = self.f, self.base.dim
        v = _blocks(phi_leaf.owned, f, dim)
        c = slice(f // 2 - 1, f // 2 + 1)
        cz = c if dim == 3 else slice(0, 1)
        if tiles is None:
            phi_base.owned[...] = v[:, cz, :, c, :, c].mean(axis=(1, 3, 5))
        else:
            r = self.f // self.tile
            cells = np.unique(np.asarray(tiles, dtype=np.int64).reshape(-1, 3)
                              // np.array([r, r, r if dim == 3 else 1]), axis=0)
            k, j, i = cells[:, 2], cells[:, 1], cells[:, 0]
            lo = f // 2 - 1
            total = None
            for dz in ((lo, lo + 1) if dim == 3 else (0,)):
                for dy in (lo, lo + 1):
                    row = v[k, dz, j, dy, i, lo] + v[k, dz, j, dy, i, lo + 1]
                    total = row if total is None else total + row
            phi_base.owned[k, j, i] = total / (4 * (2 if dim == 3 else 1))
        phi_base.update_ghosts()

    def water_fraction(self, phi_leaf):
        return water_fraction(self.base, phi_leaf)

    def face_coefficients(self, phi_leaf, rho_water, rho_air):
        return face_coefficients(self.base, phi_leaf, rho_water, rho_air)

    # -- base -> leaf ------------------------------------------------------------------------
    def prolong(self, velocity, leaf_velocity, masked=False):
        """Owned leaf faces = multilinear interpolation of the base MAC velocity (ghosts
        valid); then the leaf ghosts are refreshed with the base components' rules.
        masked: only the faces in blocks of the widest nested mask (blocks[-1], after
        `update`); the others keep their values."""
        if masked:
            active, fa = self.blocks[-1], self.tile
        else:
            active, fa = NO_MASK, 0
        for d in range(self.base.dim):
            src, dst = velocity[d], leaf_velocity[d]
            dst.bc = src.bc
            sl, dl = src.layout, dst.layout
            c = np.array([dl.ghost_start[e] + dl.stagger[e] for e in range(3)], dtype=float)
            b = np.array([sl.ghost_start[e] + sl.stagger[e] for e in range(3)], dtype=float)
            if self.base.dim == 2:
                c[2] = b[2] = 0.0
            o, n = dl.owned_offset, dl.own_shape
            own = np.array([o[0], o[0] + n[0], o[1], o[1] + n[1], o[2], o[2] + n[2]],
                           dtype=np.int64)
            K.prolong(src.data, dst.data, c, b, float(self.f), own, active, fa)
        leaf_velocity.update_ghosts()



def _box_dilated(a, reach):
    """The interior of bool array `a` (`reach` (z, y, x) cells in from every side) dilated by
    `reach` cells per axis: what `Refinement._dilated` gives those cells (a box filter)."""
    for ax in range(3):
        for _ in range(reach[ax]):
            n = a.shape[ax]
            lo, hi, mid = [slice(None)] * 3, [slice(None)] * 3, [slice(None)] * 3
            lo[ax], mid[ax], hi[ax] = slice(0, n - 2), slice(1, n - 1), slice(2, n)
            grown = a[tuple(mid)].copy()
            grown |= a[tuple(lo)]
            grown |= a[tuple(hi)]
            a = grown
    return a


def _factor(base, phi_leaf):
    return 1 << phi_leaf.grid.levels


def _scratch(base, layout, key):
    """A base Field on `layout` reused between calls (even ghost rule)."""
    cache = base.__dict__.setdefault("_refinement_scratch", {})
    if key not in cache:
        cache[key] = base.new_field(f"refinement_{key}", layout)
    return cache[key]


def water_fraction(base, phi_leaf):
    """Ghosted base array: the mean over each base cell's leaf cells of the smeared water
    indicator H(-phi_leaf) (half-width 1.5 leaf cells): the cell's water fraction. Computed
    on the owned base cells; the ghosts are refreshed (collective; beyond walls: mirrors)."""
    hw = heaviside_water(phi_leaf.owned, phi_leaf.grid.h)
    out = _scratch(base, base.cells, "water")
    out.owned[...] = _block_mean(hw, _factor(base, phi_leaf), base.dim)
    out.update_ghosts()
    return out.data.copy()


def face_coefficients(base, phi_leaf, rho_water, rho_air):
    """1/rho on the base faces of every axis from the leaf level set: the water fraction
    theta of each face's dual cell (half a base cell either side of the face, the face's
    extent across it), from the leaf cells' smeared H, and beta = 1 / (theta rho_water +
    (1 - theta) rho_air). The ghost-fluid coefficient of `phase.face_coefficients` with
    the leaf's sub-cell fraction in place of the two-sample estimate. theta is computed on
    the owned faces (the leaf ghosts cover half a base cell) and its ghosts are refreshed
    (collective; beyond walls: mirrors). Arrays of shape `base.faces[d].array_shape`."""
    g, f = base, _factor(base, phi_leaf)
    phi_leaf.fill_wall_ghosts(depth=f // 2)  # dual cells of wall faces reach half a cell out
    lay = phi_leaf.layout
    o, n = lay.owned_offset, lay.own_shape
    r = f // 2
    # H once on the owned cells and half a base cell beyond them along every axis: each
    # axis's dual cells are a part of it
    grow = [r if e < g.dim else 0 for e in range(3)]
    hw_all = heaviside_water(phi_leaf.data[tuple(slice(o[e] - grow[e], o[e] + n[e] + grow[e])
                                                 for e in range(3))[::-1]], phi_leaf.grid.h)
    out = []
    for d in range(g.dim):
        ax = 2 - d
        sl = [slice(grow[e], grow[e] + n[e]) for e in range(3)][::-1]  # (z, y, x)
        sl[ax] = slice(0, n[d] + 2 * r)  # n / f + 1 dual cells
        theta = _block_mean(hw_all[tuple(sl)], f, g.dim)
        fl = g.faces[d]
        t = _scratch(base, fl, f"theta{d}")
        own = [slice(0, m) for m in fl.own_shape[::-1]]
        t.owned[...] = theta[tuple(own)]
        t.update_ghosts()
        out.append(np.ascontiguousarray(1.0 / (t.data * rho_water + (1.0 - t.data) * rho_air)))
    return out
