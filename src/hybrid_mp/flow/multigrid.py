"""A cell-centred geometric multigrid hierarchy for the pressure (PETSc PCMG).

    mg = Hierarchy(grid, lo_kind, hi_kind, star=(cols, vals))  # once per grid
    mg.attach(pc)                   # pc: the KSP's PC, made PCMG with the levels
    mg.update(A, pc)                # every step: coarse operators from A (whose rows are vals)

Levels: level 0 is the grid; a coarse level halves every axis (coarse cell I covers fine cells
2I and 2I + 1) while every global size is even, the coarse grid keeps 2 cells an axis (3 on a
periodic one, whose neighbours must differ) and every rank keeps a coarse cell an axis. A
coarse cell belongs to the rank that holds its first fine cell, so with an odd local size it
straddles two ranks: the interpolation is an MPIAIJ matrix and PETSc moves what crosses.

Interpolation P (fine <- coarse): cell-centred (bi/tri)linear, per axis 3/4 of the parent and
1/4 of the parent's neighbour on the fine cell's side; beyond a wall the neighbour is the parent
(Neumann), beyond an open face minus the parent (p = 0 on the face), across a periodic axis the
wrapped cell. Restriction is P^T (PCMG's default), so the V-cycle with the same symmetric smoother
down and up is symmetric, as CG needs.

Coarse operators, "galerkin" (the default): P^T A P with the linear P, the first coarse level
computed every step by `_Galerkin` (a numba kernel, the triple sum one axis at a time, into a
matrix preallocated once for its pattern; MatPtAP's to round-off, without the A P and P^T that
MatPtAP keeps for the next product, most of its 0.9 GB a rank at 128^3 on 2 ranks), the levels
below by MatPtAP (KERNEL_LEVELS); 81 points a row on the first coarse level in 3D (21 in 2D),
up to 125 (25) below. It is the coarse operator that makes the coarse correction the best one in
the A-norm, 1000:1 jumps included: 13 CG iterations at 32^2 to 512^2 on a 1000:1 bubble.
"galerkin-ptap": the same operators by PETSc's MatPtAP on every level (its A P and P^T kept
for the next step's numeric product): at 128^3 on 2 ranks 0.1 s less CPU a step and 0.54 GB
more a rank than "galerkin" (docs/performance.md, session 9).
"rediscretised" (Basilisk's way, poisson.h + multigrid-common.h: coarse face coefficients the
average of the fine faces covering them, the same 5/7-point operator): with the constant
interpolation P0 (a fine cell takes its parent's value), P0^T A P0 is the 5/7-point operator
whose coarse face conductance is the sum of the 2^(dim-1) fine ones on it, Dirichlet faces
included; 0.5 P0^T A P0 is then the pressure's own assembly of the averaged coefficients times
2^(dim-2), the factor that makes it P^T A P for smooth p (P^T sums 2^dim fine cells of h^2
scale h^2 / 4 each). Cheaper, but an average across a 1000:1 interface is a poor coarse
operator there: 32 to 71 iterations from 32^2 to 512^2 (with one density 7 at any h).
"""

import numpy as np

from hybrid_mp.kernels import pressure as kp
from hybrid_mp.kernels.pressure import DIRICHLET
from hybrid_mp.stack import petsc

COARSE = ("galerkin", "galerkin-ptap", "rediscretised")
# "galerkin": the first KERNEL_LEVELS coarse levels by the numba product, those below by
# MatPtAP (whose reuse data there is 1/8 and less of the first level's)
KERNEL_LEVELS = 1


def _coarse_ranges(ranges):
    """Cells per rank on the coarse axis: coarse cell I goes with fine cell 2I."""
    starts = np.concatenate([[0], np.cumsum(ranges)])
    return np.diff((starts + 1) // 2)


class _Level:
    """Global sizes n (x, y, z), cells per rank per axis and PETSc's global numbering."""

    def __init__(self, n, ranges, rank_coords):
        self.n, self.ranges = tuple(n), [np.asarray(r, dtype=np.int64) for r in ranges]
        self.starts = [np.concatenate([[0], np.cumsum(r)]) for r in self.ranges]
        rx, ry, rz = self.ranges
        blocks = rz[:, None, None] * ry[None, :, None] * rx[None, None, :]
        self.offset = np.concatenate([[0], np.cumsum(blocks.ravel())[:-1]]).reshape(blocks.shape)
        px, py, pz = rank_coords
        self.own_start = tuple(int(self.starts[d][p]) for d, p in enumerate(rank_coords))
        self.own_shape = tuple(int(self.ranges[d][p]) for d, p in enumerate(rank_coords))
        self.size = int(np.prod(self.n))
        self.local = int(np.prod(self.own_shape))

    def index(self, I, J, K):
        """PETSc global index of natural cell indices (broadcast arrays)."""
        p = [np.searchsorted(self.starts[d], v, side="right") - 1 for d, v in enumerate((I, J, K))]
        loc = [v - self.starts[d][p[d]] for d, v in enumerate((I, J, K))]
        rx, ry = self.ranges[0][p[0]], self.ranges[1][p[1]]
        return self.offset[p[2], p[1], p[0]] + loc[0] + rx * (loc[1] + ry * loc[2])

    def owned_cells(self):
        return [np.arange(s, s + m) for s, m in zip(self.own_start, self.own_shape)]

    def natural(self, g):
        """Natural cell indices (I, J, K) of PETSc global indices g (the inverse of index)."""
        flat = self.offset.ravel()
        block = np.searchsorted(flat, g, side="right") - 1
        pz, py, px = np.unravel_index(block, self.offset.shape)
        loc = g - flat[block]
        rx, ry = self.ranges[0][px], self.ranges[1][py]
        return (self.starts[0][px] + loc % rx, self.starts[1][py] + (loc // rx) % ry,
                self.starts[2][pz] + loc // (rx * ry))


# offset code k = 25 (Dz + 2) + 5 (Dy + 2) + Dx + 2 of a coarse entry (column - row), as
# galerkin_plane's output C[y, x, Dz, Dy, Dx]; OFFSETS[k] = (Dx, Dy, Dz)
OFFSETS = np.array([(dx, dy, dz) for dz in range(-2, 3) for dy in range(-2, 3)
                    for dx in range(-2, 3)], dtype=np.int64)
# the pressure's 5/7 slots (diagonal, lower x, upper x, lower y, ...) as offset codes
STAR_CODES = np.array([62, 61, 63, 57, 67, 37, 87], dtype=np.int64)


class _Galerkin:
    """One coarse level's P^T A P, computed plane by plane in a numba kernel (the triple sum
    one axis at a time, kernels/pressure.py galerkin_plane) and added into a matrix
    preallocated for its pattern: PETSc's MatPtAP keeps A P and P^T for the next product
    (0.9 GB a rank at 128^3 on 2 ranks), this keeps the coarse matrix only. A rank adds the
    contributions of its own fine rows; those to another rank's coarse rows go through
    PETSc's stash (MatSetValues with ADD_VALUES)."""

    def __init__(self, mg, k, struct):
        PETSc = petsc()
        fine, coarse = mg.levels[k - 1], mg.levels[k]
        self.coarse, self.R, self._periodic = coarse, struct[3], mg.periodic
        self._codes = None  # the next level's offset codes of this matrix's entries
        R = self.R
        lo, own = np.array(fine.own_start), np.array(fine.own_shape)
        self.own, self.fstart, self.tlo = own, lo, lo - R
        tabs = [mg._rows1d(d, np.arange(lo[d] - R, lo[d] + own[d] + R), coarse.n[d])
                for d in range(3)]
        m = max(c.shape[0] for c, _ in tabs)
        self.tabc, self.tabw = np.zeros((3, m, 2), np.int64), np.zeros((3, m, 2))
        cmin, cmax = np.zeros(3, np.int64), np.zeros(3, np.int64)
        for d, (c, w) in enumerate(tabs):
            self.tabc[d, :len(c)], self.tabw[d, :len(w)] = c, w
            used = c[R:R + own[d]][w[R:R + own[d]] != 0]
            cmin[d], cmax[d] = used.min(), used.max()
        self.cstart, self.cshape = cmin, cmax - cmin + 1
        cx, cy, cz = self.cshape
        # global index of every padded coarse cell, 2 more on each side (-1: outside)
        nat, ok = [], []
        for d in range(3):
            i = np.arange(cmin[d] - 2, cmax[d] + 3)
            if mg.periodic[d]:
                i %= coarse.n[d]
            good = (i >= 0) & (i < coarse.n[d])
            nat.append(np.where(good, i, 0))
            ok.append(good)
        self.G = np.where(ok[2][:, None, None] & ok[1][None, :, None] & ok[0][None, None, :],
                          coarse.index(nat[0][None, None, :], nat[1][None, :, None],
                                       nat[2][:, None, None]), -1).astype(np.int64)
        nx, ny = own[0], own[1]
        W = 2 * R + 1
        self.T = np.zeros((ny, 5, nx, W, W))
        self.U = np.zeros((5, cy, 5, nx, W))
        self.C = np.zeros((cy, cx, 5, 5, 5))
        itype = PETSc.IntType
        self.rows, self.cols = np.zeros((cy, cx), itype), np.zeros((cy, cx, 125), itype)
        # the pattern: the product of the fine pattern with ones (no cancellation)
        self.mask = np.zeros((cz, cy, cx, 125), dtype=bool)
        for iz in range(cz):
            self._plane(iz, struct)
            self.mask[iz] = self.C.reshape(cy, cx, 125) != 0
        used = mg.comm.allreduce(self.mask.any(axis=(0, 1, 2)).astype(np.int64))
        d_nnz, o_nnz = self._counts(mg, np.flatnonzero(used))
        self.A = PETSc.Mat().createAIJ(size=((coarse.local, coarse.size),) * 2,
                                       nnz=(d_nnz, o_nnz), comm=mg.comm)
        self.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.A.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.fill(struct)

    def _counts(self, mg, codes):
        """Entries a row in the diagonal and off-diagonal blocks: every offset of the pattern
        whose column is in the domain (an upper bound where a small periodic axis wraps two
        offsets onto one column)."""
        coarse = self.coarse
        own = [c.reshape([-1 if 2 - d == ax else 1 for ax in range(3)])
               for d, c in enumerate(coarse.owned_cells())]
        d_nnz = np.zeros(coarse.own_shape[::-1], np.int64)
        o_nnz = np.zeros_like(d_nnz)
        for code in codes:
            valid, mine = True, True
            for d in range(3):
                c = own[d] + OFFSETS[code, d]
                if mg.periodic[d]:
                    c = c % coarse.n[d]
                valid = valid & (c >= 0) & (c < coarse.n[d])
                mine = mine & (c >= coarse.own_start[d]) & (c < coarse.own_start[d]
                                                             + coarse.own_shape[d])
            d_nnz += valid & mine
            o_nnz += valid & ~mine
        itype = petsc().IntType
        return (np.minimum(d_nnz.ravel(), coarse.local).astype(itype),
                np.minimum(o_nnz.ravel(), coarse.size - coarse.local).astype(itype))

    def _plane(self, iz, fine_op):
        indptr, code, vals, R = fine_op
        kp.galerkin_plane(self.cstart[2] + iz, indptr, code, vals, OFFSETS, R, self.own,
                          self.fstart, self.tabc, self.tabw, self.tlo, self.cstart,
                          self.cshape, self.T, self.U, self.C)

    def fill(self, fine_op):
        """The coarse operator of the fine operator (indptr, offset codes, values, radius)."""
        PETSc = petsc()
        A = self.A
        A.zeroEntries()
        cx, cy, _ = self.cshape
        for iz in range(self.cshape[2]):
            self._plane(iz, fine_op)
            kp.plane_indices(self.G, iz, self.mask[iz], self.rows, self.cols)
            A.setValuesRCV(self.rows.reshape(-1, 1), self.cols.reshape(-1, 125),
                           self.C.reshape(-1, 125), addv=PETSc.InsertMode.ADD_VALUES)
        A.assemble()

    def operator(self):
        """This level's matrix as the next level's fine operator (indptr, codes, values, 2);
        the codes are found once (the pattern does not change)."""
        ai, aj, av = self.A.getValuesCSR()
        if self._codes is None:
            c = self.coarse
            self._codes = np.zeros(aj.size, np.uint8)
            kp.csr_codes(ai, aj, np.array(c.own_start), np.array(c.own_shape), *c.starts,
                         c.offset, np.array(c.n), np.array(self._periodic), self._codes)
        return ai.astype(np.int64), self._codes, av, 2


class Hierarchy:
    """The levels, interpolations and coarse operators of the pressure's multigrid."""

    def __init__(self, grid, lo_kind, hi_kind, coarse="galerkin", star=None):
        if coarse not in COARSE:
            raise ValueError(coarse)
        self.coarse = coarse
        self.comm, dim = grid.comm, grid.dim
        self.dim = dim
        nproc = list(grid.proc_sizes) + [1] * (3 - len(grid.proc_sizes))
        rank = grid.comm.rank
        coords = (rank % nproc[0], (rank // nproc[0]) % nproc[1], rank // (nproc[0] * nproc[1]))
        ranges = [np.asarray(r) for r in grid.ranges[:dim]] + [np.array([1])] * (3 - dim)
        self.levels = [_Level(grid.n, ranges, coords)]
        while True:
            fine = self.levels[-1]
            n, r = list(fine.n), list(fine.ranges)
            if any(n[d] % 2 or n[d] // 2 < (3 if grid.periodic[d] else 2) for d in range(dim)):
                break
            for d in range(dim):
                n[d] //= 2
                r[d] = _coarse_ranges(r[d])
            if any(r[d].min() < 1 for d in range(dim)):
                break
            self.levels.append(_Level(n, r, coords))
        self.periodic = tuple(grid.periodic) + (False,) * (3 - dim)
        self.lo_kind, self.hi_kind = lo_kind, hi_kind
        self.P = [self._interpolation(f, c, linear=True)
                  for f, c in zip(self.levels[:-1], self.levels[1:])]
        self.P0 = ([self._interpolation(f, c, linear=False)
                    for f, c in zip(self.levels[:-1], self.levels[1:])]
                   if coarse == "rediscretised" else None)
        self.A = [None] * len(self.levels)  # coarse operators (A[0] is the caller's)
        self.galerkin = []
        if coarse == "galerkin":
            # star = (columns, values) of the caller's 2 dim + 1 point rows (Projection's
            # pattern, -1 for a missing neighbour, and its values array, refilled in place)
            cols, self._fine_vals = star
            n, k = cols.shape
            self._indptr = np.arange(n + 1, dtype=np.int64) * k
            self._codes = np.tile(STAR_CODES[:k].astype(np.uint8), n)
            op = (self._indptr, self._codes, (cols >= 0).astype(float).ravel(), 1)
            for k in range(1, min(KERNEL_LEVELS, self.nlevels - 1) + 1):
                if k > 1:
                    op = self.galerkin[-1].operator()
                self.galerkin.append(_Galerkin(self, k, op))
                self.A[k] = self.galerkin[-1].A

    def _rows1d(self, d, i, nc, linear=True):
        """P_d's rows for fine indices i (global; unwrapped on a periodic axis, where the
        columns are unwrapped too): coarse columns and weights, (n, 2) each. Fine indices
        outside a non-periodic axis get weights 0."""
        I = i // 2
        if d >= self.dim or not linear:
            return np.stack([I if d < self.dim else i, I + 1], axis=1), \
                np.stack([np.ones(i.size), np.zeros(i.size)], axis=1)
        side = np.where(i % 2 == 0, -1, 1)
        J = I + side
        wI, wJ = np.full(i.size, 0.75), np.full(i.size, 0.25)
        if not self.periodic[d]:
            for out, kind in ((J < 0, self.lo_kind[d]), (J >= nc, self.hi_kind[d])):
                # no neighbour: the parent itself (Neumann) or minus it (p = 0 on the face);
                # the unused column is the other side's (weight 0), so rows keep distinct columns
                wI[out] = 0.5 if kind == DIRICHLET else 1.0
                wJ[out] = 0.0
                J[out] = I[out] - side[out]
            outside = (i < 0) | (i >= 2 * nc)
            wI[outside] = wJ[outside] = 0.0
        return np.stack([I, J], axis=1), np.stack([wI, wJ], axis=1)

    def _weights(self, d, fine, coarse, linear):
        """Per owned fine cell on axis d: coarse columns and weights, (n, 2) (or (n, 1))."""
        i = fine.owned_cells()[d]
        cols, w = self._rows1d(d, i, coarse.n[d], linear)
        if d >= self.dim or not linear:
            return (i // 2 if d < self.dim else i)[:, None], w[:, :1]
        if self.periodic[d]:
            cols %= coarse.n[d]
        return cols, w

    def _interpolation(self, fine, coarse, linear):
        PETSc = petsc()
        (cx, wx), (cy, wy), (cz, wz) = (self._weights(d, fine, coarse, linear) for d in range(3))
        # (z, y, x, kz, ky, kx): fine rows in the DMDA's local order, 2^dim columns each
        Iz = cz[:, None, None, :, None, None]
        Iy = cy[None, :, None, None, :, None]
        Ix = cx[None, None, :, None, None, :]
        k = cx.shape[1] * cy.shape[1] * cz.shape[1]
        cols = coarse.index(Ix, Iy, Iz).reshape(fine.local, k)
        vals = (wz[:, None, None, :, None, None] * wy[None, :, None, None, :, None]
                * wx[None, None, :, None, None, :]).reshape(fine.local, k)
        order = np.argsort(cols, axis=1)
        cols = np.take_along_axis(cols, order, axis=1).astype(PETSc.IntType)
        vals = np.take_along_axis(vals, order, axis=1).astype(PETSc.ScalarType)
        indptr = (np.arange(fine.local + 1) * k).astype(PETSc.IntType)
        P = PETSc.Mat().createAIJ(size=((fine.local, fine.size), (coarse.local, coarse.size)),
                                  csr=(indptr, cols.ravel(), vals.ravel()), comm=self.comm)
        P.assemble()
        return P

    @property
    def nlevels(self):
        return len(self.levels)

    def attach(self, pc):
        """Make `pc` a PCMG with this hierarchy's levels and interpolations (PCMG's level 0 is
        the coarsest)."""
        L = self.nlevels
        pc.setType("mg")
        pc.setMGLevels(L)
        for k, P in enumerate(self.P):
            pc.setMGInterpolation(L - 1 - k, P)

    def update(self, A, pc, nullspace=None):
        """Coarse operators for the fine operator A's values, set on pc's levels."""
        L = self.nlevels
        for k in range(1, L):
            fine = A if k == 1 else self.A[k - 1]
            if self.coarse == "rediscretised":
                self.A[k] = fine.ptap(self.P0[k - 1], result=self.A[k])
                self.A[k].scale(0.5)
            elif self.coarse == "galerkin-ptap" or k > len(self.galerkin):
                self.A[k] = fine.ptap(self.P[k - 1], result=self.A[k])
            else:
                op = ((self._indptr, self._codes, self._fine_vals.ravel(), 1) if k == 1
                      else self.galerkin[k - 2].operator())
                self.galerkin[k - 1].fill(op)
            if nullspace is not None:
                self.A[k].setNullSpace(nullspace)
            ksp = pc.getMGCoarseSolve() if k == L - 1 else pc.getMGSmoother(L - 1 - k)
            ksp.setOperators(self.A[k])

    def destroy(self):
        for m in self.P + (self.P0 or []) + self.A[1:]:
            if m is not None:
                m.destroy()
