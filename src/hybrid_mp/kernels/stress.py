"""Numba kernels of the viscous stress on the MAC grid (variable viscosity): the stress itself
(the explicit step, the implicit step's right-hand side) and the rows of the implicit step's
matrix R - dt S, assembled from the same stencil."""

import numpy as np

from hybrid_mp.kernels import inline, kernel, kernel_ieee


@kernel
def add_viscous_stress(d, u, v, w, mu, inv_rho, out, i0, i1, j0, j1, k0, k1, dim, c):
    """out[f] += c * inv_rho[f] * (div (mu (grad u + grad u^T)))_d on faces f of component d.

    u, v, w: ghosted face arrays (w unused in 2D); mu: ghosted cell array, same index origin
    (face index i along d is the lower face of cell i); c = dt / h^2. Loops over the face
    block [i0, i1) x [j0, j1) x [k0, k1) in local indices; needs one ghost layer everywhere.
    The normal stress 2 mu du_d/dx_d sits at cell centres, the shear mu (du_d/dx_a + du_a/dx_d)
    on the edges between, with mu there the mean of the four cells around the edge.
    """
    U, A, B, dx, dy, dz, ax, ay, az, bx, by, bz = _axes(d, u, v, w)
    for k in range(k0, k1):
        for j in range(j0, j1):
            for i in range(i0, i1):
                m0, mm = mu[k, j, i], mu[k - dz, j - dy, i - dx]
                lo_a, hi_a = _edge_mu(mu, k, j, i, dx, dy, dz, ax, ay, az, m0, mm)
                lo_b = hi_b = 0.0
                if dim == 3:
                    lo_b, hi_b = _edge_mu(mu, k, j, i, dx, dy, dz, bx, by, bz, m0, mm)
                out[k, j, i] += c * inv_rho[k, j, i] * _stress(
                    U, A, B, k, j, i, dx, dy, dz, ax, ay, az, bx, by, bz, m0, mm, lo_a, hi_a,
                    lo_b, hi_b, dim)


@inline
def _edge_mu(mu, k, j, i, dx, dy, dz, ax, ay, az, m0, mm):
    """mu on the edges below and above face (k, j, i) of component d along axis a: the mean
    of the four cells around each (m0, mm: the cells above and below the face)."""
    lo = 0.25 * (m0 + mm + mu[k - az, j - ay, i - ax] + mu[k - az - dz, j - ay - dy, i - ax - dx])
    hi = 0.25 * (mu[k + az, j + ay, i + ax] + mu[k + az - dz, j + ay - dy, i + ax - dx] + m0 + mm)
    return lo, hi


@kernel
def edge_viscosity(mu, e, out):
    """out = mu on the edges along axis e (the z axis in 2D), each the mean of its four
    cells: out[k, j, i] is the edge at the lower corner of cell (k, j, i) between the other
    two axes p < q, from cells (k, j, i), -p, -q, -p-q (the first layer is left alone). What
    `_edge_mu` computes per face, once per cell (`stress_product`)."""
    px, py, pz = (0, 1, 0) if e == 0 else (1, 0, 0)
    qx, qy, qz = (0, 1, 0) if e == 2 else (0, 0, 1)
    nk, nj, ni = mu.shape
    for k in range(pz + qz, nk):
        for j in range(py + qy, nj):
            for i in range(px + qx, ni):
                out[k, j, i] = 0.25 * (mu[k, j, i] + mu[k - pz, j - py, i - px]
                                       + mu[k - qz, j - qy, i - qx]
                                       + mu[k - pz - qz, j - py - qy, i - px - qx])


@inline
def _axes(d, u, v, w):
    """Component d's array U, the other two A, B (ascending axes; in 2D B is unused) and the
    unit offsets (x, y, z) of d, A's axis and B's: chosen once, outside the loops (indexing a
    tuple of arrays by a run-time axis inside them made the kernel ~4x slower)."""
    if d == 0:
        return u, v, w, 1, 0, 0, 0, 1, 0, 0, 0, 1
    if d == 1:
        return v, u, w, 0, 1, 0, 1, 0, 0, 0, 0, 1
    return w, u, v, 0, 0, 1, 1, 0, 0, 0, 1, 0


@inline
def _shear(U, A, k, j, i, dx, dy, dz, ax, ay, az, uc, mu_lo, mu_hi):
    """tau_hi - tau_lo: the shear stresses mu (du_d/dx_a + du_a/dx_d) on the edges above and
    below face (k, j, i) along axis a, whose viscosities are mu_hi and mu_lo."""
    tau_lo = mu_lo * ((uc - U[k - az, j - ay, i - ax]) + (A[k, j, i] - A[k - dz, j - dy, i - dx]))
    tau_hi = mu_hi * ((U[k + az, j + ay, i + ax] - uc)
                      + (A[k + az, j + ay, i + ax] - A[k + az - dz, j + ay - dy, i + ax - dx]))
    return tau_hi - tau_lo


@inline
def _stress(U, A, B, k, j, i, dx, dy, dz, ax, ay, az, bx, by, bz, m0, mm, lo_a, hi_a, lo_b,
            hi_b, dim):
    """(div (mu (grad u + grad u^T)))_d times h^2 at face (k, j, i) of component d (`_axes`):
    m0, mm the viscosities of the cells above and below it, lo / hi those of the edges along
    the other axes a and b (`_edge_mu`)."""
    uc = U[k, j, i]
    s = 2.0 * (m0 * (U[k + dz, j + dy, i + dx] - uc) - mm * (uc - U[k - dz, j - dy, i - dx]))
    s += _shear(U, A, k, j, i, dx, dy, dz, ax, ay, az, uc, lo_a, hi_a)
    if dim == 3:
        s += _shear(U, B, k, j, i, dx, dy, dz, bx, by, bz, uc, lo_b, hi_b)
    return s


@kernel
def gather_points(points, codes, x, ghosts, out):
    """out[points[p]] = the value at local code codes[p] (see `stress_product`): x's entry,
    or a ghost value from another rank, negated for a negative code; 0 for code 0. out is a
    flat ghosted array; points are the few whose code is not their own owned entry (the
    layer around the owned block, the fixed faces in it)."""
    n = x.size
    for p in range(points.size):
        code = codes[p]
        val = 0.0
        if code != 0:
            at = abs(code) - 1
            val = x[at] if at < n else ghosts[at - n]
            if code < 0:
                val = -val
        out[points[p]] = val


@inline
def _flat(k, j, i, shape):
    """The flat (C order) index of (k, j, i) in an array of `shape`, unsigned: an unsigned
    index needs no negative-index wrap-around, which keeps LLVM from vectorising."""
    return np.uint64((k * shape[1] + j) * shape[2] + i)


@inline
def _shear_flat(U, A, e, i, uc, um, up, ac, am, ap, apm, elo, ehi):
    """`_shear` on flat arrays: the row bases (`_flat`) of U's neighbours along the axis,
    of A's four points and of the two edges' viscosities in e, at unsigned column i."""
    tau_lo = e[elo + i] * ((uc - U[um + i]) + (A[ac + i] - A[am + i]))
    tau_hi = e[ehi + i] * ((U[up + i] - uc) + (A[ap + i] - A[apm + i]))
    return tau_hi - tau_lo


@inline
def _setup_flat(d, u, v, w, shapes):
    """Component d's array U, the other two A, B (`_axes`) among the flat u, v, w, their
    shapes, and the unit offsets of d, a and b."""
    _, _, _, dx, dy, dz, ax, ay, az, bx, by, bz = _axes(d, shapes, shapes, shapes)
    a = 1 if d == 0 else 0
    b = 1 if d == 2 else 2
    U = u if d == 0 else (v if d == 1 else w)
    A = u if a == 0 else v
    B = v if b == 1 else w
    return (U, A, B, shapes[d], shapes[a], shapes[b], dx, dy, dz, ax, ay, az, bx, by, bz)


@inline
def _row_bases(k, j, sU, sA, sB, cells, dx, dy, dz, ax, ay, az, bx, by, bz):
    """The unsigned flat row bases (`_flat`) at row (k, j) of every point the stencil of a
    face of component d reads, so that point (k', j', i') is base + i: U's neighbours along
    d, a and b (minus, plus), A's and B's four points (centre, -d, +a, +a-d), the cells
    above and below (mc, ml: also the lower edges' in `edge_viscosity`) and the upper edges
    along a and b. A negative offset along x is taken off the base: i - 1 >= 0 on the
    interior."""
    dm = np.uint64(dx)
    return (_flat(k - dz, j - dy, 0, sU) - dm, _flat(k + dz, j + dy, dx, sU),
            _flat(k - az, j - ay, 0, sU) - np.uint64(ax), _flat(k + az, j + ay, ax, sU),
            _flat(k - bz, j - by, 0, sU) - np.uint64(bx), _flat(k + bz, j + by, bx, sU),
            _flat(k, j, 0, sA), _flat(k - dz, j - dy, 0, sA) - dm,
            _flat(k + az, j + ay, ax, sA), _flat(k + az - dz, j + ay - dy, ax, sA) - dm,
            _flat(k, j, 0, sB), _flat(k - dz, j - dy, 0, sB) - dm,
            _flat(k + bz, j + by, bx, sB), _flat(k + bz - dz, j + by - dy, bx, sB) - dm,
            _flat(k, j, 0, cells), _flat(k - dz, j - dy, 0, cells) - dm,
            _flat(k + az, j + ay, ax, cells), _flat(k + bz, j + by, bx, cells))


@kernel_ieee
def stress_product(d, u, v, w, shapes, x, mu, cells, ea, eb, inv_rho, own, rest, dim, c, y):
    """y = (R - c S) x on the owned faces of component d, R = diag(rho): the implicit step's
    operator without its matrix. u, v, w: the flat ghosted arrays of x (component shapes in
    `shapes`, (3, 3) rows (z, y, x); in 2D w is unused) with the fixed faces (walls, inflow
    planes) at zero and every ghost refreshed (`gather_points`: local codes +-(index + 1)
    into [x's local part, its ghost values from other ranks], a wall mirror's sign
    included); mu, ea, eb: flat cell arrays of shape `cells`: mu and `edge_viscosity` of the
    edges along the axes other than d and a, d and b (`_axes`; eb unused in 2D); inv_rho:
    component d's flat ghosted 1/rho; x, y: the flat (z, y, x) blocks of component d's owned
    faces in the local vectors; own / rest: the owned and the interior bounds (i0, i1, j0,
    j1, k0, k1). A fixed face's row is rho x. Flat arrays and unsigned row bases: the
    innermost loop vectorises (`_flat`); the arithmetic is `_stress`'s, in its order."""
    U, A, B, sU, sA, sB, dx, dy, dz, ax, ay, az, bx, by, bz = _setup_flat(d, u, v, w, shapes)
    oi0, oi1, oj0, oj1, ok0, ok1 = own
    i0, i1, j0, j1, k0, k1 = rest
    mx, my = oi1 - oi0, oj1 - oj0
    for k in range(ok0, ok1):
        for j in range(oj0, oj1):
            ro = np.uint64(((k - ok0) * my + (j - oj0)) * mx - oi0)  # x's, y's row base
            rU = _flat(k, j, 0, sU)
            inner = j0 <= j < j1 and k0 <= k < k1
            lo, hi = (i0, i1) if inner else (oi1, oi1)
            for i in range(np.uint64(oi0), np.uint64(lo)):
                y[ro + i] = (1.0 / inv_rho[rU + i]) * x[ro + i]  # rho x, as the matrix's rows
            for i in range(np.uint64(hi), np.uint64(oi1)):
                y[ro + i] = (1.0 / inv_rho[rU + i]) * x[ro + i]
            if not inner:
                continue
            (um, udp, uam, uap, ubm, ubp, ac, am, ap, apm, bc, bm, bp, bpm, mc, mlo, eah,
             ebh) = _row_bases(k, j, sU, sA, sB, cells, dx, dy, dz, ax, ay, az, bx, by, bz)
            if dim == 3:  # two loops: a branch inside would keep it from vectorising
                for i in range(np.uint64(i0), np.uint64(i1)):
                    uc = U[rU + i]
                    m0, mm = mu[mc + i], mu[mlo + i]
                    s = 2.0 * (m0 * (U[udp + i] - uc) - mm * (uc - U[um + i]))
                    s += _shear_flat(U, A, ea, i, uc, uam, uap, ac, am, ap, apm, mc, eah)
                    s += _shear_flat(U, B, eb, i, uc, ubm, ubp, bc, bm, bp, bpm, mc, ebh)
                    y[ro + i] = (1.0 / inv_rho[rU + i]) * x[ro + i] - c * s
            else:
                for i in range(np.uint64(i0), np.uint64(i1)):
                    uc = U[rU + i]
                    m0, mm = mu[mc + i], mu[mlo + i]
                    s = 2.0 * (m0 * (U[udp + i] - uc) - mm * (uc - U[um + i]))
                    s += _shear_flat(U, A, ea, i, uc, uam, uap, ac, am, ap, apm, mc, eah)
                    y[ro + i] = (1.0 / inv_rho[rU + i]) * x[ro + i] - c * s


@kernel_ieee
def stress_diagonal(d, codes, shapes, mu, cells, ea, eb, inv_rho, own, rest, dim, c, dg):
    """The diagonal of R - c S (`stress_product`'s operator, same arguments; codes: component
    d's flat ghosted local codes) into the flat block dg: rho - c times the centre's
    coefficient and those of the neighbours whose code is this face's own (+-: a wall mirror
    of the face itself), as `stress_rows` merges them."""
    C, _, _, sU, sA, sB, dx, dy, dz, ax, ay, az, bx, by, bz = _setup_flat(d, codes, codes,
                                                                          codes, shapes)
    oi0, oi1, oj0, oj1, ok0, ok1 = own
    i0, i1, j0, j1, k0, k1 = rest
    mx, my = oi1 - oi0, oj1 - oj0
    for k in range(ok0, ok1):
        for j in range(oj0, oj1):
            ro = np.uint64(((k - ok0) * my + (j - oj0)) * mx - oi0)
            rU = _flat(k, j, 0, sU)
            inner = j0 <= j < j1 and k0 <= k < k1
            lo, hi = (i0, i1) if inner else (oi1, oi1)
            for i in range(np.uint64(oi0), np.uint64(lo)):
                dg[ro + i] = 1.0 / inv_rho[rU + i]
            for i in range(np.uint64(hi), np.uint64(oi1)):
                dg[ro + i] = 1.0 / inv_rho[rU + i]
            if not inner:
                continue
            (um, udp, uam, uap, ubm, ubp, _, _, _, _, _, _, _, _, mc, mlo, eah,
             ebh) = _row_bases(k, j, sU, sA, sB, cells, dx, dy, dz, ax, ay, az, bx, by, bz)
            for i in range(np.uint64(i0), np.uint64(i1)):
                me = C[rU + i]
                m0, mm = mu[mc + i], mu[mlo + i]
                coef = -2.0 * (m0 + mm)
                coef += _self(me, C[um + i], 2.0 * mm)
                coef += _self(me, C[udp + i], 2.0 * m0)
                elo, ehi = ea[mc + i], ea[eah + i]
                coef += _self(me, C[uam + i], elo) + _self(me, C[uap + i], ehi) - (elo + ehi)
                if dim == 3:
                    elo, ehi = eb[mc + i], eb[ebh + i]
                    coef += (_self(me, C[ubm + i], elo) + _self(me, C[ubp + i], ehi)
                             - (elo + ehi))
                dg[ro + i] = 1.0 / inv_rho[rU + i] - c * coef


@inline
def _push(ce, cv, n, code, coef):
    """Append coef x (the point whose ghost code is `code`) to a row's entries: code is
    +-(global index + 1) (the sign of a mirrored ghost), 0 for a point held at zero."""
    if code == 0:
        return n
    if code > 0:
        ce[n] = code - 1
        cv[n] = coef
    else:
        ce[n] = -code - 1
        cv[n] = -coef
    return n + 1


@kernel
def stress_rows(d, eu, ev, ew, mu, inv_rho, own, rest, dim, c, row0, r0, pos, indptr, cols,
                vd, vo, c0, c1, upper, ce, cv):
    """The rows of R - c S (S the stress of `add_viscous_stress`, R = diag(rho)) for the owned
    faces of component d, in CSR, for the implicit step's matrix.

    eu, ev, ew: ghosted integer arrays of ghost codes, +-(global row + 1) of the unknown each
    point stands for (a wall mirror's sign included), 0 where the unknown is held at zero
    (fixed faces); mu: ghosted cell array; inv_rho: ghosted face array of component d. own /
    rest: the owned and the interior (i0, i1, j0, j1, k0, k1) bounds; row0: the global row of
    the first owned face, r0 its local row; ce, cv: scratch of 16 (int64, float). Owned faces
    in C order (z, y, x) are the rows r0, r0 + 1, ...; a fixed face's row is rho (its unknown
    decouples). Per row the entries are sorted by column and duplicates (a mirror of a
    neighbour that is in the stencil too) merged, so the pattern depends on the grid only;
    they are pushed in the order of a rank's numbering (component, then z, y, x), so the sort
    only moves entries from other ranks and mirrors.
    pos = [CSR slot, diagonal-block slot, off-diagonal slot], the next free ones, advanced
    here. The pattern (when cols is not empty): indptr[r0 + 1:] and cols from pos[0]. The
    values (when vd is not empty): an entry whose column is in [c0, c1) (this rank's) goes to
    vd, the others to vo, each in order: the value arrays of PETSc's diagonal and
    off-diagonal blocks (`core.aij`). upper: only the entries whose column is at least the row
    (the upper triangle with the diagonal, what a symmetric SBAIJ matrix stores; the diagonal
    is then each row's first entry, as SBAIJ wants it)."""
    comps = (eu, ev, ew)
    E = comps[d]
    st = ((1, 0, 0), (0, 1, 0), (0, 0, 1))  # unit offsets (x, y, z) per axis
    dx, dy, dz = st[d]
    oi0, oi1, oj0, oj1, ok0, ok1 = own
    i0, i1, j0, j1, k0, k1 = rest
    pattern, values = cols.size > 0, vd.size > 0
    r, p, pd, po = r0, pos[0], pos[1], pos[2]
    for k in range(ok0, ok1):
        for j in range(oj0, oj1):
            for i in range(oi0, oi1):
                row = row0 + r - r0
                rho = 1.0 / inv_rho[k, j, i]
                if not (i0 <= i < i1 and j0 <= j < j1 and k0 <= k < k1):
                    if pattern:
                        cols[p] = row
                        indptr[r + 1] = p + 1
                    if values:
                        vd[pd] = rho
                    p += 1
                    pd += 1
                    r += 1
                    continue
                m0, mm = mu[k, j, i], mu[k - dz, j - dy, i - dx]
                # edge viscosities below / above along each axis a != d; the normal stress
                # takes the cells' own
                lo0 = lo1 = lo2 = 2.0 * mm
                hi0 = hi1 = hi2 = 2.0 * m0
                centre = -2.0 * (m0 + mm)
                for a in range(dim):
                    if a == d:
                        continue
                    ax, ay, az = st[a]
                    mu_lo = 0.25 * (m0 + mm + mu[k - az, j - ay, i - ax]
                                    + mu[k - az - dz, j - ay - dy, i - ax - dx])
                    mu_hi = 0.25 * (mu[k + az, j + ay, i + ax]
                                    + mu[k + az - dz, j + ay - dy, i + ax - dx] + m0 + mm)
                    centre -= mu_lo + mu_hi
                    if a == 0:
                        lo0, hi0 = mu_lo, mu_hi
                    elif a == 1:
                        lo1, hi1 = mu_lo, mu_hi
                    else:
                        lo2, hi2 = mu_lo, mu_hi
                n = 0
                for a in range(dim):
                    if a == d:  # this component: -z, -y, -x, centre, +x, +y, +z
                        if dim == 3:
                            n = _push(ce, cv, n, E[k - 1, j, i], lo2)
                        n = _push(ce, cv, n, E[k, j - 1, i], lo1)
                        n = _push(ce, cv, n, E[k, j, i - 1], lo0)
                        n = _push(ce, cv, n, E[k, j, i], centre)
                        n = _push(ce, cv, n, E[k, j, i + 1], hi0)
                        n = _push(ce, cv, n, E[k, j + 1, i], hi1)
                        if dim == 3:
                            n = _push(ce, cv, n, E[k + 1, j, i], hi2)
                        continue
                    A = comps[a]
                    ax, ay, az = st[a]
                    mu_lo = lo0 if a == 0 else (lo1 if a == 1 else lo2)
                    mu_hi = hi0 if a == 0 else (hi1 if a == 1 else hi2)
                    n = _push(ce, cv, n, A[k - dz, j - dy, i - dx], mu_lo)
                    if a < d:
                        n = _push(ce, cv, n, A[k + az - dz, j + ay - dy, i + ax - dx], -mu_hi)
                        n = _push(ce, cv, n, A[k, j, i], -mu_lo)
                    else:
                        n = _push(ce, cv, n, A[k, j, i], -mu_lo)
                        n = _push(ce, cv, n, A[k + az - dz, j + ay - dy, i + ax - dx], -mu_hi)
                    n = _push(ce, cv, n, A[k + az, j + ay, i + ax], mu_hi)
                # insertion sort by column, then merge equal columns
                for s in range(1, n):
                    e, v = ce[s], cv[s]
                    t = s - 1
                    while t >= 0 and ce[t] > e:
                        ce[t + 1], cv[t + 1] = ce[t], cv[t]
                        t -= 1
                    ce[t + 1], cv[t + 1] = e, v
                # merge equal columns; each entry's value to its block
                s = 0
                while s < n:
                    col = ce[s]
                    val = -c * cv[s] + (rho if col == row else 0.0)  # the order of before
                    s += 1
                    while s < n and ce[s] == col:
                        val -= c * cv[s]
                        s += 1
                    if upper and col < row:
                        continue
                    if pattern:
                        cols[p] = col
                    p += 1
                    if c0 <= col < c1:
                        if values:
                            vd[pd] = val
                        pd += 1
                    else:
                        if values:
                            vo[po] = val
                        po += 1
                r += 1
                if pattern:
                    indptr[r] = p
    pos[0], pos[1], pos[2] = p, pd, po


@inline
def _self(me, code, coef):
    """A neighbour's coefficient as it adds to the diagonal: +coef if it is this face, -coef
    if it is this face's negated mirror, else 0."""
    return coef if code == me else (-coef if code == -me else 0.0)
