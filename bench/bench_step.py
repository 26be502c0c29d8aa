"""Benchmark of whole time steps, stage by stage: the 3D rising bubble and the pour.

    python bench/bench_step.py                      # bubble 64^3 and 128^3, 1 and 2 ranks, pour
    python bench/bench_step.py --cases bubble:64:2 pour:64:2 --set pressure.amg_reuse=4
    python bench/bench_step.py --cases bubble:128:2 -- -pressure_pc_hypre_boomeramg_P_max 2
    python bench/bench_step.py --cases bubble:64:1 --baseline OLD/src   # before/after at once

A case is SCENE:SIZE:RANKS. bubble = run/rising-bubble-3d.toml on the unit cube
(`--set "domain.size=[1,1,1]" --set grid.resolution=SIZE`); pour = run/pour.toml at base SIZE
with one level (`--set grid.resolution=SIZE --set grid.levels=1`), restarted from a checkpoint
taken once the jet is in the pool (`--pour-time`, 0.2 s by default; made on the first use,
kept in --cache); plume = that pour restart with the conversion on and a bubble plume
seeded under the jet in its first step: `--plume` bubbles (40,000 by default, the seed's
count) from the box source (bubbles.source = "box", x and z 0.1-0.3 m, y 0.02-0.12 m: the
pool under the jet, whose surface is at 0.15 m), radius 0.3-0.4 leaf cells, all born within
1e-4 s of the checkpoint's time (`plume_sets` below; docs/performance.md); `--pour-time 0`
starts both from t = 0 instead (the pool before the jet reaches it). Each case runs `--steps` steps (12) under `mpirun -n RANKS` with `-log_view`
and reports the mean over steps 3 to 12 (the first two load numba's cache and build the
solver): wall time of the step, of each stage (the `levelset` and `flow` log stages), of the
events inside them (velocity and phi advection, reinitialisation, projection), BoomerAMG
set-up and solve and the CG iterations, and the peak resident memory of each rank
(getrusage ru_maxrss), and the CPU seconds of the step (process time, MPI max; on a shared
machine the steadier figure); the bubble and conversion stages' wall and CPU seconds and their
shares of the step, and the bubbles alive. Extra `--set KEY=VALUE` go to every run; arguments after `--` are PETSc
options. Writes bench/results/step_<commit>_<tag>.md (the table) and .json (per-step rows), and
each case's -log_view next to them. Times are wall seconds, MPI max over ranks per step.
`--baseline SRC` (the src/ of another checkout: `git archive REV src | tar -x -C OLD`) runs
every case first on that tree (PYTHONPATH), then on this one, so a change is measured as a
ratio within one invocation; the header gives the load average before and after.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES = {
    "bubble": ["rising-bubble-3d", "--set", "domain.size=[1.0,1.0,1.0]"],
    "pour": ["pour", "--set", "grid.levels=1"],
}
FIRST, LAST = 3, 12  # the steps averaged
PLUME_BOX = ([0.1, 0.02, 0.1], [0.3, 0.12, 0.3])  # the pour's pool under the jet (m)
PLUME_RADIUS = (0.3, 0.4)  # leaf cells


def plume_sets(count, size, t0):
    """The --set arguments of the plume case: `count` bubbles from the box source, born in
    (t0, t0 + 1e-4] (the first step after the restart), and the conversion on."""
    h_leaf = 0.4 / (2 * size)  # pour.toml's 0.4 m box, one level
    r = [PLUME_RADIUS[0] * h_leaf, PLUME_RADIUS[1] * h_leaf]
    keys = {"bubbles.source": '"box"', "bubbles.source_lower": str(PLUME_BOX[0]),
            "bubbles.source_upper": str(PLUME_BOX[1]), "bubbles.source_rate": f"{count / 1e-4:g}",
            "bubbles.source_radius": f"[{r[0]!r}, {r[1]!r}]",
            "bubbles.source_t_start": repr(t0), "bubbles.source_t_stop": repr(t0 + 1e-4),
            "conversion.enabled": "true"}
    return [x for k, v in keys.items() for x in ("--set", f"{k}={v}")]


# -- the worker: one run inside mpirun --------------------------------------------------------
class _Recorder:
    """A schedule that keeps each step's diagnostics row and the event seconds so far."""

    def __init__(self):
        self.rows = []
        self.cpu = time.process_time()
        self.stage_cpu = {}

    def start(self, sim):
        for stage in sim.stages:  # each stage's CPU seconds of the step
            stage.step = self._timed(stage.name, stage.step)

    def _timed(self, name, step):
        def timed(state, dt):
            c = time.process_time()
            step(state, dt)
            self.stage_cpu[name] = time.process_time() - c
        return timed

    def next_time(self, sim):
        return float("inf")

    def after_step(self, sim):
        from hybrid_mp.core.profiling import event_seconds

        row = sim.figures()
        row.update({f"event.{k}": v for k, v in event_seconds().items()})
        now = time.process_time()  # this rank's CPU seconds of the step (steadier under load)
        row["cpu_step"], self.cpu = now - self.cpu, now
        row.update({f"{k}.cpu": v for k, v in self.stage_cpu.items()})
        self.rows.append(row)

    def finish(self, sim, completed):
        pass


def worker(out_json, cli_args):
    from hybrid_mp.app import cli
    from hybrid_mp.stack import init_petsc

    ours, petsc_args = cli.split_argv(cli_args)
    PETSc = init_petsc(petsc_args)
    PETSc.Log.begin()
    from hybrid_mp.app import driver

    args = cli._parser().parse_args(ours)  # the command line's own parser
    restart = driver.find_restart(args.restart) if args.restart else None
    sim = driver.simulation(args.scene, args.output, sets=args.sets, steps=args.steps,
                            restart=restart, t_end=args.t_end, frames=args.frames)
    rec = _Recorder()
    sim.schedules.append(rec)
    sim.run()
    comm = sim.state.grid.comm
    rows = comm.gather(rec.rows, root=0)
    rss = comm.gather(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, root=0)
    if comm.rank == 0:
        with open(out_json, "w") as f:
            json.dump({"rows": rows, "rss_mb": rss, "cells": sim.state.grid.cells.global_shape},
                      f)


# -- the driver ---------------------------------------------------------------------------------
def commit():
    try:
        out = subprocess.run(["git", "-C", HERE, "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", HERE, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def mpirun(ranks, argv, timeout, src=None):
    """Run `python argv` on `ranks` ranks; src: the src/ of another tree to import instead."""
    cmd = [sys.executable] + argv
    if ranks > 1:
        cmd = ["mpirun", "--oversubscribe", "-n", str(ranks)] + (["-x", "PYTHONPATH"] if src
                                                                  else []) + cmd
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    if src:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    print("#", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, env=env, check=True, timeout=timeout)


def pour_checkpoint(size, t, cache, timeout):
    """A checkpoint of the pour at base `size`, one level, at time t (made once, 1 rank)."""
    path = os.path.join(cache, f"pour_{size}_L1_t{t:g}")
    if not reaches(path, t):
        argv = ["-m", "hybrid_mp", *SCENES["pour"], "--set", f"grid.resolution={size}",
                "--t-end", str(t), "--frames", "1", "--output", path, "--overwrite",
                "--quiet"]
        mpirun(1, argv, timeout)
    return path


def reaches(run, t):
    """Whether a run directory holds a checkpoint at time t (a run stopped early, by a
    timeout, leaves one short of it and is made again)."""
    from hybrid_mp.errors import UsageError

    try:
        return checkpoint_time(run) >= t - 1e-9
    except UsageError:  # no run, or no checkpoint in it
        return False


def checkpoint_time(run):
    """The simulated time of a run directory's latest checkpoint."""
    from hybrid_mp.app.driver import find_restart
    from hybrid_mp.io.checkpoint import checkpoint_meta

    return float(checkpoint_meta(find_restart(run))["time"])


def summarise(data):
    """Mean over steps FIRST..LAST of the per-step MPI max of each figure."""
    rows = data["rows"]  # [rank][step] -> dict
    nsteps = len(rows[0])
    keep = [i for i in range(nsteps) if FIRST <= i + 1 <= LAST]

    def per_step(key):
        return [max(r[i].get(key, 0.0) or 0.0 for r in rows) for i in range(nsteps)]

    def mean(key):
        v = per_step(key)
        return sum(v[i] for i in keep) / len(keep)

    def mean_delta(key):  # events are cumulative: seconds in step i = e[i] - e[i-1]
        per_rank = [[r[i].get(key, 0.0) - (r[i - 1].get(key, 0.0) if i else 0.0)
                     for i in range(nsteps)] for r in rows]
        return sum(max(p[i] for p in per_rank) for i in keep) / len(keep)

    out = {"step": mean("wall_step"), "cpu_step": mean("cpu_step"), "levelset": mean("levelset.wall"), "flow": mean("flow.wall"),
           "setup": mean("flow.setup_s"), "solve": mean("flow.solve_s"),
           "its": sum(per_step("flow.iterations")[i] for i in keep) / len(keep),
           "its_max": max(per_step("flow.iterations")[i] for i in keep),
           "dt": sum(per_step("dt")[i] for i in keep) / len(keep),
           "rss_mb": max(data["rss_mb"]), "rss_all": data["rss_mb"], "steps": len(keep)}
    dt, div = per_step("dt"), per_step("flow.div_max")
    out["dt_div"] = max(dt[i] * div[i] for i in keep)  # the largest relative volume change
    out["rebuilds"] = sum(per_step("flow.amg_rebuilt")[i] for i in keep)
    for name in ("advect_velocity", "advect_scalar", "reinitialize", "projection", "viscosity"):
        out[name] = mean_delta(f"event.{name}")
    out["has_viscosity"] = any("event.viscosity" in r for r in rows[0])  # older trees: no event
    out["visc_its"] = sum(per_step("flow.viscous_iterations")[i] for i in keep) / len(keep)
    out["flow_rest"] = out["flow"] - out["advect_velocity"] - out["projection"]
    for name in ("bubbles", "conversion"):
        out[name] = mean(f"{name}.wall")
        out[f"{name}_cpu"] = mean(f"{name}.cpu")
    out["bubbles_alive"] = mean("bubbles.alive")
    out["conversions"] = sum(per_step("conversion.to_levelset")[i] + per_step("conversion.to_bubbles")[i]
                             for i in keep)
    for name in ("find_pockets", "find_clusters", "write_clusters", "pockets_to_bubbles",
                 "conversion_write"):
        out[name] = mean_delta(f"event.{name}")
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "--worker":
        return worker(argv[1], argv[2:])
    petsc = []
    if "--" in argv:
        i = argv.index("--")
        argv, petsc = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+",
                   default=["bubble:64:1", "bubble:64:2", "bubble:128:1", "bubble:128:2",
                            "pour:64:1", "pour:64:2"])
    p.add_argument("--steps", type=int, default=LAST)
    p.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    p.add_argument("--pour-time", type=float, default=0.2)
    p.add_argument("--plume", type=int, default=40000, help="bubbles seeded by the plume case")
    p.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "hybrid_mp_bench_step"))
    p.add_argument("--tag", default="", help="name of this variant in the result file names")
    p.add_argument("--timeout", type=float, default=3600.0)
    p.add_argument("--baseline", metavar="SRC",
                   help="src/ of another checkout: run every case on it first, then on this "
                        "tree, so both are measured in one invocation")
    p.add_argument("--this", metavar="SRC",
                   help="src/ to run as this tree (e.g. a `git archive` snapshot, so the tree "
                        "can change while the benchmark runs)")
    args = p.parse_args(argv)
    sets = [x for kv in args.sets for x in ("--set", kv)]
    rev = commit()
    results = os.path.join(HERE, "results")
    os.makedirs(results, exist_ok=True)
    stem = os.path.join(results, f"step_{rev}" + (f"_{args.tag}" if args.tag else ""))
    os.makedirs(args.cache, exist_ok=True)
    lines, raw = [], {}
    load = [os.getloadavg()[0]]
    this = os.path.abspath(args.this) if args.this else None
    trees = [("baseline", os.path.abspath(args.baseline)), ("this", this)] if args.baseline \
        else [("", this)]
    for case, (tree, src) in [(c, t) for c in args.cases for t in trees]:
        scene, size, ranks = case.split(":")
        size, ranks = int(size), int(ranks)
        if scene in ("pour", "plume") and args.pour_time > 0:  # the scene and its grid come
            path = pour_checkpoint(size, args.pour_time, args.cache, args.timeout)  # from the
            start = ["--restart", path, "--t-end", "1.0"]  # checkpoint
            if scene == "plume":
                start += plume_sets(args.plume, size, checkpoint_time(path))
        elif scene in ("pour", "plume"):  # --pour-time 0: a fresh start (the jet not yet in)
            start = [*SCENES["pour"], "--set", f"grid.resolution={size}", "--t-end", "1.0"]
            if scene == "plume":
                start += plume_sets(args.plume, size, 0.0)
        else:
            start = [*SCENES[scene], "--set", f"grid.resolution={size}"]
        run = ["-m", "hybrid_mp", *start, *sets, "--steps", str(args.steps), "--frames", "1"]
        with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
            out_json = os.path.join(tmp, "rows.json")
            log = f"{stem}_{scene}{size}_n{ranks}_log_view.txt"
            cli = [a for a in run[2:]] + ["--output", os.path.join(tmp, "run"), "--quiet",
                                          *petsc, "-log_view", f":{log}"]
            t0 = time.time()
            if tree:
                log = log.replace("_log_view", f"_{tree}_log_view")
                cli[-1] = f":{log}"
            mpirun(ranks, [os.path.abspath(__file__), "--worker", out_json, *cli], args.timeout,
                   src)
            with open(out_json) as f:
                data = json.load(f)
        s = summarise(data)
        s["run_s"] = time.time() - t0
        raw[f"{case}:{tree}" if tree else case] = {"summary": s, "rows": data["rows"][0],
                                                   "command": run, "src": src}
        lines.append((scene, size, ranks, tree, s))
        print(f"# {case}: {json.dumps(s)}", file=sys.stderr, flush=True)
    head = ("case", "ranks", "step s", "step CPU s", "levelset s", "advect phi s", "reinit s", "flow s",
            "advect u s", "projection s", "AMG setup s", "AMG solve s", "CG its (max)",
            "flow rest s", "viscosity s", "visc its", "AMG builds", "max dt|div u|", "dt", "peak RSS/rank MB")
    table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for scene, size, ranks, tree, s in lines:
        name = f"{scene} {size}^3" + (" L=1" if scene in ("pour", "plume") else "") + \
            (f" ({tree})" if tree else "")
        cells = (name, str(ranks), f"{s['step']:.3f}", f"{s['cpu_step']:.3f}", f"{s['levelset']:.3f}",
                 f"{s['advect_scalar']:.3f}", f"{s['reinitialize']:.3f}", f"{s['flow']:.3f}",
                 f"{s['advect_velocity']:.3f}", f"{s['projection']:.3f}", f"{s['setup']:.3f}",
                 f"{s['solve']:.3f}", f"{s['its']:.1f} ({s['its_max']:.0f})",
                 f"{s['flow_rest']:.3f}",
                 f"{s['viscosity']:.3f}" if s["has_viscosity"] else "n/a",
                 f"{s['visc_its']:.1f}", f"{s.get('rebuilds', float('nan')):.0f}",
                 f"{s['dt_div']:.1e}", f"{s['dt']:.2e}",
                 " / ".join(f"{m:.0f}" for m in s["rss_all"]))
        table.append("| " + " | ".join(cells) + " |")
    head2 = ("case", "ranks", "step s", "step CPU s", "bubbles alive", "bubbles s (CPU s)",
             "bubbles share", "conversion s (CPU s)", "conversion share (CPU share)",
             "conversions", "find_pockets s", "find_clusters s", "write_clusters s",
             "pockets_to_bubbles s", "conversion_write s")
    table += ["", "| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
    for scene, size, ranks, tree, s in lines:
        name = f"{scene} {size}^3" + (" L=1" if scene in ("pour", "plume") else "") + \
            (f" ({tree})" if tree else "")
        cells = (name, str(ranks), f"{s['step']:.3f}", f"{s['cpu_step']:.3f}",
                 f"{s['bubbles_alive']:.0f}", f"{s['bubbles']:.3f} ({s['bubbles_cpu']:.3f})",
                 f"{100 * s['bubbles'] / s['step']:.1f}%",
                 f"{s['conversion']:.3f} ({s['conversion_cpu']:.3f})",
                 f"{100 * s['conversion'] / s['step']:.1f}% "
                 f"({100 * s['conversion_cpu'] / s['cpu_step']:.1f}%)",
                 f"{s['conversions']:.0f}",
                 *(f"{s[k]:.3f}" for k in ("find_pockets", "find_clusters", "write_clusters",
                                           "pockets_to_bubbles", "conversion_write")))
        table.append("| " + " | ".join(cells) + " |")
    load.append(os.getloadavg()[0])
    base = f"; baseline: {os.path.abspath(args.baseline)}" if args.baseline else ""
    header = (f"commit {rev}{base}; mean over steps {FIRST}-{LAST}; extra: "
              f"{' '.join(args.sets) or '-'} {' '.join(petsc)}; load average (1 min) before "
              f"{load[0]:.1f}, after {load[1]:.1f}")
    same = _agreement(raw) if args.baseline else []
    text = header + "\n\n" + "\n".join(table + same) + "\n"
    with open(stem + ".md", "w") as f:
        f.write(text)
    with open(stem + ".json", "w") as f:
        json.dump(raw, f, indent=1)
    print(text)


def _agreement(raw):
    """Lines saying how far each case's per-step figures (dt, the bubbles alive, every
    conversion column but the timings) on this tree are from the baseline's."""
    out = [""]
    for key in raw:
        if not key.endswith(":baseline") or key[: -len("baseline")] + "this" not in raw:
            continue
        a, b = raw[key]["rows"], raw[key[: -len("baseline")] + "this"]["rows"]
        names = [k for k in a[0] if k == "dt" or k == "bubbles.alive" or
                 (k.startswith("conversion.") and k not in ("conversion.wall", "conversion.cpu"))]
        worst, where = 0.0, "-"
        for ra, rb in zip(a, b):
            for k in names:
                x, y = float(ra.get(k, 0.0)), float(rb.get(k, 0.0))
                d = abs(x - y) / max(abs(x), abs(y), 1e-300) if x != y else 0.0
                if d > worst:
                    worst, where = d, f"{k} at step {ra['step']}"
        out.append(f"{key[: -len(':baseline')]}: this tree vs the baseline over {len(a)} steps, "
                   f"largest relative difference of dt, bubbles.alive and the conversion "
                   f"columns: {worst:.1e} ({where})")
    return out


if __name__ == "__main__":
    main()
