"""cProfile of whole time steps of a scene, after warm-up steps (numba's cache, solver set-up).

    python bench/profile_step.py rising-bubble --warm 10 --steps 60     # 2D Hysing, 40 x 80
    python bench/profile_step.py pour --stage bubbles --warm 2 --steps 12 --set ...

Prints the mean and fastest wall time per step of the profiled steps after the first 10 of
them, then the functions by their own time (cProfile's tottime; its overhead inflates small
Python functions, so read it for where the time goes, and time changes without it). 1 rank.
`--stage NAME` profiles only that stage's step (the rest runs unprofiled) and also prints the
stage's mean wall and CPU seconds per step over steps 3 to --steps / 2 (run without the
profiler; the rest run with it) and the functions by cumulative time.
"""

import argparse
import cProfile
import io
import pstats
import tempfile
import time

import numpy as np

from hybrid_mp.stack import init_petsc


class _StepClock:
    """A schedule that notes the wall time after every step."""

    def __init__(self):
        self.t = []

    def start(self, sim):
        pass

    def next_time(self, sim):
        return float("inf")

    def after_step(self, sim):
        self.t.append(time.perf_counter())

    def finish(self, sim, completed):
        pass


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene")
    p.add_argument("--warm", type=int, default=10)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--stage", help="profile only this stage's step")
    args, rest = p.parse_known_args()
    init_petsc(rest)
    from hybrid_mp.app import driver

    out = tempfile.mkdtemp(prefix="profile_step_")
    driver.simulation(args.scene, out + "/warm", sets=args.sets, steps=args.warm,
                      frames=1).run()
    sim = driver.simulation(args.scene, out + "/run", sets=args.sets, steps=args.steps,
                            frames=1)
    if args.stage:
        return _profile_stage(sim, args)
    clock = _StepClock()
    sim.schedules.append(clock)
    prof = cProfile.Profile()
    prof.enable()
    sim.run()
    prof.disable()
    d = np.diff(clock.t[10:])
    print(f"{args.scene}: steps 11-{args.steps}: mean {d.mean() * 1e3:.1f} ms per step, "
          f"fastest {d.min() * 1e3:.1f} (under cProfile)")
    text = io.StringIO()
    pstats.Stats(prof, stream=text).sort_stats("tottime").print_stats(args.top)
    print(text.getvalue())


def _profile_stage(sim, args):
    """Time one stage's step: its first half of the steps plain (wall, CPU), the second half
    under cProfile."""
    stage = next((s for s in sim.stages if s.name == args.stage), None)
    if stage is None:
        raise SystemExit(f"no stage {args.stage!r}: {', '.join(s.name for s in sim.stages)}")
    prof = cProfile.Profile()
    wall, cpu, plain = [], [], args.steps // 2
    step = stage.step

    def timed(state, dt):
        profiled = len(wall) >= plain
        t, c = time.perf_counter(), time.process_time()
        if profiled:
            prof.enable()
        step(state, dt)
        if profiled:
            prof.disable()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)

    stage.step = timed
    sim.run()
    figures = stage.figures()
    w, c = wall[2:plain], cpu[2:plain]  # the first two load numba's cache
    print(f"{args.scene}: stage {args.stage}, steps 3-{plain} unprofiled: mean "
          f"{np.mean(w) * 1e3:.1f} ms wall, {np.mean(c) * 1e3:.1f} ms CPU per step (fastest "
          f"{min(w) * 1e3:.1f} / {min(c) * 1e3:.1f}); last figures {figures}")
    for key in ("tottime", "cumulative"):
        text = io.StringIO()
        pstats.Stats(prof, stream=text).sort_stats(key).print_stats(args.top)
        print(text.getvalue())


if __name__ == "__main__":
    main()
