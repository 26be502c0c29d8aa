"""Fast-sweeping kernels for level-set reinitialisation (|grad phi| = 1, Zhao 2005).

All kernels take the ghosted (z, y, x) array of a cell Field plus the local index (ox, oy, oz)
of the first owned cell and the owned sizes (nx, ny, nz); they touch owned cells only. In 2D
nz = 1 and the z axis has no ghosts (dim tells the kernels which axes have neighbours).

The level set is swept *signed and in place*: a cell's sign never changes (water, phi <= 0, is
negative), the kernels work on |phi| and write the sign back. A non-interface cell's face
neighbours all share its sign (a sign change to a face neighbour makes it an interface cell),
so one unsigned sweep equals separate sweeps of the water and the air side.

Refinement mask (optional `active`, `fa`): with fa > 0 only cells in active blocks are
visited, block (bk, bj, bi) = (kk // fa, jj // fa, ii // fa) of the ghosted indices (a mask
tile of `hybrid_mp.interface.refinement`'s leaf grid; fa divides the ghosted offsets and owned sizes).
The visiting order of the visited cells is the unmasked order, so a cell whose inputs are the
same gets the same value. fa = 0 (with NO_MASK, NO_ROWS) visits every owned cell, as before.
"""

import numpy as np

from hybrid_mp.kernels import jit

INF = np.inf
# |grad phi| range within which `keep` holds an interface cell's value (see interface_init)
KEEP_LO, KEEP_HI = 0.5, 2.0
TINY = 5e-324
# Upwind decisions of the second-order update need a margin above rounding (in cells).
TIE = 1e-9


NO_ROWS = np.zeros((1, 1), dtype=np.uint8)


@jit
def _on(active, fa, kk, jj, ii):
    return fa == 0 or active[kk // fa, jj // fa, ii // fa] != 0


@jit
def _axis_pair(phi, kk, jj, ii, axis, d):
    """phi d cells below and above (kk, jj, ii) along axis (0: x, 1: y, 2: z)."""
    if axis == 0:
        return phi[kk, jj, ii - d], phi[kk, jj, ii + d]
    if axis == 1:
        return phi[kk, jj - d, ii], phi[kk, jj + d, ii]
    return phi[kk - d, jj, ii], phi[kk + d, jj, ii]


@jit
def interface_init(phi, out, fixed, ox, oy, oz, nx, ny, nz, dim, h, cap, keep,
                   active, fa, tau=0.0):
    """Initial values of the owned cells; returns (interface cells, non-finite inputs).

    `phi` must have valid ghosts. A cell with a sign change to a face neighbour is an interface
    cell: out = phi / |g| with g_a = max(|phi - phi_-|, |phi_+ - phi|) / h per axis (the larger
    one-sided difference), fixed = 1. Because the difference towards a crossing neighbour is
    part of g, |out| never exceeds the linear crossing distance along any axis (<= h), and the
    larger one-sided difference stays valid at walls, where the mirrored ghost makes the
    backward difference zero. With keep = 1, interface cells keep their value instead while
    their |g| is in [KEEP_LO, KEEP_HI]: that map is idempotent, so reinitialising every step
    never moves the interface; a cell whose level set has gone flat or steep (a collapsing
    sheet) is rescaled. keep = 2: an interface cell is divided by its fourth-order central
    |grad phi| (c) where c is off 1 by more than tau, to c's nearest end of [1 - tau, 1 + tau]
    (so its slope comes back to within tau of 1), and held where c is within tau; where c
    leaves [KEEP_LO, KEEP_HI] or phi changes sign twice along an axis of the 5-cell stencil
    (a sheet within two cells) keep = 1's rule applies.
    keep = 0: every interface cell is divided by |g|. Other cells get sign * cap (cap = inf
    without a band), fixed = 0.
    """
    n_iface = 0
    n_bad = 0
    F = fa if fa > 0 else (1 << 40)  # one block covers the box when fa = 0
    for bk in range(oz // F, (oz + nz - 1) // F + 1):
        for bj in range(oy // F, (oy + ny - 1) // F + 1):
            for bi in range(ox // F, (ox + nx - 1) // F + 1):
                if fa > 0 and active[bk, bj, bi] == 0:
                    continue
                for kk in range(max(oz, bk * F), min(oz + nz, (bk + 1) * F)):
                    k = kk - oz
                    for jj in range(max(oy, bj * F), min(oy + ny, (bj + 1) * F)):
                        j = jj - oy
                        for ii in range(max(ox, bi * F), min(ox + nx, (bi + 1) * F)):
                            i = ii - ox
                            p = phi[kk, jj, ii]
                            if not np.isfinite(p):
                                n_bad += 1
                                out[k, j, i] = p
                                fixed[k, j, i] = 0
                                continue
                            water = p <= 0.0
                            cross = False
                            g2 = 0.0
                            c2 = 0.0
                            for axis in range(dim):
                                pm, pp = _axis_pair(phi, kk, jj, ii, axis, 1)
                                if ((pm <= 0.0) != water) or ((pp <= 0.0) != water):
                                    cross = True
                                g = max(abs(p - pm), abs(pp - p)) / h
                                g2 += g * g
                                if keep == 2:
                                    pm2, pp2 = _axis_pair(phi, kk, jj, ii, axis, 2)
                                    # two sign changes along the stencil: a sheet within
                                    # two cells, whose slope says nothing (held instead)
                                    flips = int((pm2 <= 0.0) != (pm <= 0.0)) \
                                        + int((pm <= 0.0) != water) + int(water != (pp <= 0.0)) \
                                        + int((pp <= 0.0) != (pp2 <= 0.0))
                                    if flips > 1:
                                        c2 = np.inf
                                    c = (8.0 * (pp - pm) - (pp2 - pm2)) / (12.0 * h)
                                    c2 += c * c
                            if cross:
                                # g2 > 0: the crossing neighbour differs from p (one is <= 0, one > 0)
                                gn = np.sqrt(g2)
                                if keep == 2:  # slope held within 1 +- tau (central |grad phi|)
                                    cn = np.sqrt(c2)
                                    hold = False
                                    if KEEP_LO <= cn <= KEEP_HI:
                                        if abs(cn - 1.0) <= tau:
                                            hold = True
                                        else:
                                            gn = cn / min(max(cn, 1.0 - tau), 1.0 + tau)
                                    elif KEEP_LO <= gn <= KEEP_HI:
                                        hold = True
                                else:
                                    hold = keep == 1 and KEEP_LO <= gn <= KEEP_HI
                                d = min(abs(p) if hold else abs(p) / gn, cap)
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
def _side(a1, a2, second):
    """One axis side of the second-order update: (upwind value, spacing). a1, a2: the
    neighbour and the next one times the cell's sign (a cell across the interface counts
    negative). Second order, (3 w - 4 a1 + a2) / 2h,
    is the first-order form with value (4 a1 - a2) / 3 and spacing 2h / 3; it needs a2 <= a1
    (a monotone upwind pair)."""
    if second and a2 <= a1:
        return (4.0 * a1 - a2) / 3.0, 2.0 / 3.0
    return a1, 1.0


@jit
def _solve(a, sp, n, h):
    """Smallest-first Godunov solve of sum_d ((w - a_d) / (sp_d h))^2 = 1 over the n axes
    (a, sp sorted by a in place); returns w."""
    for x in range(1, n):  # insertion sort, n <= 3
        y = x
        while y > 0 and a[y - 1] > a[y]:
            a[y - 1], a[y] = a[y], a[y - 1]
            sp[y - 1], sp[y] = sp[y], sp[y - 1]
            y -= 1
    w = a[0] + sp[0] * h
    A = 0.0
    B = 0.0
    C = -1.0
    for m in range(n):
        if m > 0 and w <= a[m]:
            break
        q = 1.0 / (sp[m] * h) ** 2
        A += q
        B += a[m] * q
        C += a[m] * a[m] * q
        if m > 0:
            w = (B + np.sqrt(max(B * B - A * C, 0.0))) / A
    return w


@jit
def _update2(u, u1, kk, jj, ii, dim, h, a, sp, cand):
    """The second-order upwind value of |u| at a non-interface cell (Zhang, Zhao, Qian 2006:
    one-sided second-order differences where the upwind pair is monotone, first order
    elsewhere). Differences reach two cells, across the interface too, where the signed
    values carry the crossing: so the cells next to the interface cells get their distance
    from the interface cells' values to second order, not first.

    Upwind is decided by the first-order distance u1, not by u: a neighbour counts only if
    its |u1| is smaller than the cell's (the next one only if smaller still). That fixes the
    dependency graph (acyclic, the first-order characteristics), so the sweeps reach one
    fixed point exactly, on any partition; deciding by the changing u let cells where
    characteristics meet flip between two values from one sweep order to the next. "Smaller"
    means by more than TIE h: u1 agrees between partitions to rounding only, and equal
    neighbours are common (a distance constant along an axis), so an exact comparison let
    rounding switch a stencil between first and second order (0.02 h apart on 2 ranks). Per axis
    the Godunov Hamiltonian takes the side with the larger slope (w - a) / sp at the
    solution w: the side is guessed, w solved, and the choice checked. a, sp (3) and cand
    (3, 4: per axis the lower and the upper side's value and spacing) are scratch."""
    s = -1.0 if u[kk, jj, ii] <= 0.0 else 1.0
    w1 = abs(u1[kk, jj, ii])
    tie = TIE * h
    for axis in range(dim):
        for side in range(2):
            d = 1 if side else -1
            if axis == 0:
                n1, n2 = u[kk, jj, ii + d], u[kk, jj, ii + 2 * d]
                f1, f2 = u1[kk, jj, ii + d], u1[kk, jj, ii + 2 * d]
            elif axis == 1:
                n1, n2 = u[kk, jj + d, ii], u[kk, jj + 2 * d, ii]
                f1, f2 = u1[kk, jj + d, ii], u1[kk, jj + 2 * d, ii]
            else:
                n1, n2 = u[kk + d, jj, ii], u[kk + 2 * d, jj, ii]
                f1, f2 = u1[kk + d, jj, ii], u1[kk + 2 * d, jj, ii]
            if s * f1 < w1 - tie:  # upwind by first order (a cell across the interface too)
                av, spv = _side(s * n1, s * n2, s * f2 < s * f1 - tie)
            else:
                av, spv = INF, 1.0
            cand[axis, 2 * side] = av
            cand[axis, 2 * side + 1] = spv
    w = INF
    for rep in range(3):
        for axis in range(dim):
            lo, lsp, hi, hsp = cand[axis, 0], cand[axis, 1], cand[axis, 2], cand[axis, 3]
            if w == INF:
                upper = hi + hsp * h < lo + lsp * h  # first guess: the smaller 1D solution
            else:
                upper = (w - hi) / hsp > (w - lo) / lsp
            a[axis], sp[axis] = (hi, hsp) if upper else (lo, lsp)
        new = _solve(a, sp, dim, h)
        if new == w:
            break
        w = new
    return w


@jit
def sweep(u, fixed, ox, oy, oz, nx, ny, nz, dim, h, active, fa, rows):
    """The 2^dim Gauss-Seidel sweeps over the owned block, min-updating non-fixed cells in place.
    With a mask, rows[kk // fa, jj // fa] = 0 skips rows of blocks without an active block.

    Ghost values are boundary data (wall ghosts are mirrors: a Neumann wall never lowers a
    value). Returns the largest decrease of |u| (inf when a cell first becomes finite).
    """
    change = 0.0
    F = fa if fa > 0 else nx  # cells per block along x (one block when fa = 0)
    nb = nx // F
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
                if fa > 0 and rows[kk // fa, jj // fa] == 0:
                    continue
                for bc in range(nb):
                    bb = nb - 1 - bc if rx else bc
                    if fa > 0 and active[kk // fa, jj // fa, (ox + bb * F) // fa] == 0:
                        continue
                    for ic in range(F):
                        i = bb * F + (F - 1 - ic if rx else ic)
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
def second_order_cells(u1, fixed, ox, oy, oz, nx, ny, nz, limit, active, fa, cells, keys):
    """The cells the second-order pass refines: owned, not fixed, |u1| < limit, in active
    blocks; writes their ghosted indices (kk, jj, ii) to cells and |u1| to keys; returns
    how many."""
    n = 0
    F = fa if fa > 0 else (1 << 40)  # one block covers the box when fa = 0
    for bk in range(oz // F, (oz + nz - 1) // F + 1):
        for bj in range(oy // F, (oy + ny - 1) // F + 1):
            for bi in range(ox // F, (ox + nx - 1) // F + 1):
                if fa > 0 and active[bk, bj, bi] == 0:
                    continue
                for kk in range(max(oz, bk * F), min(oz + nz, (bk + 1) * F)):
                    for jj in range(max(oy, bj * F), min(oy + ny, (bj + 1) * F)):
                        for ii in range(max(ox, bi * F), min(ox + nx, (bi + 1) * F)):
                            w = abs(u1[kk, jj, ii])
                            if fixed[kk - oz, jj - oy, ii - ox] or not w < limit:
                                continue
                            cells[n, 0] = kk
                            cells[n, 1] = jj
                            cells[n, 2] = ii
                            keys[n] = w
                            n += 1
    return n


@jit
def second_order_pass(u, u1, cells, order, dim, h, limit):
    """One pass of the second-order update (`_update2`) over `cells` in the given order
    (increasing |u1|: every upwind input is then final before it is read, so one pass is
    exact on one block; ghosts from other ranks need a pass per exchange). New |u| is at most
    limit (the band's cap). Returns the largest change of |u|."""
    a = np.empty(3)
    sp = np.empty(3)
    cand = np.empty((3, 4))
    change = 0.0
    for q in range(order.shape[0]):
        c = order[q]
        kk = cells[c, 0]
        jj = cells[c, 1]
        ii = cells[c, 2]
        v = u[kk, jj, ii]
        new = min(_update2(u, u1, kk, jj, ii, dim, h, a, sp, cand), limit)
        d = abs(new - abs(v))
        if d > change:
            change = d
        u[kk, jj, ii] = -new if v <= 0.0 else new
    return change


@jit
def crossing_shift(phi0, u, ox, oy, oz, nx, ny, nz, dim, active, fa):
    """Largest displacement, in cells, of a linear zero crossing between face neighbours.

    Pairs are (owned cell, its upper neighbour) on each axis, so every grid edge is counted by
    exactly one rank. Both arrays need valid ghosts. With a mask only pairs from active cells
    count, and phi0 is only read in active blocks (elsewhere the reinitialisation did not
    change u, so u stands for it).
    """
    shift = 0.0
    F = fa if fa > 0 else (1 << 40)  # one block covers the box when fa = 0
    for bk in range(oz // F, (oz + nz - 1) // F + 1):
        for bj in range(oy // F, (oy + ny - 1) // F + 1):
            for bi in range(ox // F, (ox + nx - 1) // F + 1):
                if fa > 0 and active[bk, bj, bi] == 0:
                    continue
                for kk in range(max(oz, bk * F), min(oz + nz, (bk + 1) * F)):
                    for jj in range(max(oy, bj * F), min(oy + ny, (bj + 1) * F)):
                        for ii in range(max(ox, bi * F), min(ox + nx, (bi + 1) * F)):
                            p0 = phi0[kk, jj, ii]
                            p1 = u[kk, jj, ii]
                            for axis in range(dim):
                                if axis == 0:
                                    k2, j2, i2 = kk, jj, ii + 1
                                elif axis == 1:
                                    k2, j2, i2 = kk, jj + 1, ii
                                else:
                                    k2, j2, i2 = kk + 1, jj, ii
                                q1 = u[k2, j2, i2]
                                q0 = phi0[k2, j2, i2] if _on(active, fa, k2, j2, i2) else q1
                                if (p0 <= 0.0) == (q0 <= 0.0):
                                    continue
                                t0 = p0 / (p0 - q0)
                                t1 = p1 / (p1 - q1)
                                d = abs(t1 - t0)
                                if d > shift:
                                    shift = d
    return shift


@jit
def copy_active(src, dst, ox, oy, oz, nx, ny, nz, active, fa):
    """dst[kk, jj, ii] = src[k, j, i] (or src[kk, jj, ii] when src has dst's shape) for the
    cells (k, j, i) of the box (ox, oy, oz) + (nx, ny, nz) in active blocks (all if fa = 0)."""
    same = src.shape[0] == dst.shape[0] and src.shape[1] == dst.shape[1] \
        and src.shape[2] == dst.shape[2]
    F = fa if fa > 0 else (1 << 40)  # one block covers the box when fa = 0
    for bk in range(oz // F, (oz + nz - 1) // F + 1):
        for bj in range(oy // F, (oy + ny - 1) // F + 1):
            for bi in range(ox // F, (ox + nx - 1) // F + 1):
                if fa > 0 and active[bk, bj, bi] == 0:
                    continue
                for kk in range(max(oz, bk * F), min(oz + nz, (bk + 1) * F)):
                    k = kk - oz
                    for jj in range(max(oy, bj * F), min(oy + ny, (bj + 1) * F)):
                        j = jj - oy
                        for ii in range(max(ox, bi * F), min(ox + nx, (bi + 1) * F)):
                            i = ii - ox
                            if same:
                                dst[kk, jj, ii] = src[kk, jj, ii]
                            else:
                                dst[kk, jj, ii] = src[k, j, i]
