"""A KSP convergence test on the largest (weighted) entry of the true residual: Basilisk's
TOLERANCE tests, for the pressure (`pressure.max_div`: max |dt div u|) and the implicit
viscosity (`viscosity.tol`: max |r| / rho, in velocity units).

    test = MaxNormTest(size=N, min_its=1)
    ksp.setConvergenceTest(test)
    test.start(ksp, b.norm(), bound, weights=None)   # before each solve (collective)
    test.met(rnorm, r)                               # a residual vector r meets it? (collective)
"""

import math

from hybrid_mp.stack import petsc

# KSPConvergedReason values (petsc4py names DIVERGED_ITS DIVERGED_MAX_IT)
ITERATING, CONVERGED_RTOL, CONVERGED_ATOL = 0, 2, 3
DIVERGED_ITS, DIVERGED_DTOL, DIVERGED_NANORINF = -3, -4, -9


class MaxNormTest:
    """KSP convergence test: PETSc's default (||r||_2 <= max(rtol ||b||, atol); divergence at
    dtol ||b|| after the first iteration, or a NaN), or, after `min_its` iterations,
    max_i w_i |r_i| <= bound for the true residual r = b - A x and weights w_i > 0 (a Vec,
    or None: all 1). The residual (one mat-vec, KSPBuildResidual) is formed only where
    ||r||_2 cannot decide: at ||r||_2 <= bound / max w every entry meets the bound, above
    sqrt(N) bound / min w one does not. Norms are global, so every rank takes the same
    decision. It holds no reference to the solver that owns the KSP (the KSP keeps the test:
    no reference cycle through PETSc, see `stack.release_petsc_objects`)."""

    def __init__(self, size, min_its=0):
        self.root_n, self.min_its = math.sqrt(size), int(min_its)
        self.bound = self.low = self.high = self.ttol = self.dtol = math.inf
        self.weights = self.residual = None

    def start(self, ksp, bnorm, bound, weights=None):
        """The thresholds of the next solve: ksp's tolerances against ||b|| = bnorm, the
        bound on max w_i |r_i| and the weights (kept until the next start). Collective."""
        rtol, atol, dtol, _ = ksp.getTolerances()
        self.ttol, self.dtol = max(rtol * bnorm, atol), dtol * bnorm
        self.bound, self.weights = bound, weights
        w_max, w_min = (1.0, 1.0) if weights is None else (weights.max()[1], weights.min()[1])
        self.low = bound / w_max
        self.high = self.root_n * bound / w_min if w_min > 0 else math.inf

    def met(self, rnorm, r):
        """Whether residual vector r (2-norm rnorm) meets the bound (r is overwritten when
        weighted). Collective."""
        if rnorm <= self.low:
            return True
        if rnorm > self.high:
            return False
        if self.weights is not None:
            r.pointwiseMult(r, self.weights)
        return r.norm(petsc().NormType.NORM_INFINITY) <= self.bound

    def __call__(self, ksp, its, rnorm):
        if math.isnan(rnorm) or math.isinf(rnorm):
            return DIVERGED_NANORINF
        if rnorm <= self.ttol:
            return CONVERGED_RTOL
        if its >= self.min_its and rnorm <= self.high:
            if rnorm <= self.low:
                return CONVERGED_ATOL
            self.residual = ksp.buildResidual(self.residual)
            if self.met(rnorm, self.residual):
                return CONVERGED_ATOL
        if its > 0 and rnorm >= self.dtol:
            return DIVERGED_DTOL
        return ITERATING
