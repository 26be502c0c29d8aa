"""`hybrid-mp compare SCENE`: one scene run under two or more variants, side by side.

    hybrid-mp compare pour --set grid.resolution=32 --t-end 0.6
    mpirun -n 2 python -m hybrid_mp compare pour --set grid.resolution=16 --steps 20 \\
        --variant sph:bubbles.enabled=true --variant grid-only:bubbles.enabled=false

A variant is `NAME:KEY=VALUE,KEY=VALUE,...`: the assignments of --set, applied after the common
--config and --set (`NAME:` alone runs the scene as it is; a comma only separates assignments
where the next word is a KEY=, so list values keep theirs). Without --variant the variants are
`conversion` (conversion.enabled=true) and `no-conversion` (conversion.enabled=false, the
seed's all-SPH baseline). Every variant's config is checked before the first one runs.

The variants run one after another in this process's MPI world (every rank runs each in turn,
so `mpirun -n N` gives each variant N ranks), each into its own run directory DIR/NAME: a
complete run (frames, checkpoints, diagnostics.csv, config.toml) to open, render or restart as
any other. Then rank 0 reads their diagnostics.csv and writes

    DIR/compare.csv  one row per step per variant (step 0 is the initial state): variant, step,
                     time, dt, wall_step and every column of PANELS that some variant has
                     (empty where this variant has not)
    DIR/compare.md   a side-by-side summary: a column per variant
    DIR/compare.png  the PANELS over simulated time: a row per panel, a column per variant

DIR is --output (default output/SCENE-compare). Nothing there is replaced without --overwrite
(or --force): neither a variant's run directory nor a compare.* file. Columns of PANELS that no
variant's diagnostics have are skipped, said once (on stdout and in compare.md). A run stopped
by SIGTERM/SIGUSR1 ends the comparison (exit 75, no table): run it again with --overwrite.
"""

import argparse
import csv
import os
import shlex
import sys
from dataclasses import dataclass, field

import numpy as np

from hybrid_mp.errors import EXIT_RESUME, UsageError
from hybrid_mp.stack import release_petsc_objects

OUTPUTS = ("compare.csv", "compare.md", "compare.png")
DEFAULT_VARIANTS = ("conversion:conversion.enabled=true", "no-conversion:conversion.enabled=false")


@dataclass(frozen=True)
class Series:
    """One diagnostics column in a panel. `kind`: "stock" (an amount at each step: plotted as
    it is, summarised by its last and largest value), "per step" (what happened in the step:
    plotted as it is, summarised by its total) or "running total" (a per-step figure plotted as
    its sum so far, summarised by its total)."""
    column: str
    label: str
    kind: str = "stock"


# The plotted and tabulated columns, by name. The conversion.* ones are the conversion stage's
# air accounting (issue 10, docs/conversion.md); a column no variant's diagnostics hold is skipped.
PANELS = (
    ("SPH bubbles", "count", (Series("bubbles.alive", "bubbles"),)),
    ("air volume", "m^3; m^2 in 2D", (
        Series("bubbles.air_volume", "in SPH bubbles"),
        Series("conversion.pocket_air", "in level-set pockets in the water"),
        Series("bubbles.burst_volume", "burst at the surface, so far", "running total"),
        Series("conversion.to_levelset_air", "converted to level set, so far", "running total"),
        Series("conversion.to_bubbles_air", "converted to bubbles, so far", "running total"),
        Series("conversion.vented_air", "pockets vented to the open air, so far", "running total"),
        Series("conversion.levelset_air", "pocket air made (+) or lost (-) by the level set, so far",
               "running total"),
        Series("conversion.held_air", "pocket air put back by conversion.hold, so far",
               "running total"),
        Series("conversion.entrained_air", "entrained air, total"),
    )),
    ("per step", "count", (
        Series("levelset.escaped_air", "escaped air markers", "per step"),
        Series("bubbles.created", "bubbles made of escaped air", "per step"),
        Series("bubbles.injected", "bubbles injected", "per step"),
        Series("bubbles.burst", "bubbles burst", "per step"),
        Series("conversion.to_levelset", "clusters to level set", "per step"),
        Series("conversion.to_bubbles", "pockets to bubbles", "per step"),
        Series("conversion.absorbed", "bubbles absorbed into pockets", "per step"),
    )),
    ("cost per step", "wall s", None),  # None: wall_step and every STAGE.wall column
)
KEYS = ("step", "time", "dt", "wall_step")


@dataclass
class Variant:
    name: str
    spec: str  # as given
    assignments: list = field(default_factory=list)  # "KEY=VALUE" strings

    @property
    def overrides(self):
        from hybrid_mp.app.config import parse_assignment

        out = {}
        for text in self.assignments:
            sec, key, value = parse_assignment(text)
            out.setdefault(sec, {})[key] = value
        return out


def parse_variant(spec):
    """'NAME:KEY=VALUE,KEY=VALUE' -> Variant (UsageError naming what is wrong)."""
    import re

    name, colon, rest = spec.partition(":")
    if not colon or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+-]*", name):
        raise UsageError(f"--variant {spec}: expected NAME:KEY=VALUE,... with a NAME of letters, "
                         "digits and _.+- (it names the variant's run directory)")
    items = [] if not rest.strip() else \
        [s.strip() for s in re.split(r",(?=\s*[A-Za-z_]\w*\.\w+\s*=)", rest)]
    for text in items:
        if not re.fullmatch(r"[A-Za-z_]\w*\.\w+\s*=.*\S.*", text):
            raise UsageError(f"--variant {spec}: '{text}' is not KEY=VALUE "
                             "(e.g. bubbles.enabled=false)")
    return Variant(name, spec, items)


def parse_variants(specs):
    variants = [parse_variant(s) for s in specs]
    if len(variants) < 2:
        raise UsageError("a comparison needs two or more --variant NAME:KEY=VALUE,...")
    names = [v.name for v in variants]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UsageError(f"--variant: the name {twice[0]} is given twice (names must differ)")
    return variants


def parser(cls=argparse.ArgumentParser):
    from hybrid_mp.app.cli import add_run_options

    p = cls(prog="hybrid-mp compare", allow_abbrev=False,
            description="Run a scene under two or more variants and write a side-by-side table "
                        "(compare.csv, compare.md) and plot (compare.png) of their diagnostics.")
    p.add_argument("scene", help="a scene name (see hybrid-mp --list) or a scene .toml file")
    p.add_argument("--variant", metavar="NAME:KEY=VALUE,...", action="append", default=[],
                   dest="variants",
                   help="one variant (repeatable, two or more); default: conversion on and off")
    add_run_options(p, "where the variants' runs and the comparison go "
                       "(default: output/SCENE-compare)")
    p.add_argument("--force", action="store_true", dest="overwrite", help="same as --overwrite")
    return p


def main(argv, parser_class=argparse.ArgumentParser):
    from hybrid_mp.app import cli, driver
    from hybrid_mp.core.schedules import listen_for_stop_signals
    from hybrid_mp.stack import init_petsc, world_rank

    listen_for_stop_signals()
    ours, petsc_args = cli.split_argv(argv)
    args = parser(parser_class).parse_args(ours)
    given = bool(args.variants)
    variants = parse_variants(args.variants or DEFAULT_VARIANTS)
    init_petsc(petsc_args)
    flags = cli.run_flags(args)
    common = driver.resolve_config(args.scene, **flags)  # errors of the common settings, as is
    configs = {}
    for v in variants:
        try:
            configs[v.name] = driver.resolve_config(args.scene, overrides=v.overrides, **flags)
        except UsageError as exc:
            default = "" if given else " (a default variant; choose others with --variant)"
            raise UsageError(f"--variant {v.spec}{default}: {exc}") from None
    outdir = args.output or os.path.join("output", f"{common['scene']['name'] or 'run'}-compare")
    run_dirs = {v.name: os.path.join(outdir, v.name) for v in variants}
    driver.on_root(check_output, outdir, list(run_dirs.values()), args.overwrite)
    root = world_rank() == 0
    for v in variants:
        if root and not args.quiet:
            print(f"compare: variant {v.name} ({', '.join(v.assignments) or 'the scene as it is'})"
                  f" -> {run_dirs[v.name]}", flush=True)
        driver.prepare_output(run_dirs[v.name], overwrite=args.overwrite)
        sim, _ = driver.build(configs[v.name], run_dirs[v.name], quiet=args.quiet,
                              max_steps=args.steps)
        sim.run()
        if sim.stopped_by is not None:
            if root:
                print(f"{cli.resume_message(sim, run_dirs[v.name])}; the comparison stopped "
                      f"with variant {v.name}: run it again with --overwrite", file=sys.stderr)
            release_petsc_objects(sim)
            return EXIT_RESUME
        release_petsc_objects(sim)  # before the next variant builds its own, in one order
        del sim
    from hybrid_mp.stack import mpi

    command = shlex.join(["hybrid-mp", "compare", *argv])
    ranks = mpi().COMM_WORLD.size
    skipped = driver.on_root(write_comparison, outdir, variants, run_dirs, command, ranks)
    if root:
        if skipped:
            print(f"compare: not in any variant's diagnostics, skipped: {', '.join(skipped)}")
        if not args.quiet:
            print(f"comparison in {outdir}: {', '.join(OUTPUTS)}")
    return 0


def check_output(outdir, run_dirs, overwrite):
    """UsageError if `outdir` cannot hold the comparison, or (unless `overwrite`) naming what
    in it the comparison would replace."""
    from hybrid_mp.app.driver import held_run

    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise UsageError(f"--output {outdir}: exists and is not a directory")
    if overwrite:
        return
    held = [os.path.join(outdir, n) for n in OUTPUTS if os.path.exists(os.path.join(outdir, n))]
    held += [d for d in run_dirs if held_run(d)]
    if held:
        more = f" (and {len(held) - 1} more)" if len(held) > 1 else ""
        raise UsageError(f"{held[0]} already exists{more}; "
                         "pass --overwrite to replace the comparison or --output to choose another")


def write_comparison(outdir, variants, run_dirs, command, ranks):
    """compare.csv, compare.md and compare.png from the variants' diagnostics.csv (one
    process); returns the PANELS columns that no variant has."""
    from hybrid_mp.validation import read_diagnostics

    tables = {v.name: read_diagnostics(run_dirs[v.name]) for v in variants}
    panels, skipped = present_panels(tables)
    columns = [s.column for _, _, series in panels for s in series if s.column not in KEYS]
    write_table(os.path.join(outdir, "compare.csv"), tables, KEYS + tuple(columns))
    with open(os.path.join(outdir, "compare.md"), "w") as f:
        f.write(summary(tables, variants, panels, skipped, command, ranks))
    plot(os.path.join(outdir, "compare.png"), tables, variants, panels)
    return skipped


def present_panels(tables):
    """PANELS with the series some variant has (the cost panel: wall_step and each stage's
    wall time, in the order of the first variant that has it); and the names none has."""
    have = {}
    for table in tables.values():
        have.update(dict.fromkeys(table))
    panels, skipped = [], []
    for title, unit, series in PANELS:
        if series is None:
            series = (Series("wall_step", "whole step", "per step"),
                      *(Series(c, c[:-len(".wall")], "per step")
                        for c in have if c.endswith(".wall")))
        kept = [s for s in series if s.column in have]
        skipped += [s.column for s in series if s.column not in have]
        if kept:
            panels.append((title, unit, kept))
    return panels, skipped


def write_table(path, tables, columns):
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(("variant", *columns))
        for name, table in tables.items():
            for i in range(len(table["step"])):
                out.writerow((name, *(_text(table[c][i]) if c in table else "" for c in columns)))


def _text(value):
    value = float(value)
    return str(int(value)) if value.is_integer() and abs(value) < 2**53 else repr(value)


def values(table, s):
    """(time, values) of series `s` as plotted: per-step figures and walls without step 0
    (the initial state, no step taken), running totals summed."""
    t, y = table["time"], table[s.column].astype(float)
    if s.kind == "running total":
        return t, np.cumsum(np.nan_to_num(y))
    if s.kind == "per step":
        return t[1:], y[1:]
    return t, y


def summary(tables, variants, panels, skipped, command, ranks):
    """The Markdown side-by-side summary."""
    names = [v.name for v in variants]
    lines = [f"# Comparison: `{command}`", "",
             f"{ranks} MPI rank{'s' if ranks > 1 else ''}; each variant ran in DIR/NAME, one "
             "after another in the same MPI world.", "",
             "| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]

    def row(label, cells):
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    row("settings", [", ".join(f"`{a}`" for a in v.assignments) or "the scene as it is"
                     for v in variants])
    row("steps", [str(len(tables[n]["step"]) - 1) for n in names])
    row("simulated time reached", [f"{tables[n]['time'][-1]:.4g}" for n in names])

    def cell(name, s, how):
        if s.column not in tables[name]:
            return "-"
        y = values(tables[name], s)[1]
        if how == "total":
            return _g(np.nansum(y) if s.kind == "per step" else y[-1]) if len(y) else "-"
        if how == "median":
            return _g(np.nanmedian(y)) if len(y) else "-"
        return f"{_g(y[-1])} (max {_g(np.nanmax(y))})"

    for title, unit, series in panels:
        cost = title == "cost per step"
        for s in series:
            if cost:
                row(f"wall s per step, {s.label}: median", [cell(n, s, "median") for n in names])
            elif s.kind == "stock":
                row(f"{title}, {s.label} ({unit}): last (max)", [cell(n, s, "last") for n in names])
            else:
                row(f"{title}, {s.label} ({unit}): total", [cell(n, s, "total") for n in names])
    wall = Series("wall_step", "", "per step")
    totals = [float(np.nansum(values(tables[n], wall)[1])) for n in names]
    row("wall s of all steps", [f"{w:.4g}" for w in totals])
    row(f"ratio to {names[0]}", [f"{w / totals[0]:.3f}" if totals[0] > 0 else "-" for w in totals])
    lines += ["", "Wall times are of one machine in one invocation; the first variant's first "
              "steps also pay for one-time work (numba loading its compiled kernels, PETSc and "
              "hypre set-up), hence medians. Only ratios within one comparison mean anything.",
              "'-': not in that variant's diagnostics."]
    if skipped:
        lines.append(f"Not in any variant's diagnostics (skipped): {', '.join(skipped)}.")
    lines.append("Table: compare.csv (a row per step per variant); plot: compare.png.")
    return "\n".join(lines) + "\n"


def _g(x):
    return f"{x:.4g}"


def plot(path, tables, variants, panels):
    """compare.png: a row per panel, a column per variant, shared axes (matplotlib, Agg)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(variants) + 1.8, 2.6 * len(panels)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), len(variants), sharex=True, sharey="row", squeeze=False)
    for r, (title, unit, series) in enumerate(panels):
        for c, v in enumerate(variants):
            ax = axes[r][c]
            table = tables[v.name]
            for k, s in enumerate(series):
                if s.column in table:
                    ax.plot(*values(table, s), color=f"C{k % 10}", lw=1.2, label=s.label)
            if not ax.lines:
                ax.text(0.5, 0.5, "not in this variant's diagnostics", ha="center",
                        va="center", transform=ax.transAxes, color="0.5")
            if r == 0:
                ax.set_title(v.name)
            if c == 0:
                ax.set_ylabel(f"{title}\n({unit})")
            if r == len(panels) - 1:
                ax.set_xlabel("simulated time (s)")
            ax.grid(alpha=0.3)
        handles = {}
        for ax in axes[r]:
            for h, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, h)
        axes[r][-1].legend(handles.values(), handles.keys(), fontsize=7,
                           loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.savefig(path, dpi=100)
