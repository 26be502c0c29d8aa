"""Numba kernel for the pressure operator's values (the structure is built once in numpy)."""

import numpy as np

from hybrid_mp.kernels import jit

# per face kind codes: 0 interior neighbour (or periodic), 1 Neumann (wall, inflow), 2 Dirichlet
INTERIOR, NEUMANN, DIRICHLET = 0, 1, 2


@jit
def operator_values(vals, bx, by, bz, off, own, n, start, lo_kind, hi_kind, dim):
    """Fill vals[row, :] = (diagonal, -beta lower x, -beta upper x, lower y, ...) for the
    owned cells in C order (z, y, x).

    bx, by, bz: ghosted face arrays (z, y, x); off[d]: local index (x, y, z) in the face
    array of axis d of the lower face of the first owned cell, per axis e (off[d, e]);
    own: owned cells per axis (x, y, z); start: global index of the first owned cell;
    n: global cells per axis; lo_kind, hi_kind: face kind of the lower/upper boundary face
    per axis (INTERIOR on periodic axes).
    """
    row = 0
    for k in range(own[2]):
        for j in range(own[1]):
            for i in range(own[0]):
                c = (i, j, k)
                diag = 0.0
                for d in range(dim):
                    if d == 0:
                        b = bx
                    elif d == 1:
                        b = by
                    else:
                        b = bz
                    fi = off[d, 0] + i
                    fj = off[d, 1] + j
                    fk = off[d, 2] + k
                    blo = b[fk, fj, fi]
                    if d == 0:
                        bhi = b[fk, fj, fi + 1]
                    elif d == 1:
                        bhi = b[fk, fj + 1, fi]
                    else:
                        bhi = b[fk + 1, fj, fi]
                    g = start[d] + c[d]
                    kind = lo_kind[d] if g == 0 else INTERIOR
                    if kind == INTERIOR:
                        vals[row, 1 + 2 * d] = -blo
                        diag += blo
                    else:
                        vals[row, 1 + 2 * d] = 0.0
                        if kind == DIRICHLET:
                            diag += 2.0 * blo
                    kind = hi_kind[d] if g == n[d] - 1 else INTERIOR
                    if kind == INTERIOR:
                        vals[row, 2 + 2 * d] = -bhi
                        diag += bhi
                    else:
                        vals[row, 2 + 2 * d] = 0.0
                        if kind == DIRICHLET:
                            diag += 2.0 * bhi
                vals[row, 0] = diag
                row += 1



@jit
def galerkin_plane(Iz, indptr, code, vals, offs, R, own, fstart, tabc, tabw, tlo, cstart,
                   cshape, T, U, C):
    """One plane (global coarse z index Iz) of the coarse operator P^T A P, P separable
    (P = Px Py Pz, two entries a fine index and axis), A given by its owned rows.

    Rows of A: owned fine cells in C order (z, y, x); entries indptr[r]:indptr[r + 1] with
    values vals and offset codes code (offs[code] = (ox, oy, oz) in fine cells, |o| <= R).
    tabc[d, t], tabw[d, t] (t = fine index - tlo[d], unwrapped): the two coarse columns
    (unwrapped) and weights of P_d's row. Output C[y, x, Dz, Dy, Dx] (cshape padded coarse
    cells from cstart, D = column - row + 2): this rank's share of the rows of the plane; the
    sum over ranks is P^T A P. The triple sum is taken one axis at a time (z, then y, then x),
    so a fine entry costs a few products instead of 64. T, U: work arrays (multigrid._Galerkin).
    """
    nx, ny, nz = own[0], own[1], own[2]
    W = 2 * R + 1
    T[...] = 0.0
    U[...] = 0.0
    C[...] = 0.0
    # z: T[y, Dz, x, oy, ox]; the fine planes whose P rows reach Iz: 2 Iz - 1 .. 2 Iz + 2
    for kl in range(max(0, 2 * Iz - 1 - fstart[2]), min(nz, 2 * Iz + 3 - fstart[2])):
        tz = fstart[2] + kl - tlo[2]
        for e in range(2):
            wa = tabw[2, tz, e]
            if wa == 0.0 or tabc[2, tz, e] != Iz:
                continue
            for jl in range(ny):
                for il in range(nx):
                    r = il + nx * (jl + ny * kl)
                    for q in range(indptr[r], indptr[r + 1]):
                        v = vals[q]
                        if v == 0.0:
                            continue
                        c = code[q]
                        tb = tz + offs[c, 2]
                        for f in range(2):
                            wb = tabw[2, tb, f]
                            if wb != 0.0:
                                T[jl, tabc[2, tb, f] - Iz + 2, il, offs[c, 1] + R,
                                  offs[c, 0] + R] += wa * wb * v
    # y, then x: loops ordered so the innermost runs along contiguous rows of T, U and C
    for jl in range(ny):  # y: U[Dz, Iy, Dy, x, ox]
        ty = fstart[1] + jl - tlo[1]
        for dz in range(5):
            for e in range(2):
                wa = tabw[1, ty, e]
                if wa == 0.0:
                    continue
                iy = tabc[1, ty, e] - cstart[1]
                for oy in range(W):
                    tb = ty + oy - R
                    for f in range(2):
                        wb = tabw[1, tb, f]
                        if wb == 0.0:
                            continue
                        w = wa * wb
                        dy = tabc[1, tb, f] - tabc[1, ty, e] + 2
                        for il in range(nx):
                            for ox in range(W):
                                U[dz, iy, dy, il, ox] += w * T[jl, dz, il, oy, ox]
    for dz in range(5):  # x: C[Iy, Ix, Dz, Dy, Dx]
        for iy in range(cshape[1]):
            for dy in range(5):
                for il in range(nx):
                    tx = fstart[0] + il - tlo[0]
                    for ox in range(W):
                        u = U[dz, iy, dy, il, ox]
                        if u == 0.0:
                            continue
                        tb = tx + ox - R
                        for e in range(2):
                            wa = tabw[0, tx, e]
                            ix = tabc[0, tx, e] - cstart[0]
                            for f in range(2):
                                wb = tabw[0, tb, f]
                                C[iy, ix, dz, dy, tabc[0, tb, f] - tabc[0, tx, e] + 2] += \
                                    wa * wb * u


@jit
def plane_indices(G, iz, mask, rows, cols):
    """Global row and column indices of one plane of galerkin_plane's output: G[z, y, x] the
    global index of each padded coarse cell (-1 outside the domain), padded by 2 more on every
    side; iz the plane's padded z index; mask[y, x, k]: entry k = (Dz, Dy, Dx) is in the
    matrix's pattern (else the column is -1, which PETSc skips)."""
    ny, nx = rows.shape
    for j in range(ny):
        for i in range(nx):
            rows[j, i] = G[iz + 2, j + 2, i + 2]
            k = 0
            for dz in range(5):
                for dy in range(5):
                    for dx in range(5):
                        cols[j, i, k] = G[iz + dz, j + dy, i + dx] if mask[j, i, k] else -1
                        k += 1


@jit
def csr_codes(ai, aj, own_start, own_shape, starts_x, starts_y, starts_z, offset, n, periodic,
              code):
    """Offset codes 25 (Dz + 2) + 5 (Dy + 2) + Dx + 2 of the entries (ai, aj: local rows in
    C order, global columns) of a coarse level's owned rows; offset[pz, py, px]: the first
    global index of each rank's block, starts_*: the blocks' first cells per axis; a periodic
    axis takes the nearest image. Without numpy's temporaries (8 index arrays an entry)."""
    nbx, nby = starts_x.size - 1, starts_y.size - 1
    flat = offset.ravel()
    nx, ny = own_shape[0], own_shape[1]
    for r in range(ai.size - 1):
        rx_, ry_, rz_ = r % nx, (r // nx) % ny, r // (nx * ny)
        row = (own_start[0] + rx_, own_start[1] + ry_, own_start[2] + rz_)
        for q in range(ai[r], ai[r + 1]):
            g = aj[q]
            b = np.searchsorted(flat, g, side="right") - 1
            px, py, pz = b % nbx, (b // nbx) % nby, b // (nbx * nby)
            loc = g - flat[b]
            bx = starts_x[px + 1] - starts_x[px]
            by = starts_y[py + 1] - starts_y[py]
            col = (starts_x[px] + loc % bx, starts_y[py] + (loc // bx) % by,
                   starts_z[pz] + loc // (bx * by))
            c = 0
            for d in range(3):
                D = col[d] - row[d]
                if periodic[d]:
                    D = (D + n[d] // 2) % n[d] - n[d] // 2
                c += (D + 2) * (1, 5, 25)[d]
            code[q] = c
