"""The Slurm job script: with `srun` played by mpirun (it checks the MPI world size against the
allocation before the run, runs the scene, and resubmits a run the time-limit signal stopped,
`sbatch` played by a recorder), and submitted with sbatch to a real one-node Slurm on this
machine (scripts/slurm_localhost.sh sets it up from Debian's packages)."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import MPI_ENV, ROOT

SCRIPT = ROOT / "slurm" / "hybrid_mp.sbatch"


def fake_srun(tmp_path, ranks):
    """An `srun` that starts `ranks` MPI ranks whatever the allocation says."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    srun = bin_dir / "srun"
    srun.write_text(f'#!/bin/sh\nshift\nexec mpirun -n {ranks} "$@"\n')  # drop --mpi=...
    srun.chmod(0o755)
    return bin_dir


def fake_sbatch(bin_dir):
    """An `sbatch` that records its arguments, one line per call."""
    sbatch = bin_dir / "sbatch"
    sbatch.write_text('#!/bin/sh\necho "$*" >> "$SBATCH_LOG"\n')
    sbatch.chmod(0o755)


def job_env(tmp_path, srun_ranks, ntasks):
    env = dict(os.environ, **MPI_ENV, SLURM_NTASKS=str(ntasks), SLURM_SUBMIT_DIR=str(ROOT),
               HYBRID_MP_PYTHON=sys.executable, SBATCH_LOG=str(tmp_path / "sbatch.log"))
    bin_dir = fake_srun(tmp_path, srun_ranks)
    fake_sbatch(bin_dir)
    env["PATH"] = f"{bin_dir}:{env['PATH']}"
    return env


def run_job(tmp_path, srun_ranks, ntasks, *args):
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)],
                          env=job_env(tmp_path, srun_ranks, ntasks), capture_output=True,
                          text=True, timeout=300)


@pytest.mark.mpi
def test_job_script_runs_a_scene_on_the_allocation(tmp_path):
    out = tmp_path / "run"
    proc = run_job(tmp_path, 2, 2, "zalesak", "--set", "grid.resolution=20", "--steps", "2",
                   "--output", out)
    assert proc.returncode == 0, proc.stderr
    assert (out / "zalesak.xdmf").exists()


@pytest.mark.mpi
def test_job_script_refuses_a_world_size_mismatch(tmp_path):
    out = tmp_path / "run"
    proc = run_job(tmp_path, 1, 2, "zalesak", "--output", out)
    assert proc.returncode != 0
    assert "MPI world size 1 != SLURM_NTASKS 2" in proc.stderr
    assert not out.exists()


@pytest.fixture(scope="module")
def slurm():
    """A running one-node Slurm with at least the 2 CPUs the jobs ask for. As root,
    scripts/slurm_localhost.sh is always run (it installs Debian's slurmctld, slurmd and munge if
    missing, and restarts daemons that run another configuration); otherwise an existing Slurm
    is used, and without one the tests are skipped. Under CI it must work. Daemons the fixture
    started are stopped after the module: left running, a munged killed from outside leaves a
    stale socket that makes every later MPI start wait ~2.3 s (PMIx's munge retries)."""
    script = ["bash", str(ROOT / "scripts" / "slurm_localhost.sh")]
    started = False
    if os.geteuid() == 0:
        started = subprocess.run(["pgrep", "-x", "slurmctld"], capture_output=True).returncode != 0
        proc = subprocess.run(script, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    elif not (shutil.which("sinfo") and subprocess.run(["sinfo", "-h"]).returncode == 0):
        if os.environ.get("CI"):
            pytest.fail("no running Slurm and not root: scripts/slurm_localhost.sh needs root")
        pytest.skip("no running Slurm and not root: scripts/slurm_localhost.sh needs root")
    cpus = subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True).stdout
    assert int(cpus.split()[0]) >= 2, f"the Slurm node has {cpus.strip()} CPUs; the jobs need 2"
    yield True
    if started:
        subprocess.run(script + ["stop"], capture_output=True, timeout=120)


def job_state(job):
    """`squeue`'s state and reason for `job` (e.g. 'PENDING Resources'), for failure messages."""
    proc = subprocess.run(["squeue", "-h", "-j", job, "-o", "%T %r"], capture_output=True,
                          text=True)
    return proc.stdout.strip() or proc.stderr.strip()


def submit(tmp_path, *args, sbatch_options=(), env=None):
    """sbatch slurm/hybrid_mp.sbatch ARGS on 2 tasks; returns (job id, its output file)."""
    env = dict(os.environ, **MPI_ENV, HYBRID_MP_PYTHON=sys.executable, **(env or {}))
    out = tmp_path / "job-%j.out"
    proc = subprocess.run(["sbatch", "--parsable", "--ntasks=2", f"--chdir={ROOT}",
                           f"--output={out}", *sbatch_options, str(SCRIPT), *map(str, args)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    job = proc.stdout.strip().split(";")[0]
    return job, tmp_path / f"job-{job}.out"


def wait_for(job, timeout):
    """Wait until Slurm no longer lists `job` (finished, failed or cancelled)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        listed = subprocess.run(["squeue", "-h", "-j", job], capture_output=True, text=True)
        if job not in listed.stdout:
            return
        time.sleep(1)
    state = job_state(job)
    subprocess.run(["scancel", job])
    pytest.fail(f"Slurm job {job} still listed after {timeout} s ({state})")


@pytest.mark.mpi
def test_a_real_slurm_job_runs_the_scene(slurm, tmp_path):
    run = tmp_path / "run"
    job, log = submit(tmp_path, "zalesak", "--set", "grid.resolution=20", "--steps", "3",
                      "--output", run, sbatch_options=["--time=00:10:00"])  # > USR1@300
    wait_for(job, 240)
    text = log.read_text() if log.exists() else "(no job output)"
    assert (run / "zalesak.xdmf").exists(), text
    assert list((run / "checkpoints").glob("checkpoint_*.h5")), text


def slurm_jobs():
    """Ids of the jobs Slurm lists (pending or running); asks again while squeue fails (a busy
    controller), so an empty answer means no job."""
    for _ in range(30):
        proc = subprocess.run(["squeue", "-h", "-o", "%i"], capture_output=True, text=True)
        if proc.returncode == 0:
            return set(proc.stdout.split())
        time.sleep(1)
    pytest.fail(f"squeue kept failing: {proc.stderr}")


@pytest.mark.mpi
def test_slurm_signals_the_job_and_its_resubmission_finishes_the_run(slurm, tmp_path):
    """Slurm delivers SIGUSR1 to the job's tasks (`scancel --signal`, what `--signal` makes
    Slurm do before a time limit: its timing is only known to within a minute, so the test
    sends it itself once the run is under way); the job checkpoints, exits 75 and resubmits
    itself with --restart, and the resubmitted job finishes the run."""
    import csv

    from hybrid_mp.io.checkpoint import checkpoint_meta, latest_checkpoint

    run, t_end = tmp_path / "run", 628.0
    before = slurm_jobs()
    job, first_log = submit(tmp_path, "zalesak", "--set", "grid.resolution=300", "--t-end",
                            t_end, "--frames", "4", "--output", run,
                            sbatch_options=["--time=00:10:00", "--signal=USR1@30"],
                            env={"HYBRID_MP_SIGNAL": "USR1@30", "HYBRID_MP_RESUBMITS": "2"})
    table = run / "diagnostics.csv"
    t0 = time.monotonic()
    while not (table.exists() and len(table.read_text().splitlines()) > 20):
        assert time.monotonic() - t0 < 300, f"the run did not start in 5 minutes ({job_state(job)})"
        time.sleep(0.5)
    subprocess.run(["scancel", "--signal=USR1", job], check=True)
    while slurm_jobs() - before and time.monotonic() - t0 < 900:
        time.sleep(2)
    logs = [first_log] + sorted(tmp_path.glob("hybrid_mp-*.out"))
    text = "\n".join(f"== {p.name}\n{p.read_text()}" for p in logs if p.exists())
    assert not slurm_jobs() - before, "the jobs did not end in 15 minutes\n" + text
    assert "stopped by SIGUSR1" in first_log.read_text(), text
    assert len([p for p in logs if p.exists()]) == 2, text  # the resubmitted job ran
    assert checkpoint_meta(latest_checkpoint(str(run)))["time"] == pytest.approx(t_end), text
    with open(table) as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == list(range(steps[-1] + 1)), "the diagnostics table is not continuous"


def rank_descendants(pid):
    """Process ids below `pid` running hybrid_mp (the ranks under bash -> srun -> mpirun)."""
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
                cmd = open(f"/proc/{entry}/cmdline").read()
            except OSError:
                continue
            children.setdefault(ppid, []).append((int(entry), cmd))
    found, todo = [], [pid]
    while todo:
        for child, cmd in children.get(todo.pop(), []):
            todo.append(child)
            if "hybrid_mp" in cmd and "mpirun" not in cmd:
                found.append(child)
    return found


@pytest.mark.mpi
def test_time_limit_signal_checkpoints_and_the_job_resubmits_itself(tmp_path):
    """SIGUSR1 to every task (what `#SBATCH --signal=USR1@300` makes Slurm do) ends the step
    with a checkpoint and status 75; the script then submits `--restart DIR`, and that job
    finishes the run."""
    from conftest import finish, wait_for_steps

    out = tmp_path / "run"
    args = ["deformation", "--set", "grid.resolution=24", "--t-end", "1.5", "--frames", "6",
            "--output", out]
    env = job_env(tmp_path, 2, 2)
    env["HYBRID_MP_RESUBMITS"] = "3"
    proc = subprocess.Popen(["bash", str(SCRIPT), *map(str, args)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    wait_for_steps(proc, out, 5)
    for pid in rank_descendants(proc.pid):
        os.kill(pid, signal.SIGUSR1)
    status, _, err = finish(proc)
    assert status == 0, err  # the job itself ends well: it handed the run on
    assert "stopped by SIGUSR1" in err
    (submitted,) = (tmp_path / "sbatch.log").read_text().splitlines()
    words = submitted.split()
    assert words[-3:] == [str(SCRIPT), "--restart", str(out)]
    assert "--ntasks=2" in words and "--export=ALL,HYBRID_MP_RESUBMITS=2" in words

    env["HYBRID_MP_RESUBMITS"] = "2"  # the resubmitted job
    proc = subprocess.run(["bash", str(SCRIPT), "--restart", str(out)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    from hybrid_mp.io.checkpoint import checkpoint_meta, latest_checkpoint

    assert checkpoint_meta(latest_checkpoint(str(out)))["time"] == pytest.approx(1.5, rel=1e-12)
    assert len((tmp_path / "sbatch.log").read_text().splitlines()) == 1  # nothing more
