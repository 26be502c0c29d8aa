"""Fast-sweeping kernels for level-set reinitialisation (|grad phi| = 1, Zhao 2005).

All kernels take the ghosted (z, y, x) array of a cell Field plus the local index (ox, oy, oz)
of the first owned cell and the owned sizes (nx, ny, nz); they touch owned cells only. In 2D
nz = 1 and the z axis has no ghosts (dim tells the kernels which axes have neighbours).

The level set is swept *signed and in place*: a cell's sign never changes (water, phi <= 0, is
negative), the kernels work on |phi| and write the sign back. A non-interface cell's face
neighbours all share its sign (a sign change to a face neighbour makes it an interface cell),
so one unsigned sweep equals separate sweeps of the water and the air side.
"""

import numpy as np

from hybrid_mp.kernels import jit

INF = np.inf
TINY = 5e-324


@jit
def interface_init(phi, out, fixed, ox, oy, oz, nx, ny, nz, dim, h, cap, keep):
    """Initial values of the owned cells; returns (interface cells, non-finite inputs).

    `phi` must have valid ghosts. A cell with a sign change to a face neighbour is an interface
    cell: out = phi / |g| with g_a = max(|phi - phi_-|, |phi_+ - phi|) / h per axis (the larger
    one-sided difference), fixed = 1. Because the difference towards a crossing neighbour is
    part of g, |out| never exceeds the linear crossing distance along any axis (<= h), and the
    larger one-sided difference stays valid at walls, where the mirrored ghost makes the
    backward difference zero. With `keep`, interface cells keep their value instead: that map
    is idempotent, so reinitialising every step never moves the interface. Other cells get
    sign * cap (cap = inf without a band), fixed = 0.
    """
    n_iface = 0
    n_bad = 0
    for k in range(nz):
        kk = k + oz
        for j in range(ny):
            jj = j + oy
            for i in range(nx):
                ii = i + ox
                p = phi[kk, jj, ii]
                if not np.isfinite(p):
                    n_bad += 1
                    out[k, j, i] = p
                    fixed[k, j, i] = 0
                    continue
                water = p <= 0.0
                cross = False
                g2 = 0.0
                for axis in range(dim):
                    if axis == 0:
                        pm = phi[kk, jj, ii - 1]
                        pp = phi[kk, jj, ii + 1]
                    elif axis == 1:
                        pm = phi[kk, jj - 1, ii]
                        pp = phi[kk, jj + 1, ii]
                    else:
                        pm = phi[kk - 1, jj, ii]
                        pp = phi[kk + 1, jj, ii]
                    if ((pm <= 0.0) != water) or ((pp <= 0.0) != water):
                        cross = True
                    g = max(abs(p - pm), abs(pp - p)) / h
                    g2 += g * g
                if cross:
                    # g2 > 0: the crossing neighbour differs from p (one is <= 0, one > 0)
                    d = min(abs(p) if keep else abs(p) / np.sqrt(g2), cap)
                    if not water and d <= 0.0:
                        d = TINY  # an underflow must not turn air (phi > 0) into water
                    out[k, j, i] = -d if water else d
                    fixed[k, j, i] = 1
                    n_iface += 1
                else:
                    out[k, j, i] = -cap if water else cap
                    fixed[k, j, i] = 0
    return n_iface, n_bad


@jit
def godunov(a, b, c, h):
    """Godunov upwind solution u of sum_a ((u - a)^+)^2 = h^2 for the axis minima a, b, c."""
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    u = a + h
    if u <= b:
        return u
    d = a - b
    u = 0.5 * (a + b + np.sqrt(2.0 * h * h - d * d))
    if u <= c:
        return u
    s = a + b + c
    q = s * s - 3.0 * (a * a + b * b + c * c - h * h)
    return (s + np.sqrt(max(q, 0.0))) / 3.0


@jit
def sweep(u, fixed, ox, oy, oz, nx, ny, nz, dim, h):
    """The 2^dim Gauss-Seidel sweeps over the owned block, min-updating non-fixed cells in place.

    Ghost values are boundary data (wall ghosts are mirrors: a Neumann wall never lowers a
    value). Returns the largest decrease of |u| (inf when a cell first becomes finite).
    """
    change = 0.0
    for s in range(1 << dim):
        rx = s & 1
        ry = (s >> 1) & 1
        rz = (s >> 2) & 1
        for kc in range(nz):
            k = nz - 1 - kc if rz else kc
            kk = k + oz
            for jc in range(ny):
                j = ny - 1 - jc if ry else jc
                jj = j + oy
                for ic in range(nx):
                    i = nx - 1 - ic if rx else ic
                    if fixed[k, j, i]:
                        continue
                    ii = i + ox
                    v = u[kk, jj, ii]
                    old = abs(v)
                    a = min(abs(u[kk, jj, ii - 1]), abs(u[kk, jj, ii + 1]))
                    b = min(abs(u[kk, jj - 1, ii]), abs(u[kk, jj + 1, ii]))
                    if dim == 3:
                        c = min(abs(u[kk - 1, jj, ii]), abs(u[kk + 1, jj, ii]))
                    else:
                        c = INF
                    if min(a, min(b, c)) + 0.0 >= old:
                        continue  # the update exceeds its smallest input: no decrease possible
                    new = godunov(a, b, c, h)
                    if new < old:
                        if old - new > change:
                            change = old - new
                        u[kk, jj, ii] = -new if v <= 0.0 else new
    return change


@jit
def crossing_shift(phi0, u, ox, oy, oz, nx, ny, nz, dim):
    """Largest displacement, in cells, of a linear zero crossing between face neighbours.

    Pairs are (owned cell, its upper neighbour) on each axis, so every grid edge is counted by
    exactly one rank. Both arrays need valid ghosts.
    """
    shift = 0.0
    for k in range(nz):
        kk = k + oz
        for j in range(ny):
            jj = j + oy
            for i in range(nx):
                ii = i + ox
                p0 = phi0[kk, jj, ii]
                p1 = u[kk, jj, ii]
                for axis in range(dim):
                    if axis == 0:
                        q0 = phi0[kk, jj, ii + 1]
                        q1 = u[kk, jj, ii + 1]
                    elif axis == 1:
                        q0 = phi0[kk, jj + 1, ii]
                        q1 = u[kk, jj + 1, ii]
                    else:
                        q0 = phi0[kk + 1, jj, ii]
                        q1 = u[kk + 1, jj, ii]
                    if (p0 <= 0.0) == (q0 <= 0.0):
                        continue
                    t0 = p0 / (p0 - q0)
                    t1 = p1 / (p1 - q1)
                    d = abs(t1 - t0)
                    if d > shift:
                        shift = d
    return shift
