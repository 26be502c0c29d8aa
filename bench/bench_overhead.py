"""The per-step helpers this tree's overhead work touched, timed one by one on a real state:
Hysing case 1 at 1/40 after `--steps` steps (the bubble deformed), 1 rank.

    python bench/bench_overhead.py                        # this tree
    PYTHONPATH=OLD/src python bench/bench_overhead.py     # another tree's src, the same calls

Each line: the call, its best mean over 5 repeats of `--calls` calls, in microseconds. The
calls exist in both trees (they are what a step calls), so two invocations side by side
compare the trees; a shared machine moves both alike within a minute.
"""

import argparse
import tempfile
import timeit

from hybrid_mp.stack import init_petsc


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--calls", type=int, default=200)
    a = p.parse_args()
    init_petsc([])
    import hybrid_mp
    from hybrid_mp.app import driver
    from hybrid_mp.core.probes import contour_length

    sim = driver.simulation("rising-bubble", tempfile.mkdtemp(prefix="bench_overhead_"),
                            steps=a.steps, frames=1)
    sim.run()
    state = sim.state
    g, phi, vel = state.grid, state.fields["phi"], state.velocity
    flow = next(s for s in sim.stages if s.name == "flow")
    probe = sim.probes[0]
    beta = flow._beta(state)
    it = state.interface
    cases = {
        "BubbleMetrics.figures": lambda: probe.figures(state),
        "  contour_length": lambda: contour_length(phi.data, g.cells.owned_offset,
                                                   g.cells.own_shape, g.h),
        "TwoPhaseFlow._fastest_face": lambda: flow._fastest_face(g, vel, beta, phi),
        "Grid.cells_beside_faces (y)": lambda: g.cells_beside_faces(phi.data, 1),
        "Interface.update_mask": it.update_mask,
        "Simulation.figures (a diagnostics row)": sim.figures,
    }
    print(f"# {hybrid_mp.__file__}; Hysing 1/40 after {a.steps} steps; best of 5 x {a.calls}")
    for name, fn in cases.items():
        t = min(timeit.repeat(fn, number=a.calls, repeat=5)) / a.calls
        print(f"{name:40s} {t * 1e6:9.1f} us")


if __name__ == "__main__":
    main()
