"""A cell-centred geometric multigrid hierarchy for the pressure (PETSc PCMG).

    mg = Hierarchy(grid, lo_kind, hi_kind)        # once per grid (numpy, no loops over cells)
    mg.attach(pc)                                  # pc: the KSP's PC, made PCMG with the levels
    mg.update(A)                                   # every step: coarse operators from A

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

Coarse operators, "galerkin" (the default): P^T A P with the linear P, one sparse triple
product per level and step (PETSc keeps the symbolic product, so a step redoes only the
numeric one); 27 points a row on the first coarse level in 3D (9 in 2D), up to 125 below. It is
the coarse operator that makes the coarse correction the best one in the A-norm, 1000:1 jumps
included: 13 CG iterations at 32^2 to 512^2 on a 1000:1 bubble.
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

from hybrid_mp.kernels.pressure import DIRICHLET
from hybrid_mp.stack import petsc

COARSE = ("galerkin", "rediscretised")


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


class Hierarchy:
    """The levels, interpolations and coarse operators of the pressure's multigrid."""

    def __init__(self, grid, lo_kind, hi_kind, coarse="galerkin"):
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

    def _weights(self, d, fine, coarse, linear):
        """Per fine cell on axis d: coarse columns and weights, (n, 2) (or (n, 1))."""
        i = fine.owned_cells()[d]
        I = i // 2
        if d >= self.dim or not linear:
            return I[:, None], np.ones((i.size, 1))
        nc = coarse.n[d]
        side = np.where(i % 2 == 0, -1, 1)
        J = I + side
        wI, wJ = np.full(i.size, 0.75), np.full(i.size, 0.25)
        if self.periodic[d]:
            J %= nc
        else:
            for out, kind in ((J < 0, self.lo_kind[d]), (J >= nc, self.hi_kind[d])):
                # no neighbour: the parent itself (Neumann) or minus it (p = 0 on the face);
                # the unused column is the other side's (weight 0), so rows keep distinct columns
                wI[out] = 0.5 if kind == DIRICHLET else 1.0
                wJ[out] = 0.0
                J[out] = I[out] - side[out]
        return np.stack([I, J], axis=1), np.stack([wI, wJ], axis=1)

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
            else:
                self.A[k] = fine.ptap(self.P[k - 1], result=self.A[k])
            if nullspace is not None:
                self.A[k].setNullSpace(nullspace)
            ksp = pc.getMGCoarseSolve() if k == L - 1 else pc.getMGSmoother(L - 1 - k)
            ksp.setOperators(self.A[k])

    def destroy(self):
        for m in self.P + (self.P0 or []) + self.A[1:]:
            if m is not None:
                m.destroy()
