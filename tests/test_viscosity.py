"""Viscosity (flow/viscosity.py): explicit and backward-Euler steps of the full stress."""

import math
import textwrap

import numpy as np
import pytest
from conftest import restarted_run
from test_navier_stokes import final_state

from hybrid_mp.core.grid import Grid
from hybrid_mp.flow.viscosity import Viscosity, explicit_limit

K = 2 * math.pi  # wave number of the Taylor-Green vortex in the unit square


def taylor_green(g, vel):
    """u = sin(K x) cos(K y), v = -cos(K x) sin(K y): discretely divergence-free on the MAC grid,
    so the full stress with constant mu is mu times the discrete Laplacian."""
    for d, c in enumerate(vel.components):
        X, Y, _ = g.coordinates(c.layout)
        c.data[...] = (np.sin(K * X) * np.cos(K * Y) if d == 0 else -np.cos(K * X) * np.sin(K * Y))


def decay_steps(scheme, res, dt, steps, nu=0.01, rtol=1e-12):
    """Taylor-Green amplitude after `steps` viscous steps (rho = 1, mu = nu), periodic box."""
    g = Grid((1.0, 1.0), res, periodic=(True, True))
    vel = g.new_velocity()
    taylor_green(g, vel)
    visc = Viscosity(g, {}, scheme=scheme, rtol=rtol)
    mu = np.full(g.cells.array_shape, nu)
    inv_rho = [np.ones(g.faces[d].array_shape) for d in range(2)]
    amp0 = vel.max_component()
    for _ in range(steps):
        visc.apply(vel, mu, inv_rho, dt)
    return vel.max_component() / amp0, g


@pytest.mark.parametrize("scheme", ["explicit", "implicit"])
def test_taylor_green_decays_by_the_discrete_factor_and_converges_to_the_analytic_one(scheme):
    nu, errors = 0.01, []
    for res, steps in ((32, 20), (64, 80)):  # dt ~ h^2: the same end time
        h = 1.0 / res
        dt = 0.1 * explicit_limit(h, 2, nu)
        amp, _ = decay_steps(scheme, res, dt, steps, nu)
        lam = 8 / h**2 * math.sin(K * h / 2) ** 2  # eigenvalue of -Laplacian_h for this mode
        per_step = 1 - nu * dt * lam if scheme == "explicit" else 1 / (1 + nu * dt * lam)
        analytic = math.exp(-2 * nu * K**2 * dt * steps)
        errors.append(abs(amp - analytic) / (1 - analytic))
        print(f"{scheme} h = 1/{res}: amplitude {amp:.10f}, discrete {per_step ** steps:.10f}, "
              f"analytic {analytic:.10f}, decay error {errors[-1]:.2e}")
        assert abs(amp - per_step**steps) < 1e-9
    # second order in h (dt ~ h^2): the error of the decay falls about 4x
    assert errors[0] < 5e-3 and errors[1] < 0.3 * errors[0]


def test_implicit_is_stable_far_above_the_explicit_limit():
    res, nu = 32, 0.01
    dt = 50 * explicit_limit(1.0 / res, 2, nu)
    amp, _ = decay_steps("implicit", res, dt, 10, nu)
    h = 1.0 / res
    lam = 8 / h**2 * math.sin(K * h / 2) ** 2
    print(f"implicit at 50x the explicit limit: amplitude {amp:.6f}")
    assert abs(amp - (1 + nu * dt * lam) ** -10) < 1e-9
    # the explicit step at 2x its limit grows the grid-scale modes (rounding seeds them)
    blow, _ = decay_steps("explicit", res, 2.2 * explicit_limit(h, 2, nu), 200, nu)
    assert blow > 1.0


def bubble_case(scheme, dt_factor, res=32, rtol=1e-12, seed=0, boundary=None, matrix="sbaij",
                tol=0.0, guess=None):
    """Variable mu and rho (a bubble, 10:1 in both, smeared over 3 cells), walls, a random
    velocity: the increment of one viscous step of dt_factor x the explicit limit. guess: a
    rate field (`Viscosity.apply`) as a run keeps it, zero ("zero") or per component the
    owned arrays to start from; then also its owned arrays after the step are returned."""
    boundary = boundary or {"x_lower": "free-slip", "x_upper": "free-slip",
                            "y_lower": "no-slip", "y_upper": "no-slip"}
    g = Grid((1.0, 1.0), res)
    vel = g.new_velocity(boundary=boundary)
    X, Y, _ = g.coordinates(g.cells)
    phi = 0.25 - np.sqrt((X - 0.45) ** 2 + (Y - 0.55) ** 2)
    hw = np.broadcast_to(np.clip(0.5 - phi / (3 * g.h), 0, 1), g.cells.array_shape)
    mu = 1.0 + 9.0 * hw
    rho = 100.0 + 900.0 * hw
    inv_rho = []
    for d in range(2):
        lo, hi = g.cells_beside_faces(rho, d)
        inv_rho.append(2.0 / (lo + hi))
    for d, c in enumerate(vel.components):
        Xf, Yf, _ = g.coordinates(c.layout)
        c.data[...] = np.sin(3 * Xf + d) * np.cos(2 * Yf - d) + 0.3 * np.sin(11 * Xf * Yf)
    vel.update_ghosts()
    before = [c.owned.copy() for c in vel.components]
    visc = Viscosity(g, boundary, scheme=scheme, rtol=rtol, matrix=matrix, tol=tol)
    dt = dt_factor * explicit_limit(g.h, 2, 0.01)
    rate = None
    if guess is not None:
        rate = g.new_velocity("viscous_rate")
        for c, a in zip(rate.components, guess if guess != "zero" else []):
            c.owned[...] = a
    visc.apply(vel, mu, inv_rho, dt, rate=rate)
    out = g, vel, [c.owned - b for c, b in zip(vel.components, before)], visc
    return out if rate is None else (*out, [c.owned.copy() for c in rate.components])


def test_implicit_increment_matches_explicit_for_small_steps():
    diffs = []
    for f in (0.01, 0.001):
        _, _, de, _ = bubble_case("explicit", f)
        _, _, di, _ = bubble_case("implicit", f)
        size = max(np.abs(a).max() for a in de)
        diffs.append(max(np.abs(a - b).max() for a, b in zip(de, di)) / size)
        print(f"dt = {f} x limit: |implicit - explicit| / |increment| = {diffs[-1]:.2e}")
    # backward Euler differs from forward Euler by O(dt^2): 10x smaller dt, ~10x closer
    assert diffs[0] < 1e-2 and diffs[1] < 0.2 * diffs[0]


def test_implicit_operator_is_symmetric_with_walls():
    """CG needs R - dt S symmetric: x . A y == y . A x for random vectors (walls, no-slip;
    the full matrix: sbaij is symmetric by construction)."""
    _, _, _, visc = bubble_case("implicit", 10.0, matrix="aij")
    x, y = visc.A.createVecs()
    ax, ay = visc.A.createVecs()
    rng = np.random.default_rng(1)
    x.getArray()[...] = rng.standard_normal(x.getLocalSize())
    y.getArray()[...] = rng.standard_normal(y.getLocalSize())
    visc.A.mult(x, ax)
    visc.A.mult(y, ay)
    a, b = y.dot(ax), x.dot(ay)
    print(f"y.Ax = {a:.12e}, x.Ay = {b:.12e}")
    assert abs(a - b) < 1e-12 * abs(a)
    assert x.dot(ax) > 0


def velocity_residual(visc):
    """max over the faces of |b - A x| / rho for the last solve's increment x: the
    velocity's residual in velocity units (viscosity.tol's measure)."""
    r = visc.b.duplicate()
    visc.A.mult(visc.x, r)
    r.aypx(-1.0, visc.b)
    return float(np.abs(r.getArray() * visc.inv_rho.getArray()).max())


@pytest.mark.parametrize("matrix", ["sbaij", "none"])
@pytest.mark.parametrize("tol", [1e-3, 1e-6])
def test_tol_stops_at_the_velocity_residual_in_the_max_norm(tol, matrix):
    """viscosity.tol: the solve stops once max |r| / rho <= tol, before rtol = 1e-12 would,
    and a tighter tol takes more iterations; the increment is the tight solve's to within
    what tol allows (|A^-1 r| <= |r| / rho_min here, since A >= R)."""
    _, _, tight, ref = bubble_case("implicit", 20.0, rtol=1e-12, matrix=matrix)
    _, _, loose, visc = bubble_case("implicit", 20.0, rtol=1e-12, tol=tol, matrix=matrix)
    worst = velocity_residual(visc)
    its, its_ref = visc.stats["iterations"], ref.stats["iterations"]
    diff = max(np.abs(a - b).max() for a, b in zip(loose, tight))
    print(f"tol {tol:g}: {its} iterations (rtol 1e-12: {its_ref}), max |r| / rho = "
          f"{worst:.2e}, max |du - du(rtol 1e-12)| = {diff:.2e}")
    assert worst <= tol
    assert 1 <= its < its_ref
    assert diff <= 100 * tol  # ||A^-1 R||_inf is not 1, but far below 100 on this grid

@pytest.mark.parametrize("matrix", ["sbaij", "none"])
def test_the_solve_starts_from_the_rate_and_leaves_its_increment_there(matrix):
    """With a rate field the solve starts from dt times it and leaves increment / dt in it:
    from zero the same increment as from the explicit increment (to solver tolerance), and
    the same solve started from its own result needs no iteration."""
    _, _, plain, _ = bubble_case("implicit", 2.0, rtol=1e-8, matrix=matrix)
    _, _, first, visc, rate = bubble_case("implicit", 2.0, rtol=1e-8, matrix=matrix,
                                          guess="zero")
    dt = 2.0 * explicit_limit(1.0 / 32, 2, 0.01)
    scale = max(np.abs(a).max() for a in plain)
    diff = max(np.abs(a - b).max() for a, b in zip(first, plain)) / scale
    kept = max(np.abs(r * dt - a).max() for r, a in zip(rate, first)) / scale
    _, _, again, warm, _ = bubble_case("implicit", 2.0, rtol=1e-8, matrix=matrix, guess=rate)
    back = max(np.abs(a - b).max() for a, b in zip(again, first)) / scale
    print(f"{matrix}: from zero {visc.stats['iterations']} iterations, max |du - du(explicit "
          f"guess)| / max |du| = {diff:.1e}; rate * dt - du: {kept:.1e}; from the rate "
          f"{warm.stats['iterations']} iterations, du moved by {back:.1e}")
    assert diff < 1e-6 and kept < 1e-15
    assert warm.stats["iterations"] == 0 < visc.stats["iterations"] and back < 1e-15


def matrix_free_product(visc, vel, x, mu, inv_rho, dt):
    """y = (R - dt S) x by the stress kernel itself (what the assembled matrix must equal): x
    held at zero on the fixed faces, its ghosts refreshed by the velocity's rules; a fixed
    face's row is rho x."""
    from hybrid_mp.kernels.stress import add_viscous_stress

    g = visc.grid
    xs = visc._split(x, readonly=True)
    inner = []
    for d in range(g.dim):
        lay = g.faces[d]
        mask = np.zeros(lay.array_shape, dtype=bool)
        i0, i1, j0, j1, k0, k1 = visc.rest[d]
        mask[k0:k1, j0:j1, i0:i1] = True
        inner.append(mask[lay.owned])
        vel[d].owned[...] = np.where(inner[d], xs[d], 0.0)
    vel.update_ghosts()
    u, v, w = vel.arrays()
    out = []
    for d in range(g.dim):
        own = g.faces[d].owned
        s = np.zeros(g.faces[d].array_shape)
        add_viscous_stress(d, u, v, w, mu, np.ones(s.shape), s, *visc.rest[d], g.dim,
                           -dt / g.h**2)
        rho = 1.0 / inv_rho[d][own]
        out.append(np.where(inner[d], rho * xs[d] + s[own], rho * xs[d]))
    return np.concatenate([a.ravel() for a in out])


OPERATOR_CASES = {
    # 2D: walls of every kind; 3D: a periodic axis, no-slip, free-slip, open, an inflow plane
    "2d": ((1.0, 0.75), 16, None, {"x_lower": "no-slip", "x_upper": "free-slip",
                                   "y_lower": "open", "y_upper": "no-slip"}, ()),
    "3d": ((1.0, 0.75, 0.5), 12, (True, False, False),
           {"y_lower": "no-slip", "y_upper": "open", "z_lower": "free-slip",
            "z_upper": "no-slip"}, ("z_upper",)),
}


def assembled_operator_error(case, matrix="sbaij", diagonal=False):
    """max |A x - matrix-free (R - dt S) x| / max |A x| for a random x, random mu and rho,
    and max |A x - A^T x| / max |A x| (with aij: whether the operator is symmetric, what
    sbaij's storage assumes);
    the matrix is assembled twice, first for other values (a step's values overwrite the
    last step's in the matrix's own arrays). diagonal: instead, max |diag(A) - diag(aij's
    A)| / max |diag| (the matrix-free operator's Jacobi diagonal). mu's ghosts are refreshed and dt is the same on
    every rank, as in a run: only then is the operator symmetric (SBAIJ stores the upper
    triangle, so a ghost that is not its cell's value would show here)."""
    size, res, periodic, boundary, prescribed = OPERATOR_CASES[case]
    g = Grid(size, res, periodic=periodic)
    rng = np.random.default_rng(3 + g.comm.rank)
    same = np.random.default_rng(7)  # dt is every rank's (else the operator is not symmetric)
    visc = Viscosity(g, boundary, prescribed, scheme="implicit", matrix=matrix)
    field = g.new_field("mu")
    for _ in range(2):
        field.owned[...] = rng.uniform(1.0, 10.0, field.owned.shape)
        field.update_ghosts()
        mu = field.data
        inv_rho = [1.0 / rng.uniform(100.0, 1000.0, g.faces[d].array_shape)
                   for d in range(g.dim)]
        dt = same.uniform(1.0, 5.0) * explicit_limit(g.h, g.dim, 0.1)
        visc._assemble(mu, inv_rho, dt)
    if diagonal:
        full = Viscosity(g, boundary, prescribed, scheme="implicit", matrix="aij")
        full._assemble(mu, inv_rho, dt)
        a, b = visc.A.getDiagonal().getArray(), full.A.getDiagonal().getArray()
        err = g.comm.allreduce(float(np.abs(a - b).max()), op=_max())
        return err / g.comm.allreduce(float(np.abs(b).max()), op=_max())
    x, y = visc.A.createVecs()
    x.getArray()[...] = rng.standard_normal(x.getLocalSize())
    visc.A.mult(x, y)
    yt = y.duplicate()
    visc.A.multTranspose(x, yt)
    ref = matrix_free_product(visc, g.new_velocity(boundary=boundary, prescribed=prescribed),
                              x, mu, inv_rho, dt)
    err = g.comm.allreduce(float(np.abs(y.getArray() - ref).max()), op=_max())
    asym = g.comm.allreduce(float(np.abs(y.getArray() - yt.getArray()).max()), op=_max())
    scale = g.comm.allreduce(float(np.abs(ref).max()), op=_max())
    return err / scale, asym / scale


def _max():
    from mpi4py import MPI

    return MPI.MAX


@pytest.mark.parametrize("matrix", ["sbaij", "aij", "none"])
@pytest.mark.parametrize("case", sorted(OPERATOR_CASES))
def test_assembled_matrix_is_the_matrix_free_operator(case, matrix):
    err, asym = assembled_operator_error(case, matrix)
    print(f"{case}, {matrix}: max |A x - (R - dt S) x| / max |A x| = {err:.2e}, "
          f"max |A x - A^T x| / max |A x| = {asym:.2e}")
    assert err < 1e-14 and asym < 1e-14
    if matrix == "none":
        err = assembled_operator_error(case, matrix, diagonal=True)
        print(f"{case}, none: max |diag - the matrix's diag| / max |diag| = {err:.2e}")
        assert err < 1e-14


def test_assembled_matrix_without_reaching_petscs_arrays(monkeypatch):
    """Where libpetsc's arrays cannot be reached the values go through setValuesCSR: the
    same operator."""
    from hybrid_mp.core import aij

    monkeypatch.setattr(aij, "_LIB", [None])
    for case in sorted(OPERATOR_CASES):
        for matrix in ("sbaij", "aij"):
            err, asym = assembled_operator_error(case, matrix)
            print(f"{case}, {matrix} (setValuesCSR): {err:.2e}, asymmetry {asym:.2e}")
            assert err < 1e-14 and asym < 1e-14


OPERATOR_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from hybrid_mp.stack import init_petsc
    init_petsc([])
    from test_viscosity import assembled_operator_error
    for case in ("2d", "3d"):
        for matrix in ("sbaij", "aij", "none"):
            err, asym = assembled_operator_error(case, matrix)
            print(case, matrix, err, asym)
            assert err < 1e-14 and asym < 1e-14, (case, matrix, err, asym)
        err = assembled_operator_error(case, "none", diagonal=True)
        print(case, "none diagonal", err)
        assert err < 1e-14, (case, err)
""")


@pytest.mark.mpi
def test_assembled_matrix_is_the_matrix_free_operator_on_2_and_3_ranks(mpi_script):
    from conftest import ROOT

    run = mpi_script(OPERATOR_SCRIPT.format(tests=str(ROOT / "tests")))
    for n in (2, 3):
        print(n, "ranks:", run(nprocs=n).strip())


RANKS_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from hybrid_mp.stack import init_petsc
    init_petsc([])
    from test_viscosity import bubble_case
    g, vel, _, visc = bubble_case("implicit", 20.0, res=40, rtol=1e-12, matrix=sys.argv[2])
    out = []
    for d, c in enumerate(vel.components):
        full = np.zeros(g.faces[d].global_shape[::-1])
        full[g.faces[d].owned_global] = c.owned
        out.append(g.comm.allreduce(full))
    if g.comm.rank == 0:
        np.save(sys.argv[1], np.concatenate([a.ravel() for a in out]))
        print("iterations", visc.stats["iterations"])
""")


@pytest.mark.mpi
@pytest.mark.parametrize("matrix", ["sbaij", "none"])
def test_implicit_step_agrees_on_1_2_and_3_ranks(mpi_script, tmp_path, matrix):
    from conftest import ROOT

    run = mpi_script(RANKS_SCRIPT.format(tests=str(ROOT / "tests")))
    res = {}
    for n in (1, 2, 3):
        path = tmp_path / f"u{n}.npy"
        print(n, run(nprocs=n, args=(path, matrix)).strip())
        res[n] = np.load(path)
    scale = np.abs(res[1]).max()
    for n in (2, 3):
        diff = np.abs(res[n] - res[1]).max()
        print(f"{n} ranks: max |u - u(1 rank)| = {diff:.2e} (max |u| {scale:.2e})")
        assert diff < 1e-9 * scale


@pytest.mark.mpi
@pytest.mark.parametrize("matrix", ["sbaij", "none"])
def test_implicit_viscosity_run_restarts_exactly(tmp_path, matrix):
    """Also the first guess of viscosity.first_guess = "last" (the last increment,
    `viscous_rate`) comes back from the checkpoint: from another guess the solve would stop
    at another iterate."""
    args = ["rising-bubble", "--set", "grid.resolution=32", "--set", "viscosity.scheme=implicit",
            "--set", f"viscosity.matrix={matrix}", "--set", "viscosity.first_guess=last",
            "--t-end", "0.3", "--frames", "6", "--quiet"]
    a, b = (final_state(d) for d in restarted_run(args, tmp_path, steps=9))
    for key in a:
        diff = np.abs(a[key] - b[key]).max()
        print(f"{key}: max |uninterrupted - restarted| = {diff:.2e}")
        assert diff <= 1e-13 * max(np.abs(a[key]).max(), 1e-30), key
