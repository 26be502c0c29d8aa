"""SPH <-> level-set transfers on plain arrays (one rank's ghosted block of the leaf grid).

Air measure: a bubble of radius r holds `bubble_air(r, dim)` of air: its sphere's volume in 3D,
its disc's area in 2D (the measure a 2D level set's air has, per unit depth). The level set's
air is the smeared Heaviside's (`phase.heaviside_water`), as the pockets and the water volume
measure it.

SPH -> level set, `bubbles_to_phi` (seed eq. 14):
1. phi_temp(x) = sum_p V_p W(x - x_p, H_p) at the cell centres within each bubble's support
   (`kernels.conversion.splat`, W the SPH kernel of the bubbles, V_p = bubble_air);
2. a signed distance of the iso-surface phi_temp = c: (phi_temp - c) / |grad phi_temp|
   (central differences; the kernel's exact gradient was tried and kept less air in the
   pockets' measure for loose clusters: 6% short against 1.2%), clipped to
   +-(largest support + 2 h);
3. merged with the existing phi: air where either says air (max), only where phi_temp > 0;
4. c by bisection (on log c) so that the air the merge adds equals the bubbles' air, to `rtol`
   (1e-4 by default): the air added decreases monotonically as c grows. Bubbles packed
   denser than their own air (overlapping far more than SPH pressure lets them) cannot be
   matched: the air added as c -> 0 stays below the target and the returned `added` says so.
   With `redistance` (the conversion stage passes the level set's reinitialisation) each
   trial merge is redistanced before its air is measured, and that is what is written.
Optionally `forbid` (bool, the ghosted block's shape; read on the owned cells): cells the
cluster must not write into. If phi_temp > 0 reaches one of them on any rank, nothing is
written and c, added are nan (the stage forbids the open air and its smeared band: eq. 14
there blows the thin water between the cluster and the air away, docs/conversion.md).
All bubbles of the cluster are given on every rank (each splats them into its ghosted block,
only the box of cells around their supports: the cost follows the cluster, not the block);
the volumes are reduced over `comm`. `write_clusters` writes several clusters in one call:
those whose boxes share no cell are bisected together (one allreduce per iteration for all),
so a step's collectives do not grow with its number of clusters (`bubbles_to_phi` is one).

Level set -> SPH, `pocket_to_bubbles` (`pockets_to_bubbles`: several pockets from one list of
their cells, one allgather): a pocket of air A becomes N = ceil(A / a_max) bubbles
of equal radius (a_max: the air of a bubble of radius r_max; so N = 1 for a pocket below one
largest bubble), each holding A / N, at the centres of the pocket's N deepest cells (largest
phi, ties by global index: the same on any rank count); the pocket's cells become water
(phi = -HALF_WIDTH h, the smeared Heaviside's full water).
"""

import math

import numpy as np

from hybrid_mp.core.profiling import log_event
from hybrid_mp.interface.phase import HALF_WIDTH, heaviside_water
from hybrid_mp.interface.pockets import equivalent_diameter
from hybrid_mp.kernels import conversion as K


def bubble_air(radius, dim):
    """The air a bubble of that radius holds: 4/3 pi r^3 (3D), pi r^2 (2D)."""
    r = np.asarray(radius, dtype=float)
    return 4.0 / 3.0 * math.pi * (r * r * r) if dim == 3 else math.pi * (r * r)


def bubble_radius(air, dim):
    """The inverse of bubble_air."""
    a = np.asarray(air, dtype=float)
    return np.cbrt(3.0 * a / (4.0 * math.pi)) if dim == 3 else np.sqrt(a / math.pi)


def air_volume(phi, h, dim):
    """The smeared air volume (area in 2D) of the cells of `phi` (local)."""
    return float((1.0 - heaviside_water(phi, h)).sum()) * h**dim


def _sum(comm, value):
    return comm.allreduce(value) if comm is not None and comm.size > 1 else value


def bubbles_to_phi(phi, owned, origin, h, dim, positions, radii, support, comm=None,
                   rtol=1e-4, iterations=100, forbid=None):
    """(new phi block, iso-value c, air added) for the bubbles of one cluster (module
    docstring; `write_clusters` with one cluster, on a copy of phi); c and added are nan when
    the supports reach a `forbid` cell (then phi is returned unchanged).

    phi: the ghosted (z, y, x) block (not modified); owned: its owned slices; origin: the
    position of the block's cell (0, 0, 0) centre, (x, y, z); positions (n, 3), radii and
    support (n,): every bubble of the cluster(s), the same on every rank."""
    out = phi.copy()
    c, added, _, _ = write_clusters(out, owned, origin, h, dim, [(positions, radii, support)],
                                    comm, rtol, iterations, forbid)
    return out, float(c[0]), float(added[0])


def write_clusters(phi, owned, origin, h, dim, clusters, comm=None, rtol=1e-4, iterations=100,
                   forbid=None, keep=None, redistance=None, fixed=None):
    """PETSc log event `write_clusters`. Eq. 14 for several clusters at once, written into `phi` (the ghosted block) in place,
    each with its own iso-value, as if written one after the other in the given order.

    clusters: a list of (positions (n, 3), radii (n,), support (n,)), the same on every rank.
    A cluster is written unless its supports reach a `forbid` cell (c, added nan) or, with
    `keep`, eq. 14 cannot add its air within that fraction. Clusters whose boxes (supports
    plus the gradient's cells) share no cell are independent: they are bisected together,
    one allreduce per iteration for all of them (and one for their largest phi_temp and
    forbid test, one for the air they start from); a cluster whose box meets an earlier one's
    waits for a later round, so the result is that of the one-by-one order, bit for bit.
    Returns (c, added, written) arrays (one entry per cluster) and the flat indices (C order
    of the owned block) of the owned cells whose value changed, possibly repeated.

    redistance (optional, collective): redistance(block, region, box) turns the ghosted
    block's cells of `region` (bool, the block's shape, True only inside `box`: (z, y, x)
    slices of the block) into the signed distance the level set's reinitialisation makes of
    them, in place (ghosts too); it reads the block within the box and the reinitialisation's
    reach around it only. Given, each trial iso-value's
    merge is redistanced on its box widened by REDISTANCE_MARGIN cells before its air is
    measured, and the redistanced box is what is written: the next reinitialisation then
    finds a distance, not eq. 14's steep field, and leaves the air that was matched.
    fixed (optional, bool, the block's shape): cells the redistancing leaves as they are
    (boundary data: the stage's open air and its band, whose interface is not the cluster's)."""
    with log_event("write_clusters"):
        return _write_clusters(phi, owned, origin, h, dim, clusters, comm, rtol, iterations,
                               forbid, keep, redistance, fixed)


# cells around a cluster's box that its redistancing may change (the smeared band, 1.5 h, of
# a zero set near the box's edge, rounded up)
REDISTANCE_MARGIN = 2


def _write_clusters(phi, owned, origin, h, dim, clusters, comm, rtol, iterations, forbid, keep,
                    redistance=None, fixed=None):
    n = len(clusters)
    c_all, got_all = np.full(n, math.nan), np.full(n, math.nan)
    written = np.zeros(n, dtype=bool)
    changed = [np.empty(0, np.int64)]
    own_shape = tuple(s.stop - s.start for s in owned)
    margin = 0 if redistance is None else REDISTANCE_MARGIN
    for batch in _rounds(clusters, h, dim, margin):
        work = [_Splat(phi, owned, origin, h, dim, *clusters[j], margin=margin) for j in batch]
        trial = None if redistance is None else _Redistanced(phi, work, redistance, fixed)
        k = len(work)
        high = np.zeros(2 * k)  # hit (forbid) flags, then the largest phi_temp
        for i, w in enumerate(work):
            if forbid is not None and w.temp.size:
                high[i] = float((w.reach[w.inner] & forbid[w.box][w.inner]).any())
            high[k + i] = float(w.temp.max()) if w.temp.size else 0.0
        if comm is not None and comm.size > 1:
            comm.Allreduce(_mpi().IN_PLACE, high, op=_max())
        hit, top = high[:k] > 0, high[k:]
        target = np.array([w.target for w in work])
        live = ~hit & (target > 0) & (top > 0)
        base = _sum(comm, np.array([air_volume(w.sub[w.inner], h, dim) if live[i] else 0.0
                                    for i, w in enumerate(work)]))
        c = np.where(hit, math.nan, math.inf)
        got = np.where(hit, math.nan, 0.0)
        # added(lo) >= target >= added(hi): above the largest phi_temp only the smeared band
        # of the deepest cells is left
        lo, hi = top * 1e-12, 4.0 * top
        active = live.copy()
        for _ in range(iterations):
            if not active.any():
                break
            c[active] = np.sqrt(lo[active] * hi[active])
            if trial is None:
                local = np.array([w.air(c[i]) if active[i] else 0.0 for i, w in enumerate(work)])
            else:
                local = trial.air(c, active)
            g = _sum(comm, local) - base
            got[active] = g[active]
            done = active & (np.abs(g - target) <= rtol * target)
            more = active & ~done
            lo = np.where(more & (g > target), c, lo)
            hi = np.where(more & ~(g > target), c, hi)
            active = more
            if trial is not None:  # a jump of the redistanced air (below): settle() goes on
                active &= hi > lo * (1.0 + 1e-9)
        if trial is not None:
            got = trial.settle(c, got, target, base, live, comm, rtol, iterations)
        ok = ~hit if keep is None else ~hit & (np.abs(got - target) <= keep * target)
        if trial is None:
            for i, w in enumerate(work):
                if ok[i] and live[i]:
                    changed.append(w.write(phi, c[i], own_shape))
        else:
            changed.append(trial.write(ok & live, own_shape))
        c_all[batch], got_all[batch], written[batch] = c, got, ok
    return c_all, got_all, written, np.concatenate(changed)


def eq14_pieces(positions, radii, support, origin, h, dim, rtol=1e-4):
    """The equivalent diameters (of the sphere, in 2D the disc) of the pockets eq. 14 makes
    of one cluster on its own in water: `write_clusters` on a box of the leaf lattice (cell
    centres at origin + (i + 1/2) h) around the supports that holds only water, then the
    air cells joined across faces and grown two layers into the smeared band, as
    `pockets.find_pockets` labels them (`kernels.conversion.air_pieces`), each piece's
    smeared air. Local: every rank holds every bubble of a cluster, so every rank gets the
    same answer with no collective. Empty when eq. 14 adds no air.

    A loose cluster's iso-surface splits: in the 40,000-bubble plume a cluster of 3.18 leaf
    cells came out as pockets of 1.97, 1.72, 2.30 and 1.95 cells, and the three below
    conversion.to_bubbles went back to bubbles the next step (the stage asks this first)."""
    pos = np.ascontiguousarray(positions, dtype=float).reshape(-1, 3)
    support = np.asarray(support, dtype=float)
    if not len(pos):
        return np.empty(0)
    cap = float(support.max()) + 2.0 * h  # eq. 14's clip: no air below it
    lo = np.zeros(3, np.int64)
    shape = [1, 1, 1]  # (x, y, z) cells
    for d in range(dim):  # the supports plus the gradient's cell and the band's two layers
        lo[d] = int(np.floor(((pos[:, d] - support).min() - origin[d]) / h)) - 4
        shape[d] = int(np.ceil(((pos[:, d] + support).max() - origin[d]) / h)) + 4 - lo[d]
    water = np.full(shape[::-1], -cap)
    org = [origin[d] + (lo[d] + 0.5) * h if d < dim else 0.0 for d in range(3)]
    if dim == 2:
        pos = pos.copy()
        pos[:, 2] = 0.0
    owned = tuple(slice(0, n) for n in water.shape)
    _, added, _, _ = _write_clusters(water, owned, org, h, dim, [(pos, radii, support)], None,
                                     rtol, 100, None, None)  # (not the stage's write event)
    if not added[0] > 0:
        return np.empty(0)
    label = np.empty(water.size, np.int64)
    K.air_pieces(water, HALF_WIDTH * h, np.empty(water.size, np.int64), label)
    inside = label >= 0
    _, piece = np.unique(label[inside], return_inverse=True)
    air = np.bincount(piece, 1.0 - heaviside_water(water.reshape(-1)[inside], h)) * h**dim
    return equivalent_diameter(air, dim)


class _Splat:
    """One cluster's eq. 14 on this rank: phi_temp on the box of cells around its supports
    (one cell of margin for the gradient), the distance to an iso-value and the merge."""

    def __init__(self, phi, owned, origin, h, dim, positions, radii, support, margin=0):
        pos = np.ascontiguousarray(positions, dtype=float).reshape(-1, 3)
        radii = np.asarray(radii, dtype=float)
        support = np.ascontiguousarray(support, dtype=float)
        air = np.ascontiguousarray(bubble_air(radii, dim))
        self.target = float(air.sum())
        self.h, self.dim = h, dim
        self.box, self.inner = _box(phi.shape, owned, origin, h, dim, pos, support, margin)
        self.sub = phi[self.box].copy()
        self.temp = temp = np.zeros(self.sub.shape)
        if temp.size:
            org = np.asarray(origin, dtype=float) + np.array([b.start for b in self.box[::-1]]) * h
            K.splat(pos, air, support, len(pos), org, float(h), temp)
        axes = tuple(a for a in range(3 - dim, 3) if temp.shape[a] > 1)
        grads = np.gradient(temp, h, axis=axes) if temp.size and axes else []
        grads = [grads] if isinstance(grads, np.ndarray) else grads
        self.norm = np.sqrt(sum(g * g for g in grads)) if len(grads) else np.zeros(temp.shape)
        self.reach = temp > 0
        self.cap = float(support.max()) + 2.0 * h if len(support) else 2.0 * h
        self.owned_start = [o.start for o in owned]

    def merged(self, c):
        dist = np.clip((self.temp - c) / np.maximum(self.norm, 1e-300), -self.cap, self.cap)
        return np.where(self.reach, np.maximum(self.sub, dist), self.sub)

    def air(self, c):
        """This rank's smeared air in the box's owned cells with the iso-value c."""
        return air_volume(self.merged(c)[self.inner], self.h, self.dim)

    def write(self, phi, c, own_shape, new=None):
        """phi[box] = the merge at c (or `new`); the flat owned indices of the owned cells it
        changed."""
        new = self.merged(c) if new is None else new
        phi[self.box] = new
        moved = np.argwhere(new[self.inner] != self.sub[self.inner])
        if not len(moved):
            return np.empty(0, np.int64)
        first = [b.start + i.start - o for b, i, o in zip(self.box, self.inner, self.owned_start)]
        return np.ravel_multi_index(tuple((moved + first).T), own_shape)


class _Redistanced:
    """A round's clusters with their merges redistanced (write_clusters' `redistance`): one
    scratch copy of the block, one collective redistance per trial for all the round's
    clusters (their boxes share no cell)."""

    def __init__(self, phi, work, redistance, fixed=None):
        self.phi, self.work, self.redistance = phi, work, redistance
        self.scratch = None  # made by the first trial (a round of refused clusters has none)
        self.region = np.zeros(phi.shape, dtype=bool)
        for w in work:
            self.region[w.box] = True
        self.box = _union(w.box for w in work)  # every trial's work stays in it
        if fixed is not None:
            self.region[self.box] &= ~fixed[self.box]

    def _fill(self, c, which):
        if self.scratch is None:
            self.scratch = self.phi.copy()
        s, b = self.scratch, self.box
        here = self.region[b]
        s[b][here] = self.phi[b][here]  # (outside the region s is phi)
        for i, w in enumerate(self.work):
            if which[i]:
                s[w.box] = w.merged(c[i])
        self.redistance(s, self.region, b)  # collective: every rank, every trial
        return s

    def air(self, c, which):
        s = self._fill(c, which)
        return np.array([air_volume(s[w.box][w.inner], w.h, w.dim) if which[i] else 0.0
                         for i, w in enumerate(self.work)])

    def settle(self, c, got, target, base, live, comm, rtol, iterations):
        """Collective: the round's redistanced merges at their iso-values c, kept for write();
        where that air is off the target by more than rtol, a constant shift of the
        redistanced values over the kernels' reach, bisected in [-2 h, 2 h] (the air is
        continuous in it). The redistanced air jumps where a cell changes sign: the cells
        next to it become interface cells, which the reinitialisation holds or rescales
        instead of sweeping (a 12-cell pocket's 6 bubbles missed 1% that way). Returns the
        air added (reduced)."""
        self.fields = [None] * len(self.work)
        if not live.any():  # (the same on every rank) refused clusters: nothing to redistance
            return got
        s = self._fill(c, live)
        fields = [s[w.box].copy() if live[i] else None for i, w in enumerate(self.work)]
        off = live & ~(np.abs(got - target) <= rtol * target)
        h = self.work[0].h if self.work else 0.0
        lo, hi = np.full(len(c), -2.0 * h), np.full(len(c), 2.0 * h)
        shift = np.zeros(len(c))
        for _ in range(iterations):  # off is the same on every rank (got is reduced)
            if not off.any():
                break
            shift = np.where(off, 0.5 * (lo + hi), shift)
            local = np.array([air_volume((fields[i] + shift[i] * w.reach)[w.inner], w.h, w.dim)
                              if off[i] else 0.0 for i, w in enumerate(self.work)])
            g = _sum(comm, local) - base
            got = np.where(off, g, got)
            more = off & ~(np.abs(g - target) <= rtol * target)
            lo = np.where(more & (g < target), shift, lo)
            hi = np.where(more & ~(g < target), shift, hi)
            off = more
        self.fields = [f if f is None else f + shift[i] * w.reach
                       for i, (f, w) in enumerate(zip(fields, self.work))]
        return got

    def write(self, which, own_shape):
        out = [np.empty(0, np.int64)]
        for i, w in enumerate(self.work):
            if which[i]:
                out.append(w.write(self.phi, None, own_shape, self.fields[i]))
        return np.concatenate(out)


def _rounds(clusters, h, dim, margin=0):
    """The clusters (indices) in rounds of clusters whose boxes share no cell, each cluster
    in the round after the last one holding an earlier cluster it overlaps (the same on every
    rank: from the physical extents of the supports, widened by the boxes' cell margins)."""
    n = len(clusters)
    if not n:
        return []
    lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    for j, (pos, _, support) in enumerate(clusters):
        pos = np.asarray(pos, dtype=float).reshape(-1, 3)
        s = np.asarray(support, dtype=float)
        if len(pos):
            lo[j] = (pos - s[:, None]).min(axis=0) - (3.0 + margin) * h
            hi[j] = (pos + s[:, None]).max(axis=0) + (3.0 + margin) * h
    lo[:, dim:], hi[:, dim:] = 0.0, 0.0
    level = np.zeros(n, np.int64)
    for j in range(1, n):
        meet = np.all((lo[:j] <= hi[j]) & (hi[:j] >= lo[j]), axis=1)
        level[j] = level[:j][meet].max() + 1 if meet.any() else 0
    return [np.flatnonzero(level == r) for r in range(int(level.max()) + 1)]


def _union(boxes):
    """The smallest (z, y, x) slices holding every non-empty box (empty slices if none)."""
    lo, hi = [None] * 3, [None] * 3
    for box in boxes:
        if any(s.stop <= s.start for s in box):
            continue
        for a, s in enumerate(box):
            lo[a] = s.start if lo[a] is None else min(lo[a], s.start)
            hi[a] = s.stop if hi[a] is None else max(hi[a], s.stop)
    if lo[0] is None:
        return (slice(0, 0),) * 3
    return tuple(slice(a, b) for a, b in zip(lo, hi))


def _box(shape, owned, origin, h, dim, pos, support, margin=0):
    """The (z, y, x) slices of the block's cells within the bubbles' supports plus one cell
    (plus `margin` more), and the owned part of that box relative to it (empty slices when
    no bubble is near)."""
    box, inner = [], []
    for a in range(3):
        d = 2 - a  # physical axis of numpy axis a
        n = shape[a]
        if d >= dim or not len(pos):
            lo, hi = (0, n) if len(pos) else (0, 0)
        else:
            lo = int(np.floor(((pos[:, d] - support).min() - origin[d]) / h)) - 1 - margin
            hi = int(np.ceil(((pos[:, d] + support).max() - origin[d]) / h)) + 2 + margin
            lo, hi = min(max(lo, 0), n), min(max(hi, 0), n)
            hi = max(hi, lo)
        box.append(slice(lo, hi))
        o = owned[a]
        ilo, ihi = max(o.start, lo), min(o.stop, hi)
        inner.append(slice(ilo - lo, max(ihi, ilo) - lo))
    return tuple(box), tuple(inner)


def _mpi():
    from mpi4py import MPI

    return MPI


def _max():
    return _mpi().MAX


def pocket_to_bubbles(phi, labels, label, centres, index, h, dim, air, r_max, comm=None):
    """(positions (N, 3), radii (N,), new owned phi) for pocket `label` holding `air`
    (`pockets_to_bubbles` for one pocket).

    phi: the owned (z, y, x) block; labels: the pockets' labels of those cells
    (`pockets.Pockets.labels`); centres: (x, y, z) arrays of the owned cell centres
    (broadcastable); index: the owned cells' global indices; r_max: the largest bubble radius.
    Collective over comm (the deepest cells are agreed over the ranks)."""
    cells = np.flatnonzero((labels == label).reshape(-1))
    gid = np.broadcast_to(index, phi.shape).reshape(-1)[cells]
    xyz = np.stack([np.broadcast_to(c, phi.shape).reshape(-1)[cells] for c in centres], axis=1)
    positions, _, _ = pockets_to_bubbles(phi.reshape(-1)[cells], np.zeros(len(cells), np.int64),
                                         gid, xyz, [air], h, dim, r_max, comm)
    radii = np.full(len(positions), float(bubble_radius(air / len(positions), dim)))
    water = np.where(labels == label, -HALF_WIDTH * h, phi)
    return positions, radii, water


def pockets_to_bubbles(phi, owner, gid, xyz, air, h, dim, r_max, comm=None):
    """Level set -> SPH for several pockets at once, from the list of their cells on this
    rank: phi, owner (the pocket, 0 .. k-1), gid (global index) and xyz (m, 3) (centre) of
    each cell; air (k,): each pocket's air, which sets its number of bubbles
    N_j = ceil(air_j / a_max), placed at the centres of its N_j deepest cells (largest phi,
    ties by global index: the same on any rank count); one allgather for all pockets.
    Returns (positions (N, 3), the pocket of each bubble (N,), the air the cells give up
    when they become water (-HALF_WIDTH h, which holds none), per pocket (k,), reduced over
    comm: their smeared measure). The caller writes the water. PETSc log event
    `pockets_to_bubbles`."""
    with log_event("pockets_to_bubbles"):
        return _pockets_to_bubbles(phi, owner, gid, xyz, air, h, dim, r_max, comm)


def _pockets_to_bubbles(phi, owner, gid, xyz, air, h, dim, r_max, comm):
    air = np.asarray(air, dtype=float)
    k = len(air)
    count = np.maximum(1, np.ceil(air / float(bubble_air(r_max, dim)))).astype(np.int64)
    lost = np.bincount(owner, 1.0 - heaviside_water(phi, h), k) * h**dim
    local = _deepest(owner, -phi, gid.astype(float), xyz, count)
    every = np.concatenate(comm.allgather(local)) if comm is not None and comm.size > 1 else local
    best = _deepest(every[:, 0].astype(np.int64), every[:, 1], every[:, 2], every[:, 3:], count)
    positions = np.ascontiguousarray(best[:, 3:6])
    if dim == 2:
        positions[:, 2] = 0.0
    return positions, best[:, 0].astype(np.int64), _sum(comm, lost)


def _deepest(owner, depth, gid, xyz, count):
    """Rows (owner, depth, gid, x, y, z) of each owner's count[owner] first cells ordered by
    (depth, gid), sorted by owner then that order."""
    order = np.lexsort((gid, depth, owner))
    sorted_owner = owner[order]
    rank = np.arange(len(order)) - np.searchsorted(sorted_owner, sorted_owner)  # within its owner
    take = order[rank < count[sorted_owner]]
    return np.column_stack([owner[take].astype(float), depth[take], gid[take],
                            xyz[take]]).reshape(-1, 6)
