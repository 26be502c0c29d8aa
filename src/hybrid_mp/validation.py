"""Validation cases that print their numbers beside the reference they are checked against.

    python -m hybrid_mp.validation kinematic              # Zalesak and deformation tables
    mpirun -n 2 python -m hybrid_mp.validation kinematic --quick

Each case is a scene plus overrides, run through the same driver as the command line; the
figures come from the run's own diagnostics. Output goes to output/validation/CASE.
"""

import argparse
import os
import sys
import time

from hybrid_mp.stack import init_petsc


def run_case(scene, sets, outdir):
    """Run `scene` with `sets` (KEY=VALUE strings) to its end; return (simulation, wall s)."""
    from hybrid_mp import driver

    args = argparse.Namespace(scene=scene, config=[], sets=list(sets), t_end=None, frames=None,
                              interval=None, checkpoint_every=None, steps=None)
    config = driver.resolve_config(args)
    driver.prepare_output(outdir, overwrite=True)
    sim, _ = driver.build(config, outdir, quiet=True)
    tic = time.perf_counter()
    sim.run()
    return sim, time.perf_counter() - tic


def kinematic(quick=False):
    """Area (2D) or volume (3D) of phi <= 0 at the end relative to the start: plain level set."""
    zalesak_res = (50, 100) if quick else (100, 200)
    deform_res = (32, 64) if quick else (64, 128)
    cases = [("zalesak", r, s) for r in zalesak_res for s in ("semi-lagrangian", "bfecc")]
    cases += [("deformation", r, s) for r in deform_res for s in ("semi-lagrangian", "bfecc")]
    rows = []
    for scene, res, scheme in cases:
        sets = [f"grid.resolution={res}", f"advection.scheme={scheme}"]
        outdir = os.path.join("output", "validation", f"{scene}-{res}-{scheme}")
        sim, wall = run_case(scene, sets, outdir)
        fig = sim.figures()
        rows.append((scene, res, scheme, sim.state.step, fig["levelset.volume_ratio"], wall))
    if sim.state.grid.comm.rank == 0:
        print("| scene | resolution | scheme | steps | final/initial | loss | reference | wall s |")
        print("|---|---|---|---|---|---|---|---|")
        for scene, res, scheme, steps, ratio, wall in rows:
            ref = "1 (exact: the shape returns)"
            print(f"| {scene} | {res} | {scheme} | {steps} | {max(ratio, 0.0):.4f} | "
                  f"{100 * (1 - max(ratio, 0.0)):.2f}% | {ref} | {wall:.1f} |")
        sys.stdout.flush()


CASES = {"kinematic": kinematic}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m hybrid_mp.validation")
    p.add_argument("case", choices=sorted(CASES))
    p.add_argument("--quick", action="store_true", help="coarser grids, for a fast check")
    args, petsc_args = p.parse_known_args(argv)
    init_petsc(petsc_args)
    CASES[args.case](quick=args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
