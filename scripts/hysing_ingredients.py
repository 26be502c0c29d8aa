"""Hysing case 1 with one ingredient of the two-phase solver changed at a time.

    python scripts/hysing_ingredients.py --cells 40 baseline mu-harmonic ...
    python scripts/hysing_ingredients.py --list
    python scripts/hysing_ingredients.py --scene rising-bubble-3d --cells 32 baseline ...
    python scripts/hysing_ingredients.py --cells 80 --windows baseline   # no run: t(u_max)'s fits

Each variant runs in its own process (the variants patch module functions for the diagnosis
only; the ones worth keeping became scene keys). Prints one markdown row per variant: the
four Hysing figures and their differences from the reference (docs/validation.md).
"""

import argparse
import json
import os
import subprocess
import sys

from hybrid_mp.validation import ADELSBERGER, HYSING

# numpy is imported where used: the parent process only starts the variants' processes and
# prints their rows (its start-up is part of the whole-process time the Basilisk comparison takes)


def _heaviside(w):
    """The smeared water indicator of half-width w cells (phase.heaviside_water rescaled)."""
    from hybrid_mp.interface.phase import HALF_WIDTH, heaviside_water

    return lambda phi, h: heaviside_water(phi, h * w / HALF_WIDTH)


def _half_width_flow(w):
    """The flow stage's indicator (density, viscosity, CSF) of half-width w cells; the probes
    keep theirs."""
    from hybrid_mp.interface import interface

    interface.heaviside_water = _heaviside(w)  # Interface.water_fraction (levels = 0)


def _half_width_probe(w):
    """The bubble probe's indicator (centroid, rise velocity) of half-width w cells."""
    from hybrid_mp.core import probes

    probes.heaviside_water = _heaviside(w)


def _blend(hw, w, a, how):
    import numpy as np

    if how == "harmonic":
        return 1.0 / (hw / w + (1.0 - hw) / a)
    if how == "sharp":
        return np.where(hw >= 0.5, w, a)
    return a + (w - a) * hw


def _patch_mu(how):
    """How the viscosity is blended across the interface."""
    from hybrid_mp.flow.navier_stokes import TwoPhaseFlow

    TwoPhaseFlow._viscosity = lambda self, hw: _blend(hw, self.mu_w, self.mu_a, how)


def _patch_viscous_rho(how):
    """The 1/rho the viscous acceleration divides by: a blend of the face's Heaviside, or
    the projection's coefficient (ghost fluid from phi)."""
    from hybrid_mp.flow.navier_stokes import TwoPhaseFlow

    def inv_rho(self, g, d, hw, beta):
        if how == "projection":
            return beta[d]
        below, above = g.cells_beside_faces(hw, d)
        return 1.0 / _blend(0.5 * (below + above), self.rho_w, self.rho_a, how)

    TwoPhaseFlow._viscous_inv_rho = inv_rho


def _patch_kappa_interface():
    """CSF with the curvature of the interface itself, not of the level-set contour through
    the cell (surface_tension.interface_curvature)."""
    from hybrid_mp.flow import surface_tension as st

    orig = st.curvature
    st.curvature = lambda phi, h: st.interface_curvature(orig(phi, h), phi.data,
                                                         2 if phi.data.shape[0] == 1 else 3)


def _patch_st_rho():
    """The capillary force's 1/rho on the faces: the Heaviside blend instead of the projection's
    ghost-fluid coefficient."""
    from hybrid_mp.flow.navier_stokes import TwoPhaseFlow

    orig = TwoPhaseFlow._add_surface_tension

    def st(self, g, vel, phi, hw, beta, dt):
        b = [1.0 / TwoPhaseFlow._face_blend(g, d, hw, self.rho_w, self.rho_a)
             for d in range(g.dim)]
        return orig(self, g, vel, phi, hw, b, dt)

    TwoPhaseFlow._add_surface_tension = st


def _patch_dt(factor):
    from hybrid_mp.flow import navier_stokes as ns

    Flow = ns.TwoPhaseFlow
    orig = Flow.max_dt
    Flow.max_dt = lambda self, state: factor * orig(self, state)


def _patch_slope_tolerance(tau):
    """levelset.reinit_interface = "rescale": hold interface cells whose central |grad phi| is
    within tau of 1 (Reinitializer.SLOPE_TOLERANCE, 0.02), rescale the others to 1 +- tau."""
    from hybrid_mp.interface.reinit import Reinitializer

    Reinitializer.SLOPE_TOLERANCE = tau


# The references the percentages are against: Hysing et al.'s case 1, Adelsberger et al.'s
REFERENCES = {"rising-bubble": HYSING[1], "rising-bubble-3d": ADELSBERGER}

VARIANTS = {
    "baseline": ("as main", [], None),
    "density-harmonic": ("projection 1/rho: harmonic, not ghost fluid", ["pressure.density=harmonic"], None),
    "mu-harmonic": ("viscosity blended harmonically", [], lambda: _patch_mu("harmonic")),
    "mu-sharp": ("viscosity sharp (H >= 1/2)", [], lambda: _patch_mu("sharp")),
    "visc-rho-harmonic": ("viscous 1/rho blended harmonically", [], lambda: _patch_viscous_rho("harmonic")),
    "visc-rho-gf": ("viscous 1/rho = the projection's ghost-fluid coefficient", [],
                    lambda: _patch_viscous_rho("projection")),
    "st-rho-blend": ("capillary force / blended rho (not ghost-fluid beta)", [], _patch_st_rho),
    "kappa-interface": ("curvature of the interface, not of the cell's contour", [], _patch_kappa_interface),
    "flow-hw-1": ("flow Heaviside half-width 1.0 cells (was 1.5)", [], lambda: _half_width_flow(1.0)),
    "flow-hw-2.5": ("flow Heaviside half-width 2.5 cells", [], lambda: _half_width_flow(2.5)),
    "probe-hw-0.5": ("probe indicator half-width 0.5 cells (was 1.5)", [], lambda: _half_width_probe(0.5)),
    "dt-half": ("every step half as long", [], lambda: _patch_dt(0.5)),
    "rescale-tol-0.01": ("rescaled slope held within 1% of 1 (was 2%)", [],
                         lambda: _patch_slope_tolerance(0.01)),
    "rescale-tol-0.05": ("rescaled slope held within 5% of 1 (was 2%)", [],
                         lambda: _patch_slope_tolerance(0.05)),
    "plain-levelset": ("plain level set, no markers", ["levelset.method=plain"], None),
    "advect-sl": ("semi-Lagrangian advection (phi and velocity)", ["advection.scheme=semi-lagrangian"], None),
}


def _outdir(name, cells, extra, scene):
    tag = "".join("+" + x.split(".", 1)[-1] for x in extra)
    return os.path.join("output", "ingredients", scene, f"{name}{tag}-h{cells}")


# --windows: the half-widths (time) of the parabolas through the rise velocity's maximum, and
# the window whose spread of the curve says how flat the maximum is
WINDOWS = (0.02, 0.05, 0.1, 0.2, 0.3)
FLAT = 0.02


def windows(name, cells, extra, scene):
    """How well the time of the maximum rise velocity is defined, from a finished run's
    diagnostics: the sampled time, the parabola's vertex over each of WINDOWS, the spread
    (max - min) of the curve within +-FLAT of the sampled maximum, relative to u_max, and the
    curve's noise (relative to u_max) with the time it moves the maximum by (relative to the
    reference time), and how far below u_max the curve is at the reference time."""
    import numpy as np

    from hybrid_mp.validation import parabola_extremum, read_diagnostics

    d = read_diagnostics(_outdir(name, cells, extra, scene))
    t, ref = d["time"], REFERENCES[scene]["t_u_max"]
    for suffix in ("", "_sharp"):
        v = d["bubble.rise_velocity" + suffix]
        i = int(np.nanargmax(v))
        near = np.abs(t - t[i]) <= FLAT
        cols = [f"{t[i]:.4f} ({100 * (t[i] - ref) / ref:+.2f}%)"]
        for w in WINDOWS:
            tw = parabola_extremum(t, v, i, w)[0]
            cols.append(f"{tw:.4f} ({100 * (tw - ref) / ref:+.2f}%)")
        spread = (v[near].max() - v[near].min()) / v[i]
        # the curve's step-to-step noise: its residual from a quartic over +-0.1, and the time
        # by which noise of that size moves the maximum of a parabola of the curve's curvature
        win = np.abs(t - t[i]) <= 0.1
        noise = np.std(v[win] - np.polyval(np.polyfit(t[win] - t[i], v[win], 4), t[win] - t[i]))
        c2 = np.polyfit(t[win] - t[i], v[win], 2)[0]
        shift = np.sqrt(noise / abs(c2))
        below = (v[i] - np.interp(ref, t, v)) / v[i]  # the curve at the reference time
        print(f"| {' '.join([name] + extra)} | 1/{cells} | {'sharp' if suffix else 'smeared'} | "
              + " | ".join(cols) + f" | {100 * spread:.3f}% | {100 * noise / v[i]:.4f}% | "
              f"{100 * shift / ref:.2f}% | {100 * below:.4f}% | {d['dt'][i]:.2e} |", flush=True)


def run_one(name, cells, extra, scene):
    import numpy as np

    from hybrid_mp.stack import init_petsc

    init_petsc([])
    from hybrid_mp import validation as v

    _, sets, patch = VARIANTS[name]
    if patch:
        patch()
    outdir = _outdir(name, cells, extra, scene)
    # both scenes' boxes are 2 long in y: grid.resolution (cells along y) is 2 / h
    sim, wall = v.run_case(scene, [f"grid.resolution={2 * cells}"] + sets + extra, outdir)
    if sim.state.grid.comm.rank == 0:
        d = v.read_diagnostics(outdir)
        m = v._figures(d)
        m.update(wall=wall, steps=sim.state.step)
        # the bubble's air volume relative to its start (the air-loss table), both measures
        for suffix in ("", "_sharp"):
            vol = d.get("bubble.volume" + suffix)
            if vol is not None:
                m["air" + suffix] = {f"{t:g}": float(np.interp(t, d["time"], vol) / vol[0] - 1)
                                     for t in (0.9, 1.8, 3.0) if t <= d["time"][-1] + 1e-9}
        print("RESULT " + json.dumps(m))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("variants", nargs="*")
    p.add_argument("--cells", type=int, default=40, help="cells per unit length (1/h)")
    p.add_argument("--scene", default="rising-bubble", choices=sorted(REFERENCES),
                   help="Hysing case 1 (2D) or Adelsberger et al.'s case 1 (3D)")
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--list", action="store_true")
    p.add_argument("--windows", action="store_true",
                   help="no run: the time of u_max from finished runs' diagnostics, fitted "
                        "over several windows, and the curve's spread around it")
    a = p.parse_args()
    if a.list:
        for k, (doc, _, _) in VARIANTS.items():
            print(f"{k:20s} {doc}")
        return
    if a.one:
        return run_one(a.variants[0], a.cells, a.sets, a.scene)
    if a.windows:
        print("| variant | h | measure | sampled | " + " | ".join(f"parabola +-{w:g}" for w in WINDOWS)
              + f" | spread within +-{FLAT:g} | noise | time it moves | "
              "below u_max at the reference time | dt there |")
        print("|---" * (9 + len(WINDOWS)) + "|")
        for name in a.variants or list(VARIANTS):
            windows(name, a.cells, a.sets, a.scene)
        return
    ref = REFERENCES[a.scene]
    print("| variant | h | measure | u_max | t(u_max) | y_c(3) | circ_min | t(circ_min) | "
          "air at t = 0.9, 1.8, 3 | steps | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.variants or list(VARIANTS):
        cmd = [sys.executable, __file__, "--one", "--cells", str(a.cells), "--scene", a.scene,
               name]
        for s in a.sets:
            cmd += ["--set", s]
        out = subprocess.run(cmd, capture_output=True, text=True)
        line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
        if not line:
            print(f"| {name} | failed: {out.stderr.strip().splitlines()[-1:]} |")
            continue
        m = json.loads(line[0][7:])

        def f(key):
            if key not in m:
                return ""
            refv = ref.get(key.replace("_sharp", "").replace("_fit", ""))
            if refv is None:
                return f"{m[key]:.4f}"
            return f"{m[key]:.4f} ({100 * (m[key] - refv) / refv:+.2f}%)"

        label = " ".join([name] + a.sets)
        wall = f"{m['wall']:.0f}"
        for i, (sharp, fit, measure) in enumerate((("", "", "smeared, sampled"),
                                                    ("", "_fit", "smeared, parabola"),
                                                    ("_sharp", "", "sharp, sampled"),
                                                    ("_sharp", "_fit", "sharp, parabola"))):
            if "u_max" + fit + sharp not in m:
                continue
            air = ", ".join(f"{100 * x:+.2f}%" for x in m.get("air" + sharp, {}).values())
            first = i == 0
            print(f"| {label if first else ''} | {f'1/{a.cells}' if first else ''} | {measure} | "
                  f"{f('u_max' + fit + sharp)} | {f('t_u_max' + fit + sharp)} | "
                  f"{f('yc3' + sharp) if not fit else ''} | {f('circ_min' + fit + sharp)} | "
                  f"{f('t_circ_min' + fit + sharp)} | {air if not fit else ''} | "
                  f"{m['steps'] if first else ''} | {wall if first else ''} |",
                  flush=True)


if __name__ == "__main__":
    main()
