"""Import the parallel stack (petsc4py, mpi4py, parallel h5py) the same way everywhere.

Debian's petsc4py lives under PETSC_DIR and is only put on sys.path by a .pth file that reads
PETSC_DIR at interpreter start; Debian's h5py picks its MPI build only under mpirun. This module
fixes both before the first import, so neither users nor tests export anything by hand.
"""

import glob
import os
import sys

from hybrid_mp.errors import UsageError

# hypre is built with OpenMP: one thread per rank, or ranks that fill the cores slow down ~2x.
os.environ.setdefault("OMP_NUM_THREADS", "1")

_DEBIAN_PETSC = "/usr/lib/petscdir/petsc3*/x86_64-linux-gnu-real/lib/python3/dist-packages"


def world_rank():
    """This process's MPI rank, from MPI if it is up, else from the launcher's environment."""
    if "mpi4py.MPI" in sys.modules:
        return sys.modules["mpi4py.MPI"].COMM_WORLD.rank
    for var in ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID"):
        if var in os.environ:
            return int(os.environ[var])
    return 0


def _add_debian_petsc_path():
    for path in sorted(glob.glob(_DEBIAN_PETSC), reverse=True):
        if path not in sys.path:
            sys.path.append(path)
        return


def init_petsc(petsc_args=()):
    """Initialise petsc4py with `petsc_args` (single-dash PETSc options) and return PETSc.

    Must run before anything imports `petsc4py.PETSc`; later calls only return the module.
    """
    if "petsc4py.PETSc" in sys.modules:
        return sys.modules["petsc4py.PETSc"]
    try:
        import petsc4py
    except ImportError:
        _add_debian_petsc_path()
        try:
            import petsc4py
        except ImportError:
            raise UsageError(
                "petsc4py is not importable: run 'make setup' (Debian) or load your site's "
                "petsc4py before installing hybrid_mp (see README, 'Existing HPC environment')"
            ) from None
    added = _singleton_mca()
    try:
        petsc4py.init([sys.argv[0], *petsc_args])
        from petsc4py import PETSc  # MPI_Init, unless mpi4py did it
    finally:
        for key in added:  # our own MPI start only: not a child's mpirun
            del os.environ[key]
    return PETSc


# A process started without a launcher is an MPI singleton. Open MPI 4.1 then starts an orted
# for it and initialises the Omni-Path library (psm2: a timing loop on every core) before it
# falls back to shared memory: 0.4-0.7 s of every 1-rank run here (docs/performance.md,
# session 9), of no use to one process alone (it spawns no processes and sends no messages).
_SINGLETON_MCA = {"OMPI_MCA_ess_singleton_isolated": "1", "OMPI_MCA_pml": "ob1"}
_LAUNCHER_VARS = ("OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK", "SLURM_PROCID")


def _singleton_mca():
    """Set the singleton's Open MPI choices the user has not set; return the keys set."""
    if any(v in os.environ for v in _LAUNCHER_VARS):
        return []
    added = [k for k in _SINGLETON_MCA if k not in os.environ]
    os.environ.update({k: _SINGLETON_MCA[k] for k in added})
    return added


def petsc():
    """The PETSc module, initialised with no options if nobody initialised it yet."""
    return init_petsc()


def release_petsc_objects(*roots):
    """Collective: destroy the PETSc objects reachable from `roots` (e.g. a finished
    Simulation), in the same order on every rank, then the ones Python has dropped.

    petsc4py (3.18) frees the PETSc object of a parallel wrapper that Python drops with
    PetscObjectDelayedDestroy: the object goes to a per-communicator garbage only if its PETSc
    reference count reaches zero there (a Vec's DMDA is still held by the Vec, a KSP's Mat by
    the KSP), and the collective PetscGarbageCleanup destroys what every rank has put there.
    Python's garbage collector frees a reference cycle in an order that depends on each rank's
    own collection history, so the ranks can end with different garbage; at exit petsc4py's
    own clean-up then finds PETSC_COMM_WORLD with PETSc's inner communicator on one rank only:
    that rank waits in the garbage's gather, the other in MPI_Comm_dup (seen: a 2-rank pour
    of 2 steps hung at exit), and objects left for PetscFinalize to destroy on one rank can
    crash there (make demo at 483e54a: SEGV after the run, exit 59). Destroying the objects
    outright, in one order, leaves no garbage to disagree about; the wrappers Python frees
    afterwards hold nothing. Then, as before, what Python dropped is collected and cleaned up
    at one point on every rank. Nothing to do where PETSc was never loaded.
    """
    if "petsc4py.PETSc" not in sys.modules:
        return
    import gc

    for obj in _petsc_objects(roots):
        obj.destroy()
    gc.collect()
    sys.modules["petsc4py.PETSc"].garbage_cleanup()


def _petsc_objects(roots):
    """The petsc4py objects reachable from `roots`, each once, depth first in the order of
    each object's references (attribute dicts and lists in insertion order): the same on every
    rank for objects every rank built alike. Modules, classes, functions and numba's
    dispatchers are not followed (they lead to everything else)."""
    import gc
    import types

    PETSc = sys.modules["petsc4py.PETSc"]
    stop = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType,
            types.CodeType, types.FrameType)
    found, seen, todo = [], set(), list(reversed(roots))
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, stop) or \
                type(obj).__module__.startswith(("numba", "llvmlite")):
            continue
        seen.add(id(obj))
        if isinstance(obj, PETSc.Object):
            found.append(obj)
        todo.extend(reversed(gc.get_referents(obj)))
    return found


def mpi():
    from mpi4py import MPI

    return MPI


def h5py():
    """Parallel h5py; refuses a serial build, since every rank writes its own block."""
    os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")
    import h5py as _h5py

    if not _h5py.get_config().mpi:
        raise UsageError(
            "h5py was built without MPI: install Debian's python3-h5py-mpi (make setup) or "
            "your site's parallel h5py"
        )
    return _h5py


def versions():
    """Versions of the stack, recorded in every run's config.toml."""
    PETSc = petsc()
    MPI = mpi()
    import numba
    import numpy

    import hybrid_mp

    h5 = h5py()
    return {
        "hybrid_mp": hybrid_mp.__version__,
        "petsc": ".".join(str(v) for v in PETSc.Sys.getVersion()),
        # Open MPI's library version string carries a NUL byte, which TOML does not allow
        "mpi": MPI.Get_library_version().replace("\0", "").splitlines()[0].strip(),
        "mpi4py": __import__("mpi4py").__version__,
        "h5py": h5.version.version,
        "hdf5": h5.version.hdf5_version,
        "numpy": numpy.__version__,
        "numba": numba.__version__,
        "python": sys.version.split()[0],
    }
