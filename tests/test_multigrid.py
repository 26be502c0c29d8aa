"""The pressure's geometric multigrid (pressure.preconditioner = "gmg", flow/multigrid.py):
the BoomerAMG pressure to solver tolerance, partition independence, h-independent iterations."""

import textwrap

import numpy as np
import pytest
from test_pressure import _bubble_phi

from hybrid_mp.core.grid import Grid
from hybrid_mp.errors import UsageError
from hybrid_mp.flow.pressure import Projection
from hybrid_mp.interface.phase import face_coefficients
from hybrid_mp.stack import petsc

RHO_W, RHO_A, DT = 1000.0, 1.0, 0.01


def _velocity(g, boundary):
    """A divergent u*, the same on any partition."""
    u = g.new_velocity(boundary=boundary)
    for d, c in enumerate(u.components):
        X = g.coordinates(c.layout)
        c.data[...] = np.sin(5 * X[0] + d) * np.cos(3 * X[1] - d) * np.cos(4 * X[2] + 0.5 * d)
    u.update_ghosts()
    return u


def _solve(g, boundary, preconditioner, rtol=1e-10):
    beta = face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A, "ghost-fluid")
    u = _velocity(g, boundary)
    proj = Projection(g, boundary, prefix=f"mg_{preconditioner.replace('-', '_')}_", rtol=rtol,
                      preconditioner=preconditioner)
    return proj, proj.project(u, beta, DT), u


@pytest.mark.parametrize("dim,res,boundary,periodic", [
    (2, 64, {}, None),  # closed: null space
    (2, 64, {"y_upper": "open", "y_lower": "no-slip"}, (True, False)),
    (3, 32, {}, None),
    (3, 32, {"z_upper": "open"}, None),
])
def test_gmg_gives_the_boomeramg_pressure(dim, res, boundary, periodic):
    g = Grid((1.0,) * dim, res, periodic=periodic)
    (pa, sa, ua), (pm, sm, um) = (_solve(g, boundary, pc) for pc in ("boomeramg", "gmg"))
    assert pm.mg.nlevels >= 4
    for s in (sa, sm):  # the same stopping test: ||r|| <= rtol ||b||
        assert s["reason"] > 0 and s["residual"] <= 1e-10 * pm.b.norm()
    p = np.abs(pa.pressure.owned).max()
    assert p > 0
    np.testing.assert_allclose(pm.pressure.owned, pa.pressure.owned, rtol=0, atol=1e-8 * p)
    scale = max(c.owned.max() for c in ua.components) / g.h
    assert np.abs(pm.divergence(um)).max() < 1e-7 * scale
    assert sm["iterations"] <= 20  # measured 8-15


def test_gmg_iterations_stay_bounded_as_h_halves():
    """A multigrid property: the V-cycle's convergence factor does not depend on h (measured 13
    CG iterations at 32^2 to 256^2 with the 1000:1 bubble; BoomerAMG 13-14)."""
    its = [_solve(Grid((1.0, 1.0), n), {"y_upper": "open"}, "gmg")[1]["iterations"]
           for n in (32, 64, 128, 256)]
    print("gmg CG iterations at 32^2 .. 256^2:", its)
    assert max(its) <= its[0] + 3, its


def test_interpolation_is_trilinear_inside_and_keeps_constants_at_walls():
    g = Grid((1.0, 1.0, 1.0), 16)
    proj = Projection(g, {"z_upper": "open"}, prefix="mg_interp_", preconditioner="gmg")
    mg = proj.mg
    assert mg.nlevels == 4 and [lev.n for lev in mg.levels][-1] == (2, 2, 2)
    P = mg.P[0]  # 16^3 <- 8^3, one rank
    xc = (np.arange(8) + 0.5) * 2  # coarse centres in fine-cell units
    xf = np.arange(16) + 0.5
    Zc, Yc, Xc = np.meshgrid(xc, xc, xc, indexing="ij")
    Zf, Yf, Xf = np.meshgrid(xf, xf, xf, indexing="ij")
    lin_c, lin_f = (X + 2 * Y - 3 * Z for X, Y, Z in ((Xc, Yc, Zc), (Xf, Yf, Zf)))
    out = P.createVecLeft()
    P.mult(petsc().Vec().createWithArray(lin_c.ravel(), comm=petsc().COMM_SELF), out)
    inside = (slice(1, -1),) * 3
    np.testing.assert_allclose(out.getArray().reshape(16, 16, 16)[inside], lin_f[inside],
                               atol=1e-12)
    ones = P.createVecRight()
    ones.set(1.0)
    P.mult(ones, out)
    w = out.getArray().reshape(16, 16, 16)
    np.testing.assert_allclose(w[:-1], 1.0)  # walls: Neumann keeps constants
    np.testing.assert_allclose(w[-1], 0.5)  # open z_upper: p = 0 on the face


def test_bad_preconditioner_and_amg_reuse_with_gmg_are_usage_errors():
    g = Grid((1.0, 1.0), 16)
    with pytest.raises(UsageError, match="preconditioner"):
        Projection(g, {}, preconditioner="nonsense")
    with pytest.raises(UsageError, match="amg_reuse"):
        Projection(g, {}, preconditioner="gmg", amg_reuse=2.0)


def test_levels_stop_at_an_odd_size():
    g = Grid((1.0, 2.0), 80)  # Hysing's 1/40: 40 x 80 -> 20 x 40 -> 10 x 20 -> 5 x 10
    mg = Projection(g, {}, prefix="mg_lv_", preconditioner="gmg").mg
    assert [lev.n[:2] for lev in mg.levels] == [(40, 80), (20, 40), (10, 20), (5, 10)]


MPI_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    from test_multigrid import _ptap_error, _solve
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.flow import multigrid

    out = sys.argv[1]
    for name, dim, res, periodic, boundary in [
        # 56 and 28 cells on 3 ranks: blocks of 19 / 10 cells, so coarse cells straddle ranks
        ("closed2d", 2, 56, None, {}),
        ("open3d", 3, 28, (True, False, False), {"z_upper": "open", "y_lower": "no-slip"}),
    ]:
        g = Grid((1.0,) * dim, res, periodic=periodic)
        proj, stats, u = _solve(g, boundary, "gmg")
        multigrid.KERNEL_LEVELS = 99  # the numba product on every level, across ranks
        err = _ptap_error(_solve(g, boundary, "gmg")[0])
        multigrid.KERNEL_LEVELS = 1
        comm = g.comm
        lay = proj.pressure.layout
        parts = comm.gather((lay.owned_global, proj.pressure.owned.copy()), root=0)
        if comm.rank == 0:
            p = np.zeros(lay.global_shape[::-1])
            for sl, v in parts:
                p[sl] = v
            np.save(f"{out}_{name}.npy", p)
            print(name, stats["iterations"], proj.mg.nlevels, flush=True)
            np.save(f"{out}_{name}_ptap.npy", np.array(err))
""")


@pytest.mark.mpi
def test_one_two_and_three_ranks_agree(mpi_script, tmp_path):
    """Coarse cells straddle ranks on 3 (odd blocks); the answer is the same to solver
    tolerance on 1, 2 and 3 ranks."""
    from conftest import ROOT

    runner = mpi_script(MPI_SCRIPT, "mg_mpi.py")
    outs = {n: runner(nprocs=n, timeout=240, args=[tmp_path / f"r{n}", ROOT / "tests"])
            for n in (1, 2, 3)}
    print(outs)
    for name in ("closed2d", "open3d"):
        for n in outs:  # the numba Galerkin product across ranks: MatPtAP's to round-off
            assert np.load(tmp_path / f"r{n}_{name}_ptap.npy") < 1e-13
        p = {n: np.load(tmp_path / f"r{n}_{name}.npy") for n in outs}
        scale = np.abs(p[1]).max()
        assert scale > 0
        for n in (2, 3):
            np.testing.assert_allclose(p[n], p[1], rtol=0, atol=1e-7 * scale)


def _ptap_error(proj):
    """Largest relative Frobenius difference between the hierarchy's coarse operators and
    PETSc's P^T A P chain from the fine operator (MatPtAP)."""
    mg, B, err = proj.mg, proj.A, 0.0
    for k in range(1, mg.nlevels):
        B = B.ptap(mg.P[k - 1])
        D = mg.A[k].copy()
        D.axpy(-1.0, B)
        err = max(err, D.norm(3) / B.norm(3))
    return err


@pytest.mark.parametrize("dim,res,boundary,periodic", [
    (2, 64, {}, None),
    (2, 32, {"y_upper": "open", "y_lower": "no-slip"}, (True, False)),
    (3, 16, {"z_upper": "open"}, None),
    (3, 24, {"z_upper": "open", "y_lower": "no-slip"}, (True, False, False)),
])
@pytest.mark.parametrize("kernel_levels", [1, 99])  # the first coarse level, every level
def test_coarse_operators_are_petscs_ptap(dim, res, boundary, periodic, kernel_levels,
                                          monkeypatch):
    """The numba Galerkin product (multigrid._Galerkin) is MatPtAP's to round-off, with the
    same nonzeros (measured 2e-16 to 5e-15 relative)."""
    from hybrid_mp.flow import multigrid

    monkeypatch.setattr(multigrid, "KERNEL_LEVELS", kernel_levels)
    g = Grid((1.0,) * dim, res, periodic=periodic)
    proj = _solve(g, boundary, "gmg")[0]
    assert proj.mg.nlevels >= 3
    assert len(proj.mg.galerkin) == min(kernel_levels, proj.mg.nlevels - 1)
    assert _ptap_error(proj) < 1e-13
    B = proj.A.ptap(proj.mg.P[0])
    assert proj.mg.A[1].getInfo()["nz_used"] == B.getInfo()["nz_used"]


def test_a_large_coarsest_grid_is_solved_by_boomeramg():
    """150^2 halves once (75^2 = 5625 cells > COARSE_LU_MAX): the coarse solve is one
    BoomerAMG V-cycle instead of LU, and the pressure is still BoomerAMG's."""
    from hybrid_mp.flow.pressure import COARSE_LU_MAX

    g = Grid((1.0, 1.0), 150)
    (pa, sa, _), (pm, sm, _) = (_solve(g, {"y_upper": "open"}, pc) for pc in ("boomeramg", "gmg"))
    assert pm.mg.levels[-1].size == 75 * 75 > COARSE_LU_MAX
    assert pm.ksp.getPC().getMGCoarseSolve().getPC().getType() == "hypre"
    p = np.abs(pa.pressure.owned).max()
    np.testing.assert_allclose(pm.pressure.owned, pa.pressure.owned, rtol=0, atol=1e-8 * p)
    assert sm["iterations"] <= 20


def test_gmg_ptap_gives_the_gmg_pressure():
    """gmg-ptap: the same coarse operators by PETSc's MatPtAP, so the same iterations and
    pressure to round-off's effect on the solve."""
    g = Grid((1.0, 1.0, 1.0), 16)
    (pk, sk, _), (pp, sp, _) = (_solve(g, {"z_upper": "open"}, pc) for pc in ("gmg", "gmg-ptap"))
    assert pp.mg.galerkin == [] and pk.mg.galerkin
    assert sk["iterations"] == sp["iterations"]
    p = np.abs(pk.pressure.owned).max()
    np.testing.assert_allclose(pp.pressure.owned, pk.pressure.owned, rtol=0, atol=1e-9 * p)
