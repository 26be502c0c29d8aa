"""The domain-decomposed grid: cubic cells on PETSc DMDAs, 2D and 3D with the same code.

Conventions every component relies on:
- A 2D grid is stored as 3D arrays one cell thick in z (`nz = 1`, no z ghosts), so kernels are
  written once. Arrays are C-ordered and indexed [k, j, i] (z, y, x), as XDMF and HDF5 want.
- Scalars (phi, pressure, density) live at cell centres on `grid.cells`. Velocity is staggered
  (MAC): component d lives on the faces normal to axis d, on `grid.faces[d]`, a DMDA with one
  more point along d on non-periodic axes. Face index i on axis d sits at x_d = origin + i h, the
  lower face of cell i; cell index i sits at origin + (i + 1/2) h.
- All DMDAs share one partition, so every rank's ghosted blocks cover the same region of space.
  Advection DMDAs use a BOX stencil (a back-trace moves diagonally, into corner ghosts); the
  pressure operator gets its own STAR, width-1 DMDA on the same partition (`grid.star_cells()`).
- Ghost cells beyond a wall are filled by `Field.update_ghosts` with a mirror rule; periodic and
  inter-rank ghosts come from PETSc.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hybrid_mp.errors import UsageError
from hybrid_mp.kernels import ghosts as _ghosts
from hybrid_mp.stack import petsc

AXES = "xyz"
FACES = ("x_lower", "x_upper", "y_lower", "y_upper", "z_lower", "z_upper")
# Ghost layers beyond walls a leaf grid's refreshes fill (Grid.refined): the leaf kernels
# read one, the second-order reinitialisation two.
LEAF_WALL_DEPTH = 2


@dataclass(frozen=True)
class Layout:
    """Where one DMDA's points are: this rank's ghosted block and owned block, in (x, y, z).

    The derived shapes and slices are computed once (cached_property: a layout never changes,
    and the time step asks for them thousands of times)."""

    da: object
    dim: int
    global_shape: tuple  # points per axis (x, y, z)
    ghost_start: tuple  # global index of the first ghosted point (may be negative)
    ghost_shape: tuple
    own_start: tuple
    own_shape: tuple
    stagger: tuple  # position of point 0 in cells from the origin: 0.5 (centre) or 0.0 (face)

    @cached_property
    def array_shape(self):
        """Shape of a ghosted local array, (z, y, x)."""
        return self.ghost_shape[::-1]

    @cached_property
    def owned(self):
        """Slices of the owned block inside a ghosted local array, (z, y, x)."""
        return tuple(
            slice(o - g, o - g + n)
            for o, g, n in zip(self.own_start[::-1], self.ghost_start[::-1], self.own_shape[::-1])
        )

    @cached_property
    def owned_global(self):
        """Slices of the owned block inside the global array, (z, y, x): for HDF5 hyperslabs."""
        return tuple(slice(o, o + n) for o, n in zip(self.own_start[::-1], self.own_shape[::-1]))

    @cached_property
    def owned_offset(self):
        """Local index (x, y, z) of the first owned point in the ghosted array."""
        return tuple(o - g for o, g in zip(self.own_start, self.ghost_start))


class Grid:
    """Cubic cells of size h covering the box `origin + [0, size]`, split over the ranks.

    `resolution` is the number of cells along the largest side. `periodic` is one flag per axis.
    `ghost` is the ghost width of the advection DMDAs (it bounds the CFL number of a back-trace).
    `ownership_ranges` (optional, cells per rank along each axis) fixes the partition, as
    `refined` does for a leaf grid; by default PETSc chooses it.
    """

    def __init__(self, size, resolution, origin=None, periodic=None, ghost=3, proc_sizes=None,
                 ownership_ranges=None):
        PETSc = petsc()
        self.dim = dim = len(size)
        if dim not in (2, 3):
            raise UsageError(f"domain.size has {dim} entries; allowed: 2 (2D) or 3 (3D)")
        self.size = np.array(size, dtype=float)
        self.origin = np.zeros(dim) if origin is None else np.array(origin, dtype=float)
        self.h = float(self.size.max() / resolution)
        cells = self.size / self.h
        n = np.rint(cells).astype(int)
        for d in range(dim):
            if n[d] < 1 or abs(cells[d] - n[d]) > 1e-6 * max(1.0, cells[d]):
                raise UsageError(
                    f"domain.size[{d}] = {self.size[d]:g} is not a whole number of cells of "
                    f"size h = {self.h:g} (grid.resolution = {resolution}); cells are cubic"
                )
        self.periodic = tuple(bool(p) for p in (periodic or (False,) * dim))
        self.ghost = int(ghost)
        self.n = tuple(int(v) for v in n) + (1,) * (3 - dim)  # cells per axis (x, y, z)
        self.comm = PETSc.COMM_WORLD.tompi4py()
        self._boundary = tuple("periodic" if p else "ghosted" for p in self.periodic)
        # whether ghost refreshes need PETSc (inter-rank or periodic ghosts); else only walls
        self.petsc_ghosts = self.comm.size > 1 or any(self.periodic)

        cell_da = PETSc.DMDA().create(
            dim=dim, dof=1, sizes=self.n[:dim], proc_sizes=proc_sizes,
            boundary_type=self._boundary, stencil_type="box", stencil_width=self.ghost,
            ownership_ranges=ownership_ranges, comm=PETSc.COMM_WORLD,
        )
        self.resolution = int(resolution)
        self.levels = 0  # refinement levels below the base grid this grid is (see refined())
        self.wall_depth = None  # ghost layers beyond walls that refreshes fill (None: all)
        self.proc_sizes = tuple(cell_da.getProcSizes())
        self.ranges = [np.asarray(r, dtype=PETSc.IntType) for r in cell_da.getOwnershipRanges()]
        for d in range(dim):
            if self.periodic[d] and self.ranges[d].min() < self.ghost:
                raise UsageError(
                    f"a periodic {AXES[d]} axis of {self.n[d]} cells split over "
                    f"{len(self.ranges[d])} ranks leaves blocks thinner than the ghost width "
                    f"{self.ghost}: use fewer ranks or a finer grid"
                )
        self.cells = self._layout(cell_da, (0.5,) * dim)
        self.faces = []
        for d in range(dim):
            sizes, ranges = list(self.n[:dim]), [r.copy() for r in self.ranges]
            if not self.periodic[d]:
                sizes[d] += 1
                ranges[d][-1] += 1
            da = PETSc.DMDA().create(
                dim=dim, dof=1, sizes=sizes, proc_sizes=self.proc_sizes,
                boundary_type=self._boundary, stencil_type="box", stencil_width=self.ghost,
                ownership_ranges=ranges, comm=PETSc.COMM_WORLD,
            )
            stagger = tuple(0.0 if e == d else 0.5 for e in range(dim))
            self.faces.append(self._layout(da, stagger))
        self._star = None

    def _layout(self, da, stagger):
        def pad(t, fill):
            return tuple(int(v) for v in t) + (fill,) * (3 - self.dim)

        (gs, gm), (os_, om) = da.getGhostCorners(), da.getCorners()
        return Layout(
            da=da, dim=self.dim, global_shape=pad(da.getSizes(), 1),
            ghost_start=pad(gs, 0), ghost_shape=pad(gm, 1),
            own_start=pad(os_, 0), own_shape=pad(om, 1),
            stagger=tuple(stagger) + (0.5,) * (3 - self.dim),
        )

    def star_cells(self):
        """A cell-centred DMDA with a STAR stencil of width 1 on the same partition (pressure)."""
        if self._star is None:
            PETSc = petsc()
            da = PETSc.DMDA().create(
                dim=self.dim, dof=1, sizes=self.n[: self.dim], proc_sizes=self.proc_sizes,
                boundary_type=self._boundary, stencil_type="star", stencil_width=1,
                ownership_ranges=self.ranges, comm=PETSc.COMM_WORLD,
            )
            self._star = self._layout(da, (0.5,) * self.dim)
        return self._star

    def refined(self, levels, ghost=None):
        """The leaf grid `levels` refinement levels below this one: the same box with cells
        h / 2^levels on the same partition scaled by 2^levels (a rank's leaf block covers its
        base block). Its ghost width is what a leaf kernel needs, not the base ghost scaled:
        this grid's ghost ceil(CFL) + 2 (`advection.ghost_width`) bounds the CFL number, a
        leaf back-trace crosses at most ceil(CFL) 2^levels leaf cells, so the leaf ghost is
        (ghost - 2) 2^levels + 2 (at least 2 and half a base cell), or `ghost` if given.
        levels = 0 returns self (unless another ghost is asked for).
        Ghost refreshes of the leaf grid's fields mirror only LEAF_WALL_DEPTH layers beyond
        walls (`wall_depth`): the leaf kernels clamp positions to the domain and read at most
        two layers there; `Field.fill_wall_ghosts(depth=grid.ghost)` fills them all."""
        levels = int(levels)
        f = 1 << levels
        if ghost is None:
            ghost = self.leaf_ghost(levels)
        if levels == 0 and ghost == self.ghost:
            return self
        leaf = Grid(self.size, self.resolution * f, origin=self.origin, periodic=self.periodic,
                    ghost=int(ghost), proc_sizes=self.proc_sizes,
                    ownership_ranges=[r * f for r in self.ranges[: self.dim]])
        leaf.levels = self.levels + levels
        leaf.wall_depth = LEAF_WALL_DEPTH if leaf.levels else self.wall_depth
        return leaf

    def leaf_ghost(self, levels):
        """The default ghost width of `refined(levels)` (see there)."""
        f = 1 << int(levels)
        return max(2, f // 2, (self.ghost - 2) * f + 2) if levels else self.ghost

    # -- coordinates -----------------------------------------------------------------------
    def coordinates(self, layout, ghosted=True):
        """Broadcastable physical coordinates (X, Y, Z) of a layout's points, each (z, y, x)."""
        start = layout.ghost_start if ghosted else layout.own_start
        shape = layout.ghost_shape if ghosted else layout.own_shape
        coords = []
        for d in range(3):
            o = self.origin[d] if d < self.dim else 0.0
            x = o + (np.arange(start[d], start[d] + shape[d]) + layout.stagger[d]) * self.h
            bshape = [1, 1, 1]
            bshape[2 - d] = shape[d]
            coords.append(x.reshape(bshape))
        return tuple(coords)

    def cells_beside_faces(self, a, d):
        """The values of the cell array `a` (ghosted) below and above each face of axis d, as
        two arrays in the index space of `faces[d]` (faces at the block's edge reuse their
        one cell)."""
        ax = 2 - d
        pad = [(0, 0)] * 3
        pad[ax] = (1, 1)
        p = pad_edge(a, pad)  # padded index = cell local index + 1
        off = self.faces[d].ghost_start[d] - self.cells.ghost_start[d]
        n = self.faces[d].ghost_shape[d]
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[ax], hi[ax] = slice(off, off + n), slice(off + 1, off + n + 1)
        return p[tuple(lo)], p[tuple(hi)]

    def cells_beside_face(self, a, d, idx):
        """cells_beside_faces(a, d) at the one face `idx` ((z, y, x) in faces[d]'s ghosted
        block): its two values, without the two arrays."""
        ax, off = 2 - d, self.faces[d].ghost_start[d] - self.cells.ghost_start[d]
        last = a.shape[ax] - 1
        lo, hi = list(idx), list(idx)
        lo[ax] = min(max(idx[ax] + off - 1, 0), last)
        hi[ax] = min(max(idx[ax] + off, 0), last)
        return a[tuple(lo)], a[tuple(hi)]

    def local_origin(self, layout):
        """Physical position of the ghosted block's point (0, 0, 0) of `layout`, (x, y, z)."""
        return tuple(
            (self.origin[d] if d < self.dim else 0.0)
            + (layout.ghost_start[d] + layout.stagger[d]) * self.h
            for d in range(3)
        )

    @property
    def cell_volume(self):
        return self.h**self.dim

    def new_field(self, name, layout=None, bc="even"):
        return Field(self, layout or self.cells, name, bc)

    def new_velocity(self, name="velocity", boundary=None, prescribed=()):
        return MACVelocity(self, name, boundary, prescribed)

    def describe(self):
        n = " x ".join(str(v) for v in self.n[: self.dim])
        p = " x ".join(str(v) for v in self.proc_sizes)
        return f"{n} cells of h = {self.h:g} on {self.comm.size} rank(s) ({p})"


class Field:
    """A scalar on one layout: a ghosted local array plus the PETSc vectors behind it.

    `data` is the ghosted (z, y, x) array, `owned` the view of this rank's points. Kernels write
    owned points; `update_ghosts()` then refreshes inter-rank and periodic ghosts (PETSc) and
    fills the ghosts beyond each wall by a rule (`bc`: one rule for every side, a rule per
    axis, or a (lower, upper) pair per axis):
    - "even": mirror (Neumann); "odd": negated mirror, and points on the wall itself are zero;
    - "copy": constant extension of the last point inside (points on the wall are kept).
    Points on the wall (normal faces) are mirrored about the wall, cells about the wall face.
    `fixed_ghosts` (None, or (flat indices into `data`, values)): ghosts beyond a wall that
    hold boundary data a stage prescribes instead (the water an inflow patch feeds), written
    after the rule on every refresh.
    """

    RULES = ("even", "odd", "copy")

    def __init__(self, grid, layout, name, bc="even"):
        self.grid, self.layout, self.name = grid, layout, name
        self.bc = bc
        self.fixed_ghosts = None
        self.local = layout.da.createLocalVec()
        self.data = self.local.getArray().reshape(layout.array_shape)
        self.data[...] = 0.0
        self.owned = self.data[layout.owned]
        self._sum = None  # the global Vec of add_ghost_contributions (made on first use)
        # counts the ghost refreshes: every writer ends with one, so a reader that keeps
        # what it derived from the field knows when to derive it again (Interface)
        self.version = 0

    @property
    def bc(self):
        return self._bc

    @bc.setter
    def bc(self, bc):
        """Normalise to ((lower, upper) per axis) x 3."""
        axes = (bc,) * 3 if isinstance(bc, str) else tuple(bc) + ("even",) * (3 - len(bc))
        sides = tuple((a, a) if isinstance(a, str) else tuple(a) for a in axes)
        for pair in sides:
            for rule in pair:
                if rule not in self.RULES:
                    raise ValueError(f"ghost rule {rule!r}; allowed: {', '.join(self.RULES)}")
        if sides != getattr(self, "_bc", None):  # the advection's scratch fields are re-set
            self._planes = {}  # to the same rule every step: keep their planes
        self._bc = sides

    def update_ghosts(self):
        self.version += 1
        if self.grid.petsc_ghosts:  # one rank, no periodic axis: no ghost comes from PETSc
            self.layout.da.localToLocal(self.local, self.local)
        self.fill_wall_ghosts()

    def fill_wall_ghosts(self, depth=None):
        """Mirror the ghosts beyond walls, `depth` layers (default: the grid's wall_depth,
        None = all)."""
        for ax, (dst, src, sign) in self._wall_planes(depth or self.grid.wall_depth):
            _ghosts.fill_planes(self.data, ax, dst, src, sign)
        if self.fixed_ghosts is not None:
            index, values = self.fixed_ghosts
            self.data.reshape(-1)[index] = values

    def _wall_planes(self, depth):
        """The wall-mirror plane copies per numpy axis, in order: (axis, (dst, src, sign)),
        src = -1 for a plane set to zero (cached per ghost rule and depth)."""
        if depth in self._planes:
            return self._planes[depth]
        lay, g = self.layout, self.grid
        out = []
        for d in range(g.dim):
            if g.periodic[d]:
                continue
            ax = 2 - d  # numpy axis of physical axis d
            on_face = lay.stagger[d] == 0.0  # points sit on the walls
            n_global = lay.global_shape[d]
            ghosts = (-lay.ghost_start[d], lay.ghost_start[d] + lay.ghost_shape[d] - n_global)
            # local index of the boundary point (first / last global point) and the direction
            # pointing out of the domain
            edges = (-lay.ghost_start[d], n_global - 1 - lay.ghost_start[d])
            ops = []
            for side, out_dir in ((0, -1), (1, +1)):
                if ghosts[side] <= 0:
                    continue
                rule, edge = self.bc[d][side], edges[side]
                for k in range(1, min(ghosts[side], depth or ghosts[side]) + 1):
                    if rule == "copy":
                        src, sign = edge, 1.0
                    else:
                        src = edge - out_dir * k if on_face else edge - out_dir * (k - 1)
                        sign = -1.0 if rule == "odd" else 1.0
                    ops.append((edge + out_dir * k, src, sign))
                if on_face and rule == "odd":
                    ops.append((edge, -1, 0.0))
            if ops:
                dst, src, sign = zip(*ops)
                out.append((ax, (np.array(dst, dtype=np.int64), np.array(src, dtype=np.int64),
                                 np.array(sign, dtype=float))))
        self._planes[depth] = out
        return out

    def add_ghost_contributions(self):
        """Collective: add what was written into ghost points to the points they stand for,
        then refresh the ghosts. For deposits (particle -> grid) whose stencils reach past
        this rank's block: a ghost of a neighbour's point adds into that rank's point, a
        periodic ghost into its image (PETSc localToGlobal with ADD_VALUES, then
        globalToLocal). Ghosts beyond a wall stand for no point: they are folded first, each
        added to the point its wall mirror reads (the mirror of the geometry, whatever the
        ghost rule: cells about the wall face, faces about the wall; a deposit keeps its
        total), so nothing deposited is lost. The refresh then applies the field's ghost rule (an
        "odd" rule zeroes points on the wall: deposit into "even" fields to keep every
        contribution). Every rank calls it, with or without deposits;
        the whole ghosted block must hold contributions (or zeros) on entry."""
        self._fold_wall_ghosts()
        PETSc = petsc()
        if self._sum is None:
            self._sum = self.layout.da.createGlobalVec()
        self._sum.zeroEntries()
        self.layout.da.localToGlobal(self.local, self._sum, addv=PETSc.InsertMode.ADD_VALUES)
        self.layout.da.globalToLocal(self._sum, self.local)
        self.fill_wall_ghosts()

    def _fold_wall_ghosts(self):
        """Add every ghost layer beyond a wall into its mirror point and zero it, axis by axis
        (x, y, z; a corner ghost moves inside one axis at a time). A Python loop over the few
        ghost planes, each a numpy slice operation."""
        lay, g = self.layout, self.grid
        for d in range(g.dim):
            if g.periodic[d]:
                continue
            ax = 2 - d
            on_face = lay.stagger[d] == 0.0
            n_global = lay.global_shape[d]
            ghosts = (-lay.ghost_start[d], lay.ghost_start[d] + lay.ghost_shape[d] - n_global)
            edges = (-lay.ghost_start[d], n_global - 1 - lay.ghost_start[d])
            a = np.moveaxis(self.data, ax, 0)
            for side, out_dir in ((0, -1), (1, +1)):
                for k in range(1, ghosts[side] + 1):
                    ghost = edges[side] + out_dir * k
                    mirror = edges[side] - out_dir * (k if on_face else k - 1)
                    a[mirror] += a[ghost]
                    a[ghost] = 0.0

    def sum(self, values=None):
        """Global sum of `values` (default: the owned data)."""
        local = float(np.sum(self.owned if values is None else values))
        return self.grid.comm.allreduce(local)


class MACVelocity:
    """Staggered velocity: `components[d]` is a Field on `grid.faces[d]`.

    `boundary` maps faces ("x_lower", ...) to their kind and sets the ghost rules: the normal
    component is odd about a wall face (zero on it) and copied beyond open faces and faces in
    `prescribed` (inflow patches, whose face values a stage sets); tangential components are
    odd at no-slip walls (zero on the wall) and even elsewhere.
    """

    def __init__(self, grid, name="velocity", boundary=None, prescribed=()):
        self.grid, self.name = grid, name
        boundary = boundary or {}
        self.components = []
        for d in range(grid.dim):
            bc = []
            for e in range(grid.dim):
                sides = []
                for side in ("lower", "upper"):
                    face = f"{AXES[e]}_{side}"
                    kind = boundary.get(face, "free-slip")
                    if e == d:
                        wall = kind in ("free-slip", "no-slip") and face not in prescribed
                        sides.append("odd" if wall else "copy")
                    else:
                        sides.append("odd" if kind == "no-slip" else "even")
                bc.append(tuple(sides))
            self.components.append(Field(grid, grid.faces[d], f"{name}_{AXES[d]}", bc))

    def __getitem__(self, d):
        return self.components[d]

    def arrays(self):
        """Ghosted arrays (u, v, w) for kernels; in 2D w is a zero array of u's shape."""
        arrays = [c.data for c in self.components]
        if self.grid.dim == 2:
            if not hasattr(self, "_zero_w"):
                self._zero_w = np.zeros((1, 1, 1))
            arrays.append(self._zero_w)
        return tuple(arrays)

    def update_ghosts(self):
        for c in self.components:
            c.update_ghosts()

    def set_from(self, velocity_fn, t):
        """Fill every face (ghosts included) from an analytic field u_d(X, Y, Z, t)."""
        for d, c in enumerate(self.components):
            X, Y, Z = self.grid.coordinates(c.layout)
            c.data[...] = velocity_fn(d, X, Y, Z, t)

    def cell_centered(self):
        """Owned cell-centred velocity, shape (z, y, x, 3), for output (averages of faces)."""
        g = self.grid
        lay = g.cells
        out = np.zeros(lay.own_shape[::-1] + (3,))
        for d, c in enumerate(self.components):
            ax = 2 - d
            sl = list(c.layout.owned)
            lo = sl[ax].start
            n = lay.own_shape[d]
            sl_lo, sl_hi = list(sl), list(sl)
            sl_lo[ax] = slice(lo, lo + n)
            sl_hi[ax] = slice(lo + 1, lo + n + 1)
            out[..., d] = 0.5 * (c.data[tuple(sl_lo)] + c.data[tuple(sl_hi)])
        return out

    def max_component(self):
        """Global max over axes and faces of |u_d|: it bounds a back-trace's reach per axis."""
        local = max(float(np.abs(c.owned).max(initial=0.0)) for c in self.components)
        return self.grid.comm.allreduce(local, op=_mpi_max())


def pad_edge(a, widths):
    """np.pad(a, widths, mode="edge") for a 3-axis array, the same array (values are copies),
    without np.pad's Python set-up, which cost more than the copy on a 2D step's small
    arrays (3,364 calls, 0.45 s of a Hysing 1/40 run, docs/performance.md)."""
    shape = tuple(n + lo + hi for n, (lo, hi) in zip(a.shape, widths))
    out = np.empty(shape, dtype=a.dtype)
    out[tuple(slice(lo, lo + n) for n, (lo, _) in zip(a.shape, widths))] = a
    # axis by axis, each over the whole extent of the others: the corners come out as np.pad's
    for ax, ((lo, hi), n) in enumerate(zip(widths, a.shape)):
        head = (slice(None),) * ax
        if lo:
            out[head + (slice(0, lo),)] = out[head + (slice(lo, lo + 1),)]
        if hi:
            out[head + (slice(lo + n, lo + n + hi),)] = out[head + (slice(lo + n - 1, lo + n),)]
    return out


def _mpi_max():
    from mpi4py import MPI

    return MPI.MAX
