"""The pour's jet impact from a run's diagnostics.csv: time steps and kinetic energy against
the energy the inflow and the fall can supply (docs/validation.md, "Momentum-consistent
transport").

    python scripts/pour_impact.py RUN [RUN ...] [--until T] [--where N]

Per run, up to time T (default: the shortest run's end): steps and the summed step wall
time; the median step over t in [0.1, 0.2] (the jet falling, before it lands at about 0.2)
and the smallest step after t = 0.2 (steps shortened to end on a frame time left out), their
ratio; the largest kinetic energy and the largest excess over the energy bound

    KE(t) <= rho_w dV(t) (v^2 / 2 + g y_in) + rho_w g A (d0^2 - d(t)^2) / 2,

what the water that came in (dV, the level set's volume gain) brought as kinetic energy plus
its fall from the inflow plane y_in, plus the potential energy the water as a whole can give
up at most (from the initial pool of depth d0 to a flat pool of depth d(t) = V(t) / A over
the floor area A). Without dissipation the kinetic energy stays below it; beyond it is made
by the scheme. "water in / patch" is the level set's volume gain over what the inflow patch
lets in (pi r^2 v per second while it runs): above 1, water enters elsewhere; "rate / patch"
is the slope of the volume over t in [0.05, 0.2] (least squares; the jet falling, free of
the first steps' offset) over pi r^2 v.

--where N: per run, the N smallest steps after t = 0.2 with the face that set them (the
flow's `umax_*` diagnostics: the fastest face's velocity, axis, centre, face density and
phi / h of its two cells), and the same for the step before the impact (median of [0.1, 0.2]).
"""

import argparse
import csv
import os
import tomllib

import numpy as np


WHERE = tuple(f"flow.umax_{k}" for k in ("u", "axis", "x", "y", "z", "rho", "phi"))


def load(run):
    rows = list(csv.DictReader(open(os.path.join(run, "diagnostics.csv"), newline="")))
    d = {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
         for k in ("time", "dt", "wall_step", "levelset.volume", "flow.kinetic_energy")
         + WHERE if k in rows[0]}
    cfg = tomllib.load(open(os.path.join(run, "config.toml"), "rb"))
    return d, cfg


def figures(d, cfg, until):
    t, dt = d["time"], d["dt"]
    keep = (t <= until + 1e-12) & (np.arange(len(t)) > 0)
    f, size = cfg["fluid"], cfg["domain"]["size"]
    rho, g = f["rho_water"], abs(f["gravity"][1])
    area = size[0] * size[2]
    y_in, v = size[1], cfg["inflow"]["speed"]
    vol = d["levelset.volume"]
    d0, depth = vol[0] / area, vol / area
    bound = (rho * (vol - vol[0]) * (0.5 * v * v + g * y_in)
             + rho * g * area * (d0**2 - depth**2) / 2)
    interval = cfg["output"].get("interval") or cfg["time"]["t_end"] / cfg["output"]["frames"]
    on_frame = np.abs(t / interval - np.round(t / interval)) < 1e-9
    falling = keep & (t >= 0.1) & (t <= 0.2)
    after = keep & (t > 0.2) & ~on_frame
    ke = d["flow.kinetic_energy"]
    excess = np.where(keep, ke - bound, -np.inf)
    i = int(np.argmax(excess))
    before = float(np.median(dt[falling])) if falling.any() else np.nan
    smallest = float(dt[after].min()) if after.any() else np.nan
    inflow = cfg["inflow"]
    t_in = np.clip(t, inflow.get("t_start", 0.0), inflow.get("t_stop", np.inf)) - inflow.get("t_start", 0.0)
    patch = np.pi * inflow["radius"] ** 2 * v * t_in
    j = int(np.flatnonzero(keep)[-1])
    fall = keep & (t >= 0.05) & (t <= 0.2)
    rate = np.polyfit(t[fall], vol[fall], 1)[0] if fall.sum() > 1 else np.nan
    return {"water in / patch": float((vol[j] - vol[0]) / patch[j]) if patch[j] > 0 else np.nan,
            "rate / patch": float(rate / (np.pi * inflow["radius"] ** 2 * v)),
            "steps": int(keep.sum()), "wall s": float(np.nansum(d["wall_step"][keep])),
            "dt falling": before, "min dt after": smallest, "ratio": before / smallest,
            "t(min dt)": float(t[after][np.argmin(dt[after])]) if after.any() else np.nan,
            "max KE": float(np.nanmax(ke[keep])), "max KE - bound": float(excess[i]),
            "at t": float(t[i]), "bound there": float(bound[i]),
            "KE end": float(ke[keep][-1]), "bound end": float(bound[keep][-1])}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--until", type=float, default=None)
    p.add_argument("--where", type=int, default=0, metavar="N")
    a = p.parse_args()
    data = [load(r) for r in a.runs]
    until = a.until if a.until is not None else min(d["time"][-1] for d, _ in data)
    print(f"up to t = {until:.4f}")
    print("| run | steps | wall s | dt falling | min dt after 0.2 | ratio | at t | max KE J | "
          "max KE - bound J | at t | bound there J | KE / bound at the end J | water in / patch | "
          "rate / patch |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for run, (d, cfg) in zip(a.runs, data):
        x = figures(d, cfg, until)
        print(f"| {os.path.basename(run.rstrip('/'))} | {x['steps']} | {x['wall s']:.0f} | "
              f"{x['dt falling']:.2e} | {x['min dt after']:.2e} | {x['ratio']:.1f} | "
              f"{x['t(min dt)']:.3f} | {x['max KE']:.2f} | {x['max KE - bound']:+.2f} | "
              f"{x['at t']:.3f} | {x['bound there']:.2f} | {x['KE end']:.2f} / "
              f"{x['bound end']:.2f} | {x['water in / patch']:.3f} | {x['rate / patch']:.3f} |")
    if a.where:
        for run, (d, cfg) in zip(a.runs, data):
            where(run, d, until, a.where)


def where(run, d, until, n):
    """The n smallest steps after t = 0.2 and the faces that set them."""
    if WHERE[0] not in d:
        print(f"{run}: no flow.umax_* columns (a run before the diagnostic)")
        return
    t, dt = d["time"], d["dt"]
    keep = (t <= until + 1e-12) & (np.arange(len(t)) > 0)
    falling = np.flatnonzero(keep & (t >= 0.1) & (t <= 0.2))
    after = np.flatnonzero(keep & (t > 0.2))
    # the row of step i holds the figures after it: the face that set step i + 1's dt
    pick = [falling[len(falling) // 2]] if len(falling) else []
    pick += sorted(after[np.argsort(dt[after])[:n]] - 1)
    print(f"\n{os.path.basename(run.rstrip('/'))}: the face that set the step (row of the step before)")
    print("| t | dt | u m/s | axis | x | y | z | face rho | phi / h |")
    print("|---|---|---|---|---|---|---|---|---|")
    for i in pick:
        u, ax, x, y, z, rho, ph = (d[k][i] for k in WHERE)
        print(f"| {t[i + 1]:.4f} | {dt[i + 1]:.2e} | {u:+.2f} | {'xyz'[int(ax)]} | {x:.3f} | "
              f"{y:.3f} | {z:.3f} | {rho:.1f} | {ph:+.2f} |")


if __name__ == "__main__":
    main()
