"""Pressure projection: a variable-density Poisson solve with PETSc KSP and hypre BoomerAMG.

    beta = interface.face_coefficients(rho_water, rho_air, "ghost-fluid")  # interface.py
    proj = Projection(grid, boundary, prefix="pressure_", rtol=1e-8)
    stats = proj.project(velocity, beta, dt)   # velocity <- divergence-free part, in place
    proj.pressure                             # Field on grid.cells: the last pressure

Discretisation (MAC grid, cubic cells of size h)
- div u on cell c = sum_d (u_d[c + e_d] - u_d[c]) / h, with u_d[c] the lower face of cell c.
- The projection solves div(dt beta grad p) = div u* with beta = 1/rho on faces, then sets
  u_f <- u*_f - dt beta_f (p_hi - p_lo) / h on every face that is not a wall or inflow face.
  The linear system is the symmetric positive (semi-)definite A p = b with
  A_cc = sum of beta_f over the cell's faces, A_cn = -beta_f, b = -(h / dt) sum_d (u_hi - u_lo).
- Boundary faces (keys "x_lower", "x_upper", "y_lower", ... ; missing faces default to
  "free-slip", or "periodic" on a periodic grid axis):
  "free-slip" / "no-slip": a wall. The normal velocity on the face is set to zero and never
      updated; homogeneous Neumann for p (the face has no entry in A).
  "inflow": the normal velocity on the face is prescribed (left as given); Neumann for p.
  "open": Dirichlet p = 0 on the face (half a cell from the centre: A_cc += 2 beta_f); the
      face velocity is updated with the one-sided gradient 2 p_c / h.
  "periodic": must match the grid's periodic flag on that axis.
  The velocity must be made with the same boundary (grid.new_velocity(boundary=...)), so its
  own ghost rules keep the normal velocity on open and inflow faces; a velocity whose rules
  would zero it there is refused. On exit its ghosts are refreshed by those rules.
  Without an open face the problem is singular (constants): a constant null space is attached
  to the matrix, the right-hand side is made compatible (its mean is removed) and the returned
  pressure has zero mean.

Assembly: the star-stencil cell DMDA (`grid.star_cells()`) gives the preallocated matrix
(`da.createMatrix()`). The index arrays (rows and 2 dim + 1 columns per row, ghosted local
numbering, -1 for a missing neighbour, which PETSc ignores) are built once with numpy; every
call computes the values with numpy and inserts them in one `setValuesLocalRCV` call after
`zeroEntries()`. MAT_NEW_NONZERO_LOCATION_ERR is switched on after the first assembly, so a
change of structure is an error instead of a silent reallocation.

Solver: KSP CG with PCHYPRE BoomerAMG (preconditioner="boomeramg"), or with a geometric
multigrid V-cycle on the grid's own hierarchy (preconditioner="gmg", PETSc PCMG; levels,
interpolation and coarse operators in flow/multigrid.py, the V-cycle's options GMG_OPTIONS,
which -pressure_mg_levels_... options override; the coarsest grid solved by LU up to
COARSE_LU_MAX cells, by a tuned BoomerAMG V-cycle above), options prefix `prefix` (default "pressure_"). Tuned
BoomerAMG settings (HMIS coarsening, ext+i interpolation, strong threshold 0.5, P_max 4,
agg_nl 1, forward/backward hybrid Gauss-Seidel down/up) are put into the options database
only where the user did not set that option, so `-pressure_pc_hypre_boomeramg_coarsen_type
Falgout` or `-pressure_ksp_type gmres` win. The convergence test uses the unpreconditioned
residual (-ksp_norm_type unpreconditioned), so rtol bounds ||div u||_2 / ||div u*||_2. A bad
option value raises UsageError; a solve that does not converge raises SolverError (on all
ranks) naming PETSc's converged reason and the iteration count. Each solve starts from the
previous pressure.

Cheaper solves (all off by default, see docs/performance.md "Time step"):
- amg_reuse = g >= 1 keeps the BoomerAMG hierarchy for the next operators while it stays
  good: a solve on a kept hierarchy may take ceil(g n) iterations (n: the last solve begun on
  a fresh one); one that needs more is stopped there, the hierarchy rebuilt, and the solve
  continued to the same test (`Projection._solve`); after such a failure the next 1, 2, 4, ...
  solves (doubling with each failure in a row) build fresh before a kept hierarchy is tried
  again. The iteration counts are global, so every rank takes the same decision.
- div_tol > 0 also stops the solve once RMS(dt div u) over the cells is below div_tol (the
  residual of cell c is -(h^2 / dt) (div u_new)_c, so this is PETSc's absolute tolerance).
- max_div > 0 also stops it once max over the cells of |dt div u_new| <= max_div, Basilisk's
  test (navier-stokes/centered.h: poisson(..., tolerance = TOLERANCE / sq(dt)) on the maximum
  residual): an infinity-norm bound on the true residual, h^2 max_div / dt^2 (`core.krylov.MaxNormTest`).
  A warm start that already meets it skips the AMG set-up and the solve (0 iterations).
"""

import math
import time

import numpy as np

from hybrid_mp.core.grid import AXES
from hybrid_mp.core.krylov import CONVERGED_ATOL, DIVERGED_ITS, MaxNormTest
from hybrid_mp.core.profiling import log_event
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.flow.multigrid import Hierarchy
from hybrid_mp.kernels import pressure as kp
from hybrid_mp.stack import petsc

WALLS = ("free-slip", "no-slip")
KINDS = WALLS + ("periodic", "open", "inflow")

# Tuned BoomerAMG settings for 1000:1 bubbly flow (../shared/reference/stack.md, pitfall 10).
TUNED_OPTIONS = {
    "pc_hypre_boomeramg_coarsen_type": "HMIS",
    "pc_hypre_boomeramg_interp_type": "ext+i",
    "pc_hypre_boomeramg_strong_threshold": "0.5",
    "pc_hypre_boomeramg_P_max": "4",
    "pc_hypre_boomeramg_agg_nl": "1",
    # forward hybrid Gauss-Seidel down, backward up: a symmetric V-cycle (as CG needs) at half
    # the fine-level smoothing cost of PETSc's default symmetric-SOR/Jacobi both ways
    # (96^3, 1 rank: 21 instead of 20 iterations, solve 1.85 s instead of 2.42 s)
    "pc_hypre_boomeramg_relax_type_down": "SOR/Jacobi",
    "pc_hypre_boomeramg_relax_type_up": "backward-SOR/Jacobi",
}
SOLVER_OPTIONS = {"ksp_type": "cg", "ksp_norm_type": "unpreconditioned", "pc_type": "hypre",
                  "pc_hypre_type": "boomeramg"}
# The geometric multigrid's V-cycle (flow/multigrid.py), like the tuned BoomerAMG: one forward
# SOR sweep down and one backward sweep up on each level (a symmetric V-cycle at half the cost
# of symmetric SOR both ways), a direct solve on the coarsest grid.
GMG_OPTIONS = {"ksp_type": "cg", "ksp_norm_type": "unpreconditioned", "pc_type": "mg",
               "pc_mg_distinct_smoothup": "1",
               "mg_levels_ksp_type": "richardson", "mg_levels_ksp_max_it": "1",
               "mg_levels_pc_type": "sor", "mg_levels_pc_sor_local_forward": "1",
               "mg_levels_up_ksp_type": "richardson", "mg_levels_up_ksp_max_it": "1",
               "mg_levels_up_pc_type": "sor", "mg_levels_up_pc_sor_local_backward": "1",
               # a closed box's coarsest operator is singular (constants): where LU meets a
               # zero pivot it shifts it instead of failing the run (serial LU and the
               # redundant LU of more ranks)
               "mg_coarse_pc_factor_shift_type": "nonzero",
               "mg_coarse_redundant_pc_factor_shift_type": "nonzero"}
# The coarsest grid is solved by LU up to COARSE_LU_MAX cells; a larger one (a size that halves
# few times: odd factors, or a grid that does not halve at all) by one tuned BoomerAMG V-cycle,
# so gmg stays usable on any size (with no coarse level it is the BoomerAMG preconditioner).
COARSE_LU_MAX = 4096
COARSE_AMG_OPTIONS = dict({"mg_coarse_ksp_type": "preonly", "mg_coarse_pc_type": "hypre",
                           "mg_coarse_pc_hypre_type": "boomeramg"},
                          **{"mg_coarse_" + k: v for k, v in TUNED_OPTIONS.items()})
PRECONDITIONERS = ("boomeramg", "gmg", "gmg-ptap", "gmg-rediscretised")
# the multigrid's coarse operators (flow/multigrid.py) of each gmg preconditioner
GMG_COARSE = {"gmg": "galerkin", "gmg-ptap": "galerkin-ptap", "gmg-rediscretised": "rediscretised"}
_DEFAULTS_SET = {}  # option name -> the value a Projection put there (not the user's)


def face_names(dim):
    return [f"{AXES[d]}_{side}" for d in range(dim) for side in ("lower", "upper")]


def reason_name(reason):
    """PETSc's name of a KSPConvergedReason (as -ksp_converged_reason prints it)."""
    reason = int(reason)
    if reason == DIVERGED_ITS:
        return "DIVERGED_ITS"  # petsc4py calls it DIVERGED_MAX_IT
    PETSc = petsc()
    for name in dir(PETSc.KSP.ConvergedReason):
        if not name.startswith("_") and getattr(PETSc.KSP.ConvergedReason, name) == reason:
            return name
    return f"reason {reason}"


def _petsc_message(exc):
    """The informative line of a PETSc.Error (its str holds the PETSc call stack)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in reversed(lines):
        text = ln.split("]", 1)[1].strip() if ln.startswith("[") and "]" in ln else ln
        if text and not text.endswith(")") and "()" not in text:
            return text
    return lines[0] if lines else repr(exc)


# -- the projection -----------------------------------------------------------------------------
class Projection:
    """Variable-density pressure projection on `grid` with the given `boundary` dict."""

    def __init__(self, grid, boundary=None, prefix="pressure_", rtol=1e-8, tuned=True,
                 inflow=None, amg_reuse=0.0, div_tol=0.0, max_div=0.0,
                 preconditioner="boomeramg"):
        PETSc = petsc()
        self.grid, self.prefix, self.rtol = grid, prefix, float(rtol)
        if preconditioner not in PRECONDITIONERS:
            raise UsageError(f"pressure preconditioner = {preconditioner!r}; allowed: "
                             f"{', '.join(PRECONDITIONERS)}")
        self.preconditioner = preconditioner
        if amg_reuse and preconditioner != "boomeramg":
            raise UsageError(f"amg_reuse = {amg_reuse!r} keeps a BoomerAMG hierarchy; the "
                             f"{preconditioner} preconditioner takes amg_reuse = 0")
        # The residual is -(h^2 / dt) div u_new on each cell: an absolute tolerance on it is
        # a bound on the divergence the projection leaves (see _divergence_atol).
        if not div_tol >= 0:
            raise UsageError(f"div_tol = {div_tol!r}; allowed: a number >= 0 (0: off)")
        self.div_tol = float(div_tol)
        if not max_div >= 0:
            raise UsageError(f"max_div = {max_div!r}; allowed: a number >= 0 (0: off)")
        self.max_div = float(max_div)
        self._max_div_test = MaxNormTest(float(np.prod(grid.n))) if max_div else None
        # Adaptive reuse of the AMG hierarchy (see _solve): a solve on the kept hierarchy may
        # take amg_reuse times the iterations of the last solve on a fresh one; 0: rebuild
        # for every solve.
        if not amg_reuse == 0 and not amg_reuse >= 1:
            raise UsageError(f"amg_reuse = {amg_reuse!r}; allowed: 0 (off) or a number >= 1")
        self.amg_reuse = float(amg_reuse)
        self.fresh_its = None  # iterations of the last solve begun on a fresh hierarchy
        self.rebuilds = 0
        self._backoff = 1  # fresh solves after the next failed reuse (see _solve)
        self._wait = 0  # fresh solves still to go before a kept hierarchy is tried again
        self.boundary = self._check_boundary(grid, boundary or {})
        self.inflow = self._check_inflow(grid, inflow or {})
        self.closed = "open" not in self.boundary.values()
        self.star = star = grid.star_cells()
        self.pressure = grid.new_field("pressure")
        self.stats = {}

        t0 = time.perf_counter()
        self._build_pattern()
        self.A = star.da.createMatrix()
        self.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.A.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.nullspace = None
        if self.closed:
            self.nullspace = PETSc.NullSpace().create(constant=True, comm=grid.comm)
            self.A.setNullSpace(self.nullspace)
        self.b = star.da.createGlobalVec()
        self.x = star.da.createGlobalVec()
        self.x.set(0.0)
        self._assembled = False
        self.pattern_s = time.perf_counter() - t0

        self.ksp = ksp = PETSc.KSP().create(comm=grid.comm)
        ksp.setOptionsPrefix(prefix)
        opts = PETSc.Options()
        if preconditioner == "boomeramg":
            defaults = dict(SOLVER_OPTIONS, **(TUNED_OPTIONS if tuned else {}))
            self.mg = None
        else:
            self.mg = Hierarchy(grid, self._lo_kind, self._hi_kind,
                                coarse=GMG_COARSE[preconditioner], star=(self._cols, self._vals))
            self.mg.attach(ksp.getPC())
            # the coarse solver named either way, so one Projection's choice is not the next's
            lu = {"mg_coarse_ksp_type": "preonly",
                  "mg_coarse_pc_type": "redundant" if grid.comm.size > 1 else "lu"}
            defaults = dict(GMG_OPTIONS, **(COARSE_AMG_OPTIONS if self.mg.levels[-1].size
                                            > COARSE_LU_MAX else lu))
        for key, value in defaults.items():
            name = prefix + key
            # a value another Projection put there is a default, not the user's choice
            if not opts.hasName(name) or _DEFAULTS_SET.get(name) == opts.getString(name):
                opts.setValue(name, value)
                _DEFAULTS_SET[name] = value
        ksp.setOperators(self.A)
        ksp.setTolerances(rtol=self.rtol)
        ksp.setInitialGuessNonzero(True)
        try:
            ksp.setFromOptions()
        except PETSc.Error as exc:
            raise UsageError(self._option_error(exc)) from None
        if self._max_div_test is not None:
            ksp.setConvergenceTest(self._max_div_test)

    # -- setup --------------------------------------------------------------------------------
    @staticmethod
    def _check_inflow(grid, inflow):
        """Inflow patches: {face: boolean mask over the owned plane of that face's points}.

        A patch's faces keep the velocity a stage prescribes there (Neumann for p), on a wall
        face or inside an open face; on an open face they get zero conductance (beta = 0).
        """
        out = {}
        for face, mask in inflow.items():
            d = AXES.index(face[0])
            shape = list(grid.faces[d].own_shape[::-1])
            shape[2 - d] = 1
            out[face] = np.broadcast_to(np.asarray(mask, dtype=bool), tuple(shape))
        return out

    def _plane_index(self, d, face):
        idx = list(self.grid.faces[d].owned)
        idx[2 - d] = self.boundary_plane(d, face.split("_")[1])
        return tuple(idx)

    def _patched(self, beta):
        """beta with zero conductance on the inflow patches of open faces."""
        if not any(self.boundary[face] == "open" for face in self.inflow):
            return beta
        beta = [np.array(b, dtype=float) for b in beta]
        for face, mask in self.inflow.items():
            d = AXES.index(face[0])
            if self.boundary[face] == "open" and self.boundary_plane(d, face.split("_")[1]) is not None:
                plane = beta[d][self._plane_index(d, face)]
                plane[mask.reshape(plane.shape)] = 0.0
        return beta

    def boundary_plane(self, d, side):
        """Local index of the boundary face plane (side "lower"/"upper") of component d's
        faces, or None if this rank does not hold it."""
        return self._boundary_plane(d, side, self.grid.faces[d])

    @staticmethod
    def _check_boundary(grid, boundary):
        names = face_names(grid.dim)
        unknown = sorted(set(boundary) - set(names))
        if unknown:
            raise UsageError(
                f"boundary face {unknown[0]!r} is not a face of a {grid.dim}D box; "
                f"allowed: {', '.join(names)}")
        out = {}
        for name in names:
            d = AXES.index(name[0])
            kind = boundary.get(name, "periodic" if grid.periodic[d] else "free-slip")
            if kind not in KINDS:
                raise UsageError(f"boundary {name} = {kind!r}; allowed: {', '.join(KINDS)}")
            if (kind == "periodic") != grid.periodic[d]:
                raise UsageError(
                    f"boundary {name} = {kind!r} but the grid's {AXES[d]} axis is "
                    f"{'periodic' if grid.periodic[d] else 'not periodic'}")
            out[name] = kind
        return out

    def _build_pattern(self):
        """Row and column index arrays (ghosted local numbering of the star DMDA), once."""
        g, star = self.grid, self.star
        dim = g.dim
        sgx, sgy, _ = star.ghost_shape
        own = star.own_shape
        # global cell index of every owned cell, (z, y, x) broadcast
        I = [np.arange(star.own_start[d], star.own_start[d] + own[d]) for d in range(3)]
        gi = [I[d].reshape([-1 if 2 - d == ax else 1 for ax in range(3)]) for d in range(3)]
        shape = own[::-1]
        loc = [gi[d] - star.ghost_start[d] for d in range(3)]
        stride = (1, sgx, sgx * sgy)
        row = np.broadcast_to(sum(loc[d] * stride[d] for d in range(3)), shape).ravel()
        n = row.size
        itype = petsc().IntType
        cols = np.full((n, 2 * dim + 1), -1, dtype=itype)
        cols[:, 0] = row
        # neighbour columns (slot 1 + 2 d + side); none across a non-periodic boundary
        for d in range(dim):
            for s in (0, 1):
                if g.periodic[d]:
                    nb = np.ones(n, dtype=bool)
                else:
                    edge = gi[d] == (0 if s == 0 else g.n[d] - 1)
                    nb = ~np.broadcast_to(edge, shape).ravel()
                cols[nb, 1 + 2 * d + s] = row[nb] + stride[d] * (1 if s else -1)
        # parameters of the values kernel
        self._off = np.zeros((3, 3), dtype=np.int64)
        for d in range(dim):
            for e in range(3):
                self._off[d, e] = star.own_start[e] - g.faces[d].ghost_start[e]
        self._own = np.array(own, dtype=np.int64)
        self._n = np.array(g.n, dtype=np.int64)
        self._start = np.array(star.own_start, dtype=np.int64)
        code = {"open": kp.DIRICHLET, "periodic": kp.INTERIOR}
        self._lo_kind = np.array(
            [code.get(self.boundary[f"{AXES[d]}_lower"], kp.NEUMANN) for d in range(dim)]
            + [kp.INTERIOR] * (3 - dim), dtype=np.int64)
        self._hi_kind = np.array(
            [code.get(self.boundary[f"{AXES[d]}_upper"], kp.NEUMANN) for d in range(dim)]
            + [kp.INTERIOR] * (3 - dim), dtype=np.int64)
        self._rows = row.astype(itype).reshape(n, 1)
        self._cols = cols
        self._vals = np.zeros(cols.shape, dtype=petsc().ScalarType)
        self.entries = int((cols >= 0).sum())

    def _option_error(self, exc):
        PETSc = petsc()
        given = {k: v for k, v in PETSc.Options().getAll().items() if k.startswith(self.prefix)}
        listed = " ".join(f"-{k} {v}".strip() for k, v in sorted(given.items()))
        return (f"pressure solver: PETSc rejected an option under the prefix -{self.prefix}: "
                f"{_petsc_message(exc)} (options: {listed or 'none'})")

    # -- assembly -----------------------------------------------------------------------------
    def assemble(self, beta):
        """Insert the operator's values for face coefficients `beta` (same pattern every time)."""
        PETSc = petsc()
        g = self.grid
        if len(beta) != g.dim:
            raise UsageError(f"beta has {len(beta)} arrays; expected {g.dim}")
        arrays = []
        for d in range(g.dim):
            b = np.asarray(beta[d], dtype=float)
            if b.shape != g.faces[d].array_shape:
                raise UsageError(
                    f"beta[{d}] has shape {b.shape}; expected {g.faces[d].array_shape}")
            arrays.append(np.ascontiguousarray(b))
        while len(arrays) < 3:
            arrays.append(_DUMMY)
        vals = self._vals
        kp.operator_values(vals, *arrays, self._off, self._own, self._n, self._start,
                           self._lo_kind, self._hi_kind, g.dim)
        A = self.A
        if self._assembled:
            A.zeroEntries()
        A.setValuesLocalRCV(self._rows, self._cols, vals, addv=PETSc.InsertMode.INSERT_VALUES)
        A.assemble()
        if not self._assembled:
            A.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATION_ERR, True)
            A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
            self._assembled = True

    # -- divergence and projection ------------------------------------------------------------
    def _face_slices(self, d):
        """Slices (z, y, x) into the ghosted face array of axis d: lower and upper faces of the
        owned cells."""
        g = self.grid
        cl, fl = g.cells, g.faces[d]
        lo, hi = [], []
        for e in range(3):
            start = cl.own_start[e] - fl.ghost_start[e]
            n = cl.own_shape[e]
            lo.append(slice(start, start + n))
            hi.append(slice(start + 1, start + n + 1) if e == d else slice(start, start + n))
        return tuple(lo[::-1]), tuple(hi[::-1])

    def _flux_sum(self, velocity):
        """sum_d (u_hi - u_lo) on the owned cells (h times the divergence)."""
        g = self.grid
        out = np.zeros(g.cells.own_shape[::-1])
        for d in range(g.dim):
            lo, hi = self._face_slices(d)
            u = velocity[d].data
            out += u[hi] - u[lo]
        return out

    def divergence(self, velocity):
        """The discrete divergence on the owned cells, (z, y, x)."""
        return self._flux_sum(velocity) / self.grid.h

    def _boundary_plane(self, d, side, layout):
        """Local index of the boundary face plane on axis d of `layout` if this rank holds it."""
        g = self.grid
        if g.periodic[d]:
            return None
        gidx = 0 if side == "lower" else g.n[d]
        a = gidx - layout.ghost_start[d]
        if side == "lower" and layout.own_start[d] != 0:
            return None
        if side == "upper" and layout.own_start[d] + layout.own_shape[d] != g.n[d] + 1:
            return None
        return a

    def _set_wall_faces(self, velocity):
        """Zero the normal velocity on wall faces (owned planes, all local rows)."""
        for d in range(self.grid.dim):
            lay = self.grid.faces[d]
            for side in ("lower", "upper"):
                face = f"{AXES[d]}_{side}"
                if self.boundary[face] in WALLS:
                    a = self._boundary_plane(d, side, lay)
                    if a is not None:
                        idx = [slice(None)] * 3
                        idx[2 - d] = a
                        plane = velocity[d].data[tuple(idx)]
                        if face in self.inflow:  # keep the patch's prescribed velocity
                            keep = np.zeros(plane.shape, dtype=bool)
                            keep[tuple(o for j, o in enumerate(lay.owned) if j != 2 - d)] = \
                                self.inflow[face].squeeze(axis=2 - d)
                            plane[~keep] = 0.0
                        else:
                            plane[...] = 0.0

    def project(self, velocity, beta, dt):
        """Make `velocity` discretely divergence-free in place; return the solve's stats."""
        with log_event("projection"):
            return self._project(velocity, beta, dt)

    def _project(self, velocity, beta, dt):
        PETSc = petsc()
        g = self.grid
        if not dt > 0:
            raise UsageError(f"projection dt = {dt!r}; allowed: a number > 0")
        self._check_velocity_rules(velocity)
        h = g.h
        comm = g.comm
        t0 = time.perf_counter()
        beta = self._patched(beta)
        self.assemble(beta)
        t1 = time.perf_counter()

        self._set_wall_faces(velocity)
        rhs = self.b.getArray().reshape(self.star.own_shape[::-1])
        rhs[...] = self._flux_sum(velocity) * (-h / dt)
        if self.nullspace is not None:
            self.nullspace.remove(self.b)

        ksp = self.ksp
        if self.div_tol > 0:
            ksp.setTolerances(atol=self._divergence_atol(dt))
        met = self._warm_start(dt)  # the warm start's residual norm if it needs no solve
        try:
            setup_s, its, rebuilt = (0.0, 0, False) if met is not None else self._solve()
        except PETSc.Error as exc:
            its = ksp.getIterationNumber()
            reason = ksp.getConvergedReason()
            if reason < 0:
                raise SolverError(
                    f"pressure solve (-{self.prefix}) failed: {reason_name(reason)} after {its} "
                    f"iterations ({_petsc_message(exc)})") from None
            raise UsageError(self._option_error(exc)) from None
        t3 = time.perf_counter()
        reason = int(ksp.getConvergedReason()) if met is None else CONVERGED_ATOL
        res = float(ksp.getResidualNorm()) if met is None else met
        if reason < 0:
            raise SolverError(
                f"pressure solve (-{self.prefix}) did not converge: {reason_name(reason)} after "
                f"{its} iterations (residual norm {res:.3e}, rtol {ksp.getTolerances()[0]:g})")
        if self.nullspace is not None:
            self.nullspace.remove(self.x)

        p = self.pressure
        p.owned[...] = self.x.getArray().reshape(self.star.own_shape[::-1])
        p.update_ghosts()
        self._correct(velocity, beta, dt)
        velocity.update_ghosts()
        div_max = comm.allreduce(float(np.abs(self.divergence(velocity)).max(initial=0.0)),
                                 op=_mpi_max())
        self.stats = {
            "iterations": int(its), "residual": res, "reason": reason, "div_max": div_max,
            "assembly_s": t1 - t0, "setup_s": setup_s, "solve_s": t3 - t1 - setup_s,
            "amg_rebuilt": int(rebuilt),
        }
        return self.stats

    def _divergence_atol(self, dt):
        """The residual norm at which RMS(dt div u_new) = div_tol over the N cells: the
        residual of cell c is -(h^2 / dt) (div u_new)_c, so ||r||_2 = h^2 sqrt(N) div_tol /
        dt^2. PETSc stops at ||r|| <= max(rtol ||b||, atol): the looser of the two tests."""
        g = self.grid
        return g.h ** 2 * math.sqrt(float(np.prod(g.n))) * self.div_tol / dt ** 2

    def _solve(self):
        """KSPSolve with the AMG policy; returns (set-up seconds, iterations, rebuilt).

        amg_reuse = 0: a new hierarchy for every solve. amg_reuse = g >= 1: the hierarchy is
        kept for the new operator values while it stays good: a solve on the kept hierarchy
        may take ceil(g n) iterations, n those of the last solve begun on a fresh hierarchy.
        If it needs more, it is stopped there, the hierarchy rebuilt and the solve continued
        from where it stopped (the same tolerance against the same ||b||), so a stale
        hierarchy costs at most g n extra iterations and the answer meets the same test.
        Back-off: after such a failure the next `_backoff` solves build fresh hierarchies
        before a kept one is tried again, and the back-off doubles with each failure in a row
        (1, 2, 4, ... up to BACKOFF_MAX); a kept hierarchy that serves resets it to 1. So
        where the interface moves fast (the pour) a failure costs g n iterations only every
        few solves, and where it moves slowly (the bubble) the hierarchy is kept.
        """
        ksp, pc = self.ksp, self.ksp.getPC()
        max_it = ksp.getTolerances()[3]
        reuse = self.amg_reuse > 0 and self.fresh_its is not None and self._wait == 0
        limit = min(max_it, math.ceil(self.amg_reuse * self.fresh_its)) if reuse else max_it
        pc.setReusePreconditioner(reuse)
        ksp.setTolerances(max_it=limit)
        t = time.perf_counter()
        if self.mg is not None and pc.getType() == "mg":
            self.mg.update(self.A, pc, self.nullspace)
        ksp.setUp()
        # KSPSetUp only sets the PC up on the first call; later calls would rebuild the AMG
        # hierarchy lazily inside KSPSolve (PCApply sees the new matrix values). Do it here
        # so setup_s and solve_s mean what they say.
        pc.setUp()
        setup_s = time.perf_counter() - t
        try:
            ksp.solve(self.b, self.x)
        finally:
            ksp.setTolerances(max_it=max_it)
        its = ksp.getIterationNumber()
        if not reuse:
            self.fresh_its, self.rebuilds = max(its, 1), self.rebuilds + 1
            self._wait = max(self._wait - 1, 0)
            return setup_s, its, True
        if ksp.getConvergedReason() != DIVERGED_ITS or limit >= max_it:
            self._backoff = 1
            return setup_s, its, False
        # the kept hierarchy fell behind the operator: rebuild it, continue the solve, and
        # build fresh for the next few solves
        self._wait, self._backoff = self._backoff, min(2 * self._backoff, BACKOFF_MAX)
        pc.setReusePreconditioner(False)
        t = time.perf_counter()
        pc.setUp()
        setup_s += time.perf_counter() - t
        ksp.setTolerances(max_it=max_it - its)
        try:
            ksp.solve(self.b, self.x)
        finally:
            ksp.setTolerances(max_it=max_it)
        self.rebuilds += 1
        return setup_s, its + ksp.getIterationNumber(), True

    def _warm_start(self, dt):
        """Start from the previous pressure unless it is a worse guess than zero. Returns the
        residual's 2-norm if that guess already meets the max_div test (no solve needed),
        else None."""
        test = self._max_div_test
        if test is not None:
            test.start(self.ksp, self.b.norm(), self.grid.h ** 2 * self.max_div / dt ** 2)
        if self.x.norm() == 0.0:
            return None
        r = self.b.duplicate()
        self.A.mult(self.x, r)
        r.aypx(-1.0, self.b)  # r = b - A x
        rnorm = r.norm()
        met = None
        if rnorm >= self.b.norm():
            self.x.set(0.0)
        elif test is not None and test.met(rnorm, r):
            met = rnorm
        r.destroy()
        return met

    def _correct(self, velocity, beta, dt):
        """u <- u - dt beta grad p on the owned faces that are not walls or inflow faces."""
        g = self.grid
        h = g.h
        cl = g.cells
        p = self.pressure.data
        for d in range(g.dim):
            fl = g.faces[d]
            ax = 2 - d
            u = velocity[d].data
            fo = fl.owned
            hi = list(cl.owned)
            lo = list(cl.owned)
            s = fl.own_start[d] - cl.ghost_start[d]  # cell local index above the first face
            n = fl.own_shape[d]
            hi[ax] = slice(s, s + n)
            lo[ax] = slice(s - 1, s - 1 + n)
            grad = (p[tuple(hi)] - p[tuple(lo)]) / h
            bf = np.asarray(beta[d])[fo]
            for side in ("lower", "upper"):
                kind = self.boundary[f"{AXES[d]}_{side}"]
                a = self._boundary_plane(d, side, fl)
                if a is None:
                    continue
                k = a - fo[ax].start  # plane index inside the owned face block
                idx = [slice(None)] * 3
                idx[ax] = k
                idx = tuple(idx)
                if kind == "open":  # p = 0 on the face, half a cell from the centre
                    cidx = list(cl.owned)
                    cidx[ax] = (0 if side == "lower" else g.n[d] - 1) - cl.ghost_start[d]
                    pc = p[tuple(cidx)]
                    grad[idx] = 2.0 * pc / h if side == "lower" else -2.0 * pc / h
                else:  # walls and inflow: keep the face value
                    grad[idx] = 0.0
            u[fo] -= dt * bf * grad

    def _check_velocity_rules(self, velocity):
        """The velocity must be made with this boundary (grid.new_velocity(boundary=...)): its
        ghost refresh would otherwise zero the normal velocity on open and inflow faces."""
        for d, comp in enumerate(velocity.components):
            for s, side in enumerate(("lower", "upper")):
                face = f"{AXES[d]}_{side}"
                if self.boundary[face] in ("open", "inflow") and comp.bc[d][s] == "odd":
                    raise UsageError(f"velocity {velocity.name!r} treats {face} as a wall but "
                                     f"the projection has it {self.boundary[face]!r}: make it "
                                     "with grid.new_velocity(boundary=...)")


_DUMMY = np.zeros((1, 1, 1))
BACKOFF_MAX = 64  # the longest run of fresh hierarchies between two tries of a kept one


def _mpi_max():
    from mpi4py import MPI

    return MPI.MAX
