"""Particle level set: kernels, 1 vs 2 ranks, restart with markers, escaped markers, config."""

import numpy as np
import pytest
from conftest import checkpoint, escaped_in_frames, run_hybrid


# -- kernels ------------------------------------------------------------------------------
def test_counter_random_numbers_are_deterministic_and_uniform():
    from hybrid_mp.kernels.pls import uniform

    a = np.array([uniform(c, 7, s, 0) for c in range(200) for s in range(16)])
    b = np.array([uniform(c, 7, s, 0) for c in range(200) for s in range(16)])
    assert np.array_equal(a, b)
    assert 0 <= a.min() and a.max() < 1
    assert abs(a.mean() - 0.5) < 0.02 and abs(a.var() - 1 / 12) < 0.01
    assert uniform(1, 7, 0, 0) != uniform(1, 8, 0, 0) != uniform(1, 7, 0, 1)


def test_air_markers_in_the_inflow_entrance_are_those_of_the_whole_test(tmp_path):
    """`_drop_air_in_inflow` tests the entrance on the markers beside the face only
    (`InflowColumn.beside_face`): the markers it drops are those the test on every marker
    drops (the pour's markers, and points scattered around its patch)."""
    from hybrid_mp import api

    config = api.scene("pour", {"grid.resolution": 16})
    with api.Run(config, tmp_path) as r:
        ls = next(s for s in r.sim.stages if s.name == "levelset")
        g, m = r.state.grid, ls.markers
        rng = np.random.default_rng(2)
        lo, hi = np.array(g.origin), np.array(g.origin) + np.array(g.n) * g.h
        extra = rng.uniform(lo, hi, (20000, 3))
        near = extra[:10000]  # around the patch (y_upper, centre x = z = 0.2, radius 0.04)
        near[:, 0], near[:, 2] = rng.uniform(0.12, 0.28, (2, 10000))
        near[:, 1] = hi[1] - rng.uniform(0.01, 3.0, 10000) * g.h
        m.add(extra, keys=np.arange(len(extra)), key_space=len(extra),
              sign=np.where(rng.random(len(extra)) < 0.5, 1, -1).astype(np.int8),
              radius=np.full(len(extra), 0.1 * g.h))
        pos = m.positions.copy()
        whole = ls.inflow.entrance(g, (pos[:, 0], pos[:, 1], pos[:, 2])) & (m["sign"] > 0)
        count = m.count
        ls._drop_air_in_inflow(g)
        assert whole.sum() > 100 and m.count == count - whole.sum()
        np.testing.assert_array_equal(m.positions, pos[~whole])


def test_escaped_marker_correction_and_merge():
    from hybrid_mp.kernels.pls import DISTANCE, classify, correct, merge

    h = 1.0
    phi = np.full((1, 6, 6), -2.0)  # all water; local point (i, j) at ((i, j) + 0.5) h
    org = np.array([0.5, 0.5, 0.0])
    own = np.array([0, 6, 0, 6, 0, 1], dtype=np.int64)
    pos = np.array([[3.0, 3.0, 0.0], [1.0, 1.0, 0.0]])  # an air marker deep in water; a water one
    sign = np.array([1, -1], dtype=np.int8)
    radius = np.array([0.5, 0.5])
    phip, phim = phi.copy(), phi.copy()
    assert correct(phi, org, h, 2, own, pos, sign, radius, 2, phip, phim) == 1
    merge(phi, phip, phim, np.arange(phi.size))
    d = np.sqrt(0.5)  # centre of the marker's cell stencil to the marker
    assert np.allclose(phi[0, 2:4, 2:4], 0.5 - d)  # max(-2, r - d): the sphere appears
    assert (phi[0, :2] == -2).all() and (phi[0, 4:] == -2).all()
    out = np.zeros(2, dtype=np.int8)
    none = np.empty(0)
    args = (phi, org, h, pos, sign, radius, 2, 0.1, 0.5)
    assert classify(*args, 1.0, DISTANCE, out, none, False, none) == (0, 0)
    assert classify(*args, 0.0, DISTANCE, out, none, False, none) == (1, 0)
    assert list(out) == [1, 0]
    assert radius[1] == 0.5  # the water marker is 2 h inside: radius clamped to 0.5 h


def test_escaped_search_and_classify_from_kept_samples():
    """kernels.pls.escaped finds the markers the numpy test finds and keeps phi at them;
    classify from those values equals classify sampling phi itself."""
    from hybrid_mp.kernels.pls import DISTANCE, classify, escaped, sample_phi

    rng = np.random.default_rng(3)
    phi = rng.standard_normal((8, 9, 10))
    org, h, n = np.array([0.1, -0.2, 0.3]), 0.5, 4000
    pos = org + rng.random((n, 3)) * 0.5 * np.array([9.0, 8.0, 7.0])
    sign = np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8)
    radius = rng.random(n) * 0.6
    v = np.empty(n)
    sample_phi(phi, org, h, pos, n, v)
    idx, kept = np.empty(n, dtype=np.int64), np.empty(n)
    m = escaped(phi, org, h, pos, sign, radius, n, idx, kept, True)
    assert m > 100 and np.array_equal(idx[:m], np.flatnonzero(sign * v < -radius))
    assert np.array_equal(kept, v)
    results = []
    for values, sampled in ((np.empty(0), False), (kept, True)):
        out, r = np.zeros(n, dtype=np.bool_), radius.copy()
        counts = classify(phi, org, h, pos, sign, r, n, 0.05, 0.5, 0.3, DISTANCE, out, values,
                          sampled, kept)
        results.append((counts, out, r))
    (c1, o1, r1), (c2, o2, r2) = results
    assert c1 == c2 and c1[0] > 0 and np.array_equal(o1, o2) and np.array_equal(r1, r2)


# -- whole runs ---------------------------------------------------------------------------
ZALESAK = ["zalesak", "--set", "grid.resolution=50", "--t-end", "157", "--frames", "2", "--quiet"]


@pytest.mark.mpi
def test_one_and_two_ranks_agree(tmp_path):
    runs = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        run_hybrid([*ZALESAK, "--output", out], nprocs=n)
        runs[n] = checkpoint(out)
    a, b = runs[1], runs[2]
    assert a["meta"]["step"] == b["meta"]["step"]
    dphi = np.abs(a["fields"]["phi"] - b["fields"]["phi"]).max()
    ma, mb = a["particles"]["markers"], b["particles"]["markers"]
    assert len(ma["id"]) > 1000
    same = np.array_equal(ma["id"], mb["id"])
    dpos = np.abs(ma["positions"] - mb["positions"]).max() if same else np.inf
    print(f"1 vs 2 ranks after {a['meta']['step']} steps: max |dphi| = {dphi:.3e}, "
          f"{len(ma['id'])} markers, same ids: {same}, max |dx| = {dpos:.3e}")
    assert dphi <= 1e-10
    assert same and np.array_equal(ma["sign"], mb["sign"])
    assert dpos <= 1e-10 and np.abs(ma["radius"] - mb["radius"]).max() <= 1e-10
    assert a["next_ids"]["markers"] == b["next_ids"]["markers"]


@pytest.mark.mpi
def test_restart_with_markers_equals_the_uninterrupted_run(tmp_path):
    args = ["zalesak", "--set", "grid.resolution=40", "--t-end", "120", "--frames", "6",
            "--quiet", "--set", "levelset.reseed_every=5"]
    full, part = tmp_path / "full", tmp_path / "part"
    run_hybrid([*args, "--output", full])
    run_hybrid([*args, "--output", part, "--checkpoint-every", "1", "--steps", "13"], nprocs=2)
    run_hybrid(["--restart", part, "--quiet"])
    a, b = checkpoint(full), checkpoint(part)
    assert a["meta"]["step"] == b["meta"]["step"]
    assert a["next_ids"]["markers"] == b["next_ids"]["markers"]
    assert np.array_equal(a["particles"]["markers"]["id"], b["particles"]["markers"]["id"])
    dphi = np.abs(a["fields"]["phi"] - b["fields"]["phi"]).max()
    dpos = np.abs(a["particles"]["markers"]["positions"] - b["particles"]["markers"]["positions"]).max()
    print(f"restart: max |dphi| = {dphi:.3e}, max |dx| = {dpos:.3e}")
    assert dphi <= 1e-10 and dpos <= 1e-10


def test_levels_zero_is_the_uniform_grid_and_plain_method_is_unchanged(tmp_path):
    base = ["zalesak", "--set", "grid.resolution=32", "--t-end", "60", "--frames", "1", "--quiet"]
    run_hybrid([*base, "--output", tmp_path / "a"])
    run_hybrid([*base, "--set", "grid.levels=0", "--output", tmp_path / "b"])
    a, b = checkpoint(tmp_path / "a"), checkpoint(tmp_path / "b")
    assert np.array_equal(a["fields"]["phi"], b["fields"]["phi"])
    assert np.array_equal(a["particles"]["markers"]["positions"], b["particles"]["markers"]["positions"])
    # the plain method has no markers and still runs (its own whole-run tests: test_runs.py)
    run_hybrid([*base, "--set", "levelset.method=plain", "--output", tmp_path / "p"])
    proc = run_hybrid([*base, "--set", "grid.levels=8", "--output", tmp_path / "c"], check=False)
    assert proc.returncode == 2 and "grid.levels" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.mpi
def test_escaped_markers_are_handed_over_and_a_rank_without_markers_does_not_hang(tmp_path):
    # A small disk in one corner: on 2 ranks one of them holds (almost) no markers. With
    # escape_cells = 0 and the distance rule every marker on the wrong side leaves the level set.
    out = tmp_path / "e"
    run_hybrid(["zalesak", "--set", "grid.resolution=40", "--set", "initial.center=[22.0, 22.0]",
                "--set", "initial.radius=10.0", "--set", "initial.slot_length=12.0",
                "--set", "levelset.escape_cells=0.0", "--set", "levelset.escape_rule=distance",
                "--t-end", "40", "--frames", "2",
                "--quiet", "--output", out], nprocs=2)
    c = checkpoint(out)
    esc = escaped_in_frames(out)  # each frame: the markers handed over since the previous one
    import csv

    rows = list(csv.DictReader(open(out / "diagnostics.csv")))
    handed = sum(int(r["levelset.escaped_air"]) for r in rows)
    assert handed == len(esc["id"]) > 0 and len(np.unique(esc["id"])) == handed
    assert set(esc) >= {"positions", "id", "velocity", "radius", "time"}
    assert esc["velocity"].shape == (handed, 3) and (esc["radius"] > 0).all()
    assert not set(esc["id"]) & set(c["particles"]["markers"]["id"])  # taken out of the markers
    from test_output import read_xdmf

    series = read_xdmf(out / "zalesak.xdmf")
    assert len(series) == 3


CARRIED = '''
import json, sys
import numpy as np
from mpi4py import MPI
from hybrid_mp.app import driver

rule, out = sys.argv[1], sys.argv[2]
sim = driver.simulation("zalesak", out, steps=6, sets=["grid.resolution=40", "output.frames=1",
                                                       f"levelset.escape_rule={rule}"])
comm = MPI.COMM_WORLD
markers = sim.state.particles["markers"]
# one air marker 7 units (2.8 h) inside the water disk, clear of the slot
pos = np.array([[42.0, 75.0, 0.0]]) if comm.rank == 0 else np.zeros((0, 3))
ids = markers.add(pos, sign=np.ones(len(pos), dtype=np.int8), radius=np.full(len(pos), 0.25))
new = comm.bcast(int(ids[0]) if comm.rank == 0 else None, root=0)
markers.migrate()
sim.run()
esc = sim.state.handover.unclaimed()["escaped"]
rows = comm.gather([(int(i), *map(float, x), float(t))
                    for i, x, t in zip(esc.attributes.get("id", []), esc.positions,
                                       esc.attributes.get("time", []))], root=0)
kept = comm.allreduce(int(np.isin(markers.ids, [new]).sum()))
if comm.rank == 0:
    print(json.dumps({"id": new, "escaped": sorted(r for rs in rows for r in rs), "kept": kept,
                      "step": sim.state.step, "t": sim.state.time}))
'''


@pytest.mark.mpi
def test_air_carried_into_the_water_escapes_under_the_depth_rule(mpi_script, tmp_path):
    """An air marker put 2.8 h deep in the rotating Zalesak disk, moved with it by the
    prescribed rotation: rule "depth" hands it over in the first step, at the point the
    rotation took it to, the same on 1 and 2 ranks; rule "distance" keeps it in the level set
    (its correction lifts phi at it to within 0.7 h of the surface, never 1 h deep)."""
    import json

    script = mpi_script(CARRIED)
    got = {}
    for rule in ("depth", "distance"):
        for n in (1, 2):
            got[rule, n] = json.loads(script(n, args=(rule, tmp_path / f"{rule}{n}")))
    for n in (1, 2):
        d = got["depth", n]
        assert d["kept"] == 0 and [e[0] for e in d["escaped"]] == [d["id"]]
        _, x, y, _, t = d["escaped"][0]
        # the rotation about (50, 50) by omega dt from (42, 75): the marker's own path
        omega, dt = 0.010005072145190423, t
        ang = np.arctan2(25.0, -8.0) + omega * dt
        r = np.hypot(8.0, 25.0)
        # (RK2 and one step of about 1.3 units: within 0.02 of the exact arc)
        assert abs(x - (50 + r * np.cos(ang))) < 0.02 and abs(y - (50 + r * np.sin(ang))) < 0.02
        o = got["distance", n]
        assert o["kept"] == 1 and o["escaped"] == [] and o["step"] == 6
    a, b = got["depth", 1]["escaped"], got["depth", 2]["escaped"]
    assert a[0][0] == b[0][0] and np.abs(np.subtract(a[0][1:], b[0][1:])).max() <= 1e-12
