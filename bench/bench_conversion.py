"""Benchmark of the conversion's labelling: bubble clusters and level-set pockets.

    python bench/bench_conversion.py [--bubbles 40000] [--leaf 128] [--reps 3] [--before REV]
                                     [--phi CHECKPOINT --open FACE]
    mpirun -n 2 python bench/bench_conversion.py

Clusters: `--bubbles` bubbles (radius 0.3-0.8 leaf cells of a `--leaf`^3 unit box, support
3 r) uniform in the lower half (mostly singletons) plus 200 clusters of 20 packed in 2.5 cells;
find_clusters on the migrated set. Pockets: phi on the `--leaf`^3 grid, water below z = 0.6
with 200 spherical pockets of radius 2-4 cells; find_pockets(phi, ("z_upper",)), or with
`--phi` the phi_leaf of a run's checkpoint (open face `--open`, default y_upper: the pour).
Figures: the time of one call (MPI max over ranks, best of `--reps` after a warm-up that
compiles; wall and process time: on a loaded machine process time is the steadier one, though
on several ranks it also counts MPI's busy waiting), the merge rounds, and the ratio to one ghost exchange of the same set / one ghost refresh of phi
measured in the same invocation (absolute times on a shared machine are noisy; the ratios are
what to compare). `--before REV` (default 0c0ef93: find_pockets labelled every cell of the
ghosted block, find_clusters searched ghosts every round) also times find_clusters and
find_pockets as particles/clusters.py and interface/pockets.py were at REV (`git show`, with
the kernels of REV), on the same input in the same invocation, checks that both give the same
labels and tables, and prints the ratios.

    python bench/bench_conversion.py --transfers [--clusters 40] [--small 30]
                                     [--before-transfers REV]
    mpirun -n 2 python bench/bench_conversion.py --transfers

The conversions themselves, on a `--leaf`^3 box of water below z = 0.6: `--clusters` clusters
of 30 bubbles (0.3-0.8 cells, 2.5 cells across, 1.2 cells spread) in the water, written with
eq. 14 the way the stage does (forbidden near the open air, kept if within 1%):
`transfer.write_clusters` (all at once) against REV's one `bubbles_to_phi` per cluster, each
on the previous result; and `--small` pockets of radius 0.6-0.9 cells turned into bubbles: the
stage's `_pockets_to_bubbles` (one list of cells for all) against REV's loop (per pocket: its
`_pocket_cells`, `pocket_to_bubbles`, two smeared air volumes of the whole block). REV
(default a97d9ed: main before the batched transfers) is read with `git show`. Prints both
times (MPI max, best of --reps after a warm-up) and whether phi, the written clusters, the
bubbles and their radii agree (tests/test_conversion.py counts eq. 14's reductions).
"""

import argparse
import sys
import time

import numpy as np

from hybrid_mp.stack import init_petsc


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bubbles", type=int, default=40000)
    p.add_argument("--leaf", type=int, default=128)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--before", default="0c0ef93")
    p.add_argument("--phi", help="a checkpoint: label its phi_leaf (or phi) instead")
    p.add_argument("--open", default="y_upper", help="the open face with --phi")
    p.add_argument("--transfers", action="store_true", help="time the conversions instead")
    p.add_argument("--clusters", type=int, default=40)
    p.add_argument("--small", type=int, default=30)
    p.add_argument("--before-transfers", default="a97d9ed")
    args, rest = p.parse_known_args()
    init_petsc(rest)
    if args.transfers:
        return transfers(args)
    from mpi4py import MPI

    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.pockets import find_pockets
    from hybrid_mp.particles.clusters import find_clusters
    from hybrid_mp.particles.container import Particles

    comm = MPI.COMM_WORLD
    h = 1.0 / args.leaf

    def best(fn):
        """(wall s, process s, result): the best of --reps calls after a warm-up, each the
        max over the ranks (process time also counts MPI's busy waiting on shared cores)."""
        fn()
        wall, cpu = [], []
        for _ in range(args.reps):
            comm.Barrier()
            t, c = time.perf_counter(), time.process_time()
            out = fn()
            wall.append(comm.allreduce(time.perf_counter() - t, op=MPI.MAX))
            cpu.append(comm.allreduce(time.process_time() - c, op=MPI.MAX))
        return min(wall), min(cpu), out

    old_clusters = old_pockets = None
    if args.before:
        old_clusters = _module_at(args.before, "src/hybrid_mp/particles/clusters.py")
        old_pockets = _module_at(args.before, "src/hybrid_mp/interface/pockets.py")

    grid = Grid([1.0, 1.0, 1.0], args.leaf)
    rng = np.random.default_rng(1)
    n_loose = args.bubbles - 200 * 20
    loose = rng.uniform([0, 0, 0], [1, 1, 0.5], (n_loose, 3))
    centres = rng.uniform([0.1, 0.1, 0.05], [0.9, 0.9, 0.45], (200, 3))
    packed = (centres[:, None, :] + rng.normal(0, 1.0 * h, (200, 20, 3))).reshape(-1, 3)
    pos = np.clip(np.concatenate([loose, packed]), 1e-6, 1 - 1e-6)
    radii = h * rng.uniform(0.3, 0.8, len(pos))
    bubbles = Particles(grid, {"radius": 1, "velocity": 3}, name="bubbles")
    mine = slice(None) if comm.rank == 0 else slice(0)
    bubbles.add(pos[mine], radius=radii[mine], velocity=rng.normal(size=(len(pos), 3))[mine])
    bubbles.migrate()
    reach = 3.0 * bubbles["radius"]
    width = comm.allreduce(float(reach.max()) if len(reach) else 0.0, op=MPI.MAX)
    t_ghost = best(lambda: bubbles.ghosts(width))[0]
    cluster_args = (bubbles, reach, bubbles["radius"], bubbles["velocity"])
    t_cl, c_cl, cl = best(lambda: find_clusters(*cluster_args))
    count = cl.count()
    if old_clusters is not None:
        t_cl0, c_cl0, cl0 = best(lambda: old_clusters.find_clusters(*cluster_args))
        t0, t1 = cl0.table(), cl.table()
        same_cl = comm.allreduce(int(np.array_equal(cl0.labels, cl.labels)
                                     and t0.tobytes() == t1.tobytes()), op=MPI.MIN)

    if args.phi:
        from hybrid_mp.stack import h5py

        with h5py().File(args.phi, "r") as f:
            name = "fields/phi_leaf" if "fields/phi_leaf" in f else "fields/phi"
            size = f["grid"].attrs["h"] * f["grid"].attrs["n"]
            full = f[name]
            pgrid = Grid(list(size), max(full.shape))
            phi = pgrid.new_field("phi")
            phi.owned[...] = full[pgrid.cells.owned_global]
        faces = (args.open,)
        what = f"{name} of {args.phi} ({' x '.join(map(str, full.shape[::-1]))})"
    else:
        phi = grid.new_field("phi")
        X, Y, Z = grid.coordinates(grid.cells)
        phi.data[...] = Z - 0.6
        pc = rng.uniform([0.05, 0.05, 0.05], [0.95, 0.95, 0.5], (200, 3))
        pr = h * rng.uniform(2, 4, 200)
        for c, r in zip(pc, pr):
            phi.data[...] = np.maximum(phi.data, r - np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2
                                                            + (Z - c[2]) ** 2))
        faces = ("z_upper",)
        what = f"{args.leaf}^3 box, water below z = 0.6 with 200 pockets"
    phi.update_ghosts()
    t_refresh = best(phi.update_ghosts)[0]
    t_po, c_po, po = best(lambda: find_pockets(phi, faces))
    if old_pockets is not None:
        t_po0, c_po0, po0 = best(lambda: old_pockets.find_pockets(phi, faces))
        same_po = comm.allreduce(int(np.array_equal(po0.labels, po.labels)
                                     and np.array_equal(po0.table, po.table)), op=MPI.MIN)
    if comm.rank == 0:
        print(f"ranks {comm.size}; clusters: {len(pos)} bubbles in a {args.leaf}^3 leaf box; "
              f"pockets: {what}")
        print(f"find_clusters: {t_cl:.4f} s wall, {c_cl:.4f} s process ({count} clusters, "
              f"{cl.rounds} rounds) = {t_cl / t_ghost:.1f} x one ghost exchange "
              f"({t_ghost:.4f} s)")
        if old_clusters is not None:
            print(f"  at {args.before}: {t_cl0:.4f} s wall, {c_cl0:.4f} s process = "
                  f"{t_cl0 / t_cl:.2f} x / {c_cl0 / c_cl:.2f} x now (same labels and table: "
                  f"{bool(same_cl)})")
        print(f"find_pockets:  {t_po:.4f} s wall, {c_po:.4f} s process ({len(po.table)} "
              f"pockets, {po.rounds} rounds) = {t_po / t_refresh:.1f} x one ghost refresh of "
              f"phi ({t_refresh:.4f} s)")
        if old_pockets is not None:
            print(f"  at {args.before}: {t_po0:.4f} s wall, {c_po0:.4f} s process = "
                  f"{t_po0 / t_po:.2f} x / {c_po0 / c_po:.2f} x now (same labels and table: "
                  f"{bool(same_po)})")


def _best(comm, reps, fn, fresh):
    """(wall s, process s, result) of fn(fresh()): the best of reps calls after a warm-up, the
    max over the ranks each; fresh() makes the input (not timed)."""
    from mpi4py import MPI

    fn(fresh())
    wall, cpu = [], []
    for _ in range(reps):
        x = fresh()
        comm.Barrier()
        t, c = time.perf_counter(), time.process_time()
        out = fn(x)
        wall.append(comm.allreduce(time.perf_counter() - t, op=MPI.MAX))
        cpu.append(comm.allreduce(time.process_time() - c, op=MPI.MAX))
    return min(wall), min(cpu), out


def transfers(args):
    """The --transfers benchmark (module docstring)."""
    from types import SimpleNamespace

    from mpi4py import MPI

    from hybrid_mp.conversion import stage as S
    from hybrid_mp.conversion.transfer import bubble_air, write_clusters
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.phase import HALF_WIDTH
    from hybrid_mp.interface.pockets import _global_index, find_pockets

    rev = args.before_transfers
    old_t = _module_at(rev, "src/hybrid_mp/conversion/transfer.py",
                       kernels="src/hybrid_mp/kernels/conversion.py")
    old_s = _module_at(rev, "src/hybrid_mp/conversion/stage.py",
                       kernels="src/hybrid_mp/kernels/conversion.py")
    grid = Grid([1.0, 1.0, 1.0], args.leaf)
    comm, h = grid.comm, grid.h
    rng = np.random.default_rng(2)
    owned, origin = grid.cells.owned, grid.local_origin(grid.cells)
    X, Y, Z = grid.coordinates(grid.cells)
    phi = grid.new_field("phi")
    phi.data[...] = Z - 0.6
    small_c = rng.uniform([0.05, 0.05, 0.05], [0.95, 0.95, 0.5], (args.small, 3))
    small_r = h * rng.uniform(0.6, 0.9, args.small)
    for c, r in zip(small_c, small_r):
        phi.data[...] = np.maximum(phi.data, r - np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2
                                                        + (Z - c[2]) ** 2))
    phi.update_ghosts()
    # eq. 14: clusters of 30 bubbles 2.5 cells across, the stage's forbid and keep
    groups = []
    for c in rng.uniform([0.05, 0.05, 0.05], [0.95, 0.95, 0.52], (args.clusters, 3)):
        pos = c + rng.normal(0.0, 1.2 * h, (30, 3))
        radii = h * rng.uniform(0.3, 0.8, 30)
        groups.append((pos, radii, 3.0 * radii))
    forbid = np.zeros(phi.data.shape, dtype=bool)
    forbid[owned] = phi.owned > -HALF_WIDTH * h  # as near the open air

    def new_eq14(work):
        return work, write_clusters(work, owned, origin, h, 3, groups, comm, forbid=forbid,
                                    keep=S.KEEP)[2]

    def old_eq14(work):
        done = []
        for pos, radii, support in groups:
            new, _, got = old_t.bubbles_to_phi(work, owned, origin, h, 3, pos, radii, support,
                                               comm, forbid=forbid)
            target = float(bubble_air(radii, 3).sum())
            done.append(abs(got - target) <= S.KEEP * target)
            if done[-1]:
                work = new
        return work, np.array(done)

    t_new, c_new, (phi_new, ok_new) = _best(comm, args.reps, new_eq14, lambda: phi.data.copy())
    t_old, c_old, (phi_old, ok_old) = _best(comm, args.reps, old_eq14, lambda: phi.data.copy())
    same_eq14 = comm.allreduce(int(np.array_equal(phi_new, phi_old)
                                   and np.array_equal(ok_new, ok_old)), op=MPI.MIN)
    # pockets -> bubbles
    found = find_pockets(phi, ("z_upper",))
    small = found.table
    labels = found.labels
    leaf = SimpleNamespace(n=grid.n, origin=grid.origin, cells=grid.cells)
    me = SimpleNamespace(dim=3, h=h, iface=SimpleNamespace(phi_leaf=phi), leaf=leaf, grid=grid,
                         r_max_cells=0.8)
    nothing = {"label": np.empty(0, np.int64)}

    def new_pockets(work):
        pos, rad, air, cells = S.Conversion._pockets_to_bubbles(me, work, labels, small,
                                                                nothing, np.empty(0))
        return work.block()[owned].copy(), pos, rad

    def old_pockets(work):
        index = _global_index(grid, grid.cells)[0][owned]
        centres = grid.coordinates(grid.cells, ghosted=False)
        out_pos, out_rad = [np.zeros((0, 3))], [np.zeros(0)]
        for row in small:  # REV's stage._convert, step 3
            mine = old_s.Conversion._pocket_cells(me, labels, row["label"], work[owned])
            pos, rad, water = old_t.pocket_to_bubbles(work[owned], mine, 1, centres, index, h, 3,
                                                      row["volume"], 0.8 * h, comm)
            gone = comm.allreduce(old_t.air_volume(work[owned], h, 3)
                                  - old_t.air_volume(water, h, 3))
            out_pos.append(pos)
            out_rad.append(np.full(len(rad), float(old_t.bubble_radius(gone / len(rad), 3))))
            work[owned] = water
        return work[owned].copy(), np.concatenate(out_pos), np.concatenate(out_rad)

    tp_new, cp_new, (w_new, p_new, r_new) = _best(comm, args.reps, new_pockets,
                                                  lambda: S._Work(phi, owned))
    tp_old, cp_old, (w_old, p_old, r_old) = _best(comm, args.reps, old_pockets,
                                                  lambda: phi.data.copy())
    same_cells = comm.allreduce(int(np.array_equal(w_new, w_old)), op=MPI.MIN)
    same_pos = np.array_equal(p_new, p_old)
    radius_diff = float(np.max(np.abs(r_new / r_old - 1.0))) if len(r_old) else 0.0
    if comm.rank == 0:
        print(f"ranks {comm.size}; {args.leaf}^3 leaf box, water below z = 0.6; before = {rev}")
        print(f"eq. 14, {args.clusters} clusters of 30 bubbles ({int(ok_new.sum())} written): "
              f"write_clusters {t_new:.4f} s wall, {c_new:.4f} s process; at {rev} (one "
              f"bubbles_to_phi per cluster): {t_old:.4f} s wall, {c_old:.4f} s process = "
              f"{t_old / t_new:.2f} x / {c_old / c_new:.2f} x now (phi and the written "
              f"clusters identical: {bool(same_eq14)})")
        print(f"pockets -> bubbles, {len(small)} pockets of radius 0.6-0.9 cells ({len(p_new)} "
              f"bubbles): now {tp_new:.4f} s wall, {cp_new:.4f} s process; at {rev} (per "
              f"pocket): {tp_old:.4f} s wall, {cp_old:.4f} s process = {tp_old / tp_new:.2f} x "
              f"/ {cp_old / cp_new:.2f} x now (water cells identical: {bool(same_cells)}, "
              f"bubble positions identical: {same_pos}, radii within {radius_diff:.1e})")


def _module_at(rev, path, kernels="src/hybrid_mp/kernels/clusters.py"):
    """The module `path` as it was at git revision `rev`, with its kernel module
    (`from hybrid_mp.kernels import clusters as K`) also taken from `rev` (None if git cannot
    show them). Both are written to a temporary directory and imported from there (numba
    caches kernels by file)."""
    import importlib.util
    import subprocess
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    try:
        text, ktext = (subprocess.run(["git", "show", f"{rev}:{p}"], cwd=root, capture_output=True,
                                      text=True, check=True).stdout for p in (path, kernels))
    except (OSError, subprocess.CalledProcessError):
        return None
    where = Path(tempfile.mkdtemp(prefix=f"before_{rev}_"))
    (where / f"kernels_{rev}.py").write_text(ktext)
    (where / f"module_{rev}.py").write_text(text.replace(
        "from hybrid_mp.kernels import clusters as K", f"import kernels_{rev} as K"))
    sys.path.insert(0, str(where))
    spec = importlib.util.spec_from_file_location(f"module_{rev}", where / f"module_{rev}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


if __name__ == "__main__":
    main()
