"""Numba kernels of `interface.phase`, each one pass instead of tens of small array operations
a call, with the numpy forms' operations in the same order (no FMA; libm's pow and sin, which
numpy's float64 power and sin call here: bit for bit on 2.1 million arguments, a one-off
check), so the same bits:
- `dual_air_fraction`: the dual cells' air fractions from Kuhn's simplices with
  `phase._simplex_positive`'s formulas (tests/test_bubble_metrics.py holds them equal);
- `heaviside_water`: the smeared Heaviside (`phase._smeared`);
- `contour_segments`: the 2D bubble probe's marching squares (`probes.contour_length`), libm's
  hypot as numpy's; the sums stay numpy's, over the same arrays in the same order.
Each runs every step on the whole block (the bubble probe, the flow's water fraction)."""

import numpy as np

from hybrid_mp.kernels import inline, kernel


@kernel
def dual_air_fraction(a, ox, oy, oz, nx, ny, nz, simplices, s, out):
    """out[k, j, i]: the air fraction (a > 0) of the box with lower corner a[oz + k, oy + j,
    ox + i]; simplices: (count, dim + 1, 3) corner offsets (dx, dy, dz); s: scratch (dim + 1,)."""
    ns, nv = simplices.shape[0], simplices.shape[1]
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                n_air = 0
                for dz in range(nv - 2):  # the box's 2^dim corners (1 plane in 2D)
                    for dy in range(2):
                        for dx in range(2):
                            if a[oz + k + dz, oy + j + dy, ox + i + dx] > 0:
                                n_air += 1
                if n_air == 4 * (nv - 2):
                    out[k, j, i] = 1.0
                    continue
                if n_air == 0:
                    out[k, j, i] = 0.0
                    continue
                total = 0.0
                for q in range(ns):
                    for v in range(nv):  # insertion sort of the simplex's values
                        dx, dy, dz = simplices[q, v, 0], simplices[q, v, 1], simplices[q, v, 2]
                        x = a[oz + k + dz, oy + j + dy, ox + i + dx]
                        m = v
                        while m > 0 and s[m - 1] > x:
                            s[m] = s[m - 1]
                            m -= 1
                        s[m] = x
                    total = total + _simplex_positive(s, nv - 1)
                out[k, j, i] = total / ns


@inline
def _simplex_positive(s, dim):
    pos = 0
    for v in range(dim + 1):
        if s[v] > 0:
            pos += 1
    if pos == dim + 1:
        return 1.0
    if dim == 2:
        s0, s1, s2 = s[0], s[1], s[2]
        if pos == 1:
            return s2 * s2 / ((s2 - s0) * (s2 - s1))
        if pos == 2:
            return 1.0 - s0 * s0 / ((s1 - s0) * (s2 - s0))
        return 0.0
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    if pos == 1:
        return s3 ** 3.0 / ((s3 - s0) * (s3 - s1) * (s3 - s2))
    if pos == 2:
        a, b, c, d = -s0, -s1, s2, s3
        return (c * c * d * d + (a + b) * c * d * (c + d) + a * b * (c * c + c * d + d * d)) \
            / ((c + a) * (c + b) * (d + a) * (d + b))
    if pos == 3:
        return 1.0 - (-s0) ** 3.0 / ((s1 - s0) * (s2 - s0) * (s3 - s0))
    return 0.0


@kernel
def heaviside_water(phi, out, e, water, air):
    """out = the smeared H(-phi) of half-width e, element by element (flat arrays): within
    |phi| < e (and NaN) 0.5 (1 - p - sin(pi p) / pi) with p = phi / e clipped to [-1, 1], as
    `phase._smeared` computes it; elsewhere its values at the clip, `water` and `air`."""
    for n in range(phi.size):
        x = phi[n]
        if not abs(x) >= e:
            p = x / e
            p = -1.0 if p < -1.0 else (1.0 if p > 1.0 else p)
            out[n] = 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)
        else:
            out[n] = air if x > 0.0 else water


@inline
def _cross(a0, a1):
    """Fraction along the edge a0 -> a1 of its zero crossing, nan if none."""
    if (a0 > 0) != (a1 > 0):
        return a0 / (a0 - a1)
    return np.nan


@inline
def _seg(x1, y1, x2, y2):
    if np.isnan(x1) or np.isnan(y1) or np.isnan(x2) or np.isnan(y2):
        return 0.0  # np.nan_to_num of the nan hypot
    return np.hypot(x1 - x2, y1 - y2)


@kernel
def contour_segments(q, ox, oy, nx, ny, segs, saddle):
    """Marching squares on the quads whose lower-left corner is q[oy + j, ox + i] (row by
    row): for each quad with two edge crossings, in order, its segment's length under each
    edge pair (b r, b t, b l, r t, r l, t l; 0 for the pairs that do not both cross) into
    segs[:, m]; for each saddle (four crossings) the length of its two segments into
    saddle[m4]. Returns (m, m4). `probes.contour_length` sums them as it summed its arrays."""
    m = 0
    m4 = 0
    for j in range(ny):
        for i in range(nx):
            p00, p10 = q[oy + j, ox + i], q[oy + j, ox + i + 1]
            p01, p11 = q[oy + j + 1, ox + i], q[oy + j + 1, ox + i + 1]
            b, r, t, lft = _cross(p00, p10), _cross(p10, p11), _cross(p01, p11), _cross(p00, p01)
            n = (not np.isnan(b)) + (not np.isnan(r)) + (not np.isnan(t)) + (not np.isnan(lft))
            if n != 2 and n != 4:
                continue
            # crossing points of the four edges in quad coordinates (units of h)
            bx, by, rx, ry = b, 0 * b, 1 + 0 * r, r
            tx, ty, lx, ly = t, 1 + 0 * t, 0 * lft, lft
            br, tl = _seg(bx, by, rx, ry), _seg(tx, ty, lx, ly)
            bl, tr = _seg(bx, by, lx, ly), _seg(rx, ry, tx, ty)
            if n == 2:
                segs[0, m], segs[1, m], segs[2, m] = br, _seg(bx, by, tx, ty), bl
                segs[3, m], segs[4, m], segs[5, m] = tr, _seg(rx, ry, lx, ly), tl
                m += 1
            else:
                # the lower-left corner's region meets the centre: b-r and t-l, else b-l, t-r
                join = (p00 + p10 + p01 + p11 > 0) == (p00 > 0)
                saddle[m4] = br + tl if join else bl + tr
                m4 += 1
    return m, m4
