"""Validation cases that print their numbers beside the reference they are checked against.

    python -m hybrid_mp.validation kinematic              # Zalesak and deformation tables
    python -m hybrid_mp.validation bubbles                # SPH bubbles' terminal speeds
    python -m hybrid_mp.validation bubble-column          # Deen's column, two-way coupled
    mpirun -n 2 python -m hybrid_mp.validation kinematic --quick
    python -m hybrid_mp.validation dam-break --set flow.transport=momentum   # a key changed
    python -m hybrid_mp.validation hysing --quick --plot  # + PNGs beside the references
    mpirun -n 2 python -m hybrid_mp.validation hysing-convergence   # case 1 at 1/40 to 1/160

Each case is a scene plus overrides, run through the same driver as the command line; the
figures come from the run's own diagnostics. Output goes to output/validation/CASE; with
--plot [DIR] the hysing, dam-break, bubbles, kinematic and pls cases also draw their figures
beside the references into DIR (default output/validation/plots; see plots.py).
"""

import argparse
import os
import sys
import time

from hybrid_mp.stack import init_petsc, world_rank

# numpy and validation.plots are imported where used: what only reads the references below
# (scripts/hysing_ingredients.py's parent process) starts in 0.02 s, not 0.15


# KEY=VALUE changes the command line's --set adds to every run of the case (after its own)
EXTRA_SETS = []


def run_case(scene, sets, outdir, after=()):
    """Run `scene` with `sets` (KEY=VALUE strings), then the command line's --set changes,
    then `after` (what a run keeps whatever the command line says); return (simulation,
    wall s)."""
    from hybrid_mp.app import driver

    sim = driver.simulation(scene, outdir, sets=list(sets) + EXTRA_SETS + list(after))
    tic = time.perf_counter()
    sim.run()
    return sim, time.perf_counter() - tic


def kinematic(quick=False, plot=None):
    """Area (2D) or volume (3D) of phi <= 0 at the end relative to the start: plain level set."""
    zalesak_res = (50, 100) if quick else (100, 200)
    deform_res = (32, 64) if quick else (64, 128)
    cases = [("zalesak", r, s) for r in zalesak_res for s in ("semi-lagrangian", "bfecc")]
    cases += [("deformation", r, s) for r in deform_res for s in ("semi-lagrangian", "bfecc")]
    rows, turns = [], {}
    for scene, res, scheme in cases:
        sets = [f"grid.resolution={res}", f"advection.scheme={scheme}", "levelset.method=plain"]
        outdir = os.path.join("output", "validation", f"{scene}-{res}-{scheme}")
        sim, wall = run_case(scene, sets, outdir)
        fig = sim.figures()
        rows.append((scene, res, scheme, sim.state.step, fig["levelset.volume_ratio"], wall))
        if scene == "zalesak":
            turns[f"plain level set, {scheme}, {res} x {res}"] = outdir
    if sim.state.grid.comm.rank == 0:
        print("| scene | resolution | scheme | steps | final/initial | loss | reference | wall s |")
        print("|---|---|---|---|---|---|---|---|")
        for scene, res, scheme, steps, ratio, wall in rows:
            ref = "1 (exact: the shape returns)"
            print(f"| {scene} | {res} | {scheme} | {steps} | {max(ratio, 0.0):.4f} | "
                  f"{100 * (1 - max(ratio, 0.0)):.2f}% | {ref} | {wall:.1f} |")
        if plot:
            from hybrid_mp.validation import plots
            plots.zalesak({k: first_and_last_frames(v) for k, v in turns.items()},
                          os.path.join(plot, "zalesak_plain.png"))
        sys.stdout.flush()


def first_and_last_frames(outdir):
    """(first frame, last frame) of a run, read back from its frames (export.Frame)."""
    from hybrid_mp.app import export

    files = list(export.frame_files(outdir).values())
    return export.read_frame(files[0]), export.read_frame(files[-1])


def read_diagnostics(outdir):
    """diagnostics.csv of a run as {column: numpy array} (rank 0 wrote it)."""
    import csv

    import numpy as np

    with open(os.path.join(outdir, "diagnostics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for key in rows[0]:
        try:
            out[key] = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
        except ValueError:
            out[key] = np.array([r[key] for r in rows])
    return out


def _table(rows, header):
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
    sys.stdout.flush()


def _pct(value, ref):
    return f"{100 * (value - ref) / ref:+.2f}%"


# Hysing et al. 2009 (../shared/reference/physics.md)
HYSING = {1: {"u_max": 0.2417, "t_u_max": 0.921, "yc3": 1.0813, "circ_min": 0.9013,
              "t_circ_min": 1.9},
          2: {"yc3": 1.138}}
HYSING_CASE2 = ["fluid.rho_air=1.0", "fluid.mu_air=0.1", "fluid.sigma=1.96"]


# Half-widths (time) of the windows the extrema's parabolas are fitted over: the maximum rise
# velocity and the minimum circularity are flat, and their sampled times are noise
FIT_WINDOW = {"u_max": 0.1, "circ_min": 0.4}


def parabola_extremum(t, y, i, half_width, rounds=4):
    """(time, value) of the vertex of the least-squares parabola through the samples within
    half_width of t[i] (the discrete extremum), re-centred on the vertex and refitted until it
    stays (at most `rounds` fits); the sample itself when the window holds fewer than 5
    samples or the parabola opens the wrong way (no extremum of that kind there). The vertex
    is kept within the window of the last fit."""
    import numpy as np

    t, y = np.asarray(t, float), np.asarray(y, float)
    centre, best = t[i], (t[i], y[i])
    kind = np.sign(y[i] - np.nanmedian(y))  # +1 a maximum, -1 a minimum
    for _ in range(rounds):
        sel = (np.abs(t - centre) <= half_width) & np.isfinite(y)
        if sel.sum() < 5:
            break
        c2, c1, c0 = np.polyfit(t[sel] - centre, y[sel], 2)
        if not c2 * kind < 0:
            break
        dt = float(np.clip(-c1 / (2 * c2), -half_width, half_width))
        best = (centre + dt, c0 + c1 * dt + c2 * dt * dt)
        if abs(dt) < 1e-3 * half_width:
            break
        centre += dt
    return float(best[0]), float(best[1])


def _bubble_row(d, suffix=""):
    """Hysing's figures from a run's diagnostics: the sampled extrema and (suffix _fit) the
    vertices of parabolas through the samples around them (FIT_WINDOW). suffix "_sharp": the
    probe's figures over the sharp bubble (diagnostics bubble.*_sharp) instead of the smeared."""
    import numpy as np

    t = d["time"]
    v, yc, circ = (d[f"bubble.{k}{suffix}"] for k in ("rise_velocity", "centroid_y", "circularity"))
    iu, ic = int(np.nanargmax(v)), int(np.nanargmin(circ))
    tu, u = parabola_extremum(t, v, iu, FIT_WINDOW["u_max"])
    tc, c = parabola_extremum(t, circ, ic, FIT_WINDOW["circ_min"])
    return {"u_max": v[iu], "t_u_max": t[iu], "yc3": float(np.interp(3.0, t, yc)),
            "circ_min": circ[ic], "t_circ_min": t[ic], "u_max_fit": u, "t_u_max_fit": tu,
            "circ_min_fit": c, "t_circ_min_fit": tc}


def _figures(d):
    """_bubble_row of the smeared and (keys + "_sharp", when the diagnostics have them) the
    sharp measure, in one dict."""
    m = _bubble_row(d)
    if "bubble.rise_velocity_sharp" in d:
        m.update({k + "_sharp": x for k, x in _bubble_row(d, "_sharp").items()})
    return m


def _ref(ref, key):
    """The reference value of a figure (a fitted or sharp one compares with the plain one's)."""
    return ref.get(key.replace("_sharp", "").replace("_fit", ""))


def _figure_keys(ref, m):
    """(key, label) of every figure of HYSING_FIGURES with a reference in `ref`, smeared and
    sharp (when `m` has them)."""
    keys = [(k, lab) for k, lab in HYSING_FIGURES if _ref(ref, k) is not None]
    return keys + [(k + "_sharp", lab + " (sharp)") for k, lab in keys if k + "_sharp" in m]


HYSING_FIGURES = (("u_max", "max rise velocity"), ("u_max_fit", "max rise velocity, parabola"),
                  ("t_u_max", "its time"), ("t_u_max_fit", "its time, parabola"),
                  ("yc3", "centroid y_c(3)"), ("circ_min", "min circularity"),
                  ("circ_min_fit", "min circularity, parabola"),
                  ("t_circ_min", "min circularity time"),
                  ("t_circ_min_fit", "min circularity time, parabola"))


def _hysing_run(case, cells):
    """One Hysing run at h = 1/cells: (its figures _bubble_row, diagnostics, wall s, steps);
    None on ranks other than 0."""
    sets = [f"grid.resolution={2 * cells}"] + (HYSING_CASE2 if case == 2 else [])
    outdir = os.path.join("output", "validation", f"hysing{case}-h{cells}")
    sim, wall = run_case("rising-bubble", sets, outdir)
    if sim.state.grid.comm.rank != 0:
        return None
    d = read_diagnostics(outdir)
    return _figures(d), d, wall, sim.state.step


def hysing(quick=False, plot=None):
    """Hysing's 2D rising bubble: case 1 at h = 1/40 and 1/80, case 2 at 1/80."""
    runs = [(1, 40)] if quick else [(1, 40), (1, 80), (2, 80)]
    rows, curves = [], {}
    for case, cells in runs:
        out = _hysing_run(case, cells)
        if out is None:
            continue
        m, d, wall, steps = out
        curves[f"case {case}, h = 1/{cells}"] = d
        ref = HYSING[case]
        for i, (key, label) in enumerate(_figure_keys(ref, m)):
            rows.append((case, f"1/{cells}", label, f"{m[key]:.4f}", _ref(ref, key),
                         _pct(m[key], _ref(ref, key)),
                         f"{wall:.0f}, {steps} steps" if i == 0 else ""))
    if rows:
        _table(rows, ["case", "h", "figure", "hybrid_mp", "reference", "difference", "wall s"])
        if plot:
            from hybrid_mp.validation import plots
            plots.hysing(curves, {c: HYSING[c] for c, _ in runs}, os.path.join(plot, "hysing.png"))


def hysing_convergence(quick=False, plot=None):
    """Hysing case 1 at h = 1/40, 1/80, 1/160 (quick: 1/20, 1/40): every figure beside the
    reference at each h, a row per figure, each run's row printed as it ends."""
    cells_list = (20, 40) if quick else (40, 80, 160)
    ref = HYSING[1]
    results, curves = {}, {}
    for cells in cells_list:
        out = _hysing_run(1, cells)
        if out is None:
            continue
        m, d, wall, steps = out
        results[cells] = m
        curves[f"case 1, h = 1/{cells}"] = d
        print(f"h = 1/{cells}: {steps} steps, {wall:.0f} s; " + ", ".join(
            f"{key} {m[key]:.4f} ({_pct(m[key], _ref(ref, key))})"
            for key, _ in _figure_keys(ref, m)), flush=True)
    if results:
        keys = _figure_keys(ref, next(iter(results.values())))
        _table([(label, _ref(ref, key)) + tuple(
                    f"{results[c][key]:.4f} ({_pct(results[c][key], _ref(ref, key))})"
                    if c in results else "" for c in cells_list)
                for key, label in keys],
               ["figure", "reference"] + [f"h = 1/{c}" for c in cells_list])
        if plot:
            from hybrid_mp.validation import plots
            plots.hysing(curves, {1: ref}, os.path.join(plot, "hysing_convergence.png"))


# Martin and Moyce 1952: (T, Z) with T = t sqrt(2 g / a), Z = front / a
MARTIN_MOYCE = [(0.832, 1.217), (1.219, 1.474), (1.997, 2.292), (2.547, 2.995), (3.345, 4.134),
                (4.034, 4.944), (4.418, 5.881), (5.091, 6.980), (5.685, 7.945), (6.306, 8.966)]


def dam_break(quick=False, plot=None):
    """Martin and Moyce's dam break: front Z against T beside the measured points."""
    import math

    import numpy as np

    a, g = 0.1, 9.81
    cases = [("dam-break", ["grid.resolution=100"] if quick else [])]  # quick: h = a / 10
    for scene, sets in cases:
        outdir = os.path.join("output", "validation", scene)
        sim, wall = run_case(scene, sets, outdir)
        if sim.state.grid.comm.rank != 0:
            continue
        d = read_diagnostics(outdir)
        T = d["time"] * math.sqrt(2 * g / a)
        Z = d["front.x"] / a
        rows = []
        for tr, zr in MARTIN_MOYCE:
            if tr <= T[-1]:
                z = float(np.interp(tr, T, Z))
                rows.append((scene, f"{tr:.3f}", f"{z:.3f}", zr, _pct(z, zr)))
        _table(rows, ["scene", "T", "Z hybrid_mp", "Z Martin-Moyce", "difference"])
        print(f"({scene}: {sim.state.step} steps, {wall:.0f} s)")
        if plot:
            from hybrid_mp.validation import plots
            plots.dam_break({f"{scene}, h = a/{round(a / sim.state.grid.h)}": (T, Z)},
                            MARTIN_MOYCE, os.path.join(plot, "dam_break.png"))


# Adelsberger et al. 2014, case 1: DROPS' maximum rise velocity
ADELSBERGER = {"u_max": 0.357}


def bubble_3d(quick=False, plot=None):
    """Adelsberger et al.'s 3D rising bubble: the maximum rise velocity beside 0.357."""
    sets = ["grid.resolution=32"] if quick else []
    outdir = os.path.join("output", "validation", "rising-bubble-3d")
    sim, wall = run_case("rising-bubble-3d", sets, outdir)
    if sim.state.grid.comm.rank == 0:
        m = _figures(read_diagnostics(outdir))
        h = 1.0 / (sim.state.grid.n[1] / 2)
        ref = ADELSBERGER["u_max"]
        rows = []
        for suffix, measure in (("_sharp", "sharp bubble (the benchmark's)"),
                                ("", "smeared indicator (3 cells)")):
            if "u_max" + suffix not in m:
                continue
            for fit in ("", "_fit"):
                u, t = m["u_max" + fit + suffix], m["t_u_max" + fit + suffix]
                rows.append(("rising-bubble-3d", f"1/{round(1 / h)}",
                             measure + (", parabola" if fit else ""), f"{u:.4f}", ref,
                             _pct(u, ref), f"{t:.3f} (ref. about 0.88)",
                             f"{wall:.0f}" if not rows else ""))
        _table(rows, ["scene", "h", "measure", "max rise velocity", "reference", "difference",
                      "its time", "wall s"])


# A water droplet at rest in air, no gravity: Laplace's law p_in - p_out = sigma / R (2D).
DROPLET = ["initial.shape=sphere", "initial.radius=0.25", "initial.center=[0.5, 0.5]",
           "domain.size=[1.0, 1.0]", "fluid.gravity=[0, 0]", "fluid.rho_water=1000.0",
           "fluid.rho_air=1.0", "fluid.mu_water=1.0", "fluid.mu_air=0.1", "fluid.sigma=1.0",
           "boundary.y_lower=free-slip", "boundary.y_upper=free-slip",
           "viscosity.scheme=implicit", "viscosity.density=heaviside", "time.t_end=0.5",
           "output.frames=1"]


def droplet_figures(sim, radius=0.25, center=(0.5, 0.5)):
    """(pressure jump: mean p over r < R/2 minus mean over r > 3R/2, max |u|) of a run."""
    import numpy as np

    g = sim.state.grid
    X, Y, _ = g.coordinates(g.cells, ghosted=False)
    r = np.broadcast_to(np.hypot(X - center[0], Y - center[1]), g.cells.own_shape[::-1])
    p = sim.state.fields["pressure"].owned
    inner, outer = r < radius / 2, r > 1.5 * radius
    s = g.comm.allreduce(np.array([p[inner].sum(), inner.sum(), p[outer].sum(), outer.sum()]))
    return s[0] / s[1] - s[2] / s[3], sim.state.velocity.max_component()


def interface_curvature_range(sim):
    """Global (min, max) of kappa_I at the faces the interface crosses (the ghost-fluid
    jump's curvature, surface_tension.crossing_curvatures) of a run's phi."""
    import numpy as np
    from mpi4py import MPI

    from hybrid_mp.flow.surface_tension import crossing_curvatures

    g, phi = sim.state.grid, sim.state.fields["phi"]
    phi.update_ghosts()
    k = crossing_curvatures(g, phi)
    lo = g.comm.allreduce(float(k.min(initial=np.inf)), op=MPI.MIN)
    hi = g.comm.allreduce(float(k.max(initial=-np.inf)), op=MPI.MAX)
    return lo, hi


def droplet(quick=False, plot=None):
    """Static droplet (R = 0.25, sigma = 1, rho 1000/1, mu 1/0.1) at t = 0.5: the pressure
    jump against Laplace's sigma / R = 4 and the spurious currents max |u| (zero exactly)."""
    rows = []
    # CSF with explicit viscosity: with the implicit one, its step (the capillary limit for
    # the mean density) is unstable at 1000:1 (the force acts on air faces of the band)
    runs = [("csf", 32), ("csf", 64), ("ghost-fluid", 32), ("ghost-fluid", 64)]
    runs += [] if quick else [("ghost-fluid", 128)]
    for method, res in runs:
        sets = DROPLET + [f"grid.resolution={res}", f"surface_tension.method={method}"]
        if method == "csf":
            sets.append("viscosity.scheme=explicit")
        outdir = os.path.join("output", "validation", f"droplet-{method}-{res}")
        sim, wall = run_case("rising-bubble", sets, outdir)
        jump, umax = droplet_figures(sim)
        k_lo, k_hi = interface_curvature_range(sim)
        rows.append((method, f"1/{res}", sim.state.step, f"{jump:.4f}", "4", _pct(jump, 4.0),
                     f"{umax:.2e}", f"{k_lo:.4f} - {k_hi:.4f}", f"{wall:.0f}"))
    if sim.state.grid.comm.rank == 0:
        _table(rows, ["surface tension", "h", "steps", "p_in - p_out", "Laplace sigma/R",
                      "difference", "max |u| (sigma/mu = 1)", "kappa_I at the end (1/R = 4)",
                      "wall s"])


CASES = {"kinematic": kinematic, "hysing": hysing, "hysing-convergence": hysing_convergence,
         "dam-break": dam_break,
         "bubble-3d": bubble_3d, "droplet": droplet}


def shape_error(sim):
    """Global |H(phi_end) - H(phi_0)| summed over the level set's cells, relative to the
    initial area/volume: the part of the shape that moved (0 when it returns exactly)."""
    import numpy as np

    from hybrid_mp.app.registry import initial_phi
    from hybrid_mp.interface.phase import heaviside_water

    interface = sim.state.interface
    g, phi = interface.leaf, interface.phi_leaf
    X, Y, Z = g.coordinates(g.cells, ghosted=False)
    h0 = heaviside_water(np.broadcast_to(initial_phi(sim.state.config, X, Y, Z), phi.owned.shape),
                         g.h)
    h1 = heaviside_water(phi.owned, g.h)
    moved, area = g.comm.allreduce(np.array([np.abs(h1 - h0).sum(), h0.sum()]))
    return moved / area


def pls(quick=False, plot=None):
    """Particle vs plain level set: area/volume of phi <= 0 at the end relative to the start,
    and the shape error (`shape_error`).

    zalesak after one revolution, vortex at T = 8, deformation at t = T (the shape returns,
    so the exact ratio is 1); both advection schemes for zalesak. The plain level set with
    first-order reinitialisation is the foundation issue's baseline. The last rows put the
    same leaf grid on a base grid two levels coarser (grid.levels = 2: zalesak leaf 100 on
    base 25, vortex leaf 128 on base 32, deformation leaf 64 on base 16); goal: within 1.5x of the uniform leaf grid's loss.
    """
    res = {"zalesak": 50 if quick else 100, "vortex": 64 if quick else 128,
           "deformation": 32 if quick else 64}
    variants = (("plain", 1), ("plain", 2), ("particle", 2))
    cases = [("zalesak", m, s, 0, o) for s in ("semi-lagrangian", "bfecc") for m, o in variants]
    cases += [(sc, m, "bfecc", 0, o) for sc in ("vortex", "deformation") for m, o in variants]
    cases += [(sc, "particle", "bfecc", 2, 2) for sc in ("zalesak", "vortex", "deformation")]
    rows, turns = [], {}
    for scene, method, scheme, levels, order in cases:
        base = res[scene] >> levels
        sets = [f"grid.resolution={base}", f"grid.levels={levels}", f"advection.scheme={scheme}",
                f"levelset.method={method}", f"levelset.reinit_order={order}", "output.frames=1"]
        outdir = os.path.join("output", "validation",
                              f"pls-{scene}-{res[scene]}-{method}-{scheme}-L{levels}-o{order}")
        sim, wall = run_case(scene, sets, outdir)
        fig = sim.figures()
        rows.append((scene, res[scene], base, method, order, scheme, sim.state.step,
                     fig["levelset.volume_ratio"], shape_error(sim),
                     fig.get("levelset.markers", 0), *escaped_markers(sim, outdir), wall))
        if scene == "zalesak" and levels == 0 and order == 2:
            turns[f"{method} level set, {scheme}, {res[scene]} x {res[scene]}"] = outdir
    if sim.state.grid.comm.rank == 0:
        print(f"escape rule: {sim.state.config['levelset']['escape_rule']}, escape_cells "
              f"{sim.state.config['levelset']['escape_cells']:g}")
        print("| scene | leaf cells | base cells | method | reinit order | scheme | steps | "
              "final/initial | loss | shape error | markers | escaped air | escaped water | "
              "wall s |")
        print("|" + "---|" * 14)
        for (scene, r, base, method, order, scheme, steps, ratio, shape, markers, air, water,
             wall) in rows:
            print(f"| {scene} | {r} | {base} | {method} | {order} | {scheme} | {steps} | "
                  f"{ratio:.4f} | {100 * (1 - ratio):+.2f}% | {100 * shape:.2f}% | {markers} | "
                  f"{air} | {water} | {wall:.1f} |")
        print("reference: the exact ratio is 1 and the exact shape error 0 (the shapes return); "
              "the plain rows with reinit order 1 are the foundation baseline; goals: zalesak "
              "< 1% and 10x below plain, deformation < 3%, coarser base within 1.5x of the "
              "uniform leaf grid")
        if plot:
            from hybrid_mp.validation import plots
            plots.zalesak({k: first_and_last_frames(v) for k, v in turns.items()},
                          os.path.join(plot, "zalesak.png"))
        sys.stdout.flush()


def escaped_markers(sim, outdir):
    """(air, water) markers that left the particle level set over a run (the sums of
    levelset.escaped_air / escaped_water in its diagnostics; 0, 0 for the plain level set and
    on ranks other than 0, which wrote them)."""
    if sim.state.grid.comm.rank != 0:
        return 0, 0
    d = read_diagnostics(outdir)
    return tuple(int(d[k].sum()) if k in d else 0
                 for k in ("levelset.escaped_air", "levelset.escaped_water"))


CASES["pls"] = pls

# Terminal speeds of Tomiyama's correlations in water (rho 998.2 / 1.2, mu 1e-3, sigma 0.0728)
# as computed in ../shared/reference/sph.md, m/s: pure, fully contaminated.
TOMIYAMA_REFERENCE = {1: (0.272, 0.112), 2: (0.288, 0.208), 3: (0.252, 0.252), 5: (0.232, 0.232)}


def bubbles(quick=False, plot=None):
    """A single SPH bubble in still water (scene single-bubble, one-way coupled): its rise
    speed at the end beside the drag law's terminal speed (the seed's analytic v_t; Tomiyama's: the root of
    drag = buoyancy, and the figures of the reference notes)."""
    import math

    from hybrid_mp.particles import drag

    rows, speeds = [], {}
    for law in ("tomiyama-pure", "tomiyama-full", "seed"):
        for d_mm in (1, 2, 3, 5):
            r = d_mm * 5e-4
            # one-way: the terminal speed is the law's slip speed in water at rest
            sets = [f"bubbles.drag={law}", f"bubbles.source_radius=[{r}, {r}]",
                    "bubbles.coupling=one-way", "output.frames=1"]
            outdir = os.path.join("output", "validation", f"bubble-{law}-{d_mm}mm")
            sim, wall = run_case("single-bubble", sets, outdir)
            stage = next(s for s in sim.stages if s.name == "bubbles")
            got = stage.figures()["rise_speed"]
            f = sim.state.config["fluid"]
            if law == "seed":
                k = sim.state.config["bubbles"]["k_drag"]
                g = math.hypot(*f["gravity"])
                want = math.sqrt(4 * math.pi * (f["rho_water"] - f["rho_air"]) * g * r / (3 * k))
                ref = f"analytic {want:.4f}"
            else:
                want = drag.terminal_speed(r, law, stage.prm)
                notes = TOMIYAMA_REFERENCE[d_mm][0 if law == "tomiyama-pure" else 1]
                ref = f"root {want:.4f}; notes {notes:.3f}"
            rows.append((law, d_mm, sim.state.step, f"{got:.5f}", ref, f"{got / want - 1:+.1e}",
                         f"{wall:.1f}"))
            speeds.setdefault(law, []).append((d_mm, got))
    if sim.state.grid.comm.rank == 0:
        _table(rows, ("drag law", "d mm", "steps", "rise m/s", "terminal m/s", "difference",
                      "wall s"))
        if plot:
            from hybrid_mp.validation import plots
            import numpy as np

            d_curve = np.linspace(0.5, 6.0, 111)
            laws = {}
            for law, points in speeds.items():
                v_curve = [drag.terminal_speed(d * 5e-4, law, stage.prm) for d in d_curve]
                laws[law] = (d_curve, v_curve, *zip(*points))
            plots.terminal_speeds(laws, os.path.join(plot, "terminal_speeds.png"))


CASES["bubbles"] = bubbles
PLOTTED = ("bubble-column", "bubbles", "dam-break", "hysing", "hysing-convergence", "kinematic",
           "pls")
PLOTS = os.path.join("output", "validation", "plots")


def _axis_profile(vy, h, y, ci, ck):
    """u_y along x through the axis at height y (the two cell layers beside the mid-plane
    z, cell-centred; vy is (z, y, x))."""
    return vy[ck - 1:ck + 1, int(y / h), :].mean(axis=0)


def half_width(x, u):
    """Half the distance between the two points where the profile u(x) falls to half its
    maximum on either side of it (linear between cells; nan if it never does)."""
    import numpy as np

    i = int(np.argmax(u))
    half = 0.5 * u[i]
    left = np.nonzero(u[:i] < half)[0]
    right = np.nonzero(u[i:] < half)[0]
    if half <= 0 or not len(left) or not len(right):
        return float("nan")
    a, b = left[-1], i + right[0]
    xa = x[a] + (half - u[a]) / (u[a + 1] - u[a]) * (x[a + 1] - x[a])
    xb = x[b - 1] + (half - u[b - 1]) / (u[b] - u[b - 1]) * (x[b] - x[b - 1])
    return 0.5 * float(xb - xa)


COLUMN_HEIGHTS = (0.1, 0.2, 0.25, 0.3, 0.4)  # m; Deen et al. measured at 0.25 m (mid-depth)


def column_figures(outdir, t_from, t_to=float("inf")):
    """The bubble column's figures from a run's diagnostics and frames (rank 0).

    From the diagnostics: the front's speed over heights 0.05 to 0.35 m (a least-squares line
    through bubbles.front(t) before it first reaches 0.35 m), the time of the first burst,
    the bubbles the sparger injected and those made from escaped air markers (the particle
    level set), and over t_from <= t <= t_to the mean gas hold-up (air in bubbles over air plus the
    level set's water at the time), bubble rise speed and water volume (over the first
    step's). From the frames in that window: the water's vertical velocity on the axis at
    COLUMN_HEIGHTS (the four cells around it), the plume's half-width at 0.25 m (`half_width`
    of the mean u_y profile along x through the axis) and the bubbles' mean slip, their
    rise speed minus the water's u_y in their cell; the hold-up of the sparger's bubbles alone
    (radii in bubbles.source_radius); the power the coupling gives the water
    (the force, the buoyancy of the air in bubbles, times the water's u_y at the bubbles,
    volume-weighted) and the resolved flow's viscous dissipation (`viscous_dissipation`)."""
    import glob
    import tomllib

    import numpy as np

    from hybrid_mp.stack import h5py

    d = read_diagnostics(outdir)
    t, front, burst = d["time"], d["bubbles.front"], d["bubbles.burst"]
    rising = (front > 0.05) & (front < 0.35)
    rising &= np.cumsum(front >= 0.35) == 0  # before the front first reaches 0.35 m
    speed = float(np.polyfit(t[rising], front[rising], 1)[0]) if rising.sum() > 2 else np.nan
    late = (t >= t_from) & (t <= t_to)
    air, water = d["bubbles.air_volume"][late], d["levelset.volume"][late]
    out = {"front_speed": speed, "air": float(air.mean()),
           "holdup": float((air / (air + water)).mean()),
           "water": float(water.mean() / d["levelset.volume"][0]),
           "water_end": float(d["levelset.volume"][-1] / d["levelset.volume"][0]),
           "rise": float(np.nanmean(d["bubbles.rise_speed"][late])),
           "surface": float(t[np.argmax(burst > 0)]) if (burst > 0).any() else np.nan,
           "injected": int(d["bubbles.injected"].sum()), "created": int(d["bubbles.created"].sum()),
           "t_end": float(t[-1]), "steps": int(d["step"][-1])}
    # the coupling's force on the water over the buoyancy of the air in bubbles: 1 when drag
    # balances buoyancy, i.e. the deposit passes on exactly the weight the bubbles displace
    with open(os.path.join(outdir, "config.toml"), "rb") as f:
        fluid = tomllib.load(f)["fluid"]
    g = float(np.linalg.norm(fluid["gravity"]))
    rho = fluid["rho_water"] - fluid["rho_air"]
    force = d["bubbles.water_impulse"][late] / d["dt"][late]
    out["force_ratio"] = float(force.sum() / (rho * g * air).sum())
    with open(os.path.join(outdir, "config.toml"), "rb") as f:
        r_source = tomllib.load(f)["bubbles"]["source_radius"]
    axis, profiles, slip, carried, dissipation, sparger = [], [], [], [], [], []
    for path in sorted(glob.glob(os.path.join(outdir, "frames", "*.h5"))):
        with h5py().File(path, "r") as f:
            if not t_from <= f.attrs["time"] <= t_to:
                continue
            h, n = float(f.attrs["h"]), f.attrs["n"]
            vy = f["fields/velocity"][..., 1]  # (z, y, x)
            ci, ck = n[0] // 2, n[2] // 2
            axis.append([float(vy[ck - 1:ck + 1, int(y / h), ci - 1:ci + 1].mean())
                         for y in COLUMN_HEIGHTS])
            profiles.append(_axis_profile(vy, h, 0.25, ci, ck))
            pos, vel, rad = (f[f"particles/bubbles/{k}"][...]
                             for k in ("positions", "velocity", "radius"))
            if len(pos):
                cell = np.minimum((pos / h).astype(int), n - 1)
                water_at = vy[cell[:, 2], cell[:, 1], cell[:, 0]]
                slip.append(vel[:, 1] - water_at)
                carried.append((water_at * rad ** 3).sum() / (rad ** 3).sum())
                # the sparger's bubbles: radii in the source's range (those made from
                # escaped markers have 0.3-0.8 cells; a single source radius is never hit)
                mine = (rad >= r_source[0] * (1 - 1e-12)) & (rad <= r_source[1] * (1 + 1e-12))
                air_all = 4 / 3 * np.pi * (rad ** 3).sum()
                water_now = float(np.interp(f.attrs["time"], t, d["levelset.volume"]))
                sparger.append(4 / 3 * np.pi * (rad[mine] ** 3).sum() / (air_all + water_now))
            dissipation.append(viscous_dissipation(f["fields/velocity"][...],
                                                   f["fields/phi"][...], h, fluid["mu_water"]))
    out["frames"] = len(axis)
    out["axis"] = dict(zip(COLUMN_HEIGHTS, np.mean(axis, axis=0))) if axis else {}
    if profiles:
        x = (np.arange(n[0]) + 0.5) * h
        out["half_width"] = half_width(x, np.mean(profiles, axis=0))
        out["h"] = h
    out["slip"] = float(np.concatenate(slip).mean()) if slip else np.nan
    out["holdup_sparger"] = float(np.mean(sparger)) if sparger else np.nan
    # energy: the coupling works on the water at the rate force x the water's u_y at the
    # bubbles; at steady state the water dissipates as much, the resolved flow by its
    # viscosity (below) and the rest in the discretisation
    out["power"] = float(rho * g * out["air"] * np.mean(carried)) if carried else np.nan
    out["dissipation"] = float(np.mean(dissipation)) if dissipation else np.nan
    return out


def viscous_dissipation(velocity, phi, h, mu):
    """mu times the integral of |grad u|^2 over the water (phi < 0), W: the resolved flow's
    viscous dissipation from a frame's cell-centred velocity ((z, y, x, 3), central
    differences; equal to the integral of 2 mu S:S for a divergence-free field with walls)."""
    import numpy as np

    total = 0.0
    for c in range(3):
        for grad in np.gradient(velocity[..., c], h):
            total += float((grad[phi < 0] ** 2).sum())
    return mu * total * h ** 3


def _set_value(key, default):
    """The value the command line's --set gives `key` (the last one), else `default`."""
    for item in reversed(EXTRA_SETS):
        k, _, v = item.partition("=")
        if k.strip() == key:
            return type(default)(v.strip())
    return default


def bubble_column(quick=False, plot=None):
    """Deen et al. 2001's square bubble column (scene bubble-column) with two-way coupling:
    the plume's front speed (one-way beside it: the bubbles' own terminal speed), the water's
    vertical velocity on the axis, and the gas hold-up beside the drift-flux estimate
    U_s / (C0 U_s + v_t) (Zuber and Findlay, C0 = 1, v_t from the drag law in use).

    Two-way at h = 6.25 mm (96 cells along y; --quick: 24, h = 25 mm) to t_end (4 s; quick
    3 s), averages over t >= t_end / 2; one-way to 2.2 s at 24 cells with the plain level set
    (the water stays at rest, so the front rises at v_t on any grid). --set grid.resolution=N
    and --set time.t_end=T choose the two-way run's grid and end (its directory is named by
    N); its level set is the scene's (the particle level set) unless --set
    levelset.method=plain. The gas is the sparger's bubbles and those made from escaped air
    markers; both counts are printed. --plot draws bubble_column.png
    (scripts/bubble_column_figure.py)."""
    from hybrid_mp.particles import drag

    res = _set_value("grid.resolution", 24 if quick else 96)
    t_end = _set_value("time.t_end", 3.0 if quick else 4.0)
    t_from = t_end / 2
    runs = {}
    for coupling, n, t in (("two-way", res, t_end), ("one-way", 24, 2.2)):
        outdir = os.path.join("output", "validation", f"bubble-column-{coupling}-{n}")
        sets = [f"grid.resolution={n}", "output.interval=0.25", f"time.t_end={t}",
                f"bubbles.coupling={coupling}"]
        one_way = coupling == "one-way"
        sim, wall = run_case("bubble-column", [] if one_way else sets, outdir,
                             after=sets + ["levelset.method=plain"] if one_way else ())
        runs[coupling] = (sim, wall, outdir)
    sim = runs["two-way"][0]
    if sim.state.grid.comm.rank != 0:
        return
    c = sim.state.config
    b = c["bubbles"]
    stage = next(s for s in sim.stages if s.name == "bubbles")
    r = 0.5 * (b["source_radius"][0] + b["source_radius"][1])
    v_t = drag.terminal_speed(r, b["drag"], stage.prm)
    area = c["domain"]["size"][0] * c["domain"]["size"][2]
    u_s = b["source_rate"] * drag.sphere_volume(r) / area
    two = column_figures(runs["two-way"][2], t_from)
    one = column_figures(runs["one-way"][2], 2.2)
    print(f"bubble column, {sim.state.grid.describe()}, level set {c['levelset']['method']}, "
          f"d = {2e3 * r:g} mm, drag {b['drag']}: v_t = {v_t:.4f} m/s, U_s = {1e3 * u_s:.2f} "
          f"mm/s; two-way to t = {t_end:g} s ({sim.state.step} steps, "
          f"{runs['two-way'][1]:.0f} s), averages over t >= {t_from:g} s ({two['frames']} "
          f"frames); one-way at 24 cells, plain level set")
    _table(column_rows(two, one, v_t, u_s, r), ("figure", "two-way", "one-way", "reference"))
    if plot:
        from hybrid_mp.validation import plots
        plots.bubble_column({f"two-way {res}": runs["two-way"][2],
                             "one-way 24": runs["one-way"][2]}, t_from,
                            os.path.join(plot, "bubble_column.png"))


def column_rows(two, one, v_t, u_s, r):
    """The bubble column's table rows (figure, two-way, one-way, reference) from
    `column_figures` of the two runs (one may be None)."""
    one = one or {}
    rows = [("front speed m/s (0.05-0.35 m)", f"{two['front_speed']:.3f}",
             f"{one.get('front_speed', float('nan')):.3f}",
             f"v_t = {v_t:.3f} (one-way: the front rises at v_t)"),
            ("first bubble bursts at the surface, s", f"{two['surface']:.2f}",
             f"{one.get('surface', float('nan')):.2f}", f"(0.45 m - r) / v_t = {(0.45 - r) / v_t:.2f}"),
            ("mean bubble rise speed m/s", f"{two['rise']:.3f}", "", f"v_t = {v_t:.3f}"),
            ("mean slip: bubble rise minus water u_y in its cell, m/s", f"{two['slip']:.3f}", "",
             f"v_t = {v_t:.3f}"),
            ("gas hold-up", f"{100 * two['holdup']:.2f}%", "",
             f"drift flux U_s / (U_s + v_t) = {100 * u_s / (u_s + v_t):.2f}%; "
             f"with the mean rise speed U_s / v_b = {100 * u_s / two['rise']:.2f}%"),
            ("gas hold-up of the sparger's bubbles alone (frames)",
             f"{100 * two['holdup_sparger']:.2f}%", "", ""),
            ("bubbles from the sparger / from escaped air markers",
             f"{two['injected']} / {two['created']}", "", ""),
            ("coupling force on the water / buoyancy of the air in bubbles",
             f"{two['force_ratio']:.3f}", "", "1 (drag balances buoyancy)"),
            ("power the coupling gives the water, W", f"{two['power']:.3f}", "", ""),
            ("viscous dissipation of the resolved water flow, W", f"{two['dissipation']:.4f}",
             "", "= the power at steady state, less what the discretisation dissipates"),
            ("water volume (mean) / at the start", f"{two['water']:.3f}", "", "1"),
            ("water volume at the end / at the start", f"{two['water_end']:.3f}", "", "1"),
            ("plume half-width at y = 0.25 m (u_y at half its peak), mm",
             f"{1e3 * two.get('half_width', float('nan')):.1f}", "",
             "sparger half-width 15")]
    rows += [(f"water u_y on the axis at y = {y:g} m, m/s", f"{v:.3f}", "", "")
             for y, v in two["axis"].items()]
    return rows


CASES["bubble-column"] = bubble_column


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m hybrid_mp.validation")
    p.add_argument("case", choices=sorted(CASES))
    p.add_argument("--quick", action="store_true", help="coarser grids, for a fast check")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change a key in every run of the case (repeatable)")
    p.add_argument("--plot", nargs="?", const=PLOTS, metavar="DIR",
                   help=f"also write the case's figures beside the references as PNGs into "
                        f"DIR (default {PLOTS}; cases {', '.join(PLOTTED)})")
    args, petsc_args = p.parse_known_args(argv)
    EXTRA_SETS[:] = args.set
    if args.plot and args.case not in PLOTTED:
        if world_rank() == 0:
            print(f"{p.prog}: error: --plot: case {args.case} has no plots (cases with plots: "
                  f"{', '.join(PLOTTED)})", file=sys.stderr)
        return 2
    init_petsc(petsc_args)
    CASES[args.case](quick=args.quick, plot=args.plot)
    return 0


