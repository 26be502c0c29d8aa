"""Numba kernels of the refinement mask (`hybrid_mp.interface.refinement`): base -> leaf prolongation.

Index spaces: a leaf point with local index (i, j, k) of its ghosted leaf array sits, in units
of base cells from the origin, at ((i + c[0]) / f, (j + c[1]) / f, (k + c[2]) / f) with
c = leaf ghost_start + leaf stagger; in the local index space of a base array with offset
b = base ghost_start + base stagger, that is x_b = (i + c[0]) / f - b[0] (and so on).
"""

import numpy as np

from hybrid_mp.interface.phase import HALF_WIDTH
from hybrid_mp.kernels import inline, jit


@jit
def prolong(src, dst, c, b, f, own, active, fa):
    """dst (leaf, owned points in own = (i0, i1, j0, j1, k0, k1)) = multilinear interpolation
    of src (base, ghosted) at the leaf points. Only leaf points inside an active block (a mask
    tile of fa leaf cells) are visited when fa > 0: `active` (uint8) is indexed
    [k // fa, j // fa, i // fa] (the tiles of the ghosted block, one extra layer per axis for
    the upper wall faces; in 2D k = 0); fa = 0 visits every point.
    Stencils are clamped into the base array (the caller's ghosts cover owned leaf points).
    Returns the number of points written."""
    nz, ny, nx = src.shape
    inv = 1.0 / f
    written = 0
    F = fa if fa > 0 else (1 << 40)  # one block covers the owned box when fa = 0
    for bk in range(own[4] // F, (own[5] - 1) // F + 1):
        for bj in range(own[2] // F, (own[3] - 1) // F + 1):
            for bi in range(own[0] // F, (own[1] - 1) // F + 1):
                if fa > 0 and active[bk, bj, bi] == 0:
                    continue
                for k in range(max(own[4], bk * F), min(own[5], (bk + 1) * F)):
                    z = (k + c[2]) * inv - b[2]
                    if nz > 1:
                        kk = min(max(np.int64(np.floor(z)), 0), nz - 2)
                        fz = z - kk
                    else:
                        kk = 0
                        fz = 0.0
                    for j in range(max(own[2], bj * F), min(own[3], (bj + 1) * F)):
                        y = (j + c[1]) * inv - b[1]
                        jj = min(max(np.int64(np.floor(y)), 0), ny - 2)
                        fy = y - jj
                        for i in range(max(own[0], bi * F), min(own[1], (bi + 1) * F)):
                            x = (i + c[0]) * inv - b[0]
                            ii = min(max(np.int64(np.floor(x)), 0), nx - 2)
                            fx = x - ii
                            c00 = src[kk, jj, ii] + fx * (src[kk, jj, ii + 1] - src[kk, jj, ii])
                            c10 = src[kk, jj + 1, ii] + fx * (src[kk, jj + 1, ii + 1]
                                                              - src[kk, jj + 1, ii])
                            v = c00 + fy * (c10 - c00)
                            if nz > 1:
                                c01 = src[kk + 1, jj, ii] + fx * (src[kk + 1, jj, ii + 1]
                                                                  - src[kk + 1, jj, ii])
                                c11 = src[kk + 1, jj + 1, ii] + fx * (src[kk + 1, jj + 1, ii + 1]
                                                                      - src[kk + 1, jj + 1, ii])
                                v = v + fz * (c01 + fy * (c11 - c01) - v)
                            dst[k, j, i] = v
                            written += 1
    return written


@inline
def _near(phi, i0, j0, k0, f, fz, band):
    """1 if a leaf cell of the tile whose first cell is local (i0, j0, k0) has |phi| < band."""
    for k in range(k0, k0 + fz):
        for j in range(j0, j0 + f):
            for i in range(i0, i0 + f):
                if abs(phi[k, j, i]) < band:
                    return 1
    return 0


@inline
def _clamp(phi, i0, j0, k0, f, fz, cap):
    """The tile's leaf cells (first one local (i0, j0, k0)) become their clamped sign +-cap."""
    for k in range(k0, k0 + fz):
        for j in range(j0, j0 + f):
            for i in range(i0, i0 + f):
                phi[k, j, i] = cap if phi[k, j, i] > 0 else -cap


@jit
def near_blocks(phi, off, f, fz, band, near):
    """near[bk, bj, bi] (owned blocks of f leaf cells per axis: mask tiles) = 1 if some leaf
    cell of the block has |phi| < band.
    off = local index (i, j, k) of the first owned leaf cell; fz = f in 3D, 1 in 2D."""
    nbz, nby, nbx = near.shape
    for bk in range(nbz):
        for bj in range(nby):
            for bi in range(nbx):
                near[bk, bj, bi] = _near(phi, off[0] + bi * f, off[1] + bj * f,
                                         off[2] + bk * fz, f, fz, band)


@jit
def near_tiles(phi, off, f, fz, band, tiles, out):
    """out[q] = near_blocks' value of the owned tile tiles[q] = (bi, bj, bk)."""
    for q in range(tiles.shape[0]):
        out[q] = _near(phi, off[0] + tiles[q, 0] * f, off[1] + tiles[q, 1] * f,
                       off[2] + tiles[q, 2] * fz, f, fz, band)


@jit
def clamp_outside(phi, off, f, fz, mask, cap):
    """Leaf cells of owned blocks (mask tiles of f leaf cells per axis) with mask = 0:
    phi = cap where phi > 0, else -cap."""
    nbz, nby, nbx = mask.shape
    for bk in range(nbz):
        for bj in range(nby):
            for bi in range(nbx):
                if not mask[bk, bj, bi]:
                    _clamp(phi, off[0] + bi * f, off[1] + bj * f, off[2] + bk * fz, f, fz, cap)


@jit
def clamp_tiles(phi, off, f, fz, tiles, cap):
    """clamp_outside on the owned tiles tiles[q] = (bi, bj, bk) only (whatever the mask)."""
    for q in range(tiles.shape[0]):
        _clamp(phi, off[0] + tiles[q, 0] * f, off[1] + tiles[q, 1] * f,
               off[2] + tiles[q, 2] * fz, f, fz, cap)


@jit
def water_sum(phi, off, n, h):
    """Sum over the owned leaf cells (first at local index off, n cells per axis, (i, j, k))
    of the smeared water indicator H(-phi) of `phase.heaviside_water`, taken as exactly
    1 / 0 where |phi| >= HALF_WIDTH h (where the formula gives 1 / 0 to within 1e-16)."""
    w = HALF_WIDTH * h
    total = 0.0
    for k in range(off[2], off[2] + n[2]):
        for j in range(off[1], off[1] + n[1]):
            for i in range(off[0], off[0] + n[0]):
                v = phi[k, j, i]
                if v <= -w:
                    total += 1.0
                elif v < w:
                    p = v / w
                    total += 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)
    return total
