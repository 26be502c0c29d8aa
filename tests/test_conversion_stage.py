"""The conversion stage (conversion/stage.py) in real runs: a cluster that straddles the rank
boundaries converts once, the same on 1, 2 and 3 ranks, keeping its air within 1% and the
momentum exactly; a pocket turned into bubbles and back keeps its air within 2%; the hold of a
pocket on one rank is the same on every rank (the 2-rank hang of session 8); with the
conversion off the bubble stage never writes phi; bad keys; a restart across a conversion."""

import json
import sys

import numpy as np
import pytest

from conftest import ROOT, checkpoint, one_line_error, run, run_hybrid

# The pour box at 16^3 (h = 25 mm) without its jet: a pool 0.25 deep; 40 bubbles (r 10-16 mm,
# 0.4-0.64 cells) are born in the first step in a box of 2.4 cells around the domain's centre
# line x = z = 0.2 (where 2 and 3 ranks split the box), 5 cells below the surface (their
# supports, 3 r, stop 2 cells short of the surface's smeared band, where the stage refuses to
# write): one cluster of equivalent diameter ~3.5 cells, above conversion.to_levelset = 3.
CLUSTER = ["inflow.face=none", "grid.resolution=16", "initial.depth=0.25", "conversion.enabled=true",
           "bubbles.source=box", "bubbles.source_lower=[0.17, 0.06, 0.17]",
           "bubbles.source_upper=[0.23, 0.12, 0.23]", "bubbles.source_rate=1e7",
           "bubbles.source_t_stop=4e-6", "bubbles.source_radius=[0.010, 0.016]",
           "bubbles.source_seed=3"]


# CLUSTER's pool with its bubbles loose: 200 bubbles of 7.5 mm (0.3 cells) in a box of 4 cells
# (x, z 0.15-0.25, y 0.03-0.13), about 2 a cell, their supports (0.9 cells) just touching
LOOSE = [c for c in CLUSTER if not c.startswith(("bubbles.source_lower", "bubbles.source_upper",
                                                 "bubbles.source_rate", "bubbles.source_radius"))]
LOOSE += ["bubbles.source_lower=[0.15, 0.03, 0.15]", "bubbles.source_upper=[0.25, 0.13, 0.25]",
          "bubbles.source_rate=5e7", "bubbles.source_radius=[0.0075, 0.0075]"]


def one_step(changes, out):
    """Collective: build pour with `changes`, take one step by hand around the conversion stage;
    return {before, after: the global bubble sets and smeared air; grid momentum change, ...}."""
    from hybrid_mp import api
    from hybrid_mp.conversion.transfer import air_volume, bubble_air

    config = api.scene("pour", _parsed(changes))
    run_ = api.Run(config, out)
    sim, state = run_.sim, run_.state
    comm = state.grid.comm
    rho_a = config["fluid"]["rho_air"]
    iface = state.interface
    dt = sim._next_dt()
    rec = {}

    def bubbles():
        b = run_.particles("bubbles")
        return b if b is not None else {"id": np.zeros(0, np.int64), "radius": np.zeros(0),
                                        "velocity": np.zeros((0, 3))}

    def smeared_air():
        return comm.allreduce(air_volume(iface.phi_leaf.owned, iface.leaf.h, state.grid.dim))

    for stage in sim.stages:
        if stage.name == "conversion":
            rec["before"] = bubbles()
            rec["air_before"] = smeared_air()
            u_old = [c.owned.copy() for c in state.velocity.components]
        stage.step(state, dt)
        if stage.name == "conversion":
            rec["after"] = bubbles()
            rec["air_after"] = smeared_air()
            beta = iface.face_coefficients(config["fluid"]["rho_water"], rho_a,
                                           config["pressure"]["density"])
            grid_p = np.zeros(3)
            for d, c in enumerate(state.velocity.components):
                rho = 1.0 / beta[d][c.layout.owned]
                grid_p[d] = comm.allreduce(float((rho * (c.owned - u_old[d])).sum())
                                           * state.grid.cell_volume)
            rec["grid_momentum_change"] = grid_p
            rec["figures"] = stage.figures()
    dim = state.grid.dim

    def momentum(b):
        return rho_a * (bubble_air(b["radius"], dim)[:, None] * b["velocity"]).sum(axis=0)

    rec["bubble_momentum_change"] = momentum(rec["after"]) - momentum(rec["before"])
    phi = run_.field("phi")
    run_.close()
    return rec, phi


def _parsed(changes):
    from hybrid_mp.app.config import parse_assignment

    out = {"conversion.enabled": True}  # (pour ships with it on; the tests ask for it)
    for c in changes:
        sec, name, value = parse_assignment(c)
        out[f"{sec}.{name}"] = value
    return out


class _Pool:
    """Collective: pour at 16^3 without its jet (a pool 0.25 deep, the conversion on, plus
    `changes`) built by hand, to write pockets into and step its conversion stage alone."""

    def __init__(self, out, changes=()):
        from hybrid_mp import api

        config = api.scene("pour", _parsed(["inflow.face=none", "grid.resolution=16",
                                            "initial.depth=0.25", *changes]))
        self.run = api.Run(config, out)
        self.state = self.run.state
        self.comm, self.iface = self.state.grid.comm, self.state.interface
        self.conv = next(s for s in self.run.sim.stages if s.name == "conversion")
        self.phi, self.leaf = self.iface.phi_leaf, self.iface.leaf

    def air(self):
        """The level set's smeared air (all ranks)."""
        from hybrid_mp.conversion.transfer import air_volume

        return self.comm.allreduce(air_volume(self.phi.owned, self.leaf.h, self.leaf.dim))

    def write(self, new):
        """phi_leaf's owned cells = new (those that change, through Interface.set_phi)."""
        changed = new != self.phi.owned
        cells = np.argwhere(changed)[:, ::-1] + np.array(self.leaf.cells.own_start)
        self.iface.set_phi(cells, new[changed])

    def add_pocket(self, centre, radius):
        """A spherical pocket of `radius` leaf cells around `centre` (x, y, z) in the water."""
        X, Y, Z = self.leaf.coordinates(self.leaf.cells, ghosted=False)
        d = np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (Z - centre[2]) ** 2)
        self.write(np.maximum(self.phi.owned, radius * self.leaf.h - d))


def pocket_round_trip(out):
    """Collective: a pocket of radius 1.2 cells written into the pool (deep enough that its
    smeared band does not touch the surface's: open air would win there), turned into bubbles by
    the stage (to_bubbles = 2.9 cells), then back into the level set (to_levelset = 1); the
    level set's smeared air at each stage and the bubbles' air."""
    from hybrid_mp.conversion.transfer import bubble_air

    pool = _Pool(out, ["conversion.to_bubbles=2.9"])
    state, comm, conv, air = pool.state, pool.comm, pool.conv, pool.air

    def bubble_total():
        bs = state.particles["bubbles"]
        mine = float(bubble_air(bs["radius"], pool.leaf.dim).sum())
        return comm.allreduce(mine), bs.global_count()

    rec = {"air0": air()}
    pool.add_pocket((0.2, 0.1, 0.21), 1.2)  # 6 cells deep
    rec["air1"] = air()
    conv.step(state, 1e-4)  # level set -> bubbles
    rec["air2"], rec["bubble_air2"] = air(), bubble_total()[0]
    rec["bubbles2"] = bubble_total()[1]
    rec["fig2"] = conv.figures()
    conv.to_levelset, conv.to_bubbles = 1.0, 0.0
    conv.step(state, 1e-4)  # and back
    rec["air3"], rec["bubbles3"] = air(), bubble_total()[1]
    rec["fig3"] = conv.figures()
    pool.run.close()
    return rec


def held_pocket(out):
    """Collective: the hold of one pocket that lies inside one rank's block: a pocket of radius
    1.2 cells (2.4 cells across, above to_bubbles = 2: it stays a pocket) written into the pool
    at x = z = 0.06, in the first rank's block on 2 and 3 ranks, searched (the hold's target),
    eroded by 0.1 h on its cells, searched again with conversion.hold. Every rank's figures
    after each search, the air the erosion took, the pocket cells each rank owns."""
    pool = _Pool(out, ["conversion.hold=true"])
    state, comm, conv, phi = pool.state, pool.comm, pool.conv, pool.phi
    pool.add_pocket((0.06, 0.1, 0.06), 1.2)  # 6 cells deep
    conv.step(state, 1e-4)  # the first search: what the hold keeps
    rec = {"first": comm.allgather(conv.figures())}
    inside = conv._pockets().labels >= 0  # the pocket's cells, its smeared band included
    rec["cells"] = comm.allgather(int(inside.sum()))
    before = pool.air()
    pool.write(np.where(inside, phi.owned - 0.1 * pool.leaf.h, phi.owned))
    rec["eroded"] = before - pool.air()
    conv.step(state, 1e-4)  # the hold puts it back
    rec["second"] = comm.allgather(conv.figures())
    pool.run.close()
    return rec


def main(case, out):
    """`python tests/test_conversion_stage.py CASE OUT` (under mpirun): cluster, pocket or
    held."""
    from mpi4py import MPI

    if case == "held":
        rec = held_pocket(out)
        if MPI.COMM_WORLD.rank == 0:
            json.dump(rec, open(f"{out}/result.json", "w"))
        return
    if case == "pocket":
        rec = pocket_round_trip(out)
        if MPI.COMM_WORLD.rank == 0:
            json.dump(rec, open(f"{out}/result.json", "w"))
        return
    rec, phi = one_step(CLUSTER, out)
    if MPI.COMM_WORLD.rank == 0:
        b, a = rec["before"], rec["after"]
        from hybrid_mp.conversion.transfer import bubble_air

        np.save(f"{out}/phi.npy", phi)
        json.dump({"before": len(b["id"]), "after": len(a["id"]),
                   "bubble_air": float(bubble_air(b["radius"], 3).sum()),
                   "air_change": rec["air_after"] - rec["air_before"],
                   "grid_p": rec["grid_momentum_change"].tolist(),
                   "bubble_p": rec["bubble_momentum_change"].tolist(),
                   "figures": rec["figures"]}, open(f"{out}/result.json", "w"))


def results(case, nprocs, tmp_path, timeout=900):
    out = tmp_path / f"{case}{nprocs}"
    out.mkdir()
    run([__file__, case, out], nprocs=nprocs, timeout=timeout)
    rec = json.load(open(out / "result.json"))
    return (rec, np.load(out / "phi.npy")) if case == "cluster" else rec


@pytest.fixture(scope="module")
def cluster_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cluster")
    return {n: results("cluster", n, tmp) for n in (1, 2, 3)}


@pytest.mark.mpi
def test_cluster_converts_once_the_same_on_1_2_3_ranks(cluster_runs):
    r1, phi1 = cluster_runs[1]
    print({k: v for k, v in r1.items() if k != "figures"}, r1["figures"])
    assert r1["before"] == 40 and r1["after"] == 0  # every bubble went into the level set
    assert r1["figures"]["to_levelset"] == 1 and r1["figures"]["to_levelset_total"] == 1
    for n in (2, 3):
        rn, phin = cluster_runs[n]
        assert rn["figures"]["to_levelset"] == 1 and rn["after"] == 0, n
        diff = float(np.abs(phin - phi1).max())
        print(f"1 vs {n} ranks: max |phi diff| {diff:.2e}")
        assert diff < 1e-10


@pytest.mark.mpi
def test_cluster_air_kept_within_1_percent_and_momentum_exactly(cluster_runs):
    for n, (r, _) in cluster_runs.items():
        ratio = r["air_change"] / r["bubble_air"]
        print(f"{n} ranks: level-set air gained / bubble air {ratio:.5f}, air_error "
              f"{r['figures']['air_error']:.3e}")
        assert abs(ratio - 1.0) < 0.01
        gp, bp = np.array(r["grid_p"]), np.array(r["bubble_p"])
        print(f"  momentum: grid {gp}, bubbles {bp}")
        assert np.linalg.norm(bp) > 0  # the bubbles moved: there was momentum to pass on
        np.testing.assert_allclose(gp + bp, 0.0, atol=1e-12 * np.linalg.norm(bp) + 1e-300)


@pytest.mark.mpi
def test_pocket_to_bubbles_and_back_within_2_percent(tmp_path):
    r = results("pocket", 2, tmp_path)
    pocket = r["air1"] - r["air0"]
    print(r)
    assert r["fig2"]["to_bubbles"] == 1 and r["bubbles2"] >= 2  # one pocket, several bubbles
    assert abs(r["air2"] - r["air0"]) < 1e-9 * r["air0"]  # its cells became water ...
    assert abs(r["bubble_air2"] / pocket - 1.0) < 1e-9  # ... and its air is in the bubbles
    # the budget: what the bubbles took beyond the pocket's labelled cells (their smeared band
    # one face step further out) is band air, not a change the level set made to the pockets:
    # the search after the round trip finds the pockets' air where the budget left it
    f2, f3 = r["fig2"], r["fig3"]
    print({k: (f2[k], f3[k]) for k in ("to_bubbles_air", "band_air", "levelset_air", "pocket_air")})
    assert f2["band_air"] > 0
    assert abs(f3["levelset_air"]) < 1e-9 * pocket  # was +band_air before band_air was counted
    came = f3["created_air_total"] + f3["formed_air_total"] + f3["band_air_total"] \
        + f3["levelset_air_total"]
    assert abs(f3["entrained_air"] - came) < 1e-12 * pocket
    assert r["fig3"]["to_levelset"] == 1 and r["bubbles3"] == 0
    back = (r["air3"] - r["air0"]) / pocket
    print(f"pocket {pocket:.4e} -> bubbles -> level set: {back:.5f} of its air")
    assert abs(back - 1.0) < 0.02


@pytest.mark.mpi
def test_the_hold_of_a_pocket_on_one_rank_is_the_same_on_every_rank(tmp_path):
    """The hold (conversion.hold) of a pocket whose cells all lie on one rank: on 2 and 3 ranks
    (3 oversubscribed) every rank's figures are the same and those of 1 rank. The ranks that
    own none of the pocket's cells summed their (no) cells with np.bincount, which gives int64
    zeros for an empty input, into an Allreduce whose other rank passed float64: the sums came
    back as garbage there (held_air -1.7e10 m^3 on rank 1 of make demo's pour at step 182), the
    ranks' pocket tables parted and the run hung (session 8). Each run has a timeout."""
    runs = {n: results("held", n, tmp_path, timeout=300) for n in (1, 2, 3)}
    one, eroded = runs[1]["second"][0], runs[1]["eroded"]
    print({n: (r["cells"], r["eroded"], r["second"][0]["held_air"]) for n, r in runs.items()})
    assert one["pockets"] == 1 and one["to_bubbles"] == 0
    assert abs(one["held_air"] / eroded - 1.0) < 1e-6  # the hold put back what was eroded
    for n in (2, 3):
        r = runs[n]
        assert 0 in r["cells"] and sum(r["cells"]) == runs[1]["cells"][0]  # a rank without any
        for search in ("first", "second"):
            assert all(f == r[search][0] for f in r[search])  # every rank, the same figures
        for key in ("held_air", "pocket_air", "levelset_air", "pockets", "to_bubbles"):
            assert abs(r["second"][0][key] - one[key]) <= 1e-9 * one["pocket_air"], key


def test_a_written_cluster_is_what_the_reinitialisation_keeps(tmp_path):
    """The CLUSTER written with eq. 14 (step 1) is redistanced before its iso-value is chosen
    (conversion/stage.py `_redistance`): the level-set stage's reinitialisation, run on it
    again, moves no value and leaves the pocket's air as written. Eq. 14's own field, far
    steeper than a distance on the water side, was moved by up to 7.5 h and its pocket held
    +74% of the air after that reinitialisation (bench/conversion_reinit_only.py)."""
    from hybrid_mp import api
    from hybrid_mp.interface.pockets import find_pockets

    config = api.scene("pour", _parsed(CLUSTER))
    with api.Run(config, tmp_path) as r:
        conv = next(s for s in r.sim.stages if s.name == "conversion")
        ls = next(s for s in r.sim.stages if s.name == "levelset")
        r.advance(1)
        fig = conv.figures()
        assert fig["to_levelset"] == 1
        phi = r.state.interface.phi_leaf
        h = phi.grid.h
        written = find_pockets(phi, conv.open_faces).table["volume"].sum()
        before = phi.owned.copy()
        r.state.interface.update_mask()  # as the level-set stage's step begins
        ls.reinit_phi(phi)
        after = find_pockets(phi, conv.open_faces).table["volume"].sum()
        moved = float(np.abs(phi.owned - before).max()) / h
    print(f"bubble air {fig['to_levelset_air']:.5e}, pocket after the write {written:.5e}, "
          f"after a reinitialisation {after:.5e}; largest change {moved:.2e} h")
    assert abs(written / fig["to_levelset_air"] - 1.0) < 0.01
    assert abs(after / written - 1.0) < 1e-3
    assert moved < 1e-3


@pytest.mark.parametrize("hold", [True, False])
def test_a_written_cluster_keeps_its_air_over_the_next_steps(tmp_path, hold):
    """The CLUSTER written in step 1 holds its bubbles' air within 2% after each of the next 2
    steps with conversion.hold (each search shifts a pocket's phi until it holds its air of the
    last search again); without it the level set's advection and reinitialisation take about
    5% of this 3.2-cell pocket a step (0.941 after step 2 at bb88771)."""
    from hybrid_mp import api
    from hybrid_mp.interface.pockets import find_pockets

    config = api.scene("pour", _parsed([*CLUSTER, f"conversion.hold={str(hold).lower()}"]))
    with api.Run(config, tmp_path) as r:
        conv = next(s for s in r.sim.stages if s.name == "conversion")
        r.advance(1)
        bubble_air = conv.figures()["to_levelset_air"]
        kept = []
        for _ in range(2):
            r.advance(1)
            kept.append(find_pockets(r.state.interface.phi_leaf, conv.open_faces)
                        .table["volume"].sum() / bubble_air)
        fig = conv.figures()
    print(f"hold={hold}: pocket air / bubble air after steps 2, 3: {kept}; held_air_total "
          f"{fig['held_air_total']:.3e}")
    if hold:
        assert all(abs(k - 1.0) < 0.02 for k in kept)
        assert fig["held_air_total"] > 0.0
    else:
        assert kept[0] < 0.98
        assert fig["held_air_total"] == 0.0


def test_a_cluster_at_the_surface_stays_sph(tmp_path):
    """The CLUSTER's bubbles born just under the surface (0.2-1.8 cells deep): their supports
    reach the open air's smeared band, where eq. 14 would blow the thin water above them away
    and join the new air to the atmosphere (what broke the 32^3 pour's surface,
    docs/conversion.md): the stage refuses the cluster, phi is not written, the bubbles stay."""
    near = [c for c in CLUSTER if not c.startswith(("bubbles.source_lower", "bubbles.source_upper"))]
    near += ["bubbles.source_lower=[0.17, 0.205, 0.17]", "bubbles.source_upper=[0.23, 0.245, 0.23]"]
    rec, _ = one_step(near, tmp_path)
    fig = rec["figures"]
    print(len(rec["before"]["id"]), len(rec["after"]["id"]), fig["refused"], fig["to_levelset"])
    assert len(rec["before"]["id"]) > 30 and len(rec["after"]["id"]) == len(rec["before"]["id"])
    assert fig["refused"] == 1 and fig["to_levelset"] == 0
    assert rec["air_after"] == rec["air_before"]


def test_a_cluster_that_would_split_below_to_bubbles_stays_sph(tmp_path):
    """A loose cluster (LOOSE: 200 bubbles of 0.3 cells in 4 cells, one cluster above
    to_levelset) whose eq. 14 iso-surface comes apart into pockets below to_bubbles: the
    stage refuses it (before this rule it was written and the next search turned those
    pieces back into bubbles, the plume's flip-flop); the same bubbles packed as CLUSTER is
    written as one pocket (test_cluster_converts_once_...)."""
    from hybrid_mp.conversion.transfer import eq14_pieces

    rec, _ = one_step(LOOSE, tmp_path)
    b, fig = rec["before"], rec["figures"]
    h = 0.4 / 16
    d = eq14_pieces(b["positions"], b["radius"], 3.0 * b["radius"], np.zeros(3), h, 3) / h
    print(len(b["id"]), np.round(np.sort(d), 2), fig["refused"], fig["to_levelset"])
    assert len(d) > 1 and d.min() < 2.0  # what the write would have made
    assert fig["refused"] == 1 and fig["to_levelset"] == 0 and fig["to_bubbles"] == 0
    assert len(rec["after"]["id"]) == len(b["id"])
    assert rec["air_after"] == rec["air_before"]


def test_the_budget_without_pockets_is_skipped_and_changes_nothing(tmp_path):
    """With no pocket now and no pocket cell at the last search, `_pocket_budget` returns its
    zeros without the passes over the block: LOOSE (refused, no pocket) for 4 steps, every
    conversion figure of every step equal to the full budget's (forced on every search)."""
    from hybrid_mp import api

    runs = []
    for full in (False, True):
        config = api.scene("pour", _parsed(LOOSE))
        with api.Run(config, tmp_path / str(full)) as r:
            conv = next(s for s in r.sim.stages if s.name == "conversion")
            skipped = []

            def budget(*args, conv=conv, step=conv._pocket_budget, full=full):
                if full:
                    conv._had_pockets = True
                skipped.append(not len(args[-1]) and not conv._had_pockets)
                return step(*args)

            conv._pocket_budget = budget
            figures = []
            for _ in range(4):
                r.advance(1)
                figures.append(conv.figures())
        runs.append((figures, skipped))
    (a, skipped), (b, none) = runs
    print(skipped, none, a[-1]["levelset_air"], a[-1]["refused"])
    assert skipped == [False, True, True, True] and not any(none)
    assert a == b


def test_a_pinched_off_pocket_is_formed_air_with_the_cells_it_swept():
    """The budget's FORMED term: a pocket that holds a cell of the open air of the last search
    pinched off from it; all its air outside the pocket cells of then is formed air, also that
    in cells that were water then (the closing interface swept over them): counting only the
    cells that were open air put those in the level set's drift. A pocket that grew into water
    without touching the open air of then keeps that growth in the drift (levelset_air)."""
    from types import SimpleNamespace

    from mpi4py import MPI

    from hybrid_mp.conversion import stage as S
    from hybrid_mp.interface.phase import heaviside_water
    from hybrid_mp.interface.pockets import POCKET, WATER

    h = 0.01
    phi = np.full((1, 1, 6), -2 * h)
    phi[0, 0, :3] = [0.5 * h, 0.3 * h, -0.2 * h]  # pocket 0 (new: one cell was open air)
    phi[0, 0, 4:] = [0.4 * h, 0.1 * h]  # pocket 4 (it was a pocket; one cell was water)
    labels = np.array([[[0, 0, 0, WATER, 4, 4]]])
    prev = np.array([[[S.OPEN_CELL, S.WATER_CELL, S.WATER_CELL, S.WATER_CELL, S.POCKET_CELL,
                       S.WATER_CELL]]])
    conv = S.Conversion.__new__(S.Conversion)
    conv.previous = SimpleNamespace(owned=prev)
    conv.h, conv.dim = h, 1
    conv.grid = SimpleNamespace(comm=MPI.COMM_SELF)
    air = (1.0 - heaviside_water(phi, h)) * h
    table = np.zeros(2, POCKET)
    table["label"], table["volume"] = [0, 4], [air[0, 0, :3].sum(), air[0, 0, 4:].sum()]
    meta = {"conversion_pocket_air": float(air[0, 0, 4])}  # pocket 4 as the last search left it
    out = conv._pocket_budget(meta, phi, labels, S._classes(labels), table)
    assert out["formed_air"] == pytest.approx(air[0, 0, :3].sum(), rel=1e-12)
    assert out["vented_air"] == 0.0
    assert out["levelset_air"] == pytest.approx(air[0, 0, 5], rel=1e-12)  # pocket 4's growth


def test_bad_conversion_keys_are_one_line_errors():
    for sets in (["conversion.to_bubbles=3.0"], ["conversion.to_bubbles=4", "conversion.to_levelset=3"],
                 ["conversion.enabled=true", "bubbles.enabled=false"], ["conversion.to_levelset=0.5"],
                 ["conversion.every=0"]):
        args = ["pour", "--steps", "1", "--set", "conversion.enabled=true"]
        for s in sets:
            args += ["--set", s]
        err = one_line_error(run_hybrid(args, check=False, timeout=120))
        print(sets, err)
        assert "conversion" in err


def test_with_conversion_off_the_bubble_stage_never_writes_phi(tmp_path):
    """The cluster case with conversion.enabled = false (the all-SPH baseline): phi_leaf is the
    same before and after the bubble stage in every step, and the bubbles stay SPH; with the
    conversion on, the conversion stage (only) writes it (the cluster, then the hold)."""
    from hybrid_mp import api

    for enabled in (False, True):
        config = api.scene("pour", _parsed([*CLUSTER, f"conversion.enabled={str(enabled).lower()}",
                                            "conversion.hold=true"]))
        with api.Run(config, tmp_path / str(enabled)) as r:
            sim, state = r.sim, r.state
            assert [s.name for s in sim.stages] == ["levelset", "bubbles", *(["conversion"] if enabled else []), "flow"]
            writes = {}
            for stage in sim.stages:  # each stage's step, watched: did it change phi_leaf?
                def watched(state, dt, stage=stage, step=stage.step):
                    before = state.interface.phi_leaf.data.copy()
                    step(state, dt)
                    if not np.array_equal(before, state.interface.phi_leaf.data):
                        writes[stage.name] = writes.get(stage.name, 0) + 1
                stage.step = watched
            r.advance(3)
            count = state.particles["bubbles"].count
        print(enabled, writes, count)
        assert "bubbles" not in writes and "flow" not in writes
        # on: the cluster's write in step 1, then conversion.hold's shift of its pocket in
        # steps 2 and 3 (the level set changed its air in between)
        assert writes.get("conversion", 0) == (3 if enabled else 0)
        assert count == (0 if enabled else 40)


def diagnostics(outdir):
    import csv

    with open(outdir / "diagnostics.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.mpi
def test_a_restart_across_a_conversion_equals_the_uninterrupted_run(tmp_path):
    """conversion.every = 2: the cluster converts in step 1; the run stops after step 3 and a
    restart on the same 2 ranks (a step without a search next) ends with the same phi,
    velocity, bubbles and conversion columns as the run that went through."""
    import shutil

    args = ["pour", "--quiet", "--set", "conversion.enabled=true", "--set", "conversion.every=2",
            "--t-end", "0.05"]
    for c in CLUSTER:
        args += ["--set", c]
    run_hybrid([*args, "--steps", 6, "--output", tmp_path / "whole"], nprocs=2, timeout=900)
    run_hybrid([*args, "--steps", 3, "--output", tmp_path / "part"], nprocs=2, timeout=900)
    shutil.copytree(tmp_path / "part", tmp_path / "part0")
    run_hybrid(["--restart", tmp_path / "part", "--quiet", "--steps", 3], nprocs=2, timeout=900)
    a, b = checkpoint(tmp_path / "whole"), checkpoint(tmp_path / "part")
    assert int(b["meta"]["step"]) == 6 == int(a["meta"]["step"])
    for name, field in a["fields"].items():
        assert np.array_equal(field, b["fields"][name]), name
    for col in ("id", "positions", "radius", "velocity"):
        assert np.array_equal(a["particles"]["bubbles"][col], b["particles"]["bubbles"][col]), col
    rows_a, rows_b = diagnostics(tmp_path / "whole"), diagnostics(tmp_path / "part")
    keys = [k for k in rows_a[0] if k.startswith("conversion.") and k != "conversion.wall"]
    assert len(keys) == 37
    assert [[r[k] for k in keys] for r in rows_a] == [[r[k] for k in keys] for r in rows_b]
    assert sum(int(r["conversion.to_levelset"]) for r in rows_a[1:]) == 1
    assert rows_a[-1]["conversion.to_levelset_total"] == "1"
    assert [r["conversion.searched"] for r in rows_a[1:]] == ["1", "0"] * 3


def test_a_restart_can_turn_the_conversion_on(tmp_path):
    """A checkpoint of a run without the conversion, restarted with --set
    conversion.enabled=true (how a long run's window is measured with it): the stage starts
    its running sums at 0 and converts the cluster in its first step (was a KeyError)."""
    args = [f"{c}" for c in CLUSTER if not c.startswith("conversion.")]
    sets = [x for c in args for x in ("--set", c)]
    run_hybrid(["pour", "--quiet", *sets, "--set", "conversion.enabled=false", "--t-end", "0.05",
                "--steps", 1, "--output", tmp_path / "run"], timeout=900)
    assert not any(k.startswith("conversion.") for k in diagnostics(tmp_path / "run")[0])
    run_hybrid(["--restart", tmp_path / "run", "--quiet", "--set", "conversion.enabled=true",
                "--steps", 1], timeout=900)
    rows = diagnostics(tmp_path / "run")
    assert rows[-1]["conversion.searched"] == "1"
    assert rows[-1]["conversion.to_levelset"] == "1" == rows[-1]["conversion.to_levelset_total"]
    assert rows[-1]["conversion.burst_total"] == "0"


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])


def test_a_fresh_start_with_levels_writes_its_first_frame(tmp_path):
    """With grid.levels > 0 the conversion's checkpointed field pocket_class is a leaf field:
    the first frame of a fresh start (which lists every leaf field) stopped the run with "a
    stage writes the cell field(s) ['pocket_class'], not listed in the config's output
    choices" before; it is a choice now, in frames only when named."""
    out = tmp_path / "run"
    run_hybrid(["pour", "--set", "grid.resolution=8", "--set", "grid.levels=1", "--set",
                "conversion.enabled=true", "--steps", "1", "--frames", "1", "--quiet",
                "--output", out], timeout=600)
    from hybrid_mp.stack import h5py

    with h5py().File(out / "frames" / "pour_00000.h5", "r") as f:
        names = set()
        f.visit(names.add)
    assert not any("pocket_class" in n for n in names), names
