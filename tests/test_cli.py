"""The command line contract: scenes, config cascade, one-line errors with exit status 2."""

import pytest
import tomllib
from conftest import one_line_error, run_hybrid

from hybrid_mp.app import config as cfg
from hybrid_mp.app.scenes import load_scene, scene_files
from hybrid_mp.errors import UsageError


def test_list_names_every_scene_with_a_description():
    out = run_hybrid(["--list"]).stdout.splitlines()
    names = {line.split()[0] for line in out}
    assert {"zalesak", "vortex", "deformation"} <= names
    assert all(len(line.split(None, 1)) == 2 for line in out)


@pytest.mark.parametrize("args, expected", [
    (["zalesk"], "did you mean 'zalesak'"),
    (["zalesak", "--set", "grid.resolutoin=64"], "did you mean 'grid.resolution'"),
    (["zalesak", "--set", "grid.resolution=abc"], "grid.resolution"),
    (["zalesak", "--set", "grid.resolution=2.5"], "expected a whole number"),
    (["zalesak", "--set", "time.cfl=10"], "time.cfl = 10 is out of range"),
    (["zalesak", "--set", "advection.scheme=bfec"], "did you mean 'bfecc'"),
    (["zalesak", "--set", "boundary.x_lower=periodic"], "periodic must be set on both faces"),
    (["zalesak", "--set", "grids.resolution=64"], "unknown section [grids]"),
    (["zalesak", "--set", "resolution"], "expected KEY=VALUE"),
    (["zalesak", "--t-end", "-1"], "time.t_end = -1"),
    (["zalesak", "--frobnicate"], "unknown option --frobnicate"),
    (["zalesak", "--frame", "3"], "did you mean --frames"),
    (["zalesak", "--config", "no/such/file.toml"], "no such file"),
    (["--restart", "no/such/dir"], "no such file or directory"),
    ([], "no scene given"),
])
def test_bad_input_gives_one_line_and_status_2(args, expected):
    err = one_line_error(run_hybrid(args, check=False))
    assert expected in err, err


def test_bad_config_file_names_the_key(tmp_path):
    path = tmp_path / "over.toml"
    path.write_text("[initial]\nradius = 'big'\n")
    err = one_line_error(run_hybrid(["zalesak", "--config", path], check=False))
    assert "initial.radius" in err and "expected a number" in err
    path.write_text("[grid\nresolution = 3\n")
    assert "not valid TOML" in one_line_error(run_hybrid(["zalesak", "--config", path], check=False))


def test_show_config_round_trips_through_the_validator():
    out = run_hybrid(["zalesak", "--set", "grid.resolution=50", "--t-end", "10",
                      "--show-config"]).stdout
    resolved = tomllib.loads(out)
    assert resolved["grid"]["resolution"] == 50
    assert resolved["time"]["t_end"] == 10.0
    assert resolved["initial"]["shape"] == "zalesak_disk"
    assert cfg.validate(resolved) == resolved


def test_a_multiline_description_survives_show_config_and_a_restart(tmp_path):
    """Any string value round-trips through the config writer (tomli_w): a multi-line
    description with quotes and backslashes, in --show-config, config.toml and a restart."""
    import tomli_w

    text = 'two lines,\nwith "quotes" and a \\ backslash'
    conf = tmp_path / "description.toml"
    conf.write_text(tomli_w.dumps({"scene": {"description": text}}))
    out = run_hybrid(["zalesak", "--config", conf, "--show-config"]).stdout
    assert tomllib.loads(out)["scene"]["description"] == text
    run = tmp_path / "run"
    run_hybrid(["zalesak", "--config", conf, "--set", "grid.resolution=16", "--steps", "2",
                "--quiet", "--output", run])
    run_hybrid(["--restart", run, "--steps", "1", "--quiet"])
    written = tomllib.loads((run / "config.toml").read_text())
    assert written["scene"]["description"] == text


def test_every_bundled_scene_validates():
    for name in scene_files():
        resolved = cfg.validate(load_scene(name))
        assert resolved["scene"]["description"], name


def test_typed_values_and_defaults():
    resolved = cfg.validate({"domain": {"size": [1, 2]}, "grid": {"resolution": 8}})
    assert resolved["domain"]["size"] == [1.0, 2.0]
    assert resolved["advection"]["scheme"] == "bfecc"
    with pytest.raises(UsageError, match="expected 2 or 3 numbers"):
        cfg.validate({"domain": {"size": [1.0]}})
    with pytest.raises(UsageError, match="expected true or false"):
        cfg.validate({"advection": {"limiter": 1}})
    assert cfg.parse_assignment("advection.scheme=maccormack") == ("advection", "scheme", "maccormack")
    assert cfg.parse_assignment("domain.size=[1, 2]") == ("domain", "size", [1, 2])


def test_existing_output_is_not_overwritten_unless_asked(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.toml").write_text("keep me\n")
    args = ["zalesak", "--set", "grid.resolution=20", "--steps", "1", "--output", out, "--quiet"]
    err = one_line_error(run_hybrid(args, check=False))
    assert "already holds a run" in err and "--overwrite" in err
    assert (out / "config.toml").read_text() == "keep me\n"
    run_hybrid(args + ["--overwrite"])
    assert (out / "config.toml").read_text() != "keep me\n"


@pytest.mark.mpi
def test_bad_input_under_mpirun_is_one_line_and_does_not_hang():
    proc = run_hybrid(["zalesak", "--set", "grid.resolutoin=64"], nprocs=2, timeout=120, check=False)
    assert proc.returncode != 0
    err = proc.stderr.strip()
    lines = [line for line in err.splitlines() if line.startswith("hybrid-mp:")]
    assert len(lines) == 1 and "grid.resolution" in lines[0], err
    assert "Traceback" not in err


FAILING_RANK = r'''
import sys
from mpi4py import MPI
from hybrid_mp.app import cli
from hybrid_mp.interface import levelset

step = levelset.LevelSet.step


def failing_step(self, state, dt):  # a bug on one rank only, at step 3
    if MPI.COMM_WORLD.rank == 1 and state.step == 3:
        raise RuntimeError("a bug on rank 1")
    return step(self, state, dt)


levelset.LevelSet.step = failing_step
sys.exit(cli.main(sys.argv[1:]))
'''


@pytest.mark.mpi
def test_an_unexpected_error_on_one_rank_ends_the_job(tmp_path):
    """An exception only one rank raises (a bug, not a collective UsageError / SolverError)
    aborts the whole MPI job with its traceback instead of leaving the other rank waiting in
    the next collective."""
    from conftest import run

    script = tmp_path / "failing_rank.py"
    script.write_text(FAILING_RANK)
    proc = run([script, "zalesak", "--set", "grid.resolution=32", "--set", "levelset.method=plain",
                "--steps", "10", "--quiet", "--output", tmp_path / "out"],
               nprocs=2, timeout=120, check=False)
    print(proc.stderr[-600:])
    assert proc.returncode != 0
    assert "RuntimeError: a bug on rank 1" in proc.stderr


SAMPLING_OUTSIDE = r'''
import sys
import numpy as np
from mpi4py import MPI
from hybrid_mp.app import cli
from hybrid_mp.interface import pls

step = pls.ParticleLevelSet.step


def sampling_step(self, state, dt):  # rank 1 samples far outside its block at step 1
    if MPI.COMM_WORLD.rank == 1 and state.step == 1:
        self.markers.sample(state.velocity, np.full((1, 3), 1e3))
    return step(self, state, dt)  # rank 0 goes on into the step's collectives


pls.ParticleLevelSet.step = sampling_step
sys.exit(cli.main(sys.argv[1:]))
'''


@pytest.mark.mpi
def test_a_sample_error_on_one_rank_ends_the_job(tmp_path):
    """Particles.sample raises on the rank whose point is outside its ghosted block, just
    before the other rank enters a collective: the job ends with that rank's one-line
    message (RankError -> MPI_Abort) instead of hanging (a SolverError, which the command line
    treats as collective, left rank 0 waiting until the timeout)."""
    from conftest import run

    script = tmp_path / "sampling_outside.py"
    script.write_text(SAMPLING_OUTSIDE)
    proc = run([script, "zalesak", "--set", "grid.resolution=32", "--steps", "10", "--quiet",
                "--output", tmp_path / "out"], nprocs=2, timeout=300, check=False)
    print(proc.stderr[-600:])
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("hybrid-mp:")]
    assert lines == ["hybrid-mp: solver error on rank 1: markers: 1 sample points outside the "
                     "ghosted block"], proc.stderr
    assert "Traceback" not in proc.stderr


def test_docs_list_every_config_key():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "scenes.md").read_text()
    missing = [f"{s}.{k}" for s, ps in cfg.base_schema().items() for k in ps
               if f"`{s}.{k}`" not in text]
    assert not missing, f"docs/scenes.md lacks {missing}"


LATE_WRAPPER = """
from hybrid_mp.stack import init_petsc, release_petsc_objects

PETSc = init_petsc()
from mpi4py import MPI

rank = MPI.COMM_WORLD.rank


class Run:  # what a finished run holds: a DMDA and a parallel Vec that references it
    pass


run = Run()
run.da = PETSc.DMDA().create([8, 8], stencil_width=1)
run.vec = run.da.createGlobalVec()
late = run.da if rank == 1 else None  # rank 1's collector frees this wrapper later
release_petsc_objects(run)
del run
late = None
print(f"rank {rank} released", flush=True)
"""


def test_a_wrapper_one_rank_frees_late_does_not_hang_the_exit(mpi_script):
    """release_petsc_objects(run) destroys the PETSc objects the run holds, in one order on
    every rank, so a wrapper that one rank's garbage collector frees only after the collective
    clean-up holds nothing. With the clean-up alone (gc + garbage_cleanup, as the command line
    did until now) this script hung at exit: on rank 1 the DMDA went to petsc4py's garbage
    after the clean-up, and petsc4py's exit clean-up had rank 1 in the garbage's gather and
    rank 0 in MPI_Comm_dup (measured: killed by a 60 s timeout; the same wait kept a 2-rank
    pour of 2 steps from exiting)."""
    out = mpi_script(LATE_WRAPPER)(nprocs=2, timeout=120)
    # the two ranks' lines may interleave in mpirun's merged stdout: count, not split
    assert (out.count("rank 0 released"), out.count("rank 1 released")) == (1, 1), out
