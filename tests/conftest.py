"""Shared test helpers. Parallel tests run a real `mpirun -n 2` subprocess with a timeout."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MPI_ENV = {
    "OMPI_ALLOW_RUN_AS_ROOT": "1",
    "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
    "OMPI_MCA_rmaps_base_oversubscribe": "1",
    "OMP_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


def run(args, nprocs=1, timeout=300, check=True, cwd=None):
    """Run `python ARGS` (under mpirun -n NPROCS when NPROCS > 1); return CompletedProcess."""
    env = dict(os.environ, **MPI_ENV)
    cmd = [sys.executable, *map(str, args)]
    if nprocs > 1:
        cmd = ["mpirun", "-n", str(nprocs), *cmd]
    try:
        proc = subprocess.run(
            cmd, env=env, cwd=cwd or ROOT, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"timed out after {timeout}s (a hang?): {' '.join(cmd)}\n{exc.stdout}\n{exc.stderr}")
    if check and proc.returncode != 0:
        pytest.fail(f"exit {proc.returncode}: {' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}")
    return proc


def one_line_error(proc):
    """The stderr of a finished `hybrid-mp` process that failed on bad input: exit status 2,
    one line starting "hybrid-mp: error: ", no traceback."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("hybrid-mp: error: "), err
    return err


def run_hybrid(args, nprocs=1, timeout=300, check=True):
    """Run the command line, `python -m hybrid_mp ARGS`."""
    return run(["-m", "hybrid_mp", *args], nprocs=nprocs, timeout=timeout, check=check)


def restarted_run(args, outdir, steps, nprocs=1, timeout=300):
    """Run `args` to the end into outdir/full, and again into outdir/part stopped after
    `steps` steps (a checkpoint every frame) and resumed from its checkpoint: the pair of run
    directories a restart test compares."""
    full, part = Path(outdir) / "full", Path(outdir) / "part"
    run_hybrid([*args, "--output", full], nprocs=nprocs, timeout=timeout)
    run_hybrid([*args, "--output", part, "--checkpoint-every", "1", "--steps", str(steps)],
               nprocs=nprocs, timeout=timeout)
    run_hybrid(["--restart", part, "--quiet"], nprocs=nprocs, timeout=timeout)
    return full, part


@pytest.fixture
def mpi_script(tmp_path):
    """Write a script into tmp_path and return a runner for it: runner(nprocs) -> stdout."""

    def make(source, name="script.py"):
        path = tmp_path / name
        path.write_text(source)

        def runner(nprocs=2, timeout=300, args=()):
            return run([path, *args], nprocs=nprocs, timeout=timeout).stdout

        return runner

    return make


def checkpoint(path):
    """A checkpoint as global numpy arrays: the newest one of a run directory, or a file.

    {"fields": {name: array} (every dataset under /fields, MAC components by their own
    names), "particles": {set: {"positions", "id", attribute...: arrays sorted by id}},
    "next_ids": {set: its id counter (sets of `state.particles`)}, "meta": {key: value} (the
    raw HDF5 attributes)}. The one checkpoint reader of the tests."""
    from hybrid_mp.io.checkpoint import latest_checkpoint
    from hybrid_mp.stack import h5py

    path = Path(path)
    if path.is_dir():
        path = latest_checkpoint(str(path))
    out = {"fields": {}, "particles": {}, "next_ids": {}}
    with h5py().File(path, "r") as f:
        f["fields"].visititems(lambda name, obj: out["fields"].__setitem__(name, obj[...])
                               if hasattr(obj, "shape") else None)
        for name, g in f.get("particles", {}).items():
            cols = {a: ds[...] for a, ds in g.items()}  # positions and the attributes
            order = np.argsort(cols["id"], kind="stable") if "id" in cols else slice(None)
            out["particles"][name] = {k: v[order] for k, v in cols.items()}
            if "next_id" in g.attrs:
                out["next_ids"][name] = int(g.attrs["next_id"])
        out["meta"] = {k: f["meta"].attrs[k] for k in f["meta"].attrs if k != "__kinds__"}
    return out


def simulate(scene, outdir, sets=(), overrides=None, steps=None, **flags):
    """Run `scene` in this process (one rank) to its end or `steps`; return the Simulation.
    The one in-process runner of the tests (`driver.simulation` with `run()`)."""
    from hybrid_mp.app import driver

    sim = driver.simulation(scene, outdir, sets=sets, overrides=overrides, steps=steps, **flags)
    sim.run()
    return sim


def escaped_in_frames(outdir):
    """The `escaped` particle sets of every frame of a run joined, sorted by id, with a "frame"
    column: each frame holds the air markers handed over since the previous frame, so this is
    every marker the run handed over (none is taken without an SPH stage)."""
    from hybrid_mp.stack import h5py

    parts = []
    for path in sorted((Path(outdir) / "frames").glob("*.h5")):
        with h5py().File(path, "r") as f:
            g = f["particles"]["escaped"]
            if int(g.attrs["count"]):
                cols = {k: g[k][...] for k in g}
                cols["frame"] = np.full(len(cols["positions"]), int(f.attrs["frame"]))
                parts.append(cols)
    if not parts:
        return {"positions": np.zeros((0, 3)), "id": np.zeros(0, dtype=np.int64),
                "frame": np.zeros(0, dtype=np.int64)}
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(out["id"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def start_hybrid(args, nprocs=2, preexec_fn=None, script=None):
    """Start `python -m hybrid_mp ARGS` (or `python SCRIPT ARGS`) under mpirun in the background."""
    import subprocess

    env = dict(os.environ, **MPI_ENV)
    head = [str(script)] if script else ["-m", "hybrid_mp"]
    cmd = ["mpirun", "-n", str(nprocs), sys.executable, *head, *map(str, args)]
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn)


def wait_for_steps(proc, outdir, steps, timeout=300):
    """Wait until a background run has logged `steps` steps in its diagnostics.csv."""
    import time

    path = Path(outdir) / "diagnostics.csv"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the run ended early (exit {proc.returncode}): {proc.communicate()}")
        if path.exists() and sum(1 for _ in open(path)) - 2 >= steps:  # header and step 0
            return
        time.sleep(0.1)
    proc.kill()
    pytest.fail(f"no {steps} steps within {timeout}s")


def finish(proc, timeout=300):
    """(exit status, stdout, stderr) of a background run; fail on a hang."""
    import subprocess

    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"timed out after {timeout}s (a hang?)\n{out}\n{err}")
    return proc.returncode, out, err


def rank_pids(proc):
    """The process ids of the ranks mpirun started (its children; Open MPI forks them itself)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == proc.pid:
                pids.append(int(entry))
    return sorted(pids)

