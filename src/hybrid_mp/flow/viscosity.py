"""Viscosity of the two-phase flow: the full stress S(u) = div(mu (grad u + grad u^T)) on the MAC grid.

    visc = Viscosity(grid, boundary, prescribed, scheme="implicit", rtol=1e-8)
    stats = visc.apply(velocity, mu, inv_rho, dt)   # velocity += dt / rho S(.) on the interior faces

`scheme`:
- "explicit": u <- u + dt / rho S(u). Stable for dt <= h^2 / (2 (dim + 1) max(mu / rho))
  (`explicit_limit`), which the flow stage then adds to its step limits.
- "implicit": backward Euler, rho (u^(n+1) - u) = dt S(u^(n+1)), unconditionally stable (the
  viscous limit leaves the step choice). Solved for the increment d = u^(n+1) - u,
      (R - dt S) d = dt S(u),   R = diag(rho on the faces),
  with d = 0 on wall and inflow faces. All components are coupled (the full stress, its cross
  terms included). R - dt S is symmetric positive definite (S is the variational MAC
  discretisation: normal stresses at cell centres, shear stresses on the edges with mu the
  mean of the four cells around the edge), so the solve is CG. The operator is assembled each
  step as a PETSc AIJ matrix from the stencil of the explicit form's kernel (kernels.stress
  `stress_rows`); its columns come from ghost codes, the global row of the unknown behind every
  ghosted point made by the velocity's own ghost refresh, so inter-rank, periodic and wall
  mirror ghosts (their signs included) enter as the matrix-free product saw them. The
  preconditioner is PETSc's SOR, a symmetric Gauss-Seidel sweep per rank (block Jacobi over
  the ranks), which CG can use; on the 64^3 bubble it needs 8 iterations where Jacobi needs 22
  (docs/performance.md); any -viscosity_pc_type that takes the matrix works. KSP options prefix `viscosity_` (e.g.
  -viscosity_ksp_monitor); the convergence test uses the unpreconditioned residual
  relative to ||dt S(u)||; the first guess is the explicit increment, or (given `apply` a
  rate: viscosity.first_guess = "last") the last step's increment rescaled to this dt (the
  flow keeps it as the state field `viscous_rate`, so a checkpoint holds it and a restart
  is exact; zero on the first step). Backward Euler's error
  is first order in dt, as the explicit form's; the same scheme as Popinet's Basilisk
  `viscosity.h` (backward Euler for the full stress with variable mu, solved there by
  multigrid).
  `matrix`: "sbaij" (default) stores only the upper triangle (PETSc SBAIJ, block size 1: about
  half the memory of "aij"); its SOR is the same local symmetric sweep. "aij" stores every
  entry, for preconditioners that need it (hypre, gamg). The symmetry SBAIJ assumes holds
  when mu's ghosts hold their cells' values and dt is every rank's, as in a run. "none"
  holds no matrix: a PETSc shell whose product is the stress kernel on the increment's
  ghosts, gathered through the same ghost codes (`_Product`; equal to the matrix's product
  to round-off; its right-hand side is the same kernel's), preconditioned by Jacobi; PCs that need
  the matrix's entries (sor, icc, hypre) are not available with it.
  `tol` > 0 also stops the solve, after at least one iteration, once max over the faces of
  |r| / rho <= tol (the velocity's residual in velocity units, in the max norm, as Basilisk's
  viscous multigrid measures it against TOLERANCE; `core.krylov.MaxNormTest`).
"""

import time

import numpy as np

from hybrid_mp.core.aij import AIJValues
from hybrid_mp.core.krylov import MaxNormTest
from hybrid_mp.core.profiling import log_event
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.kernels.stress import (add_viscous_stress, edge_viscosity, gather_points,
                                      stress_diagonal, stress_product, stress_rows)
from hybrid_mp.stack import petsc

SCHEMES = ("explicit", "implicit")
# the operator: assembled symmetric (upper triangle) or full, or none (matrix-free)
MATRICES = ("sbaij", "aij", "none")
# the implicit solve's first guess: the explicit increment, or the last step's (`apply`'s rate)
GUESSES = ("explicit", "last")


def explicit_limit(h, dim, nu_max):
    """The explicit step's stability bound for the kinematic viscosity nu_max."""
    return h * h / (2 * (dim + 1) * nu_max) if nu_max > 0 else float("inf")


class Viscosity:
    def __init__(self, grid, boundary, prescribed=(), scheme="explicit", rtol=1e-8,
                 prefix="viscosity_", matrix="sbaij", tol=0.0):
        if scheme not in SCHEMES:
            raise UsageError(f"viscosity scheme {scheme!r}; allowed: {', '.join(SCHEMES)}")
        if matrix not in MATRICES:
            raise UsageError(f"viscosity matrix {matrix!r}; allowed: {', '.join(MATRICES)}")
        if not tol >= 0:
            raise UsageError(f"viscosity tol = {tol!r}; allowed: a number >= 0 (0: off)")
        self.grid, self.scheme, self.rtol, self.prefix = grid, scheme, float(rtol), prefix
        self.tol = float(tol)
        self.upper, self.matrix_free = matrix == "sbaij", matrix == "none"
        self.rest = [interior_faces(grid, d) for d in range(grid.dim)]
        self.stats = {"iterations": 0}
        if scheme == "implicit":
            self._setup_solver(boundary, prescribed)

    # -- the step -----------------------------------------------------------------------------
    def apply(self, vel, mu, inv_rho, dt, rate=None):
        """vel += the viscous increment over dt. vel: MACVelocity (ghosts refreshed here);
        mu: ghosted cell array; inv_rho: per component the ghosted face array of 1/rho.
        rate (implicit): a MACVelocity holding the last solve's increment / dt (zero before
        the first): the solve starts from dt times it and leaves its own there; None: from
        the explicit increment."""
        with log_event("viscosity"):
            return self._apply(vel, mu, inv_rho, dt, rate)

    def _apply(self, vel, mu, inv_rho, dt, rate=None):
        vel.update_ghosts()  # the stress reads the neighbours of every face
        g = self.grid
        u, v, w = vel.arrays()
        if self.scheme == "explicit":
            new = [c.data.copy() for c in vel.components]
            for d in range(g.dim):
                add_viscous_stress(d, u, v, w, mu, inv_rho[d], new[d], *self.rest[d], g.dim,
                                   dt / g.h**2)
            for c, a in zip(vel.components, new):
                c.data[...] = a
            return self.stats
        return self._solve(vel, mu, inv_rho, dt, rate)

    # -- implicit -------------------------------------------------------------------------------
    def _setup_solver(self, boundary, prescribed):
        PETSc = petsc()
        g = self.grid
        self.sizes = [int(np.prod(g.faces[d].own_shape)) for d in range(g.dim)]
        n = sum(self.sizes)
        self.offsets = np.cumsum([0] + self.sizes)
        # the right-hand side's unit weights and its result per component: views of one
        # buffer each (the components are done one after the other; none without them)
        shapes = [g.faces[d].array_shape for d in range(g.dim)]
        size = 0 if self.matrix_free else max(int(np.prod(sh)) for sh in shapes)
        ones, out = np.ones(size), np.zeros(size)
        self.ones = [ones[:int(np.prod(sh))].reshape(sh) for sh in shapes] if size else None
        self.out = [out[:int(np.prod(sh))].reshape(sh) for sh in shapes] if size else None
        self.x = PETSc.Vec().createMPI((n, PETSc.DECIDE), comm=g.comm)
        self.b = self.x.duplicate()
        self.codes = self._ghost_codes(g, boundary, prescribed, self.x.getOwnershipRange()[0])
        self.own = []
        for d in range(g.dim):
            lay = g.faces[d]
            o, m = lay.owned_offset, lay.own_shape
            self.own.append((o[0], o[0] + m[0], o[1], o[1] + m[1], o[2], o[2] + m[2]))
        self.scratch = (np.zeros(16, dtype=np.int64), np.zeros(16))
        self.A = None  # made by the first _assemble (its pattern is the grid's)
        self.csr = None  # (indptr, cols, vals): only where AIJValues is not available
        if self.matrix_free:
            self.A = PETSc.Mat().createPython([(n, PETSc.DECIDE), (n, PETSc.DECIDE)],
                                              context=_Product(self), comm=g.comm)
            self.A.setUp()
        ksp = self.ksp = PETSc.KSP().create(comm=g.comm)
        ksp.setOptionsPrefix(self.prefix)
        # the defaults set on the objects, not in the options database (where they would
        # become the next solver's under the same prefix: sor cannot take a shell matrix);
        # setFromOptions below lets -viscosity_ options override them
        ksp.setType("cg")
        ksp.getPC().setType("jacobi" if self.matrix_free else "sor")
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setTolerances(rtol=self.rtol, max_it=10000)
        ksp.setInitialGuessNonzero(True)
        self.test = None
        if self.tol > 0:  # at least one iteration: the first guess is only the explicit step
            self.inv_rho = self.x.duplicate()
            self.test = MaxNormTest(self.x.getSize(), min_its=1)
            ksp.setConvergenceTest(self.test)
        try:
            ksp.setFromOptions()
        except PETSc.Error as exc:
            raise UsageError(f"viscosity solver: PETSc rejected an option under the prefix "
                             f"-{self.prefix} ({str(exc).strip().splitlines()[-1]})") from None

    def _ghost_codes(self, g, boundary, prescribed, rstart):
        """Per component the ghosted int64 array of ghost codes: +-(global row + 1) of the
        unknown each point of the block stands for, 0 where the increment is held at zero (the
        fixed faces: walls and inflow planes). Made by refreshing the ghosts of a velocity
        holding the codes, so inter-rank, periodic and wall-mirror ghosts (their signs
        included) are those of the velocity's own rules."""
        codes = g.new_velocity("viscous_rows", boundary=boundary, prescribed=prescribed)
        for d in range(g.dim):
            lay = g.faces[d]
            inner = np.zeros(lay.array_shape, dtype=bool)
            i0, i1, j0, j1, k0, k1 = self.rest[d]
            inner[k0:k1, j0:j1, i0:i1] = True
            rows = rstart + self.offsets[d] + 1 + np.arange(self.sizes[d], dtype=float)
            codes[d].owned[...] = np.where(inner[lay.owned], rows.reshape(lay.own_shape[::-1]),
                                           0.0)
        codes.update_ghosts()
        out = [np.rint(c.data).astype(np.int64) for c in codes.components]
        if g.dim == 2:
            out.append(np.zeros((1, 1, 1), dtype=np.int64))
        return out

    def _rows(self, mu, inv_rho, dt, indptr, cols, vd, vo, split=True):
        """One sweep of `stress_rows` over the components: the pattern into (indptr, cols)
        and/or the values into (vd, vo) (see there; empty arrays are not written), split
        into the diagonal and off-diagonal blocks, or all into vd in CSR order."""
        g = self.grid
        row0 = self.x.getOwnershipRange()[0]
        c0, c1 = self.x.getOwnershipRange() if split else (-(1 << 62), 1 << 62)
        pos = np.zeros(3, dtype=np.int64)
        for d in range(g.dim):
            stress_rows(d, *self.codes, mu, inv_rho[d], self.own[d], self.rest[d], g.dim,
                        dt / g.h**2, row0 + self.offsets[d], self.offsets[d], pos, indptr,
                        cols, vd, vo, c0, c1, self.upper, *self.scratch)
        return pos

    def _assemble(self, mu, inv_rho, dt):
        """R - dt S as a PETSc AIJ matrix: its values written by the stencil kernel straight
        into the matrix's arrays (`core.aij`); the matrix and its pattern are made on the
        first call from a CSR of columns that is then dropped. Where PETSc's arrays cannot be
        reached the values go through a CSR of the caller's and `setValuesCSR`."""
        PETSc = petsc()
        if self.matrix_free:
            self.A.getPythonContext().set(mu, inv_rho, dt)
            self.A.assemble()  # a new state: Jacobi takes the new diagonal
            return
        none_i, none_f = np.zeros(0, dtype=PETSc.IntType), np.zeros(0)
        if self.A is None:
            n = self.x.getLocalSize()
            width = 3 + 6 * (self.grid.dim - 1)  # entries a row at most (15 in 3D, 9 in 2D)
            indptr = np.zeros(n + 1, dtype=PETSc.IntType)
            cols = np.zeros(width * n, dtype=PETSc.IntType)
            p, nd, _ = self._rows(mu, inv_rho, dt, indptr, cols, none_f, none_f)
            sizes, comm = [(n, PETSc.DECIDE), (n, PETSc.DECIDE)], self.grid.comm
            if self.upper:
                self.A = PETSc.Mat().createSBAIJ(sizes, 1, csr=(indptr, cols[:p]), comm=comm)
            else:
                self.A = PETSc.Mat().createAIJ(sizes, csr=(indptr, cols[:p]), comm=comm)
            self.A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
            off = None
            if self.A.getType() == "mpisbaij":
                off = off_block(indptr, cols[:p], self.x.getOwnershipRange())
            self.values = AIJValues(self.A, int(nd), off)
            if not self.values.available:
                self.csr = (indptr, cols[:p].copy(), np.zeros(p))
            del indptr, cols
        if self.csr is None:
            with self.values as (vd, vo):
                self._rows(mu, inv_rho, dt, none_i, none_i, vd, vo)
        else:
            indptr, cols, vals = self.csr
            self._rows(mu, inv_rho, dt, none_i, none_i, vals, none_f, split=False)
            self.A.setValuesCSR(indptr, cols, vals)
        self.A.assemble()

    def _split(self, vec, readonly=False):
        """Per component the owned face block (z, y, x) viewing the local part of `vec`."""
        a = vec.getArray(readonly=readonly)
        g = self.grid
        return [a[self.offsets[d]:self.offsets[d + 1]].reshape(g.faces[d].own_shape[::-1])
                for d in range(g.dim)]

    def _solve(self, vel, mu, inv_rho, dt, rate=None):
        PETSc = petsc()
        g = self.grid
        t0 = time.perf_counter()
        with log_event("viscosity_matrix"):
            self._assemble(mu, inv_rho, dt)
        ksp = self.ksp
        ksp.setOperators(self.A)  # new values: the preconditioner is set up anew
        u, v, w = vel.arrays()
        # b = dt S(u) on the interior faces, 0 on the fixed ones (without the matrix: the
        # product's kernel, the edges' mu made once); the first guess is the last step's
        # increment rescaled to dt (zero on the first step: a better start than the explicit
        # increment dt S(u) / rho, docs/performance.md, which is the guess without a rate)
        for d, (b, x) in enumerate(zip(self._split(self.b), self._split(self.x))):
            own = g.faces[d].owned
            if self.matrix_free:
                self.A.getPythonContext().stress(d, (u, v, w), dt, b)
            else:
                out = self.out[d]
                out[...] = 0.0
                add_viscous_stress(d, u, v, w, mu, self.ones[d], out, *self.rest[d], g.dim,
                                   dt / g.h**2)
                b[...] = out[own]
            x[...] = b * inv_rho[d][own] if rate is None else dt * rate[d].owned
        if self.test is not None:  # the max-norm test weighs each face's residual by 1/rho
            for d, w in enumerate(self._split(self.inv_rho)):
                w[...] = inv_rho[d][g.faces[d].owned]
            self.test.start(ksp, self.b.norm(), self.tol, weights=self.inv_rho)
        try:
            with log_event("viscosity_solve"):
                ksp.solve(self.b, self.x)
        except PETSc.Error as exc:
            raise SolverError(f"viscosity solve (-{self.prefix}) failed: "
                              f"{str(exc).strip().splitlines()[-1]}") from None
        its, reason = ksp.getIterationNumber(), int(ksp.getConvergedReason())
        if reason < 0:
            from hybrid_mp.flow.pressure import reason_name

            raise SolverError(
                f"viscosity solve (-{self.prefix}) did not converge: {reason_name(reason)} "
                f"after {its} iterations (residual norm {ksp.getResidualNorm():.3e}, "
                f"rtol {ksp.getTolerances()[0]:g})")
        for d, x in enumerate(self._split(self.x)):
            vel[d].owned[...] += x
            if rate is not None:
                rate[d].owned[...] = x / dt
        self.stats = {"iterations": int(its), "solve_s": time.perf_counter() - t0}
        return self.stats


class _Product:
    """R - dt S without its matrix (viscosity.matrix = "none"): petsc4py's context of a shell
    matrix whose product is `kernels.stress.stress_product` on the increment's ghosted arrays.
    These are x's owned blocks copied in, then the points whose ghost code is not their own
    entry (the layer around the owned block that the stencil reads, the fixed faces in it)
    filled by `gather_points` from the codes made local: +-(local index + 1) into [the
    vector's local part, the values of other ranks' rows it reads], the latter brought by
    one PETSc scatter. So every ghost is what the assembled matrix's column says, and the
    product equals the matrix's to round-off. The diagonal (Jacobi): `stress_diagonal`.
    Holds 3 ghosted value arrays and the few points' codes instead of the matrix (7.4
    entries of 12 B a row as sbaij)."""

    def __init__(self, visc):
        PETSc = petsc()
        self.v, g = visc, visc.grid
        r0, r1 = visc.x.getOwnershipRange()
        n = r1 - r0
        rows = [np.abs(c) - 1 for c in visc.codes[:g.dim]]  # -1 where held at zero
        far = np.unique(np.concatenate([r[(r >= 0) & ((r < r0) | (r >= r1))] for r in rows]))
        self.ghosts = PETSc.Vec().createSeq(len(far), comm=PETSc.COMM_SELF)
        index = PETSc.IS().createGeneral(far.astype(PETSc.IntType), comm=PETSc.COMM_SELF)
        self.scatter = PETSc.Scatter().create(visc.x, index, self.ghosts, None)
        self.codes, self.work, self.points, self.owned, self.local = [], [], [], [], []
        for d in range(g.dim):
            lay, r, c = g.faces[d], rows[d], visc.codes[d]
            local = np.where((r >= r0) & (r < r1), r - r0, n + np.searchsorted(far, r))
            code = (np.sign(c) * (local + 1)).astype(np.int32)
            # the owned block and the layer around it (what the stencil reads); of it the
            # points that are not a copy of their own owned entry
            i0, i1, j0, j1, k0, k1 = visc.own[d]
            sh = lay.array_shape
            box = np.zeros(sh, dtype=bool)
            box[max(k0 - 1, 0):k1 + 1, max(j0 - 1, 0):j1 + 1, max(i0 - 1, 0):i1 + 1] = True
            own = np.zeros(sh, dtype=bool)
            own[lay.owned] = True
            mine = np.zeros(sh, dtype=np.int64)
            mine[lay.owned] = visc.offsets[d] + 1 + np.arange(visc.sizes[d]).reshape(
                lay.own_shape[::-1])
            self.local.append(code.reshape(-1))  # (the diagonal's: which neighbour is the face)
            special = box & ~(own & (code == mine))
            self.points.append(np.flatnonzero(special))
            self.codes.append(code.ravel()[self.points[-1]])
            self.work.append(np.zeros(sh))
            self.owned.append(lay.owned)
        if g.dim == 2:
            self.work.append(np.zeros((1, 1, 1)))
        self.flat = [w.reshape(-1) for w in self.work]
        self.shapes = np.array([w.shape for w in self.work], dtype=np.int64)
        self.cells = np.array(g.cells.array_shape, dtype=np.int64)
        self.zero = np.zeros(0)  # stress's x
        # mu on the edges along each axis (the z axis in 2D), once per step
        self.edges = [np.zeros(g.cells.array_shape).reshape(-1)
                      for _ in range(1 if g.dim == 2 else 3)]
        visc.codes = None  # the matrix's columns are not needed any more

    def set(self, mu, inv_rho, dt):
        self.mu, self.inv_rho, self.dt = mu, inv_rho, dt
        # the product's flat views (a copy only of an array that is not contiguous)
        self.flat_mu = np.ascontiguousarray(mu).reshape(-1)
        self.flat_inv_rho = [np.ascontiguousarray(a).reshape(-1) for a in inv_rho]
        for e, out in enumerate(self.edges):
            edge_viscosity(mu, 2 if self.v.grid.dim == 2 else e, out.reshape(mu.shape))

    def mult(self, mat, x, y):
        PETSc = petsc()
        v, g = self.v, self.v.grid
        self.scatter.scatter(x, self.ghosts, addv=PETSc.InsertMode.INSERT,
                             mode=PETSc.ScatterMode.FORWARD)
        xl, gl = x.getArray(readonly=True), self.ghosts.getArray(readonly=True)
        xs = v._split(x, readonly=True)
        for d in range(g.dim):
            self.work[d][self.owned[d]] = xs[d]
            gather_points(self.points[d], self.codes[d], xl, gl, self.flat[d])
        c = self.dt / g.h**2
        for d, (xd, yd) in enumerate(zip(xs, v._split(y))):
            stress_product(d, *self.flat, self.shapes, xd.reshape(-1), self.flat_mu,
                           self.cells, *self._edges(d), self.flat_inv_rho[d], v.own[d],
                           v.rest[d], g.dim, c, yd.reshape(-1))

    multTranspose = mult  # R - dt S is symmetric

    def stress(self, d, vel, dt, out):
        """out = dt S(u)_d on the owned faces of component d (0 on the fixed ones): the
        product's kernel with x = 0 and -dt, on the velocity's own ghosted arrays vel."""
        v, g = self.v, self.v.grid
        if self.zero.size < out.size:
            self.zero = np.zeros(out.size)
        stress_product(d, *[a.reshape(-1) for a in vel], self.shapes, self.zero[:out.size],
                       self.flat_mu, self.cells, *self._edges(d), self.flat_inv_rho[d],
                       v.own[d], v.rest[d], g.dim, -dt / g.h**2, out.reshape(-1))

    def getDiagonal(self, mat, diag):
        v, g = self.v, self.v.grid
        c = self.dt / g.h**2
        for d, dd in enumerate(v._split(diag)):
            ea, eb = self._edges(d)
            stress_diagonal(d, self.local[d], self.shapes, self.flat_mu, self.cells, ea, eb,
                            self.flat_inv_rho[d], v.own[d], v.rest[d], g.dim, c,
                            dd.reshape(-1))

    def _edges(self, d):
        """The flat edge viscosities of component d's shear terms along a and b."""
        if self.v.grid.dim == 2:
            return self.edges[0], self.edges[0]
        a, b = [e for e in range(3) if e != d]  # the edges along the third axis of (d, a)
        return self.edges[3 - d - a], self.edges[3 - d - b]  # and of (d, b)


def off_block(indptr, cols, own):
    """(global rows, indptr, global columns) of the entries of CSR (indptr, cols) whose
    column is not in this rank's range own = (c0, c1): an MPISBAIJ matrix's off-diagonal
    block, whose values `core.aij` sets through petsc4py."""
    c0, c1 = own
    off = (cols < c0) | (cols >= c1)
    counts = np.add.reduceat(off, indptr[:-1]) if len(off) else np.zeros(0, dtype=int)
    counts[np.diff(indptr) == 0] = 0  # reduceat gives an empty row its next entry
    keep = np.flatnonzero(counts)
    return c0 + keep, np.concatenate([[0], np.cumsum(counts[keep])]), cols[off]


def interior_faces(g, d):
    """Local index bounds (i0, i1, j0, j1, k0, k1) of the owned faces of component d that
    are not on a wall (boundary faces of a non-periodic axis d are left to the BCs)."""
    lay = g.faces[d]
    bounds = []
    for e in range(3):
        o = lay.own_start[e] - lay.ghost_start[e]
        lo, hi = o, o + lay.own_shape[e]
        if e == d and not g.periodic[d]:
            lo = max(lo, -lay.ghost_start[e] + 1)  # skip global face 0
            hi = min(hi, lay.global_shape[e] - 1 - lay.ghost_start[e])  # and face n
        bounds += [lo, max(lo, hi)]
    return tuple(bounds)
