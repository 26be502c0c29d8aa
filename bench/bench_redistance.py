"""Eq. 14's write with its redistancing: the cluster's box against the whole block.

    python bench/bench_redistance.py [--leaf 128] [--clusters 1] [--reps 3]
    mpirun -n 2 python bench/bench_redistance.py

A `--leaf`^3 unit box (ghost width 4, the leaf grid's at one level) of water below z = 0.6;
`--clusters` clusters of 40 bubbles (radius 0.4-0.64 cells, in a box of 2.4 cells: the
conversion tests' CLUSTER at this resolution), the first across the middle of the box (where
2 and 3 ranks split it), written by `transfer.write_clusters` with the stage's keep and its
redistancing (`Conversion._redistance`: two reinitialisations per bisection trial, order 2,
band 8, interface cells held) in two ways in the same invocation: on the clusters' box and
its reach (the stage's now), and over the whole block with the box active (the stage's until
session 9: a copy of the block, the mask of the whole block, every kernel visiting every
cell). Prints the time of one write (MPI max, best of --reps after a warm-up; wall and
process seconds) and whether phi, the iso-values and the written flags are identical.
"""

import argparse

import numpy as np
from bench_conversion import _best  # (this directory)

from hybrid_mp.stack import init_petsc


ONLY_BOX = False  # (a profiling switch)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--leaf", type=int, default=128)
    p.add_argument("--clusters", type=int, default=1)
    p.add_argument("--reps", type=int, default=3)
    args = p.parse_args()
    init_petsc([])
    from types import SimpleNamespace

    from mpi4py import MPI

    from hybrid_mp.conversion import stage as S
    from hybrid_mp.conversion.transfer import write_clusters
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.reinit import Reinitializer

    grid = Grid([1.0, 1.0, 1.0], args.leaf, ghost=4)
    comm, h = grid.comm, grid.h
    owned, origin = grid.cells.owned, grid.local_origin(grid.cells)
    X, Y, Z = grid.coordinates(grid.cells)
    phi = grid.new_field("phi")
    phi.data[...] = Z - 0.6
    phi.update_ghosts()
    rng = np.random.default_rng(3)
    centres = [np.array([0.5, 0.5, 0.45])]
    centres += list(rng.uniform([0.1, 0.1, 0.1], [0.9, 0.9, 0.45], (args.clusters - 1, 3)))
    groups = []
    for c in centres:
        pos = c + rng.uniform(-1.2 * h, 1.2 * h, (40, 3))
        radii = h * rng.uniform(0.4, 0.64, 40)
        groups.append((pos, radii, 3.0 * radii))

    def stage():
        return SimpleNamespace(reinit=Reinitializer(grid, band=8.0, order=2), leaf=grid,
                               keep_interface=True, _scratch=None)

    box_stage, whole_stage = stage(), stage()

    def whole(block, region, box):  # the stage's _redistance before session 9
        me = whole_stage
        if me._scratch is None:
            me._scratch = grid.new_field("conversion_scratch", grid.cells)
        f = me._scratch
        f.data[...] = block
        mask = region.astype(np.uint8)
        for _ in range(S.REDISTANCE_PASSES):
            me.reinit.reinitialize(f, keep_interface=me.keep_interface, active=(1, mask))
        block[region] = f.data[region]

    def boxed(block, region, box):
        S.Conversion._redistance(box_stage, block, region, box)

    def write(redistance):
        def run(work):
            c, _, ok, _ = write_clusters(work, owned, origin, h, 3, groups, comm, keep=S.KEEP,
                                         redistance=redistance)
            return work, c, ok
        return run

    out = {}
    for name, fn in ((("box", boxed), ("whole block", whole)) if not ONLY_BOX else (("box", boxed), ("whole block", boxed))):
        out[name] = _best(comm, args.reps, write(fn), lambda: phi.data.copy())
    (tb, cb, (pb, c_b, ok_b)), (tw, cw, (pw, c_w, ok_w)) = out["box"], out["whole block"]
    same = comm.allreduce(int(np.array_equal(pb, pw) and np.array_equal(c_b, c_w)
                              and np.array_equal(ok_b, ok_w)), op=MPI.MIN)
    if comm.rank == 0:
        print(f"{args.leaf}^3 leaf box, {comm.size} rank(s), {len(groups)} cluster(s) of 40 "
              f"bubbles, written: {ok_b.tolist()}")
        print(f"write with the redistancing on the box:         {tb:.3f} s wall, {cb:.3f} s process")
        print(f"write with the redistancing of the whole block: {tw:.3f} s wall, {cw:.3f} s process")
        print(f"ratio {tw / tb:.1f} x wall, {cw / cb:.1f} x process; phi, iso-values and "
              f"written flags identical: {bool(same)}")


if __name__ == "__main__":
    main()
