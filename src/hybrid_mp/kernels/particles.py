"""Numba kernels of the particle container: ownership, in-place compaction and merge, MAC sampling.

Coordinates are physical. A rank's owner along axis d comes from a lookup table `tab_d`
(cell index -> process coordinate along d, built from `grid.ranges`), and the rank from
`rank_of[pz, py, px]`. The kernels allocate nothing except where noted.

MAC sampling (`sample_mac`, `advect_rk2`): component c lives on a ghosted array `a_c` whose
local point (i, j, k) sits at org[c] + (i, j, k) h (org[c] = `grid.local_origin(faces[c])`).
Interpolation is trilinear (bilinear in 2D, where arrays are one layer thick and w = 0). A
sample whose stencil is not inside the ghosted block is clamped to the block and counted.
"""

import math

import numpy as np

from hybrid_mp.kernels import inline, jit, kernel  # noqa: F401  (see there)


@inline
def _proc(x, lo, inv_h, tab):
    """Process coordinate of position x along an axis (cell index clamped into the table)."""
    c = np.int64(np.floor((x - lo) * inv_h))
    if c < 0:
        c = 0
    elif c >= tab.shape[0]:
        c = tab.shape[0] - 1
    return tab[c]


@inline
def _owner(pos, p, dim, origin, inv_h, tab_x, tab_y, tab_z, rank_of):
    """The rank whose block holds particle p (its position already wrapped or clamped)."""
    c1 = _proc(pos[p, 1], origin[1], inv_h, tab_y) if dim > 1 else 0
    c2 = _proc(pos[p, 2], origin[2], inv_h, tab_z) if dim > 2 else 0
    return rank_of[c2, c1, _proc(pos[p, 0], origin[0], inv_h, tab_x)]


# classify() flags
KEEP, CLAMPED, REMOVED, NONFINITE = 0, 1, 2, 3


@kernel
def classify(pos, n, dim, origin, length, h, periodic, clamp, tab_x, tab_y, tab_z, rank_of, dest, flags):
    """Per particle: wrap periodic axes, clamp or flag particles outside walls, owner rank.

    pos (n, 3) is modified in place (wrapping, clamping). dest[p] = owner rank or -1 (removed);
    flags[p] = KEEP / CLAMPED / REMOVED / NONFINITE. Returns nothing; counts come from flags.
    """
    inv_h = 1.0 / h
    for p in range(n):
        flag = KEEP
        for d in range(dim):
            x = pos[p, d]
            if not np.isfinite(x):
                flag = NONFINITE
                break
            lo = origin[d]
            L = length[d]
            if periodic[d]:
                r = x - lo
                if r < 0.0 or r >= L:
                    r = r - L * np.floor(r / L)
                    if r >= L or r < 0.0:  # rounding: -1e-17 mod L == L
                        r = 0.0
                    x = lo + r
                    pos[p, d] = x
            else:
                hi = lo + L
                if x < lo or x >= hi:
                    if clamp:
                        x = lo if x < lo else np.nextafter(hi, lo)
                        pos[p, d] = x
                        flag = CLAMPED
                    else:
                        flag = REMOVED
                        break
        flags[p] = flag
        if flag == REMOVED or flag == NONFINITE:
            dest[p] = -1
        else:
            dest[p] = _owner(pos, p, dim, origin, inv_h, tab_x, tab_y, tab_z, rank_of)


@kernel
def all_home(pos, n, dim, origin, length, h, periodic, tab_x, tab_y, tab_z, rank_of, me):
    """True when `classify` would change nothing and send nothing: every position is finite,
    inside the domain (no wrap, clamp or removal) and in rank `me`'s block. The same
    arithmetic as classify (so never True where classify would move a particle); stops at
    the first particle that is not home. Writes nothing."""
    inv_h = 1.0 / h
    for p in range(n):
        for d in range(dim):
            x = pos[p, d]
            if not np.isfinite(x):
                return False
            lo = origin[d]
            if periodic[d]:
                r = x - lo
                if r < 0.0 or r >= length[d]:
                    return False
            elif x < lo or x >= lo + length[d]:
                return False
        if _owner(pos, p, dim, origin, inv_h, tab_x, tab_y, tab_z, rank_of) != me:
            return False
    return True


@kernel
def not_interior(pos, n, dim, lo, hi, width, out):
    """Indices (ascending, in out[:m]; returns m) of the particles not strictly inside the box
    lo + width .. hi - width on every axis (NaN counts as not inside): the candidates for
    other ranks' ghosts. One pass, no per-particle temporaries."""
    m = 0
    for p in range(n):
        for d in range(dim):
            x = pos[p, d]
            if not (x > lo[d] + width and x < hi[d] - width):
                out[m] = p
                m += 1
                break
    return m


@kernel
def compact_rows(a, n, keep):
    """Move rows a[p] with keep[p] to the front, in order (in place); returns the new count."""
    w = 0
    for p in range(n):
        if keep[p]:
            if w != p:
                for c in range(a.shape[1]):
                    a[w, c] = a[p, c]
            w += 1
    return w


@inline
def _axis(x, o, h, n):
    """Base index (clamped so the 2-point stencil fits in 0..n-1), fraction, and outside flag."""
    return _axis_t((x - o) / h, n)


@inline
def _axis_inv(x, o, h, inv, n):
    """_axis with (x - o) * inv for (x - o) / h when inv > 0: pass inv = 1 / h only when h is
    a power of two (then both are the correctly rounded x / h: bit-identical), else 0."""
    return _axis_t((x - o) * inv if inv > 0.0 else (x - o) / h, n)


@inline
def _axis_t(t, n):
    out = False
    if not (t >= 0.0):  # also NaN
        t = 0.0
        out = True
    elif t > n - 1.0:
        t = n - 1.0
        out = True
    i = np.int64(t)
    if i > n - 2:
        i = n - 2
    if i < 0:
        i = 0
    return i, t - i, out


@inline
def _lerp3(a, i, j, k, fx, fy, fz):
    """Trilinear interpolation at a known stencil (i, j, k) with fractions (fx, fy, fz)."""
    c00 = a[k, j, i] + fx * (a[k, j, i + 1] - a[k, j, i])
    c10 = a[k, j + 1, i] + fx * (a[k, j + 1, i + 1] - a[k, j + 1, i])
    c01 = a[k + 1, j, i] + fx * (a[k + 1, j, i + 1] - a[k + 1, j, i])
    c11 = a[k + 1, j + 1, i] + fx * (a[k + 1, j + 1, i + 1] - a[k + 1, j + 1, i])
    c0 = c00 + fy * (c10 - c00)
    c1 = c01 + fy * (c11 - c01)
    return c0 + fz * (c1 - c0)


@inline
def _lerp2(a, i, j, fx, fy):
    c00 = a[0, j, i] + fx * (a[0, j, i + 1] - a[0, j, i])
    c10 = a[0, j + 1, i] + fx * (a[0, j + 1, i + 1] - a[0, j + 1, i])
    return c00 + fy * (c10 - c00)


@inline
def _trilinear(a, org, h, x, y, z):
    nz, ny, nx = a.shape
    i, fx, o1 = _axis(x, org[0], h, nx)
    j, fy, o2 = _axis(y, org[1], h, ny)
    if nz == 1:
        return _lerp2(a, i, j, fx, fy), o1 or o2
    k, fz, o3 = _axis(z, org[2], h, nz)
    return _lerp3(a, i, j, k, fx, fy, fz), o1 or o2 or o3


@inline
def _velocity(u, v, w, org, h, dim, x, y, z):
    vx, o1 = _trilinear(u, org[0], h, x, y, z)
    vy, o2 = _trilinear(v, org[1], h, x, y, z)
    if dim == 3:
        vz, o3 = _trilinear(w, org[2], h, x, y, z)
        return vx, vy, vz, o1 or o2 or o3
    return vx, vy, 0.0, o1 or o2


@kernel
def sample_mac(u, v, w, org, h, dim, pos, n, out):
    """out[p] = velocity at pos[p] (p < n); returns the number of samples outside the block."""
    outside = 0
    for p in range(n):
        vx, vy, vz, o = _velocity(u, v, w, org, h, dim, pos[p, 0], pos[p, 1], pos[p, 2])
        out[p, 0] = vx
        out[p, 1] = vy
        out[p, 2] = vz
        if o:
            outside += 1
    return outside


@inline
def _velocity_shared(u, v, w, org, h, inv, dim, x, y, z):
    """_velocity with the axis lookups shared: along axis d the two components other than d
    have the same origin and length (cell-centred alignment, see `mac_axes_shared`), so each
    axis needs two lookups (face-aligned, centred) instead of three; inv as in _axis_inv.
    Bit-identical."""
    nzu, nyu, nxu = u.shape
    nyv, nxv = v.shape[1], v.shape[2]
    i_f, fx_f, o1 = _axis_inv(x, org[0, 0], h, inv, nxu)  # u along x
    i_c, fx_c, o2 = _axis_inv(x, org[1, 0], h, inv, nxv)  # v (and w) along x
    j_f, fy_f, o3 = _axis_inv(y, org[1, 1], h, inv, nyv)  # v along y
    j_c, fy_c, o4 = _axis_inv(y, org[0, 1], h, inv, nyu)  # u (and w) along y
    if dim == 3:
        k_f, fz_f, o5 = _axis_inv(z, org[2, 2], h, inv, w.shape[0])  # w along z
        k_c, fz_c, o6 = _axis_inv(z, org[0, 2], h, inv, nzu)  # u (and v) along z
        vx = _lerp3(u, i_f, j_c, k_c, fx_f, fy_c, fz_c)
        vy = _lerp3(v, i_c, j_f, k_c, fx_c, fy_f, fz_c)
        vz = _lerp3(w, i_c, j_c, k_f, fx_c, fy_c, fz_f)
        return vx, vy, vz, o1 or o2 or o3 or o4 or o5 or o6
    return _lerp2(u, i_f, j_c, fx_f, fy_c), _lerp2(v, i_c, j_f, fx_c, fy_f), 0.0, o1 or o2 or o3 or o4


def exact_inverse(h):
    """1 / h when h is a power of two (x * (1 / h) == x / h exactly for every x), else 0."""
    return 1.0 / h if h > 0 and math.frexp(h)[0] == 0.5 else 0.0


def mac_axes_shared(u, v, w, org, dim):
    """True when _velocity_shared equals _velocity: along each axis d the components other
    than d have the same local origin and array length (always so on one DMDA partition)."""
    if dim == 2:
        return True
    return (org[1, 0] == org[2, 0] and v.shape[2] == w.shape[2] and org[0, 1] == org[2, 1]
            and u.shape[1] == w.shape[1] and org[0, 2] == org[1, 2] and u.shape[0] == v.shape[0])


@inline
def _mac_sample(u, v, w, org, h, inv, dim, shared, x, y, z):
    if shared:
        return _velocity_shared(u, v, w, org, h, inv, dim, x, y, z)
    return _velocity(u, v, w, org, h, dim, x, y, z)


@kernel
def advect_rk2(u, v, w, org, h, inv, dim, pos, n, dt, shared, safe_lo, safe_hi):
    """Midpoint RK2 in a frozen MAC field, in place: x += dt u(x + dt/2 u(x)).

    Returns (particles for which a sample left the ghosted block (clamped), particles whose
    new position is not strictly inside the box safe_lo..safe_hi (NaN counts)). `shared`
    (from `mac_axes_shared`): the samples share their axis lookups; inv = 1 / h for a power
    of two h (`exact_inverse`, else 0): multiplications for the divisions (the same result).
    """
    outside = 0
    away = 0
    half = 0.5 * dt
    for p in range(n):
        x = pos[p, 0]
        y = pos[p, 1]
        z = pos[p, 2]
        vx, vy, vz, o1 = _mac_sample(u, v, w, org, h, inv, dim, shared, x, y, z)
        vx, vy, vz, o2 = _mac_sample(u, v, w, org, h, inv, dim, shared, x + half * vx,
                                     y + half * vy, z + half * vz)
        x = x + dt * vx
        y = y + dt * vy
        pos[p, 0] = x
        pos[p, 1] = y
        if dim == 3:
            z = z + dt * vz
            pos[p, 2] = z
        if o1 or o2:
            outside += 1
        if not (x > safe_lo[0] and x < safe_hi[0] and y > safe_lo[1] and y < safe_hi[1]
                and z > safe_lo[2] and z < safe_hi[2]):
            away += 1
    return outside, away


@kernel
def merge_plan(ids, n, keep, recv_ids, plan):
    """The sorted merge of the kept rows of ids[:n] and of recv_ids (both sorted by id).

    plan[k] = source of output row k: a kept row index p >= 0, or -(j + 1) for received row j.
    Returns the output count.
    """
    r = recv_ids.shape[0]
    p = 0
    j = 0
    k = 0
    while True:
        while p < n and not keep[p]:
            p += 1
        if p < n and (j >= r or ids[p] < recv_ids[j]):
            plan[k] = p
            p += 1
        elif j < r:
            plan[k] = -(j + 1)
            j += 1
        else:
            break
        k += 1
    return k


@kernel
def apply_plan(a, recv, plan, count, out):
    """out[k] = a[plan[k]] or recv[-plan[k] - 1] for k < count (out must not alias a)."""
    w = a.shape[1]
    for k in range(count):
        s = plan[k]
        if s >= 0:
            for c in range(w):
                out[k, c] = a[s, c]
        else:
            for c in range(w):
                out[k, c] = recv[-s - 1, c]
