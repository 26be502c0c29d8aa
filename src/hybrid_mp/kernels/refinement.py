"""Numba kernels of the refinement mask (`hybrid_mp.refinement`): base -> leaf prolongation.

Index spaces: a leaf point with local index (i, j, k) of its ghosted leaf array sits, in units
of base cells from the origin, at ((i + c[0]) / f, (j + c[1]) / f, (k + c[2]) / f) with
c = leaf ghost_start + leaf stagger; in the local index space of a base array with offset
b = base ghost_start + base stagger, that is x_b = (i + c[0]) / f - b[0] (and so on).
"""

import numpy as np

from hybrid_mp.kernels import jit


@jit
def prolong(src, dst, c, b, f, own, active, fa):
    """dst (leaf, owned points in own = (i0, i1, j0, j1, k0, k1)) = multilinear interpolation
    of src (base, ghosted) at the leaf points. Only leaf points inside an active base block
    are visited when fa > 0: `active` (uint8) is indexed [k // fa, j // fa, i // fa] (the base
    cells of the ghosted block, one extra layer per axis for the upper wall faces; in 2D
    k = 0); fa = 0 visits every point.
    Stencils are clamped into the base array (the caller's ghosts cover owned leaf points).
    Returns the number of points written."""
    nz, ny, nx = src.shape
    inv = 1.0 / f
    written = 0
    for k in range(own[4], own[5]):
        z = (k + c[2]) * inv - b[2]
        if nz > 1:
            kk = min(max(np.int64(np.floor(z)), 0), nz - 2)
            fz = z - kk
        else:
            kk = 0
            fz = 0.0
        for j in range(own[2], own[3]):
            y = (j + c[1]) * inv - b[1]
            jj = min(max(np.int64(np.floor(y)), 0), ny - 2)
            fy = y - jj
            for i in range(own[0], own[1]):
                if fa > 0 and active[k // fa, j // fa, i // fa] == 0:
                    continue
                x = (i + c[0]) * inv - b[0]
                ii = min(max(np.int64(np.floor(x)), 0), nx - 2)
                fx = x - ii
                c00 = src[kk, jj, ii] + fx * (src[kk, jj, ii + 1] - src[kk, jj, ii])
                c10 = src[kk, jj + 1, ii] + fx * (src[kk, jj + 1, ii + 1] - src[kk, jj + 1, ii])
                v = c00 + fy * (c10 - c00)
                if nz > 1:
                    c01 = src[kk + 1, jj, ii] + fx * (src[kk + 1, jj, ii + 1] - src[kk + 1, jj, ii])
                    c11 = src[kk + 1, jj + 1, ii] + fx * (src[kk + 1, jj + 1, ii + 1]
                                                         - src[kk + 1, jj + 1, ii])
                    v = v + fz * (c01 + fy * (c11 - c01) - v)
                dst[k, j, i] = v
                written += 1
    return written
