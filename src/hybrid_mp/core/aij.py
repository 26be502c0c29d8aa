"""The value arrays of an assembled PETSc AIJ or SBAIJ matrix, to be written in place.

petsc4py 3.18 can only set values through copies (`setValuesCSR` reads a CSR of the caller's,
which for the viscosity's matrix at 128^3 are 190 MB of column indices and 380 MB of values
per rank besides the matrix). A kernel that knows the matrix's pattern can write the values
straight into PETSc's own arrays instead: `MatSeqAIJGetArray` (`MatSeqSBAIJGetArray`) of the
diagonal block, called through ctypes from the libpetsc that petsc4py loaded. AIJ's
off-diagonal block is reached the same way (`MatMPIAIJGetSeqAIJ`); PETSc has no call that
hands out MPISBAIJ's, so its values (only rows beside another rank's, few) are written into a
buffer of this object's and set with one `setValuesIJV` on the way out.

    vals = AIJValues(A, nd, off)     # A assembled, nd entries in its diagonal block on this rank
    if vals.available:               # off: (rows, indptr, cols) of the off-diagonal block (MPISBAIJ)
        with vals as (vd, vo):      # numpy views of the two blocks' values, in CSR order
            ...                     # write them
        A.assemble()                # PETSc sees new values (state, cached diagonals)

In each block a row's entries are stored by ascending global column (the off-diagonal block's
compressed columns keep that order), the rows one after the other; SBAIJ holds only the
entries on and above the diagonal, the diagonal first: a writer that produces a row's entries
sorted by column fills vd with those whose column this rank owns and vo with the others, in
order. `available` is False where libpetsc cannot be found (no /proc/self/maps, a static
build): the caller then sets values through petsc4py.
"""

import ctypes

import numpy as np

from hybrid_mp.errors import SolverError
from hybrid_mp.stack import petsc

_LIB = []  # [the ctypes library or None], found once
_CALLS = ("MatSeqAIJGetArray", "MatSeqAIJRestoreArray", "MatMPIAIJGetSeqAIJ",
          "MatSeqSBAIJGetArray", "MatSeqSBAIJRestoreArray")


def _libpetsc():
    """The libpetsc mapped into this process (the one petsc4py uses), or None."""
    if not _LIB:
        lib = None
        try:
            with open("/proc/self/maps") as f:
                paths = {ln.split()[-1] for ln in f if "libpetsc" in ln and "/" in ln}
            for path in sorted(paths):
                cand = ctypes.CDLL(path)
                if all(hasattr(cand, name) for name in _CALLS):
                    lib = cand
                    break
        except OSError:
            lib = None
        if lib is not None:
            P = ctypes.POINTER
            for name in _CALLS[:2] + _CALLS[3:]:
                getattr(lib, name).argtypes = [ctypes.c_void_p, P(P(ctypes.c_double))]
            lib.MatMPIAIJGetSeqAIJ.argtypes = [ctypes.c_void_p, P(ctypes.c_void_p),
                                               P(ctypes.c_void_p), P(ctypes.c_void_p)]
        _LIB.append(lib)
    return _LIB[0]


class AIJValues:
    """The value arrays of the assembled matrix `A` (seqaij, mpiaij, seqsbaij or mpisbaij with
    block size 1, real scalars): `nd` entries in this rank's diagonal block, the rest of its
    local entries in the off-diagonal block, whose pattern `off` = (global rows, indptr,
    global columns) an MPISBAIJ matrix needs. Checks the counts against PETSc's."""

    def __init__(self, A, nd, off=None):
        PETSc = petsc()
        lib = _libpetsc()
        kind = A.getType()
        self.available = (lib is not None and kind in KINDS and A.getBlockSize() == 1
                          and np.dtype(PETSc.ScalarType) == np.float64)
        if not self.available:
            return
        self.lib, self.A, self.blocks, self.off = lib, A, [], None
        get, self.restore = KINDS[kind]
        total = int(A.getInfo(PETSc.Mat.InfoType.LOCAL)["nz_used"])
        if kind == "mpiaij":
            ad, ao, colmap = ctypes.c_void_p(), ctypes.c_void_p(), ctypes.c_void_p()
            self._check(lib.MatMPIAIJGetSeqAIJ(ctypes.c_void_p(A.handle), ctypes.byref(ad),
                                               ctypes.byref(ao), ctypes.byref(colmap)))
            diag = int(A.getDiagonalBlock().getInfo()["nz_used"])
            self.blocks = [(ad, diag), (ao, total - diag)]
        elif kind == "mpisbaij":
            self._diag = A.getDiagonalBlock()  # a reference kept while its handle is used
            diag = int(self._diag.getInfo()["nz_used"])
            rows, indptr, cols = off
            self.off = (np.asarray(rows, dtype=PETSc.IntType),
                        np.asarray(indptr, dtype=PETSc.IntType),
                        np.asarray(cols, dtype=PETSc.IntType), np.zeros(len(cols)))
            self.blocks = [(ctypes.c_void_p(self._diag.handle), diag)]
            if total - diag != len(cols):
                raise SolverError(f"SBAIJ matrix holds {total - diag} off-diagonal-block "
                                  f"entries, the pattern {len(cols)}")
        else:
            self.blocks = [(ctypes.c_void_p(A.handle), total)]
        if self.blocks[0][1] != nd or total < nd:
            raise SolverError(f"{kind} matrix holds {self.blocks[0][1]} diagonal-block entries "
                              f"of {total}, the pattern {nd}: the matrix is not the one assumed")
        self.get = getattr(lib, get)
        self._ptrs = []

    @staticmethod
    def _check(err):
        if err:
            raise SolverError(f"PETSc error {err} while reaching a matrix's values")

    def __enter__(self):
        arrays = []
        for mat, n in self.blocks:
            ptr = ctypes.POINTER(ctypes.c_double)()
            self._check(self.get(mat, ctypes.byref(ptr)))
            self._ptrs.append((mat, ptr))
            arrays.append(np.ctypeslib.as_array(ptr, shape=(n,)) if n else np.zeros(0))
        if self.off is not None:
            arrays.append(self.off[3])
        elif len(arrays) == 1:
            arrays.append(np.zeros(0))
        return arrays

    def __exit__(self, *exc):
        # AIJ's Restore bumps each block's state and drops its cached (inverse) diagonal;
        # SBAIJ's assembly drops its inverse diagonal (the caller assembles)
        restore = getattr(self.lib, self.restore)
        for mat, ptr in self._ptrs:
            self._check(restore(mat, ctypes.byref(ptr)))
        self._ptrs = []
        if self.off is not None and len(self.off[0]):
            rows, indptr, cols, vals = self.off
            self.A.setValuesIJV(indptr, cols, vals, rowmap=rows)
        return False


# per matrix type: the calls that get and restore the diagonal block's values
KINDS = {"seqaij": ("MatSeqAIJGetArray", "MatSeqAIJRestoreArray"),
         "mpiaij": ("MatSeqAIJGetArray", "MatSeqAIJRestoreArray"),
         "seqsbaij": ("MatSeqSBAIJGetArray", "MatSeqSBAIJRestoreArray"),
         "mpisbaij": ("MatSeqSBAIJGetArray", "MatSeqSBAIJRestoreArray")}
