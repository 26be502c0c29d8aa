"""Whole runs through the command line: 1 rank vs 2 ranks, restart, and the output in VTK's reader."""

import csv

import numpy as np
import pytest
from conftest import checkpoint, restarted_run, run_hybrid
from test_output import arrays, read_xdmf


def final_fields(outdir):
    """phi and (time, step) of the newest checkpoint of a run."""
    c = checkpoint(outdir)
    return {"phi": c["fields"]["phi"]}, {k: c["meta"][k] for k in ("time", "step")}


RUNS = {
    "zalesak": ["--set", "grid.resolution=50", "--t-end", "157", "--frames", "2"],
    "deformation": ["--set", "grid.resolution=24", "--t-end", "0.75", "--frames", "3"],
    # two-phase, a jet from an inflow patch at the open top: its level set is a distance
    # constant along the jet, so neighbours tie (the reinitialisation's upwind decisions)
    "pour": ["--set", "grid.resolution=32", "--t-end", "0.025", "--frames", "1",
             "--set", "pressure.rtol=1e-12"],
}


@pytest.mark.mpi
@pytest.mark.parametrize("scene", sorted(RUNS))
def test_one_and_two_ranks_give_the_same_phi(scene, tmp_path):
    runs = {}
    for n in (1, 2):
        out = tmp_path / f"n{n}"
        run_hybrid([scene, *RUNS[scene], "--output", out, "--quiet"], nprocs=n, timeout=300)
        runs[n] = final_fields(out)
    (phi1, meta1), (phi2, meta2) = runs[1], runs[2]
    assert meta1["step"] == meta2["step"] and meta1["time"] == meta2["time"]
    diff = np.abs(phi1["phi"] - phi2["phi"]).max()
    print(f"{scene}: max |phi(1 rank) - phi(2 ranks)| = {diff:.3e} after {meta1['step']} steps")
    assert diff <= 1e-10


@pytest.mark.mpi
def test_restart_equals_the_uninterrupted_run(tmp_path):
    args = ["deformation", "--set", "grid.resolution=24", "--t-end", "0.6", "--frames", "6",
            "--quiet"]
    full, part = tmp_path / "full", tmp_path / "part"
    run_hybrid([*args, "--output", full])
    # Interrupt after 11 steps (between frames) with a checkpoint every frame, then resume on
    # a different number of ranks, from the run directory (its latest checkpoint).
    run_hybrid([*args, "--output", part, "--checkpoint-every", "1", "--steps", "11"], nprocs=2)
    run_hybrid(["--restart", part, "--quiet"])
    (phi_a, meta_a), (phi_b, meta_b) = final_fields(full), final_fields(part)
    assert meta_a["step"] == meta_b["step"]
    diff = np.abs(phi_a["phi"] - phi_b["phi"]).max()
    print(f"restart: max |phi(uninterrupted) - phi(restarted)| = {diff:.3e}")
    assert diff <= 1e-12
    # The resumed run continued the same series and the same diagnostics table.
    steps = [int(r["step"]) for r in csv.DictReader(open(part / "diagnostics.csv"))]
    assert steps == list(range(meta_a["step"] + 1))
    assert sorted(read_xdmf(part / "deformation.xdmf")) == sorted(read_xdmf(full / "deformation.xdmf"))


def test_run_output_opens_in_vtk_xdmf_reader(tmp_path):
    out = tmp_path / "z"
    run_hybrid(["zalesak", "--set", "grid.resolution=40", "--t-end", "62.8", "--frames", "4",
                "--output", out, "--quiet"])
    series = read_xdmf(out / "zalesak.xdmf")
    assert len(series) == 5
    assert np.allclose(sorted(series), np.linspace(0, 62.8, 5))
    img = series[max(series)]["fluid"]
    assert img.GetDimensions() == (41, 41, 2)  # nodes; 2D is one cell thick
    assert np.allclose(img.GetSpacing(), (2.5, 2.5, 2.5))
    cells = arrays(img)
    assert {"phi", "velocity", "rank"} <= set(cells)
    assert cells["phi"].shape == (1600,) and cells["velocity"].shape == (1600, 3)
    # The first frame is the initial slotted disk: water (phi <= 0) where the disk is.
    phi0 = arrays(series[0.0]["fluid"])["phi"].reshape(40, 40)
    assert phi0[30, 20 - 5] < 0 < phi0[5, 5]  # inside the disk beside the slot; a far corner
    assert phi0[25, 20] > 0  # in the slot
    assert np.abs(cells["velocity"][:, 2]).max() == 0


def test_pour_restart_equals_the_uninterrupted_run(tmp_path):
    """The inflow's ghost water (levelset.InflowColumn) is rebuilt from the restored phi."""
    args = ["pour", "--set", "grid.resolution=16", "--set", "bubbles.enabled=false",
            "--set", "conversion.enabled=false", "--t-end", "0.15", "--frames", "3", "--quiet"]
    full, part = restarted_run(args, tmp_path, steps=5)
    (phi_a, meta_a), (phi_b, meta_b) = final_fields(full), final_fields(part)
    assert meta_a["step"] == meta_b["step"] > 5
    diff = np.abs(phi_a["phi"] - phi_b["phi"]).max()
    print(f"pour restart: max |phi(uninterrupted) - phi(restarted)| = {diff:.3e}")
    assert diff <= 1e-12
