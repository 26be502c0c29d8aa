"""Pressure projection: divergence, hydrostatics, partition independence, errors, reassembly."""

import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import MPI_ENV, ROOT

from hybrid_mp.core.grid import Grid
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.flow.pressure import Projection
from hybrid_mp.interface.phase import face_coefficients
from hybrid_mp.stack import petsc

RHO_W, RHO_A = 1000.0, 1.0
DT, G = 0.01, 9.81


def _bubble_phi(grid, centre=(0.45, 0.4, 0.55), radius=0.2):
    """An air bubble (phi > 0 inside) in water."""
    phi = grid.new_field("phi")
    X = grid.coordinates(grid.cells)
    r = np.sqrt(sum((x - c) ** 2 for x, c in zip(X[: grid.dim], centre)))
    phi.data[...] = radius - r
    phi.update_ghosts()
    return phi


def _random_velocity(grid, seed=0, boundary=None):
    u = grid.new_velocity(boundary=boundary)
    rng = np.random.default_rng(seed + grid.comm.rank)
    for c in u.components:
        c.owned[...] = rng.standard_normal(c.owned.shape)
    u.update_ghosts()
    return u


def _grid(dim, res=None, periodic=None):
    return Grid((1.0,) * dim, res or (64 if dim == 2 else 24), periodic=periodic)


# (1) divergence after projection ----------------------------------------------------------------
CASES = [
    (2, {}, None),  # closed box: null space
    (2, {"y_upper": "open"}, None),
    (2, {}, (True, False)),  # periodic x, walls in y (closed)
    (2, {"y_upper": "open", "y_lower": "no-slip"}, (True, False)),
    (3, {}, None),
    (3, {"z_upper": "open"}, None),
]


@pytest.mark.parametrize("method", ["ghost-fluid", "harmonic", "heaviside", "fraction", "film"])
@pytest.mark.parametrize("dim,boundary,periodic", CASES)
def test_projection_is_divergence_free(dim, boundary, periodic, method):
    g = _grid(dim, periodic=periodic)
    phi = _bubble_phi(g)
    beta = face_coefficients(g, phi, RHO_W, RHO_A, method)
    u = _random_velocity(g, boundary=boundary)
    scale = u.max_component() / g.h
    div0 = np.abs(Projection(g, boundary).divergence(u)).max()
    assert div0 > 0.1 * scale  # a strongly divergent u*
    # 1e-10 left "fraction"'s 3D open box at 1.16e-9 (its air faces beside the water are
    # intermediate densities); the bound on the divergence below is the same for every rule
    proj = Projection(g, boundary, rtol=1e-11)
    stats = proj.project(u, beta, DT)
    assert stats["reason"] > 0 and 0 < stats["iterations"] <= 40
    div = np.abs(proj.divergence(u)).max()
    assert div == pytest.approx(stats["div_max"], rel=1e-12, abs=1e-300)
    assert div < 1e-9 * scale, (div / scale, stats)
    assert proj.closed == ("open" not in boundary.values())
    if proj.closed:  # the pressure is defined up to a constant: zero mean
        p = proj.pressure
        mean = p.sum() / np.prod(g.n)
        assert abs(mean) < 1e-10 * np.abs(p.owned).max()
    # wall faces keep zero normal velocity, open faces carry the outflow
    for d in range(dim):
        if periodic and periodic[d]:
            continue
        a = u[d].data
        ax = 2 - d
        first = -g.faces[d].ghost_start[d]
        last = first + g.n[d]
        for side, idx in (("lower", first), ("upper", last)):
            kind = boundary.get(f"{'xyz'[d]}_{side}", "free-slip")
            plane = np.take(a, idx, axis=ax)
            if kind == "open":
                assert np.abs(plane).max() > 1e-3
            else:
                assert np.abs(plane).max() == 0.0


def test_heaviside_density_gives_air_beside_water_a_share_of_its_inertia():
    """pressure.density = "heaviside": outside the band (|phi| > 1.5 h on both cells) the
    phases' own densities; an air face whose cells are both air but within the band (the film
    the pour's impact leaves) is far heavier than air, where ghost-fluid gives it air's."""
    g = _grid(2, 32)
    phi = g.new_field("phi")
    phi.data[...] = g.coordinates(g.cells)[1] - 0.5 - 0.25 * g.h  # cell centres at +-0.25 h
    phi.update_ghosts()
    smeared = face_coefficients(g, phi, RHO_W, RHO_A, "heaviside")[1]
    sharp = face_coefficients(g, phi, RHO_W, RHO_A, "ghost-fluid")[1]
    y = np.broadcast_to(g.coordinates(g.faces[1])[1], smeared.shape)  # face heights
    x = np.broadcast_to(g.coordinates(g.faces[1])[0], smeared.shape)
    inner = (x > 0) & (x < 1)
    deep_water, deep_air = inner & (y < 0.5 - 3 * g.h), inner & (y > 0.5 + 3 * g.h)
    np.testing.assert_allclose(smeared[deep_water], 1 / RHO_W, rtol=1e-12)
    np.testing.assert_allclose(smeared[deep_air], 1 / RHO_A, rtol=1e-12)
    film = inner & np.isclose(y, 0.5 + g.h)  # both cells air, at 0.25 h and 1.25 h from water
    assert film.any()
    np.testing.assert_allclose(sharp[film], 1 / RHO_A, rtol=1e-14)
    H = lambda p: 0.5 * (1 - p / 1.5 - np.sin(np.pi * p / 1.5) / np.pi)  # noqa: E731
    rho = RHO_A + (RHO_W - RHO_A) * 0.5 * (H(0.25) + H(1.25))
    np.testing.assert_allclose(1 / smeared[film], rho, rtol=1e-12)
    assert rho > 100 * RHO_A


def test_fraction_density_is_the_water_share_of_each_faces_dual_cell():
    """pressure.density = "fraction": across a plane interface the faces normal to it get
    ghost-fluid's theta, those along it the water share of their dual cell; an air film 0.2 h
    thick through a row of cell centres (both cells of its faces air: ghost-fluid gives them
    air's density) gets the film's 0.8 share of water, exactly; far from it, the phases'."""
    g = _grid(2, 32)
    phi = g.new_field("phi")
    y_cells = g.coordinates(g.cells)[1]
    phi.data[...] = y_cells - 0.5 - 0.25 * g.h  # cell centres at -0.75 h, +0.25 h, +1.25 h
    phi.update_ghosts()
    sharp = face_coefficients(g, phi, RHO_W, RHO_A, "ghost-fluid")
    frac = face_coefficients(g, phi, RHO_W, RHO_A, "fraction")
    def inner(d):  # faces inside the box (not on or beyond its walls)
        x, y = (np.broadcast_to(c, g.faces[d].array_shape) for c in g.coordinates(g.faces[d])[:2])
        return (x > 0) & (x < 1) & (y > 0) & (y < 1)

    np.testing.assert_allclose(frac[1][inner(1)], sharp[1][inner(1)], rtol=1e-12)
    y = np.broadcast_to(g.coordinates(g.faces[0])[1], frac[0].shape)
    rho = 1.0 / frac[0]
    for distance, share in ((-0.75, 1.0), (0.25, 0.25), (1.25, 0.0)):
        row = inner(0) & np.isclose(y, 0.5 + (0.25 + distance) * g.h)
        assert row.any()
        np.testing.assert_allclose(rho[row], share * RHO_W + (1 - share) * RHO_A, rtol=1e-12)
    film_y = 0.5 + 0.5 * g.h  # a row of cell centres
    phi.data[...] = 0.1 * g.h - np.abs(y_cells - film_y)
    phi.update_ghosts()
    sharp = face_coefficients(g, phi, RHO_W, RHO_A, "ghost-fluid")[0]
    frac = face_coefficients(g, phi, RHO_W, RHO_A, "fraction")[0]
    film = inner(0) & np.isclose(y, film_y)
    far = inner(0) & (np.abs(y - film_y) > 1.5 * g.h)
    assert film.any() and far.any()
    np.testing.assert_allclose(1 / sharp[film], RHO_A, rtol=1e-12)
    np.testing.assert_allclose(1 / frac[film], 0.8 * RHO_W + 0.2 * RHO_A, rtol=1e-12)
    np.testing.assert_allclose(1 / frac[far], RHO_W, rtol=1e-12)


def test_film_density_is_the_fraction_in_an_air_film_and_ghost_fluid_elsewhere():
    """pressure.density = "film": the 0.2 h air film between two water layers gets the
    fraction rule's 0.8 share; beside a single free surface every face keeps ghost-fluid's
    density (there the fraction rule gives the air a quarter of water's)."""
    g = _grid(2, 32)
    phi = g.new_field("phi")
    y_cells = g.coordinates(g.cells)[1]
    film_y = 0.5 + 0.5 * g.h
    phi.data[...] = 0.1 * g.h - np.abs(y_cells - film_y)
    phi.update_ghosts()
    y = np.broadcast_to(g.coordinates(g.faces[0])[1], g.faces[0].array_shape)
    x = np.broadcast_to(g.coordinates(g.faces[0])[0], g.faces[0].array_shape)
    film = (x > 0) & (x < 1) & np.isclose(y, film_y)
    rule = face_coefficients(g, phi, RHO_W, RHO_A, "film")
    frac = face_coefficients(g, phi, RHO_W, RHO_A, "fraction")
    np.testing.assert_allclose(1 / rule[0][film], 0.8 * RHO_W + 0.2 * RHO_A, rtol=1e-12)
    np.testing.assert_array_equal(rule[1], face_coefficients(g, phi, RHO_W, RHO_A)[1])
    phi.data[...] = y_cells - 0.5 - 0.25 * g.h  # one free surface
    phi.update_ghosts()
    for sharp, rule in zip(face_coefficients(g, phi, RHO_W, RHO_A),
                           face_coefficients(g, phi, RHO_W, RHO_A, "film")):
        np.testing.assert_array_equal(rule, sharp)
    frac = face_coefficients(g, phi, RHO_W, RHO_A, "fraction")[0]
    assert (1 / frac).max() > 200 * RHO_A  # where the fraction rule gives air a share


def test_inflow_face_keeps_its_velocity():
    g = _grid(2, 48)
    phi = _bubble_phi(g)
    beta = face_coefficients(g, phi, RHO_W, RHO_A)
    boundary = {"x_lower": "inflow", "x_upper": "open"}
    u = _random_velocity(g, seed=4, boundary=boundary)
    inflow = 0.5 * (1 + np.sin(np.pi * g.coordinates(g.faces[0])[1]))  # profile along y
    first = -g.faces[0].ghost_start[0]
    u[0].data[:, :, first] = inflow[:, :, 0]
    proj = Projection(g, boundary, rtol=1e-10)
    stats = proj.project(u, beta, DT)
    assert stats["div_max"] < 1e-9 * u.max_component() / g.h
    rows = g.faces[0].owned[1]  # owned y rows (y ghosts beyond the walls are mirrored)
    np.testing.assert_array_equal(u[0].data[:, rows, first], inflow[:, rows, 0])
    # ghosts beyond the inflow face: constant extension of the face value ("copy")
    np.testing.assert_array_equal(u[0].data[:, :, first - 1], u[0].data[:, :, first])
    # what comes in goes out through the open face
    o = g.faces[0].owned
    flux_in = u[0].data[o][:, :, 0].sum()
    flux_out = u[0].data[o][:, :, -1].sum()
    assert flux_out == pytest.approx(flux_in, rel=1e-8)


# (2) hydrostatics -----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["ghost-fluid", "harmonic", "heaviside", "fraction", "film"])
@pytest.mark.parametrize("dim,top", [(2, "free-slip"), (2, "open"), (3, "free-slip"), (3, "open")])
def test_hydrostatic_pool_stays_at_rest(dim, top, method):
    """Water below 0.6 (vertical = last axis), air above; u* = -dt g on the vertical faces."""
    g = _grid(dim, 32)
    up = dim - 1
    phi = g.new_field("phi")
    phi.data[...] = g.coordinates(g.cells)[up] - 0.6
    phi.update_ghosts()
    boundary = {f"{'xyz'[up]}_upper": top}
    u = g.new_velocity(boundary=boundary)
    u[up].owned[...] = -DT * G
    u.update_ghosts()  # walls: zero normal velocity
    proj = Projection(g, boundary, rtol=1e-10)
    stats = proj.project(u, face_coefficients(g, phi, RHO_W, RHO_A, method), DT)
    assert u.max_component() < 1e-8 * G * DT, (u.max_component() / (G * DT), stats)
    # the pressure increases downwards by rho g h per water cell
    p = proj.pressure.owned
    steps = -np.diff(p, axis=2 - up)
    lower = np.take(steps, range(0, 10), axis=2 - up)  # deep in the water (0.6 / h > 11 cells)
    np.testing.assert_allclose(lower, RHO_W * G * g.h, rtol=1e-6)


# (3) 1 rank vs 2 ranks --------------------------------------------------------------------------
MPI_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from hybrid_mp.stack import init_petsc
    init_petsc([])
    from hybrid_mp.errors import SolverError
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.flow.pressure import Projection
    from hybrid_mp.interface.phase import face_coefficients

    out = sys.argv[1]

    def gather(grid, field):
        comm = grid.comm
        parts = comm.gather((field.layout.owned_global, field.owned.copy()), root=0)
        if comm.rank:
            return None
        a = np.zeros(field.layout.global_shape[::-1])
        for sl, v in parts:
            a[sl] = v
        return a

    for name, dim, res, periodic, boundary, method, max_div in [
        ("closed2d", 2, 40, None, {}, "ghost-fluid", 0.0),
        ("open3d", 3, 20, (True, False, False), {"z_upper": "open", "z_lower": "no-slip"},
         "ghost-fluid", 0.0),
        ("fraction3d", 3, 20, None, {"z_upper": "open"}, "fraction", 0.0),
        ("maxdiv3d", 3, 20, None, {"z_upper": "open"}, "ghost-fluid", 1e-5),
    ]:
        g = Grid((1.0,) * dim, res, periodic=periodic)
        phi = g.new_field("phi")
        X = g.coordinates(g.cells)
        centre = (0.45, 0.4, 0.55)
        phi.data[...] = 0.2 - np.sqrt(sum((x - c) ** 2 for x, c in zip(X[:dim], centre)))
        phi.update_ghosts()
        u = g.new_velocity(boundary=boundary)
        for d, c in enumerate(u.components):  # an analytic u*, the same on any partition
            Xf = g.coordinates(c.layout)
            c.data[...] = np.sin(3 * Xf[0] + d) * np.cos(2 * Xf[1] - d) + (d == dim - 1) * -0.1
            if dim == 3:
                c.data[...] *= np.cos(Xf[2] + 0.5 * d)
        u.update_ghosts()
        proj = Projection(g, boundary, rtol=1e-11, max_div=max_div)
        stats = proj.project(u, face_coefficients(g, phi, 1000.0, 1.0, method), 0.01)
        p = gather(g, proj.pressure)
        vel = [gather(g, c) for c in u.components]
        if g.comm.rank == 0:
            np.save(f"{out}_{name}_p.npy", p)
            for d, v in enumerate(vel):
                np.save(f"{out}_{name}_u{d}.npy", v)
            print(name, stats["iterations"], stats["div_max"], flush=True)

    # a forced failure raises SolverError on every rank
    from hybrid_mp.stack import petsc
    petsc().Options()["mpifail_ksp_max_it"] = 1
    g = Grid((1.0, 1.0), 32)
    phi = g.new_field("phi")
    phi.data[...] = 0.2 - np.sqrt(sum((x - 0.5) ** 2 for x in g.coordinates(g.cells)[:2]))
    phi.update_ghosts()
    u = g.new_velocity()
    u[0].owned[...] = np.sin(7 * g.coordinates(g.faces[0], ghosted=False)[1])
    u.update_ghosts()
    proj = Projection(g, {}, prefix="mpifail_", rtol=1e-12)
    try:
        proj.project(u, face_coefficients(g, phi, 1000.0, 1.0), 0.01)
    except SolverError as exc:  # one file per rank (printed lines of two ranks can interleave)
        with open(f"{out}_fail{g.comm.rank}.txt", "w") as f:
            f.write(str(exc))
""")


@pytest.mark.mpi
def test_one_and_two_ranks_agree(mpi_script, tmp_path):
    runner = mpi_script(MPI_SCRIPT, "proj_mpi.py")
    out1 = runner(nprocs=1, timeout=180, args=[tmp_path / "r1"])
    out2 = runner(nprocs=2, timeout=180, args=[tmp_path / "r2"])
    for n in (1, 2):
        for rank in range(n):
            msg = (tmp_path / f"r{n}_fail{rank}.txt").read_text()
            assert "DIVERGED_ITS" in msg and "after 1 iterations" in msg, msg
    assert "closed2d" in out1 and "open3d" in out2
    # max_div: both partitions meet the bound, stopping within one iteration of each other.
    # Not at the same one: BoomerAMG's hierarchy depends on the partition, so even the rtol
    # 1e-11 solves above differ by one (measured 20 / 21, 19 / 19, 19 / 20; max_div 9 / 10);
    # within a run every rank takes the same decision (a split one would hang the solve).
    rows = [dict((ln.split()[0], ln.split()[1:]) for ln in out.splitlines()) for out in (out1, out2)]
    print("(iterations, max |div u|), 1 and 2 ranks:", rows)
    its = [int(r["maxdiv3d"][0]) for r in rows]
    assert abs(its[0] - its[1]) <= 1 and max(its) < int(rows[0]["open3d"][0])
    for r in rows:
        assert 0.01 * float(r["maxdiv3d"][1]) <= 1e-5  # dt = 0.01: dt |div u| <= max_div
    for name in ("closed2d", "open3d", "fraction3d"):
        p1, p2 = (np.load(tmp_path / f"r{n}_{name}_p.npy") for n in (1, 2))
        assert np.abs(p1).max() > 0
        np.testing.assert_allclose(p2, p1, rtol=0, atol=1e-7 * np.abs(p1).max())
        for d in range(2 if name == "closed2d" else 3):
            u1, u2 = (np.load(tmp_path / f"r{n}_{name}_u{d}.npy") for n in (1, 2))
            np.testing.assert_allclose(u2, u1, rtol=0, atol=1e-8 * max(np.abs(u1).max(), 1.0))


# (4) errors -----------------------------------------------------------------------------------
def test_bad_option_value_is_a_usage_error():
    PETSc = petsc()
    PETSc.Options()["bad_ksp_type"] = "nonsense"
    try:
        with pytest.raises(UsageError) as info:
            Projection(_grid(2, 16), {}, prefix="bad_")
    finally:
        PETSc.Options().delValue("bad_ksp_type")
    msg = str(info.value)
    assert "\n" not in msg
    assert "-bad_" in msg and "nonsense" in msg and "Unable to find requested KSP type" in msg


def test_bad_option_on_the_command_line_gives_one_line():
    code = textwrap.dedent("""
        import sys
        from hybrid_mp.stack import init_petsc
        init_petsc(sys.argv[1:])
        from hybrid_mp.errors import UsageError
        from hybrid_mp.core.grid import Grid
        from hybrid_mp.flow.pressure import Projection
        try:
            Projection(Grid((1.0, 1.0), 8), {})
        except UsageError as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)
    """)
    proc = subprocess.run(
        [sys.executable, "-c", code, "-pressure_pc_hypre_boomeramg_coarsen_type", "Nonsense"],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env=dict(__import__("os").environ, **MPI_ENV))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "-pressure_" in lines[0] and "Nonsense" in lines[0]


def test_user_options_win_over_tuned_defaults(tmp_path):
    PETSc = petsc()
    opts = PETSc.Options()
    opts["ovr_ksp_type"] = "gmres"
    opts["ovr_pc_hypre_boomeramg_coarsen_type"] = "Falgout"
    proj = Projection(_grid(2, 16), {}, prefix="ovr_")
    assert proj.ksp.getType() == "gmres"
    assert opts.getString("ovr_pc_hypre_boomeramg_coarsen_type") == "Falgout"
    assert opts.getString("ovr_pc_hypre_boomeramg_interp_type") == "ext+i"  # a tuned default
    proj.project(_random_velocity(proj.grid), face_coefficients(
        proj.grid, _bubble_phi(proj.grid), RHO_W, RHO_A), DT)
    path = tmp_path / "ksp.txt"
    viewer = PETSc.Viewer().createASCII(str(path), comm=PETSc.COMM_SELF)
    proj.ksp.view(viewer)
    viewer.destroy()
    text = path.read_text()
    assert re.search(r"Coarsen type +Falgout", text) and re.search(r"Interpolation type +ext\+i", text), text
    # the default prefix gets the tuned settings
    proj = Projection(_grid(2, 16), {}, prefix="tuned_")
    assert proj.ksp.getType() == "cg" and proj.ksp.getPC().getType() == "hypre"
    assert opts.getString("tuned_pc_hypre_boomeramg_coarsen_type") == "HMIS"


@pytest.mark.parametrize("error_if_not_converged", [False, True])
def test_non_convergence_raises_solver_error(error_if_not_converged):
    PETSc = petsc()
    prefix = f"fail{int(error_if_not_converged)}_"
    opts = PETSc.Options()
    opts[prefix + "ksp_max_it"] = 1
    if error_if_not_converged:
        opts[prefix + "ksp_error_if_not_converged"] = None
    g = _grid(2, 32)
    proj = Projection(g, {}, prefix=prefix, rtol=1e-12)
    with pytest.raises(SolverError) as info:
        proj.project(_random_velocity(g), face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A), DT)
    msg = str(info.value)
    assert "DIVERGED_ITS" in msg and "after 1 iterations" in msg and "\n" not in msg


def test_bad_boundary_is_a_usage_error():
    g = _grid(2, 8)
    with pytest.raises(UsageError, match="z_upper"):
        Projection(g, {"z_upper": "open"})
    with pytest.raises(UsageError, match="allowed"):
        Projection(g, {"x_lower": "outflow"})
    with pytest.raises(UsageError, match="periodic"):
        Projection(g, {"x_lower": "periodic"})
    with pytest.raises(UsageError, match="method"):
        face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A, "arithmetic")


# (5) values-only reassembly -------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_reassembly_keeps_the_structure(dim):
    PETSc = petsc()
    g = _grid(dim, 48 if dim == 2 else 20)
    boundary = {f"{'xyz'[dim - 1]}_upper": "open"}
    proj = Projection(g, boundary, rtol=1e-11)
    A = proj.A
    u = _random_velocity(g, seed=1, boundary=boundary)
    proj.project(u, face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A), DT)
    info1 = A.getInfo()
    # a different bubble: new values, same pattern
    beta2 = face_coefficients(g, _bubble_phi(g, centre=(0.6, 0.3, 0.4), radius=0.15),
                              RHO_W, RHO_A)
    u2 = _random_velocity(g, seed=2, boundary=boundary)
    u_fresh = _random_velocity(g, seed=2, boundary=boundary)
    stats = proj.project(u2, beta2, DT)
    info2 = A.getInfo()
    assert proj.A is A and proj.ksp.getOperators()[0].handle == A.handle
    assert info2["nz_allocated"] == info1["nz_allocated"] and info2["nz_used"] == info1["nz_used"]
    assert info2["mallocs"] == 0
    assert info2["assemblies"] > info1["assemblies"]
    assert stats["div_max"] < 1e-9 * u_fresh.max_component() / g.h
    # same answer as a fresh projection with beta2
    fresh = Projection(g, boundary, rtol=1e-11)
    fresh.project(u_fresh, beta2, DT)
    pmax = np.abs(fresh.pressure.owned).max()
    np.testing.assert_allclose(proj.pressure.owned, fresh.pressure.owned, atol=1e-7 * pmax)
    for a, b in zip(u2.components, u_fresh.components):
        np.testing.assert_allclose(a.owned, b.owned, atol=1e-8 * u_fresh.max_component())
    # a structure change is caught, not silently reallocated
    rstart = A.getOwnershipRange()[0]
    with pytest.raises(PETSc.Error):
        A.setValue(rstart, rstart + 5, 1.0)
        A.assemble()


def test_warm_start_uses_the_previous_pressure():
    g = _grid(2, 64)
    phi = _bubble_phi(g)
    beta = face_coefficients(g, phi, RHO_W, RHO_A)
    boundary = {"y_upper": "open"}
    proj = Projection(g, boundary, rtol=1e-8)
    up = g.dim - 1
    its = []
    for _ in range(2):  # the same u* twice: the second solve starts at the answer
        u = g.new_velocity(boundary=boundary)
        u[up].owned[...] = -DT * G
        u.update_ghosts()
        its.append(proj.project(u, beta, DT)["iterations"])
    assert its[1] < its[0], its


def test_face_coefficients_values():
    """Planar interface x = 0.3 + h/4 (water left): the crossing face gets the sharp values."""
    g = _grid(2, 20)
    h = g.h
    phi = g.new_field("phi")
    x0 = 0.3 + 0.25 * h  # cells 5 (centre 0.275) water, 6 (0.325) air; face 6 at x = 0.3
    phi.data[...] = g.coordinates(g.cells)[0] - x0
    phi.update_ghosts()
    i6 = 6 - g.faces[0].ghost_start[0]
    j = g.faces[0].owned[1]
    gf = face_coefficients(g, phi, RHO_W, RHO_A, "ghost-fluid")
    theta = (x0 - 0.275) / h  # water fraction of the centre-to-centre segment: 0.75
    np.testing.assert_allclose(gf[0][0, j, i6], 1 / (theta * RHO_W + (1 - theta) * RHO_A))
    np.testing.assert_allclose(gf[0][0, j, i6 - 1], 1 / RHO_W)
    np.testing.assert_allclose(gf[0][0, j, i6 + 1], 1 / RHO_A)
    np.testing.assert_allclose(gf[1][g.faces[1].owned][:, :, 5], 1 / RHO_W)  # along the interface
    hm = face_coefficients(g, phi, RHO_W, RHO_A, "harmonic")
    np.testing.assert_allclose(hm[0][0, j, i6], 0.5 * (1 / RHO_W + 1 / RHO_A))
    for b in gf + hm:
        assert np.all(np.isfinite(b)) and b.min() >= 1 / RHO_W - 1e-15 and b.max() <= 1 / RHO_A


def test_velocity_made_without_the_open_face_is_refused():
    g = _grid(2, 16)
    proj = Projection(g, {"y_upper": "open"})
    with pytest.raises(UsageError, match="y_upper"):
        proj.project(_random_velocity(g), face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A), DT)


# (adaptive reuse of the AMG hierarchy) -----------------------------------------------------------
def _projected(proj, g, phi_centre, seed=0):
    """Project a random u* with a bubble at phi_centre; returns (stats, owned velocity)."""
    beta = face_coefficients(g, _bubble_phi(g, centre=phi_centre), RHO_W, RHO_A)
    u = _random_velocity(g, seed)
    stats = proj.project(u, beta, DT)
    return stats, [c.owned.copy() for c in u.components]


def test_kept_hierarchy_gives_the_same_answer_with_fewer_setups():
    """A bubble moving a fortieth of a cell each solve (as in a time step): with amg_reuse =
    1.5 the hierarchy is kept (fewer rebuilds), no solve on it takes more than ceil(1.5 n)
    iterations, and the velocities equal the rebuild-every-solve ones to the solver
    tolerance. (Measured: 16 iterations fresh, 24 one solve later, 41 two solves later: at
    1000:1 a hierarchy goes stale within a few steps.)"""
    g = _grid(3, 24)
    fresh = Projection(g, {}, rtol=1e-10)
    kept = Projection(g, {}, rtol=1e-10, amg_reuse=1.5)
    worst = 0.0
    for k in range(6):
        centre = (0.45, 0.4 + 0.001 * k, 0.55)
        sa, ua = _projected(fresh, g, centre, seed=k)
        sb, ub = _projected(kept, g, centre, seed=k)
        if not sb["amg_rebuilt"]:
            assert sb["iterations"] <= np.ceil(1.5 * kept.fresh_its), (sb, kept.fresh_its)
        worst = max(worst, max(np.abs(a - b).max() for a, b in zip(ua, ub)))
    scale = max(np.abs(a).max() for a in ua)
    print(f"rebuilds: every solve {fresh.rebuilds}, adaptive {kept.rebuilds}; "
          f"max |u_fresh - u_kept| = {worst:.2e} (|u| {scale:.2e})")
    assert fresh.rebuilds == 6 and kept.rebuilds < 6
    assert worst <= 1e-8 * scale  # measured 9e-10 relative


def test_stale_hierarchy_is_rebuilt_and_the_solve_continued():
    """A hierarchy built for a uniform density is useless at 1000:1: the solve on it stops
    at ceil(1.2 n) iterations, the hierarchy is rebuilt and the solve continues to the same
    tolerance (the answer of a fresh solve)."""
    g = _grid(3, 24)
    kept = Projection(g, {}, rtol=1e-10, amg_reuse=1.2)
    u = _random_velocity(g, 1)
    uniform = [np.full(g.faces[d].array_shape, 1.0 / RHO_W) for d in range(3)]
    first = kept.project(u, uniform, DT)
    stats, ub = _projected(kept, g, (0.45, 0.4, 0.55), seed=2)
    fresh = Projection(g, {}, rtol=1e-10)
    ref, ua = _projected(fresh, g, (0.45, 0.4, 0.55), seed=2)
    diff = max(np.abs(a - b).max() for a, b in zip(ua, ub))
    print(f"uniform density: {first['iterations']} its; bubble on the stale hierarchy: "
          f"{stats['iterations']} its (rebuilt {stats['amg_rebuilt']}), fresh {ref['iterations']}"
          f"; max |du| = {diff:.2e}")
    assert stats["amg_rebuilt"] == 1 and kept.rebuilds == 2
    assert stats["iterations"] > np.ceil(1.2 * first["iterations"])
    assert diff <= 1e-8 * max(np.abs(a).max() for a in ua)  # measured 3e-10 relative


def test_failed_reuse_backs_off_then_tries_again():
    """After a kept hierarchy failed, the next solve builds a fresh one without trying the
    kept one (without the back-off it would keep the hierarchy the failed solve rebuilt), and
    the solve after that tries a kept hierarchy again (on the same bubble, so it serves).
    Measured: uniform 14 iterations, then 36 (stopped at 21, rebuilt), 16 (fresh), 16."""
    g = _grid(3, 24)
    kept = Projection(g, {}, rtol=1e-10, amg_reuse=1.5)
    uniform = [np.full(g.faces[d].array_shape, 1.0 / RHO_W) for d in range(3)]
    first = kept.project(_random_velocity(g, 1), uniform, DT)
    rows = [_projected(kept, g, (0.45, y, 0.55), seed=2 + k)[0]
            for k, y in enumerate((0.4, 0.401, 0.401))]
    print(f"uniform: {first['iterations']} its; then (its, rebuilt): "
          f"{[(r['iterations'], r['amg_rebuilt']) for r in rows]}")
    assert rows[0]["amg_rebuilt"] == 1 and rows[0]["iterations"] > np.ceil(1.5 * first["iterations"])
    assert rows[1]["amg_rebuilt"] == 1  # the back-off: fresh, no try
    assert rows[2]["amg_rebuilt"] == 0  # tried again, and the kept hierarchy served
    assert kept.rebuilds == 3


@pytest.mark.parametrize("value", [0.5, -1.0])
def test_bad_amg_reuse_is_a_usage_error(value):
    with pytest.raises(UsageError, match="amg_reuse"):
        Projection(_grid(2, 16), {}, amg_reuse=value)


def test_divergence_tolerance_stops_at_the_divergence_asked_for():
    """div_tol bounds RMS(dt div u) after the projection: with a negligible rtol the solve
    stops once that is met (and not much later: fewer iterations than to rtol alone)."""
    g = _grid(3, 24)
    beta = face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A)
    from mpi4py import MPI

    out = {}
    for tol in (0.0, 1e-4, 1e-7):
        proj = Projection(g, {}, rtol=1e-13, div_tol=tol)
        u = _random_velocity(g, 4)
        stats = proj.project(u, beta, DT)
        d = proj.divergence(u) * DT
        rms = np.sqrt(g.comm.allreduce(float((d * d).sum()), op=MPI.SUM) / np.prod(g.n))
        out[tol] = (stats["iterations"], rms)
    print("div_tol: (iterations, RMS(dt div u)) " + str(out))
    for tol in (1e-4, 1e-7):  # met, and stopped near it (measured 0.89 and 0.25 of tol)
        assert 0.1 * tol < out[tol][1] <= tol and out[tol][0] < out[0.0][0]
    assert out[1e-4][0] < out[1e-7][0]


def test_max_div_stops_at_the_largest_divergence_asked_for():
    """max_div bounds max |dt div u| after the projection (not an RMS: the largest cell, which
    sits at the interface): with a negligible rtol the solve stops once that is met, near it
    (a tighter bound leaves less and needs more iterations), and a second solve whose warm
    start already meets it does neither AMG set-up nor iterations."""
    g = _grid(3, 24)
    beta = face_coefficients(g, _bubble_phi(g), RHO_W, RHO_A)
    out = {}
    for tol in (0.0, 1e-4, 1e-6, 1e-8):
        proj = Projection(g, {}, rtol=1e-13, max_div=tol)
        stats = proj.project(_random_velocity(g, 4), beta, DT)
        again = proj.project(_random_velocity(g, 4), beta, DT)  # the same u*: warm start met
        out[tol] = (stats["iterations"], stats["div_max"] * DT, again)
    print("max_div: (iterations, max dt|div u|) "
          + str({k: v[:2] for k, v in out.items()}))
    for tol in (1e-4, 1e-6, 1e-8):  # met, near it (measured 0.70, 0.31, 0.35 of tol)
        its, left, again = out[tol]
        assert 0.05 * tol < left <= tol and its < out[0.0][0]
        assert again["iterations"] == 0 and again["setup_s"] == 0 and not again["amg_rebuilt"]
        assert again["div_max"] * DT <= tol
    assert out[1e-4][0] < out[1e-6][0] < out[1e-8][0]
    assert out[1e-4][1] > out[1e-6][1] > out[1e-8][1]


@pytest.mark.parametrize("value", [-1e-4, float("nan")])
def test_bad_max_div_is_a_usage_error(value):
    with pytest.raises(UsageError, match="max_div"):
        Projection(_grid(2, 16), {}, max_div=value)
