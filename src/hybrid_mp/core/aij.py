"""The value arrays of an assembled PETSc AIJ matrix, to be written in place.

petsc4py 3.18 can only set values through copies (`setValuesCSR` reads a CSR of the caller's,
which for the viscosity's matrix at 128^3 are 190 MB of column indices and 380 MB of values
per rank besides the matrix). A kernel that knows the matrix's pattern can write the values
straight into PETSc's own arrays instead: `MatSeqAIJGetArray` of the diagonal block and of
the off-diagonal block (`MatMPIAIJGetSeqAIJ`), called through ctypes from the libpetsc that
petsc4py loaded.

    vals = AIJValues(A, nd)          # A assembled, nd entries in its diagonal block on this rank
    if vals.available: 
        with vals as (vd, vo):      # numpy views of the two blocks' values, in CSR order
            ...                     # write them
        A.assemble()                # PETSc sees new values (state, cached diagonals)

In each block a row's entries are stored by ascending global column (the off-diagonal block's
compressed columns keep that order), the rows one after the other: a writer that produces a
row's entries sorted by column fills vd with those whose column this rank owns and vo with
the others, in order. `available` is False where libpetsc cannot be found (no /proc/self/maps,
a static build): the caller then sets values through petsc4py.
"""

import ctypes

import numpy as np

from hybrid_mp.errors import SolverError
from hybrid_mp.stack import petsc

_LIB = []  # [the ctypes library or None], found once


def _libpetsc():
    """The libpetsc mapped into this process (the one petsc4py uses), or None."""
    if not _LIB:
        lib = None
        try:
            with open("/proc/self/maps") as f:
                paths = {ln.split()[-1] for ln in f if "libpetsc" in ln and "/" in ln}
            for path in sorted(paths):
                cand = ctypes.CDLL(path)
                if hasattr(cand, "MatSeqAIJGetArray") and hasattr(cand, "MatMPIAIJGetSeqAIJ"):
                    lib = cand
                    break
        except OSError:
            lib = None
        if lib is not None:
            P = ctypes.POINTER
            lib.MatSeqAIJGetArray.argtypes = [ctypes.c_void_p, P(P(ctypes.c_double))]
            lib.MatSeqAIJRestoreArray.argtypes = [ctypes.c_void_p, P(P(ctypes.c_double))]
            lib.MatMPIAIJGetSeqAIJ.argtypes = [ctypes.c_void_p, P(ctypes.c_void_p),
                                               P(ctypes.c_void_p), P(ctypes.c_void_p)]
        _LIB.append(lib)
    return _LIB[0]


class AIJValues:
    """The value arrays of the assembled AIJ matrix `A` (seqaij or mpiaij, real scalars):
    `nd` entries in this rank's diagonal block, the rest of its local entries in the
    off-diagonal block. Checks the counts against PETSc's."""

    def __init__(self, A, nd):
        PETSc = petsc()
        lib = _libpetsc()
        kind = A.getType()
        self.available = (lib is not None and kind in ("seqaij", "mpiaij")
                          and np.dtype(PETSc.ScalarType) == np.float64)
        if not self.available:
            return
        self.lib, self.blocks = lib, []
        total = int(A.getInfo(PETSc.Mat.InfoType.LOCAL)["nz_used"])
        if kind == "seqaij":
            self.blocks = [(ctypes.c_void_p(A.handle), total)]
        else:
            ad, ao, colmap = ctypes.c_void_p(), ctypes.c_void_p(), ctypes.c_void_p()
            self._check(lib.MatMPIAIJGetSeqAIJ(ctypes.c_void_p(A.handle), ctypes.byref(ad),
                                               ctypes.byref(ao), ctypes.byref(colmap)))
            diag = int(A.getDiagonalBlock().getInfo()["nz_used"])
            self.blocks = [(ad, diag), (ao, total - diag)]
        if self.blocks[0][1] != nd or total < nd:
            raise SolverError(f"AIJ matrix holds {self.blocks[0][1]} diagonal-block entries of "
                              f"{total}, the pattern {nd}: the matrix is not the one assumed")
        self._ptrs = []

    @staticmethod
    def _check(err):
        if err:
            raise SolverError(f"PETSc error {err} while reaching an AIJ matrix's values")

    def __enter__(self):
        arrays = []
        for mat, n in self.blocks:
            ptr = ctypes.POINTER(ctypes.c_double)()
            self._check(self.lib.MatSeqAIJGetArray(mat, ctypes.byref(ptr)))
            self._ptrs.append((mat, ptr))
            arrays.append(np.ctypeslib.as_array(ptr, shape=(n,)) if n else np.zeros(0))
        if len(arrays) == 1:
            arrays.append(np.zeros(0))
        return arrays

    def __exit__(self, *exc):
        # Restore bumps each block's state and drops its cached (inverse) diagonal
        for mat, ptr in self._ptrs:
            self._check(self.lib.MatSeqAIJRestoreArray(mat, ctypes.byref(ptr)))
        self._ptrs = []
        return False
