"""The command line: `hybrid-mp SCENE [options] [PETSc options]`, also `python -m hybrid_mp`.

GNU-style options are ours; single-dash options (`-log_view`, `-pressure_ksp_monitor`) go to
PETSc's options database. Bad input of any kind ends in one line on stderr and exit status 2.
Exit status: 0 done, 2 bad input or a failed solver, 74 an output write failed (no space, not
writable), 75 stopped by SIGTERM/SIGUSR1 after writing a checkpoint (resume with --restart),
1 a bug (see hybrid_mp.errors).
"""

import argparse
import difflib
import os
import sys

from hybrid_mp.errors import (
    EXIT_OUTPUT,
    EXIT_RESUME,
    EXIT_USAGE,
    OutputError,
    RankError,
    SolverError,
    UsageError,
)
from hybrid_mp.stack import release_petsc_objects, world_rank as _rank

PROG = "hybrid-mp"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse prints usage and exits; we want one line and status 2
        raise UsageError(message)


def _parser():
    p = _Parser(
        prog=PROG, allow_abbrev=False,
        description="Simulate water with air bubbles at every scale on PETSc and MPI.",
        epilog="Single-dash options (e.g. -log_view) are passed to PETSc. "
               "Run in parallel with: mpirun -n 2 python -m hybrid_mp SCENE. "
               "SIGTERM or SIGUSR1 stops a run at the end of its step with a checkpoint "
               f"(exit status {EXIT_RESUME}); a failed output write exits with {EXIT_OUTPUT}.",
    )
    p.add_argument("scene", nargs="?", help="a scene name (see --list) or a scene .toml file")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")
    add_run_options(p, "output directory (default: output/SCENE)")
    p.add_argument("--restart", metavar="PATH",
                   help="resume from a run directory's latest checkpoint or from a checkpoint file")
    p.add_argument("--show-config", action="store_true",
                   help="print the fully resolved config as TOML and exit")
    p.add_argument("--version", action="store_true", help="print versions and exit")
    return p


def add_run_options(p, output_help):
    """The options that shape a run (its settings, length, output), shared by the main command
    and `hybrid-mp compare`; `run_flags(args)` hands them to driver.resolve_config."""
    p.add_argument("--output", metavar="DIR", help=output_help)
    p.add_argument("--config", metavar="FILE", action="append", default=[],
                   help="TOML file of overrides (repeatable, applied in order)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="sets",
                   help="override one key, e.g. --set grid.resolution=64 (repeatable)")
    p.add_argument("--t-end", type=float, metavar="T", help="simulated end time (time.t_end)")
    p.add_argument("--steps", type=int, metavar="N", help="stop after N steps of this run")
    p.add_argument("--frames", type=int, metavar="N", help="output frames over the run (output.frames)")
    p.add_argument("--interval", type=float, metavar="T",
                   help="simulated time between frames (output.interval)")
    p.add_argument("--checkpoint-every", type=int, metavar="K",
                   help="checkpoint every K frames (output.checkpoint_every); always at the end")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run_flags(args):
    """driver.resolve_config's keyword arguments from the options of `add_run_options`."""
    return dict(configs=args.config, sets=args.sets, t_end=args.t_end, frames=args.frames,
                interval=args.interval, checkpoint_every=args.checkpoint_every, steps=args.steps)


def _is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def split_argv(argv):
    """(our arguments, PETSc options): a single-dash word (not a number, not -h) starts a
    PETSc option and takes the next word as its value unless that starts with a dash. PETSc
    options therefore go after the scene: `hybrid-mp SCENE -log_view`."""
    ours, petsc_args = [], []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("-") and not arg.startswith("--") and arg != "-h" and not _is_number(arg):
            petsc_args.append(arg)
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if nxt is not None and (not nxt.startswith("-") or _is_number(nxt)):
                petsc_args.append(nxt)
                i += 1
        else:
            ours.append(arg)
        i += 1
    return ours, petsc_args


def check_extras(extras):
    """Arguments argparse did not know are errors: name the closest option."""
    known = [a for action in _parser()._actions for a in action.option_strings]
    for arg in extras:
        if arg.startswith("--"):
            name = arg.split("=", 1)[0]
            match = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f"; did you mean {match[0]}?" if match else ""
            raise UsageError(f"unknown option {name}{hint} (PETSc options take a single dash)")
        raise UsageError(f"unexpected argument '{arg}'")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        status = _main(argv)
        release_petsc_objects()  # every rank returned here together: no hang in PetscFinalize
        return status
    except (UsageError, SolverError) as exc:
        if _rank() == 0:
            kind = "error" if isinstance(exc, UsageError) else "solver error"
            print(f"{PROG}: {kind}: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except OutputError as exc:
        if _rank() == 0:
            print(f"{PROG}: output error: {' '.join(str(exc).split())}", file=sys.stderr)
        _exit_after_failed_write(EXIT_OUTPUT)
    except RankError as exc:  # this rank only: the others may be in a collective
        print(f"{PROG}: solver error on rank {_rank()}: {' '.join(str(exc).split())}",
              file=sys.stderr)
        _abort_job(EXIT_USAGE)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except Exception:
        # Not an error every rank reached together (those are UsageError / SolverError): the
        # other ranks may be waiting in a collective, so end the whole job, not this rank.
        import traceback

        traceback.print_exc()
        _abort_job(1)
        return 1


def _exit_after_failed_write(status):
    """End the process now, on every rank (they all raised OutputError together).

    HDF5 cannot close a file whose write failed: its exit handlers, run by MPI_Finalize or at
    interpreter exit, then crash (SEGV, exit 59, measured on Open MPI 4.1 with a full tmpfs).
    So the ranks meet once and leave without them; mpirun passes the status on.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is not None and mpi.Is_initialized() and not mpi.Is_finalized():
        mpi.COMM_WORLD.Barrier()
    os._exit(status)


def _abort_job(status):
    """MPI_Abort on COMM_WORLD when MPI is up with more than one rank (else nothing)."""
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is not None and mpi.Is_initialized() and not mpi.Is_finalized() \
            and mpi.COMM_WORLD.size > 1:
        sys.stderr.flush()
        mpi.COMM_WORLD.Abort(status)


# `hybrid-mp NAME ...` for these names runs a subcommand instead of a scene: a tool on a finished
# run's output, or (compare) a scene under several variants, tabulated and plotted side by side
TOOLS = {"export": "hybrid_mp.app.export", "render": "hybrid_mp.app.render",
         "paraview": "hybrid_mp.app.paraview", "compare": "hybrid_mp.app.compare"}


def _main(argv):
    if argv and argv[0] in TOOLS:
        import importlib

        return importlib.import_module(TOOLS[argv[0]]).main(argv[1:], parser_class=_Parser)
    from hybrid_mp.core.schedules import listen_for_stop_signals

    listen_for_stop_signals()  # a time-limit signal while the run is being built is not fatal
    ours, petsc_args = split_argv(argv)
    args, extras = _parser().parse_known_args(ours)
    check_extras(extras)
    if args.list:
        from hybrid_mp.app.scenes import describe_scenes

        print("\n".join(describe_scenes()))
        return 0
    from hybrid_mp.stack import init_petsc

    init_petsc(petsc_args)
    if args.version:
        from hybrid_mp.stack import versions

        if _rank() == 0:
            print("\n".join(f"{k} {v}" for k, v in versions().items()))
        return 0
    if not args.scene and not args.restart:
        raise UsageError("no scene given: name one (see --list) or pass --restart DIR")

    from hybrid_mp.app import driver

    restart = driver.find_restart(args.restart) if args.restart else None
    config = driver.resolve_config(args.scene, restart, **run_flags(args))
    if args.show_config:
        if _rank() == 0:
            from hybrid_mp.app.config import dumps

            print(dumps(config), end="")
        return 0
    outdir = args.output or (driver.restart_directory(restart) if restart
                             else os.path.join("output", config["scene"]["name"]))
    driver.prepare_output(outdir, overwrite=args.overwrite,
                          continuing=restart is not None and
                          os.path.abspath(outdir) == os.path.abspath(driver.restart_directory(restart)))
    sim, hint = driver.build(config, outdir, restart=restart, quiet=args.quiet, max_steps=args.steps)
    try:
        sim.run()
    except OutputError as exc:
        from hybrid_mp.io.checkpoint import latest_checkpoint

        kept = latest_checkpoint(outdir)
        raise OutputError(f"{exc}; the last good checkpoint is {kept} (resume with --restart "
                          f"{outdir} once there is space)" if kept else f"{exc}") from None
    status = 0
    if sim.stopped_by is not None:
        if _rank() == 0:
            print(resume_message(sim, outdir), file=sys.stderr)
        status = EXIT_RESUME
    elif _rank() == 0 and not args.quiet:
        print(f"output in {outdir}; {hint}")
    release_petsc_objects(sim)  # in one order on every rank: no garbage left to disagree on
    return status


def resume_message(sim, outdir):
    """The line a run stopped by a signal ends with: where it stopped and how to go on."""
    from hybrid_mp.io.checkpoint import latest_checkpoint

    size = sim.state.grid.comm.size
    launcher = f"mpirun -n {size} " if size > 1 else ""
    st = sim.state
    return (f"{PROG}: stopped by {sim.stopped_by} at step {st.step}, t = {st.time:.6g}; "
            f"checkpoint {latest_checkpoint(outdir)}; resume with: "
            f"{launcher}{PROG} --restart {outdir}")

