"""Numba kernels. Import numba only through this package so the cache is set up first.

numba's on-disk cache is not safe when several MPI ranks compile the same function at once,
so each rank gets its own cache directory (unless the user chose one).
"""

import os

from hybrid_mp.stack import world_rank

if "NUMBA_CACHE_DIR" not in os.environ:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(root, "hybrid_mp", "numba", f"rank{world_rank()}")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numba  # noqa: E402
import numpy as np  # noqa: E402

jit = numba.njit(cache=True, nogil=True, fastmath=False)

# Helpers are inlined at numba-IR level: as separate functions, every call taking an array
# costs NRT reference-count calls, which made the kernels about 2x slower.
inline = numba.njit(inline="always")

# Kernels that allocate nothing are compiled without numba's reference-counting runtime
# (NRT): even with inlined helpers numba leaves atomic incref/decref calls inside the loops
# (measured: SL pass 56 ns/cell without NRT, 80-100 ns/cell with). Otherwise as `jit`.
kernel = numba.njit(cache=True, nogil=True, fastmath=False, _nrt=False)

# `kernel` with numpy's error model: x / 0 gives inf or nan instead of raising. The check
# behind the raise is a branch in every iteration, which keeps LLVM from vectorising a loop
# that divides (the matrix-free viscous product: 2.6x slower with it). Same values otherwise.
kernel_ieee = numba.njit(cache=True, nogil=True, fastmath=False, _nrt=False,
                         error_model="numpy")

# `kernel` that may fuse a * b + c into one FMA instruction (LLVM's `contract`, nothing else
# of fastmath: NaN and infinity rules stay). Values differ from `kernel`'s by rounding only;
# the advection kernels are 10% faster with it (bench/bench_advection.py).
kernel_fma = numba.njit(cache=True, nogil=True, fastmath={"contract"}, _nrt=False)

# The "no mask" argument of the mask-restricted kernels (with tile factor fa = 0 they visit
# every cell and never read it): one shared array.
NO_MASK = np.zeros((1, 1, 1), dtype=np.uint8)
