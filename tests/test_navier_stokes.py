"""The two-phase Navier-Stokes stage: balance at rest, surface tension, ranks, solver errors."""

import csv

import numpy as np
import pytest
from conftest import checkpoint, one_line_error, run_hybrid, simulate


def run_steps(tmp_path, scene, sets, steps):
    """Build and run `scene` in-process for `steps` steps; return the Simulation."""
    return simulate(scene, tmp_path, sets=sets, steps=steps)


def test_hydrostatic_pool_stays_at_rest(tmp_path):
    sim = run_steps(tmp_path, "dam-break", ["initial.shape=pool", "initial.depth=0.1",
                                            "grid.resolution=100"], 30)  # h = 0.01
    umax = sim.state.velocity.max_component()
    g_t = 9.81 * sim.state.time  # the speed gravity alone would give in that time
    print(f"hydrostatic pool: max |u| = {umax:.2e} after t = {sim.state.time:.3f} (g t = {g_t:.2f})")
    assert umax < 1e-8 * g_t


def test_static_droplet_laplace_jump_and_spurious_currents(tmp_path):
    sigma, mu, radius = 1.0, 1.0, 0.25
    sim = run_steps(tmp_path, "rising-bubble", [
        "initial.shape=sphere", f"initial.radius={radius}", "initial.center=[0.5, 1.0]",
        "fluid.gravity=[0, 0]", "grid.resolution=64", "fluid.rho_air=1.0",
        "fluid.mu_air=0.1", f"fluid.sigma={sigma}", f"fluid.mu_water={mu}",
        "viscosity.scheme=explicit", "viscosity.density=heaviside"], 100)
    g = sim.state.grid
    X, Y, _ = g.coordinates(g.cells, ghosted=False)
    r = np.broadcast_to(np.sqrt((X - 0.5) ** 2 + (Y - 1.0) ** 2), g.cells.own_shape[::-1])
    p = sim.state.fields["pressure"].owned
    jump = p[r < 0.1].mean() - p[r > 0.4].mean()
    umax = sim.state.velocity.max_component()
    print(f"static droplet: pressure jump {jump:.4f} (Laplace sigma/R = {sigma / radius:.4f}), "
          f"spurious max |u| = {umax:.2e} = {umax * mu / sigma:.1e} sigma/mu")
    assert abs(jump - sigma / radius) < 0.05 * sigma / radius
    # CSF with a level-set curvature: capillary numbers of 1e-3 to 1e-2 are typical
    assert umax < 1e-2 * sigma / mu


def test_ghost_fluid_surface_tension_meets_laplace_and_its_spurious_currents_fall_with_h(tmp_path):
    """Static droplet (validation `droplet`): the ghost-fluid jump gives Laplace's pressure
    within 1% at h = 1/32 and 1/64, closer at 1/64; its spurious currents are far below the
    continuum force's and fall with h (they did not while the set-up's reinitialisation moved
    the initial distance's interface cells: 1.56e-4 at 1/32, 1.53e-4 at 1/64), and the
    set-up keeps the initial signed distance at the interface cells."""
    from hybrid_mp.app.driver import simulation
    from hybrid_mp.app.registry import initial_phi
    from hybrid_mp.validation import DROPLET, droplet_figures

    sim = simulation("rising-bubble", tmp_path / "setup", sets=DROPLET + ["grid.resolution=64"])
    g = sim.state.grid
    phi = sim.state.fields["phi"].owned
    X, Y, Z = g.coordinates(g.cells, ghosted=False)
    exact = np.broadcast_to(initial_phi(sim.state.config, X, Y, Z), phi.shape)
    near = np.abs(exact) < 0.5 * g.h
    assert near.sum() > 50 and np.abs(phi - exact)[near].max() < 1e-14

    figures = {}
    for method, scheme in (("ghost-fluid", "implicit"), ("csf", "explicit")):
        for res in (32, 64) if method == "ghost-fluid" else (32,):
            sim = run_steps(tmp_path / f"{method}{res}", "rising-bubble", DROPLET + [
                f"grid.resolution={res}", f"surface_tension.method={method}",
                f"viscosity.scheme={scheme}"], None)
            figures[method, res] = droplet_figures(sim)
            print(f"{method} h = 1/{res}: jump {figures[method, res][0]:.4f} (Laplace 4), "
                  f"max |u| {figures[method, res][1]:.2e}")
    (j32, u32), (j64, u64) = figures["ghost-fluid", 32], figures["ghost-fluid", 64]
    assert abs(j32 - 4.0) < 0.01 * 4.0 and abs(j64 - 4.0) < abs(j32 - 4.0)
    assert u32 < 0.2 * figures["csf", 32][1]
    assert u64 < 0.5 * u32  # measured 0.25x (3.43e-5 against 1.40e-4)


def final_state(outdir):
    """phi, pressure and the velocity components of the newest checkpoint of a run."""
    fields = checkpoint(outdir)["fields"]
    return {k: v for k, v in fields.items() if k in ("phi", "pressure") or k.startswith("velocity")}


@pytest.mark.mpi
def test_one_and_two_ranks_agree_to_solver_tolerance(tmp_path):
    args = ["rising-bubble", "--set", "grid.resolution=48", "--steps", "15", "--quiet",
            "--set", "pressure.rtol=1e-10"]
    runs = {}
    for n in (1, 2):
        run_hybrid([*args, "--output", tmp_path / f"n{n}"], nprocs=n, timeout=300)
        runs[n] = final_state(tmp_path / f"n{n}")
    scale = max(np.abs(v).max() for k, v in runs[1].items() if k.startswith("velocity"))
    for key in runs[1]:
        diff = np.abs(runs[1][key] - runs[2][key]).max()
        ref = np.abs(runs[1][key]).max()
        print(f"{key}: max |1 rank - 2 ranks| = {diff:.2e} (field max {ref:.2e})")
        tol = 1e-7 * (scale if key.startswith("velocity") else ref)
        assert diff <= tol, key
    # the bubble probe's sums (smeared and sharp) over both ranks' blocks
    last = {n: list(csv.DictReader(open(tmp_path / f"n{n}" / "diagnostics.csv")))[-1]
            for n in (1, 2)}
    for key in ("bubble.volume", "bubble.volume_sharp", "bubble.rise_velocity_sharp",
                "bubble.centroid_y_sharp"):
        a, b = float(last[1][key]), float(last[2][key])
        print(f"{key}: 1 rank {a:.10g}, 2 ranks {b:.10g}")
        assert abs(a - b) <= 1e-7 * abs(a), key


@pytest.mark.mpi
def test_momentum_transport_agrees_on_one_and_two_ranks_and_restarts_exactly(tmp_path):
    """flow.transport = "momentum" at 1000:1 (Hysing case 2's fluids): the weighted faces
    are there (flow.momentum_faces > 0), 1 and 2 ranks agree to the solver tolerance, and a
    run interrupted after 9 steps and restarted (the face density is rebuilt from the
    restored phi) ends bit for bit where the uninterrupted one does."""
    args = ["rising-bubble", "--set", "grid.resolution=32", "--set", "fluid.rho_air=1.0",
            "--set", "fluid.mu_air=0.1", "--set", "fluid.sigma=1.96",
            "--set", "flow.transport=momentum", "--set", "pressure.rtol=1e-10",
            "--t-end", "0.4", "--frames", "4", "--quiet"]
    for n in (1, 2):
        run_hybrid([*args, "--output", tmp_path / f"n{n}"], nprocs=n, timeout=300)
    run_hybrid([*args, "--output", tmp_path / "part", "--checkpoint-every", "1", "--steps", "9"],
               nprocs=2, timeout=300)
    run_hybrid(["--restart", tmp_path / "part", "--quiet"], nprocs=2, timeout=300)
    rows = list(csv.DictReader(open(tmp_path / "n2" / "diagnostics.csv")))
    faces = [int(float(r["flow.momentum_faces"])) for r in rows[1:]]
    assert min(faces) > 0, faces
    one, two, restarted = (final_state(tmp_path / k) for k in ("n1", "n2", "part"))
    scale = max(np.abs(v).max() for k, v in one.items() if k.startswith("velocity"))
    for key in one:
        ref = np.abs(one[key]).max()
        ranks, restart = np.abs(one[key] - two[key]).max(), np.abs(two[key] - restarted[key]).max()
        print(f"{key}: max |1 - 2 ranks| = {ranks:.2e}, |uninterrupted - restarted| = "
              f"{restart:.2e} (field max {ref:.2e})")
        assert ranks <= 1e-7 * (scale if key.startswith("velocity") else ref), key
        assert restart <= 1e-13 * ref, key


def test_divergence_after_projection_is_at_solver_precision(tmp_path):
    sim = run_steps(tmp_path, "rising-bubble", ["grid.resolution=48", "pressure.rtol=1e-12",
                                                "boundary.y_upper=open"], 10)
    stage = sim.stages[-1]
    div = np.abs(stage.projection.divergence(sim.state.velocity)).max()
    scale = sim.state.velocity.max_component() / sim.state.grid.h
    print(f"max |div u| = {div:.2e}, relative to max|u|/h: {div / scale:.2e}")
    assert div < 1e-9 * scale


def test_bad_petsc_option_is_one_line():
    err = one_line_error(run_hybrid(["rising-bubble", "--set", "grid.resolution=16", "--steps",
                                     "1", "--quiet", "--output", "/tmp/hybrid_mp_unused",
                                     "--overwrite", "-pressure_ksp_type", "nonsense"],
                                    check=False))
    assert "nonsense" in err and "pressure_" in err


def test_diverging_solver_stops_with_the_reason_and_keeps_the_checkpoint(tmp_path):
    out = tmp_path / "run"
    run_hybrid(["rising-bubble", "--set", "grid.resolution=16", "--steps", "3", "--quiet",
                "--output", out])
    before = sorted(p.name for p in (out / "checkpoints").iterdir())
    proc = run_hybrid(["--restart", out, "--steps", "3", "--quiet",
                       "-pressure_ksp_max_it", "1", "-pressure_ksp_rtol", "1e-14"], check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    line = proc.stderr.strip()
    assert len(line.splitlines()) == 1 and "DIVERGED_ITS" in line, line
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == before


def test_inflow_fills_the_box_through_the_patch(tmp_path):
    sim = run_steps(tmp_path, "wall-pour", ["grid.resolution=16"], 20)
    water = sim.stages[0].figures()["volume"]
    # water that entered: speed * patch area * time, give or take the patch's cell coverage
    inflow = sim.state.config["inflow"]
    expected = inflow["speed"] * np.pi * inflow["radius"] ** 2 * sim.state.time
    print(f"wall pour: water volume {water:.3e} after t = {sim.state.time:.3f}; "
          f"inflow rate x time = {expected:.3e}")
    assert 0.3 * expected < water < 3 * expected


def test_inflow_column_holds_the_water_beyond_the_patch_and_makes_none_inside(tmp_path):
    """levelset.InflowColumn: the ghosts beyond the patch hold the column's distance (to its
    end at the face while no water is inside, to its side once a jet fills the row inside);
    inside, phi is only lowered, and no cell changes phase."""
    from hybrid_mp.app import driver

    sim = driver.simulation("pour", tmp_path, sets=["grid.resolution=16", "bubbles.enabled=false", "conversion.enabled=false"])
    level_set, g = sim.stages[0], sim.state.grid
    phi, column = level_set.interface.phi, level_set.inflow
    inflow = sim.state.config["inflow"]
    R, h = inflow["radius"], g.h
    before = phi.owned.copy()
    assert column.apply(0.0)
    assert (phi.owned <= before).all() and ((phi.owned <= 0) == (before <= 0)).all()
    X, Y, Z = np.broadcast_arrays(*g.coordinates(g.cells))
    r = np.hypot(X - inflow["center"][0], Z - inflow["center"][2])
    s = Y - g.n[1] * h  # beyond the top face: s > 0
    ghost = (s > 0) & (r <= R + column.REACH * h)
    if ghost.any():  # the rank holding the top face
        np.testing.assert_allclose(phi.data[ghost], np.where(r <= R, -np.minimum(R - r, s),
                                                             r - R)[ghost], atol=1e-15)
        # a jet through the face: the ghosts continue its side
        top = np.zeros(phi.data.shape, dtype=bool)
        top[phi.layout.owned] = True
        top &= (s > -h) & (s < 0) & (r <= R)
        phi.data[top] = -(R - r[top])
        column.set_ghosts(0.0)
        jet = ghost & (r <= R)
        np.testing.assert_allclose(phi.data[jet], -(R - r[jet]), atol=1e-15)
    assert not column.set_ghosts(2 * inflow["t_stop"])  # stopped: mirrors again
    assert phi.fixed_ghosts is None


@pytest.mark.parametrize("density", ["ghost-fluid", "fraction"])
def test_inflow_takes_in_no_more_than_the_patch_lets_in(tmp_path, density):
    """The water the level set gains while the pour's jet falls (to t = 0.2, before it lands)
    against what the patch's faces let in (speed x their area x time): water enters only
    across the patch (levelset.InflowColumn). The refilled 2 h deep cylinder it replaced
    turned what the jet's sides drew in into water: 1.6x the patch's water with
    pressure.density = "fraction" (docs/validation.md, "The inflow across the patch"). The
    test measured 0.893 (ghost-fluid) and 0.956 (fraction) at d05609e (the level set loses water at the jet's entrance, where the air leaving the open
    top beside the patch shears the jet's edge); so the bounds: none made, at most 20% lost."""
    from hybrid_mp.app import driver

    sim = driver.simulation("pour", tmp_path, sets=["grid.resolution=32", "bubbles.enabled=false",
                                                    "conversion.enabled=false",
                                                    f"pressure.density={density}"])
    level_set = sim.stages[0]
    flow = next(s for s in sim.stages if s.name == "flow")
    g = sim.state.grid
    sim.start()
    sim.advance(3)  # past the first steps (the patch's faces start at rest)
    v0, t0 = level_set.figures()["volume"], sim.state.time
    while sim.state.time < 0.2:
        sim.advance(1)
    v1, t1 = level_set.figures()["volume"], sim.state.time
    sim.finish(True)
    inflow = sim.state.config["inflow"]
    faces = g.comm.allreduce(int(flow.projection.inflow[inflow["face"]].sum()))
    expected = inflow["speed"] * faces * g.h ** 2 * (t1 - t0)
    ratio = (v1 - v0) / expected
    print(f"{density}: water gained {v1 - v0:.4e} m^3 over t = {t0:.4f} .. {t1:.4f}, the patch's "
          f"{faces} faces let in {expected:.4e}: ratio {ratio:.4f}")
    assert 0.8 < ratio < 1.02
