"""The interface object (`state.interface`) and the shared state: the methods the SPH <->
level-set conversion will call (write phi in cells, keep points refined, reseed a region),
on 1 and 2 ranks; the force hook against gravity, bit for bit; the escaped hand-over."""

import json

import numpy as np
import pytest

# Zalesak's disk on base 25 with grid.levels = 2 (leaf 100 cells of h = 1, the disk centred at
# (50, 75), radius 15): a far corner (x, y < 30) holds no interface.
SETUP = r'''
import json, sys
import numpy as np
from hybrid_mp.stack import init_petsc
init_petsc([])
from hybrid_mp.app.driver import simulation

sim = simulation("zalesak", sys.argv[1], overrides={
    "grid": {"resolution": 25, "levels": 2}, "time": {"t_end": 4.0}, "output": {"frames": 1}})
sim.run()
state = sim.state
it = state.interface
comm = state.grid.comm
leaf = it.leaf
lay = leaf.cells
lo, n = np.array(lay.own_start), np.array(lay.own_shape)
'''

CONVERSION = SETUP + r'''
def gather(a):
    return np.concatenate(comm.allgather(np.asarray(a)))

def restriction_error():
    """max |phi - the mean of phi_leaf's 2 x 2 leaf cells around each base centre| (global),
    the restriction computed here as refinement.restrict does."""
    from hybrid_mp.interface.refinement import _blocks
    v = _blocks(it.phi_leaf.owned, 4, 2)[:, 0:1, :, 1:3, :, 1:3]
    return comm.allreduce(float(np.abs(it.phi.owned - v.mean(axis=(1, 3, 5))).max()), op=MPI_MAX)

from mpi4py import MPI
MPI_MAX = MPI.MAX
result = {"restricted_before": restriction_error()}

# 1. write phi in cells: a small water disk of radius 6 leaf cells at (15, 15), in the leaf
# cells within 10 of its centre (this rank's share)
i, j = np.meshgrid(np.arange(lo[0], lo[0] + n[0]), np.arange(lo[1], lo[1] + n[1]), indexing="ij")
r = np.hypot(i + 0.5 - 15.0, j + 0.5 - 15.0)
pick = r < 10.0
cells = np.stack([i[pick], j[pick], np.zeros(pick.sum(), dtype=int)], axis=1)
values = r[pick] - 6.0
before = it.refinement.mask.copy()
it.set_phi(cells, values)
local = cells - lo
got = it.phi_leaf.owned[0, local[:, 1], local[:, 0]]
tile = it.refinement.tile_mask[0, local[:, 1] // 2, local[:, 0] // 2]
near = np.abs(values) < it.refinement.band
result["written"] = int(comm.allreduce(len(cells)))
result["written_kept"] = bool(comm.allreduce(bool(np.array_equal(got[near], values[near])), op=MPI.LAND))
result["written_in_mask"] = bool(comm.allreduce(bool(tile[near].all()), op=MPI.LAND))
result["mask_new_cells"] = int(comm.allreduce(int((it.refinement.mask & ~before.astype(bool)).sum())))
result["restricted_after"] = restriction_error()
X, Y, _ = state.grid.coordinates(state.grid.cells, ghosted=False)
disk = (np.hypot(X - 15.0, Y - 15.0) < 4.0)[0]  # base cells well inside the new disk
result["phi_negative_in_disk"] = bool(comm.allreduce(bool((it.phi.owned[0][disk] < 0).all()), op=MPI.LAND))
result["disk_cells"] = int(comm.allreduce(int(disk.sum())))

# 2. keep points refined: two points in the empty upper-right corner (x, y > 85); the rank
# whose block holds a point passes it
points = np.array([[90.3, 88.7, 0.0], [95.5, 93.1, 0.0]])
g = state.grid
own = np.all([(points[:, d] >= g.origin[d] + g.cells.own_start[d] * g.h)
              & (points[:, d] < g.origin[d] + (g.cells.own_start[d] + g.cells.own_shape[d]) * g.h)
              for d in range(2)], axis=0)
def mask_at(p):
    """The mask at the base cells holding points p (all ranks; -1 where another rank owns)."""
    k = np.floor(p[:, :2] / g.h).astype(int) - np.array(g.cells.own_start[:2])
    vals = np.full(len(points), -1, dtype=np.int64)
    vals[own] = it.refinement.mask[0, k[own, 1], k[own, 0]]
    out = np.empty_like(vals)
    comm.Allreduce(vals, out, op=MPI.MAX)
    return out.tolist()
it.update_mask()
result["mask_at_points_before"] = mask_at(points)
it.keep_refined("bubbles", points[own])
it.update_mask()
result["mask_at_points_kept"] = mask_at(points)
it.finish()
it.keep_refined("bubbles", np.zeros((0, 3)))
it.update_mask()
result["mask_at_points_released"] = mask_at(points)
it.finish()

# 3. reseed a region: the leaf cells with x in [40, 60) (a band across the disk's lower arc)
m = it.markers
old_ids, old_pos = gather(m.ids), gather(m.positions)
top = m.next_id
xs = np.arange(lo[0], lo[0] + n[0])
if sys.argv[2] == "full":  # the region over the whole owned block
    region = np.zeros(lay.own_shape[::-1], dtype=bool)
    region[0][:, (xs >= 40) & (xs < 60)] = True
    it.reseed(region, state.step)
else:  # the same region as a box of the block (what the conversion passes)
    sel = np.flatnonzero((xs >= 40) & (xs < 60))
    region = np.ones((1, n[1], len(sel)), dtype=bool)
    it.reseed(region, state.step, (int(sel[0]) if len(sel) else 0, 0, 0))
ids, pos = gather(m.ids), gather(m.positions)
inside = lambda p: (p[:, 0] >= 40.0) & (p[:, 0] < 60.0)
near = lambda p: (p[:, 0] >= 39.0) & (p[:, 0] < 61.0)  # seeding's attraction: <= 1 cell away
new = ids >= top
keep = ~inside(old_pos)
kept_old = np.isin(old_ids, ids)
result["old_in_region"] = int(inside(old_pos).sum())
result["new"] = int(new.sum())
result["new_all_near_region"] = bool(near(pos[new]).all())
result["new_in_region"] = float(inside(pos[new]).mean())
result["old_outside_kept"] = bool(kept_old[keep].all())
result["old_inside_gone"] = bool(not kept_old[~keep].any())
order_a, order_b = np.argsort(old_ids[keep]), np.argsort(ids[~new])
result["outside_unchanged"] = bool(np.array_equal(old_pos[keep][order_a], pos[~new][order_b]))
sphi = np.sort(pos[new][:, 0])
result["new_x_sum"] = float(sphi.sum())
result["new_ids"] = int(np.sort(ids[new]).sum() % 1000003)
if comm.rank == 0:
    print("RESULT " + json.dumps(result))
'''


def result(stdout):
    line = next(l for l in stdout.splitlines() if l.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


@pytest.mark.mpi
def test_conversion_methods_on_one_and_two_ranks(mpi_script, tmp_path):
    script = mpi_script(CONVERSION)
    runs = {n: result(script(nprocs=n, timeout=180, args=[tmp_path / f"n{n}", "box"]))
            for n in (1, 2)}
    full = result(script(nprocs=1, timeout=180, args=[tmp_path / "full", "full"]))
    # the region as a box of the block reseeds exactly what the whole-block region does
    assert full == runs[1]
    for n, r in runs.items():
        print(f"{n} rank(s): {r}")
        # write phi in cells: the values are kept where they matter, the mask covers them,
        # phi is still the restriction of phi_leaf, and the new water shows in phi
        assert r["written"] > 250 and r["written_kept"] and r["written_in_mask"]
        assert r["mask_new_cells"] > 0 and r["disk_cells"] >= 3 and r["phi_negative_in_disk"]
        assert r["restricted_before"] == 0.0 and r["restricted_after"] == 0.0
        # keep points refined: refined only while kept
        assert r["mask_at_points_before"] == [0, 0]
        assert r["mask_at_points_kept"] == [1, 1]
        assert r["mask_at_points_released"] == [0, 0]
        # reseed a region: the region's markers are new, the others untouched
        assert r["old_in_region"] > 100 and r["new"] > 100
        assert r["new_all_near_region"] and r["new_in_region"] > 0.9
        assert r["old_outside_kept"] and r["old_inside_gone"]
        assert r["outside_unchanged"]
    a, b = runs[1], runs[2]
    assert a["new"] == b["new"] and a["new_ids"] == b["new_ids"] and a["mask_new_cells"] == b["mask_new_cells"]
    assert abs(a["new_x_sum"] - b["new_x_sum"]) <= 1e-9 * abs(a["new_x_sum"])


FORCE = r'''
import sys
import numpy as np
from hybrid_mp.stack import init_petsc
init_petsc([])
from hybrid_mp.app.driver import simulation
from hybrid_mp.app.scenes import load_scene
from hybrid_mp.core.simulation import Stage


class ConstantForce(Stage):
    """Adds a constant acceleration through the force hook every step."""
    name = "push"

    def __init__(self, a):
        self.a = a

    def step(self, state, dt):
        state.forces.add("push", [np.full(state.grid.faces[d].own_shape[::-1], self.a[d])
                                  for d in range(state.grid.dim)])


def run(out, gravity, hook):
    sim = simulation("rising-bubble", out, steps=6, overrides={
        "grid": {"resolution": 24, "levels": int(sys.argv[2])}, "fluid": {"gravity": gravity},
        "output": {"frames": 1}})
    if hook is not None:
        sim.stages.insert(len(sim.stages) - 1, ConstantForce(hook))  # before the flow
        sim.stage_seconds["push"] = 0.0
    sim.run()
    v = [c.owned.copy() for c in sim.state.velocity.components]
    return sim.state.time, v, sim.state.fields["pressure"].owned.copy(), sim.state.step


g = load_scene("rising-bubble")["fluid"]["gravity"]
a = run(sys.argv[1] + "/gravity", g, None)
b = run(sys.argv[1] + "/hook", [0.0, 0.0], g)
same = (a[0] == b[0] and all(np.array_equal(x, y) for x, y in zip(a[1], b[1]))
        and np.array_equal(a[2], b[2]))
from mpi4py import MPI
comm = MPI.COMM_WORLD
same = comm.allreduce(bool(same), op=MPI.LAND)
moved = comm.allreduce(float(np.abs(a[1][1]).max()), op=MPI.MAX)
if comm.rank == 0:
    print(f"RESULT {{\"same\": {str(same).lower()}, \"steps\": {a[3]}, \"max_v\": {moved}}}")
'''


@pytest.mark.mpi
@pytest.mark.parametrize("nprocs,levels", [(1, 0), (2, 0), (2, 1)])
def test_a_force_through_the_hook_equals_the_same_gravity_bit_for_bit(mpi_script, tmp_path,
                                                                       nprocs, levels):
    r = result(mpi_script(FORCE)(nprocs=nprocs, timeout=180, args=[tmp_path, levels]))
    print(f"{nprocs} rank(s), levels {levels}: {r}")
    assert r["steps"] == 6 and r["max_v"] > 0 and r["same"]


def test_handover_keeps_what_no_stage_took_until_the_frame():
    from hybrid_mp.core.simulation import Handover
    from hybrid_mp.io.frames import ParticleSet

    h = Handover()
    h.declare("escaped_air", output="escaped")
    one = ParticleSet(np.ones((2, 3)), {"id": np.array([3, 4]), "radius": np.array([0.1, 0.2])})
    two = ParticleSet(np.zeros((1, 3)), {"radius": np.array([0.3]), "id": np.array([9])})
    h.put("escaped_air", one)
    assert h.take("escaped_air") is one and h.take("escaped_air") is None  # taken: gone
    h.end_step()
    assert h.unclaimed()["escaped"].count == 0
    h.put("escaped_air", one)
    h.end_step()  # nobody took it: kept for the frame
    h.put("escaped_air", two)
    h.end_step()
    u = h.unclaimed()["escaped"]
    assert list(u.attributes) == ["id", "radius"] and list(u.attributes["id"]) == [3, 4, 9]
    h.clear()
    assert h.unclaimed()["escaped"].count == 0
    with pytest.raises(KeyError):
        h.put("bubbles", one)


# Interface.set_phi's local write (Refinement.rewrite, the restriction of the changed base
# cells) against the whole-grid path (write, refresh, update_mask, finish) on the same input:
# a ball of air in water, the mask built with kept points; the write is a tube along the
# diagonal (it crosses every rank's block: air of radius 1.5 leaf cells, so tiles join the
# mask) and a box over the ball's top written as deep water (its tiles leave the mask, their
# cells are clamped), one kept point inside that box (its tile stays in).
WRITE = r'''
import json, sys
import numpy as np
from hybrid_mp.stack import init_petsc
init_petsc([])
from mpi4py import MPI
from hybrid_mp.core.grid import Grid
from hybrid_mp.interface.interface import Interface
from hybrid_mp.interface.refinement import face_coefficients

comm = MPI.COMM_WORLD
POINTS = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.85], [0.5, 0.82, 0.5]])


def build(dim, levels, n):
    g = Grid((1.0,) * dim, n, ghost=3)
    it = Interface(g, levels, band=3.0, dilate=1, cap=8.0, nested=3)
    leaf = it.leaf
    X, Y, Z = leaf.coordinates(leaf.cells)
    r = np.sqrt((X - 0.5) ** 2 + (Y - 0.45) ** 2 + ((Z - 0.5) ** 2 if dim == 3 else 0.0))
    it.phi_leaf.data[...] = 0.3 - r
    it.phi_leaf.update_ghosts()
    lo = g.origin + np.array(g.cells.own_start[:dim]) * g.h
    hi = lo + np.array(g.cells.own_shape[:dim]) * g.h
    p = POINTS[:, :dim]
    mine = np.all((p >= lo) & (p < hi), axis=1)
    it.keep_refined("bubbles", np.pad(p[mine], [(0, 0), (0, 3 - dim)]))
    it.update_mask()
    it.finish()
    return it


def the_write(it, dim):
    leaf = it.leaf
    lay, h = leaf.cells, leaf.h
    X, Y, Z = np.broadcast_arrays(*leaf.coordinates(lay, ghosted=False))
    P = np.stack([X, Y, Z][:dim], axis=-1)
    axis = np.ones(dim) / np.sqrt(dim)
    dist = np.linalg.norm(P - (P @ axis)[..., None] * axis, axis=-1)
    tube = dist < 4 * h
    box = (np.abs(X - 0.5) < 0.2) & (Y > 0.6) & (Y < 0.95)
    if dim == 3:
        box &= np.abs(Z - 0.5) < 0.2
    values = np.where(tube, 1.5 * h - dist, -6.0 * h)
    pick = tube | box
    kji = np.argwhere(pick)
    cells = kji[:, ::-1] + np.array(lay.own_start)
    return cells, values[pick]


def compare(dim, levels, n):
    a, b = build(dim, levels, n), build(dim, levels, n)
    mask_before = a.mask.tile_mask.copy()
    cells, values = the_write(a, dim)
    a.set_phi(cells, values)
    local = cells - np.array(b.leaf.cells.own_start)
    b.phi_leaf.owned[local[:, 2], local[:, 1], local[:, 0]] = values
    b.phi_leaf.update_ghosts()
    b.update_mask()
    b.finish()
    ra, rb = a.mask, b.mask
    same = {"phi_leaf": np.array_equal(a.phi_leaf.data, b.phi_leaf.data),
            "phi": np.array_equal(a.phi.data, b.phi.data),
            "tile_mask": np.array_equal(ra.tile_mask, rb.tile_mask),
            "mask": np.array_equal(ra.mask, rb.mask),
            "active_cells": ra.active_cells == rb.active_cells}
    beta_a = a.face_coefficients(1000.0, 1.2)
    beta_b = b.face_coefficients(1000.0, 1.2)
    same["beta"] = all(np.array_equal(x, y) for x, y in zip(beta_a, beta_b))
    # the face coefficients are handed out again (read-only) until phi_leaf is written
    again = a.face_coefficients(1000.0, 1.2)
    cached = all(x is y and not x.flags.writeable for x, y in zip(beta_a, again))
    a.set_phi(cells[:1], values[:1] - h_of(a))
    fresh = a.face_coefficients(1000.0, 1.2)
    if levels:
        direct = face_coefficients(a.base, a.phi_leaf, 1000.0, 1.2)
    else:
        from hybrid_mp.interface.phase import face_coefficients as fc
        direct = fc(a.base, a.phi, 1000.0, 1.2, "ghost-fluid")
    renewed = all(np.array_equal(x, y) for x, y in zip(fresh, direct)) and not all(
        x is y for x, y in zip(fresh, beta_a))
    out = {k: bool(comm.allreduce(bool(v), op=MPI.LAND)) for k, v in same.items()}
    out["cached"] = bool(comm.allreduce(bool(cached), op=MPI.LAND))
    out["renewed"] = bool(comm.allreduce(bool(renewed), op=MPI.LAND))
    out["written"] = comm.allreduce(len(cells))
    out["writers"] = comm.allreduce(int(len(cells) > 0))
    out["joined"] = comm.allreduce(int((ra.tile_mask & ~mask_before).sum()))
    out["left"] = comm.allreduce(int((mask_before & ~ra.tile_mask).sum()))
    return out


def h_of(it):
    return it.leaf.h


res = {f"{d}d_L{l}": compare(d, l, n) for d, l, n in ((3, 1, 16), (2, 2, 12), (2, 0, 32))}
if comm.rank == 0:
    print("RESULT " + json.dumps(res))
'''


@pytest.mark.mpi
@pytest.mark.parametrize("nprocs", [1, 2, 3])
def test_a_local_write_equals_the_whole_grid_rebuild_bit_for_bit(mpi_script, nprocs):
    r = result(mpi_script(WRITE)(nprocs=nprocs, timeout=300))
    print(f"{nprocs} rank(s): {r}")
    for case, c in r.items():
        # the write reaches every rank, adds tiles to the mask and takes some out
        assert c["writers"] == nprocs and c["joined"] > 0 and c["left"] > 0, case
        for key in ("phi_leaf", "phi", "tile_mask", "mask", "active_cells", "beta"):
            assert c[key], (case, key)
        assert c["cached"] and c["renewed"], case


def test_face_coefficients_once_per_step_change_no_result(tmp_path, monkeypatch):
    """The pour's cluster case with one level (bubbles two-way coupled, a cluster written into
    the level set in the first step): 3 steps with the face coefficients shared by the
    bubbles, the conversion and the flow, and with every call computing them anew (the cache
    emptied before each): fields, bubbles and diagnostics bit for bit; fewer evaluations."""
    from test_conversion_stage import CLUSTER, _parsed

    from hybrid_mp import api
    from hybrid_mp.interface import interface, refinement
    from hybrid_mp.interface.interface import Interface

    evaluations = [0]

    def counted(compute):
        def count(*args):
            evaluations[0] += 1
            return compute(*args)
        return count

    # both ways Interface.face_coefficients computes them: the leaf's (ghost-fluid with a
    # level) and phase's (every other rule: the pour scene's fraction)
    monkeypatch.setattr(refinement, "face_coefficients", counted(refinement.face_coefficients))
    monkeypatch.setattr(interface, "face_coefficients", counted(interface.face_coefficients))

    def run(out):
        evaluations[0] = 0
        r = api.Run(api.scene("pour", _parsed(CLUSTER + ["grid.levels=1"])), out)
        r.advance(3)
        conv = next(s for s in r.sim.stages if s.name == "conversion")
        st = r.state
        got = {"phi": st.interface.phi.data.copy(), "phi_leaf": st.interface.phi_leaf.data.copy(),
               "pressure": st.fields["pressure"].data.copy()}
        got.update({f"u{d}": c.data.copy() for d, c in enumerate(st.velocity.components)})
        got["bubbles"] = r.particles("bubbles")
        got["figures"] = conv.figures()
        r.close()
        return got, evaluations[0]

    shared, n_shared = run(tmp_path / "shared")
    original = Interface.face_coefficients

    def uncached(self, *args, **kw):
        self._beta_key = None
        return original(self, *args, **kw)

    monkeypatch.setattr(Interface, "face_coefficients", uncached)
    fresh, n_fresh = run(tmp_path / "fresh")
    assert shared["figures"]["to_levelset_total"] >= 1  # the cluster was written
    for key in ("phi", "phi_leaf", "pressure", "u0", "u1", "u2"):
        assert np.array_equal(shared[key], fresh[key]), key
    for key, value in shared["bubbles"].items():
        assert np.array_equal(value, fresh["bubbles"][key]), key
    assert shared["figures"] == fresh["figures"]
    print(f"face-coefficient evaluations in 3 steps: {n_shared} shared, {n_fresh} each call")
    assert n_shared < n_fresh
