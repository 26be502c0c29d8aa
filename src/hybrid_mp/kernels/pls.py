"""Numba kernels of the particle level set (Enright, Fedkiw, Ferziger, Mitchell 2002).

phi is a ghosted cell-centred array [k, j, i]; `org` is the physical position of its local
point (0, 0, 0) (`grid.local_origin(grid.cells)`), so local point (i, j, k) is the cell centre
org + (i, j, k) h. Markers are rows of `pos` (n, 3) (z = 0 in 2D) with `sign` (+1 air,
-1 water) and `radius`. Owned cells are the local index box own[0]:own[1], own[2]:own[3],
own[4]:own[5] (x, y, z).

The kernels allocate nothing and are compiled without numba's reference counting
(`hybrid_mp.kernels.kernel`, `_nrt=False`): with it numba leaves atomic incref/decref calls
around every array-taking helper inside the loops (a phi sample at the markers cost 28 ns per
marker with them, 10 ns without; results are bit-identical).

Random numbers are counter based (splitmix64 of cell index, step, slot and draw), so a
marker seeded in a cell at a step is the same on any number of ranks.
"""

import numpy as np

from hybrid_mp.kernels import inline, jit, kernel  # noqa: F401  (see there)
from hybrid_mp.kernels.particles import _trilinear

_GOLD = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@jit
def _mix(x):
    x = x + _GOLD
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


@jit
def uniform(cell, step, slot, draw):
    """A uniform number in [0, 1) from four non-negative integer counters."""
    x = _mix(np.uint64(cell))
    x = _mix(x ^ np.uint64(step))
    x = _mix(x ^ np.uint64(slot))
    x = _mix(x ^ np.uint64(draw))
    return np.float64(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@kernel
def sample_phi(phi, org, h, pos, n, out):
    """out[p] = phi interpolated (tri/bilinearly) at pos[p]; returns points outside the block."""
    outside = 0
    for p in range(n):
        v, o = _trilinear(phi, org, h, pos[p, 0], pos[p, 1], pos[p, 2])
        out[p] = v
        if o:
            outside += 1
    return outside


@kernel
def escaped(phi, org, h, pos, sign, radius, n, out, values, store):
    """The markers that have escaped (sign * phi(x_p) < -radius, phi sampled as sample_phi):
    their indices, ascending, in out[:m]; returns m. With `store`, values[p] = phi(x_p) (for
    `classify` when phi does not change afterwards). One pass, no temporaries."""
    m = 0
    for p in range(n):
        v = _trilinear(phi, org, h, pos[p, 0], pos[p, 1], pos[p, 2])[0]
        if store:
            values[p] = v
        if sign[p] * v < -radius[p]:
            out[m] = p
            m += 1
    return m


@inline
def _grad(phi, org, h, dim, x, y, z):
    """Unit normal grad phi / |grad phi| of the interpolant (central differences, +-h/2)."""
    e = 0.5 * h
    gx = (_trilinear(phi, org, h, x + e, y, z)[0] - _trilinear(phi, org, h, x - e, y, z)[0]) / h
    gy = (_trilinear(phi, org, h, x, y + e, z)[0] - _trilinear(phi, org, h, x, y - e, z)[0]) / h
    gz = 0.0
    if dim == 3:
        gz = (_trilinear(phi, org, h, x, y, z + e)[0] - _trilinear(phi, org, h, x, y, z - e)[0]) / h
    g = np.sqrt(gx * gx + gy * gy + gz * gz)
    if g < 1e-12:
        return 0.0, 0.0, 0.0
    return gx / g, gy / g, gz / g


@kernel
def correct(phi, org, h, dim, own, pos, sign, radius, n, phip, phim):
    """Enright's phi+ / phi- from escaped markers, on owned cells.

    A marker has escaped when sign * phi(x_p) < -radius. For each escaped marker and each owned
    cell centre x of its interpolation stencil (2^d cells), phi_p = sign (r - |x - x_p|);
    phip = max(phip, phi_p) for positive markers, phim = min(phim, phi_p) for negative ones.
    phip and phim must hold copies of phi on entry. Returns the number of escaped markers.
    The max/min are order independent, so the result does not depend on the marker order.
    """
    used = 0
    kmax = 2 if dim == 3 else 1
    for p in range(n):
        x = pos[p, 0]
        y = pos[p, 1]
        z = pos[p, 2]
        s = sign[p]
        r = radius[p]
        v, o = _trilinear(phi, org, h, x, y, z)
        if o or not (s * v < -r):
            continue
        used += 1
        i0 = np.int64(np.floor((x - org[0]) / h))
        j0 = np.int64(np.floor((y - org[1]) / h))
        k0 = np.int64(np.floor((z - org[2]) / h)) if dim == 3 else 0
        for dk in range(kmax):
            k = k0 + dk
            if k < own[4] or k >= own[5]:
                continue
            cz = org[2] + k * h if dim == 3 else z
            for dj in range(2):
                j = j0 + dj
                if j < own[2] or j >= own[3]:
                    continue
                cy = org[1] + j * h
                for di in range(2):
                    i = i0 + di
                    if i < own[0] or i >= own[1]:
                        continue
                    cx = org[0] + i * h
                    d = np.sqrt((cx - x) ** 2 + (cy - y) ** 2 + (cz - z) ** 2)
                    vp = s * (r - d)
                    if s > 0:
                        if vp > phip[k, j, i]:
                            phip[k, j, i] = vp
                    else:
                        if vp < phim[k, j, i]:
                            phim[k, j, i] = vp
    return used


@kernel
def merge(phi, phip, phim, cells):
    """phi = phip where |phip| <= |phim|, else phim, at the flat indices `cells` of the
    (contiguous) arrays; returns the cells changed."""
    f, fp, fm = phi.reshape(-1), phip.reshape(-1), phim.reshape(-1)
    changed = 0
    for q in range(cells.shape[0]):
        c = cells[q]
        a = fp[c]
        b = fm[c]
        v = a if abs(a) <= abs(b) else b
        if v != f[c]:
            changed += 1
            f[c] = v
    return changed


DISTANCE, DEPTH = 0, 1  # classify's escape rules (levelset.escape_rule "distance", "depth")


@inline
def _judge(v, b, p, sign, radius, rmin, rmax, escape, rule, out):
    """classify's decision for marker p with phi(x_p) = v after the last correction and b
    before it; returns 1 / -1 (air / water marker taken out) or 0."""
    sv = sign[p] * v
    out[p] = 0
    if rule == DEPTH and sign[p] > 0:
        gone = sv < -radius[p] and b < -escape
    else:
        gone = sv < -escape
    if gone:
        out[p] = 1
        return 1 if sign[p] > 0 else -1
    if sv >= -radius[p]:
        radius[p] = min(max(sv, rmin), rmax)
    return 0


@kernel
def classify(phi, org, h, pos, sign, radius, n, rmin, rmax, escape, rule, out, values, sampled,
             before):
    """out[p] = 1 for markers taken out of the level set, else 0. Rule DISTANCE: escaped by
    more than `escape` (sign * phi(x_p) < -escape). Rule DEPTH, for air markers: still escaped
    (phi(x_p) < -radius) and more than `escape` deep in the water in phi before the last
    correction (before[p] < -escape, kept by `escaped`; the correction lifts phi at an escaped
    marker to within sqrt(d)/2 h - radius of the surface, so after it no marker is ever 1 h
    deep); water markers keep rule DISTANCE (in thin water sheets they restore the sheet). Markers not escaped
    (sign * phi >= -radius) get radius = clamp(sign * phi(x_p), rmin, rmax); escaped ones keep
    theirs and go on correcting phi. phi(x_p) is sampled, or with `sampled` taken from
    values[p] (kept by `escaped` from the same phi). Returns (air markers out, water markers
    out)."""
    npos = 0
    nneg = 0
    for p in range(n):
        v = values[p] if sampled else _trilinear(phi, org, h, pos[p, 0], pos[p, 1], pos[p, 2])[0]
        b = before[p] if rule == DEPTH else v
        j = _judge(v, b, p, sign, radius, rmin, rmax, escape, rule, out)
        if j > 0:
            npos += 1
        elif j < 0:
            nneg += 1
    return npos, nneg


@kernel
def band_cells(phi, own, width, mask):
    """mask[k, j, i] (owned shape) = 1 where |phi| < width; returns the count."""
    c = 0
    for k in range(own[4], own[5]):
        for j in range(own[2], own[3]):
            for i in range(own[0], own[1]):
                b = 1 if abs(phi[k, j, i]) < width else 0
                mask[k - own[4], j - own[2], i - own[0]] = b
                c += b
    return c


@inline
def _cell(x, o, inv, start, n):
    g = np.int64(np.floor((x - o) * inv)) - start
    if g < 0:
        return np.int64(0)
    if g >= n:
        return np.int64(n - 1)
    return g


@inline
def _cell_of(x, o, h, start, n):
    """numpy's np.clip(np.floor((x - o) / h) - start, 0, n - 1) (a division, as the
    conversion's region lookup always did; `_cell` multiplies by 1 / h)."""
    g = np.int64(np.floor((x - o) / h)) - start
    return min(max(g, np.int64(0)), np.int64(n - 1))


@kernel
def in_region(pos, n, dim, origin, h, start, shape, corner, region, out):
    """out[p] = 1 for the markers whose owned cell (clipped into the owned block of `shape`
    cells from global `start`, (i, j, k)) is a True cell of `region` (bool [k, j, i], a box of
    the owned block whose first cell is owned cell `corner`, (i, j, k)), else 0; returns
    how many. One pass, no per-marker temporaries."""
    nz, ny, nx = region.shape
    m = 0
    for p in range(n):
        out[p] = 0
        i = _cell_of(pos[p, 0], origin[0], h, start[0], shape[0]) - corner[0]
        j = _cell_of(pos[p, 1], origin[1], h, start[1], shape[1]) - corner[1]
        k = (_cell_of(pos[p, 2], origin[2], h, start[2], shape[2]) if dim == 3 else 0) - corner[2]
        if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz and region[k, j, i]:
            out[p] = 1
            m += 1
    return m


@kernel
def count_cells(pos, n, dim, origin, h, start, shape, mask, target, counts, delete):
    """Per owned cell: markers in it (counts, owned shape [k, j, i]). delete[p] = 1 for markers
    in cells outside the band (mask 0) and for the markers beyond the first `target` of a cell
    (markers are sorted by id, so the survivors do not depend on the rank count)."""
    inv = 1.0 / h
    for p in range(n):
        i = _cell(pos[p, 0], origin[0], inv, start[0], shape[0])
        j = _cell(pos[p, 1], origin[1], inv, start[1], shape[1])
        k = _cell(pos[p, 2], origin[2], inv, start[2], shape[2]) if dim == 3 else 0
        if mask[k, j, i] == 0 or counts[k, j, i] >= target:
            delete[p] = 1
        else:
            delete[p] = 0
            counts[k, j, i] += 1


@kernel
def seed(phi, org, h, dim, own, start, nglobal, mask, counts, target, step, band, rmin, rmax,
         origin, lo, hi, out_pos, out_sign, out_radius, out_key):
    """New markers in owned band cells (mask 1) with counts < target, slots counts..target-1.

    Slot parity sets the sign (even: air +1, odd: water -1). A marker starts at a random point
    of its cell and is attracted to a random phi_goal = sign * U(rmin, band) by
    x += lam (phi_goal - phi(x)) N(x), at most 15 iterations; lam halves when a move would
    leave the cell's 3^d neighbourhood or the box [lo, hi). Markers that end on the wrong side
    (sign * phi < rmin) are dropped. Radius = clamp(sign * phi, rmin, rmax). key = global cell
    index * target + slot. Returns the number written.
    """
    m = 0
    nx = own[1] - own[0]
    ny = own[3] - own[2]
    nz = own[5] - own[4]
    for kk in range(nz):
        for jj in range(ny):
            for ii in range(nx):
                if mask[kk, jj, ii] == 0 or counts[kk, jj, ii] >= target:
                    continue
                gi = start[0] + ii
                gj = start[1] + jj
                gk = start[2] + kk
                cell = (gk * nglobal[1] + gj) * nglobal[0] + gi
                cx0 = origin[0] + gi * h
                cy0 = origin[1] + gj * h
                cz0 = origin[2] + gk * h if dim == 3 else 0.0
                for slot in range(counts[kk, jj, ii], target):
                    s = 1.0 if slot % 2 == 0 else -1.0
                    x = cx0 + uniform(cell, step, slot, 0) * h
                    y = cy0 + uniform(cell, step, slot, 1) * h
                    z = cz0 + uniform(cell, step, slot, 2) * h if dim == 3 else 0.0
                    goal = s * (rmin + uniform(cell, step, slot, 3) * (band - rmin))
                    lam = 1.0
                    for it in range(15):
                        v = _trilinear(phi, org, h, x, y, z)[0]
                        if abs(v - goal) < 1e-3 * h:
                            break
                        nxv, nyv, nzv = _grad(phi, org, h, dim, x, y, z)
                        step_len = lam * (goal - v)
                        xn = x + step_len * nxv
                        yn = y + step_len * nyv
                        zn = z + step_len * nzv
                        ok = (xn >= cx0 - h and xn <= cx0 + 2 * h and yn >= cy0 - h
                              and yn <= cy0 + 2 * h and xn >= lo[0] and xn < hi[0]
                              and yn >= lo[1] and yn < hi[1])
                        if dim == 3:
                            ok = ok and zn >= cz0 - h and zn <= cz0 + 2 * h and zn >= lo[2] and zn < hi[2]
                        if ok:
                            x = xn
                            y = yn
                            z = zn
                        else:
                            lam *= 0.5
                    v = _trilinear(phi, org, h, x, y, z)[0]
                    sv = s * v
                    if sv < rmin:
                        continue
                    out_pos[m, 0] = x
                    out_pos[m, 1] = y
                    out_pos[m, 2] = z
                    out_sign[m] = s
                    out_radius[m] = min(sv, rmax)
                    out_key[m] = cell * target + slot
                    m += 1
    return m
