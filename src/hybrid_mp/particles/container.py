"""The distributed particle container: particle-level-set markers now, SPH bubbles later.

Storage is structure-of-arrays per rank: positions (n, 3) float64 (z = 0 in 2D), ids (n,) int64
and one array per attribute, (n,) or (n, k). Every public array is a view of the first `count`
rows of a larger buffer: it is valid until the next call that changes the count (add, remove,
migrate, load), which may reallocate.

Invariants:
- Ids are unique across ranks and never reused; they come from a global counter that every
  rank holds the same value of (`next_id`). Each rank's particles are always sorted by id, so
  the order on a rank is a function of the set it holds, not of the history or rank count.
- After `migrate()` every particle lives on the rank whose DMDA cell block holds it.

Collective calls (every rank must make them, with or without particles): the constructor, add,
migrate, ghosts, halo, Halo.refresh,
global_count, load, from_particle_set, advect. `remove`, `particle_set` and
the views are local. Argument errors found on one rank are agreed on first and raised on every
rank together, so a bad call never leaves the other ranks hung.

Ids and rank count: `add` numbers the particles of one call in rank order after the ranks that
precede it (an exscan), so the ids equal those of a 1-rank run when the caller adds the same
particles in the same global order (e.g. rank 0 adds all, or each rank adds a contiguous part of
a global list). For particles created where they are (markers seeded per cell), pass
`keys` (a global, rank-independent key per particle, 0 <= key < key_space, e.g. cell index *
markers per cell + marker number): then id = next_id + key, independent of the rank count.

Restarts: a checkpoint holds the particle set ("id" and every attribute) but not the counter;
store `next_id` in the checkpoint's meta and pass it to `load`, or ids after the restart would
restart from the highest surviving id + 1 (still unique, but not those of an uninterrupted run).

Exchange: migrate and ghosts send contiguous numpy record buffers (a packed structured dtype
holding position, id and every attribute) with MPI Alltoall (counts) and Alltoallv (data);
nothing is pickled. Every rank sends only to the ranks it has particles for.
"""

import itertools

import numpy as np

from hybrid_mp.errors import RankError, SolverError
from hybrid_mp.io.frames import ParticleSet, agreed_schema

RESERVED = frozenset({"id", "ids", "positions", "keys", "key_space", "next_id"})
OUT_OF_DOMAIN = ("clamp", "remove")


def _mpi():
    from mpi4py import MPI

    return MPI


def _raise_collective(comm, error, cls=ValueError):
    """Raise `cls` on every rank if any rank passes an error message (the first one wins)."""
    flag = comm.allreduce(1 if error else 0)
    if flag:
        errors = [e for e in comm.allgather(error) if e]
        raise cls(errors[0])


class Ghosts:
    """Read-only copies of other ranks' particles (and periodic images) near this rank's block.

    positions (n, 3) (periodic images shifted into this rank's frame), ids (n,), attributes by
    name (`g["radius"]`), `count`. Sorted by (id, x, y, z); one id may appear more than once
    (several periodic images, e.g. with one rank along a periodic axis).
    """

    def __init__(self, positions, ids, attributes):
        self.positions = positions
        self.ids = ids
        self.attributes = attributes
        for a in (positions, ids, *attributes.values()):
            a.flags.writeable = False

    @property
    def count(self):
        return len(self.ids)

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, name):
        return self.attributes[name]

    def __repr__(self):
        return f"Ghosts({self.count} particles, attributes {list(self.attributes)})"


class Halo:
    """One ghost search's result and its send plan (`Particles.halo`).

    `ghosts`: the ghost copies found (see `Ghosts`). `refresh(values)` sends new values of the
    same particles to the same ranks (with the same periodic images) and returns them in the
    order of `ghosts`: one Alltoallv, no search and no count exchange, so a step can refresh
    densities, then forces, from one search. Valid while the container's particles are the
    ones searched: after add, remove, a migrate that moved particles, or load, refresh raises
    (on every rank together); positions changed in place are not detected (the plan then no
    longer matches the new neighbourhoods: search again).
    """

    def __init__(self, particles, idx, sendcounts, recvcounts, order, ghosts):
        self._particles = particles
        self._version = particles._version
        self._idx, self._sendcounts, self._recvcounts = idx, sendcounts, recvcounts
        self._order = order
        self.ghosts = ghosts
        self._records = {}

    def refresh(self, values):
        """Collective: {name: array (count,) or (count, k) of this rank's particles} ->
        {name: array (ghosts.count,) or (ghosts.count, k)} of the ghosts' values. Names are
        free (attributes or not); every rank passes the same names, dtypes and widths."""
        p = self._particles
        names = list(values)
        arrays = [np.asarray(values[a]) for a in names]
        error = None
        if p._version != self._version:
            error = f"{p.name}.halo: the particles changed since the search; search again"
        for a, v in zip(names, arrays):
            if error is None and (v.ndim not in (1, 2) or len(v) != p.count):
                error = (f"{p.name}.halo.refresh: {a!r} has shape {v.shape} for {p.count} "
                         "particles; expected (count,) or (count, k)")
        key = tuple((a, v.dtype.str, v.shape[1:]) for a, v in zip(names, arrays))
        record = self._records.get(key)
        if record is None:
            record = self._records[key] = np.dtype([(a, dt, shape) for a, dt, shape in key])
        # one small collective agrees on errors and on the record size (a rank with a
        # different layout would garble the exchange)
        check = np.array([1 if error else 0, record.itemsize, -record.itemsize], dtype=np.int64)
        p.comm.Allreduce(check.copy(), check, op=_mpi().MAX)
        if check[0]:
            _raise_collective(p.comm, error)
        if check[1] != -check[2]:
            raise ValueError(f"{p.name}.halo.refresh: ranks pass different value layouts")
        buf = np.empty(len(self._idx), dtype=record)
        for a, v in zip(names, arrays):
            buf[a] = v[self._idx]
        recv = p._exchange(buf, self._sendcounts, self._recvcounts)[self._order]
        out = {}
        for a in names:
            out[a] = np.ascontiguousarray(recv[a])
            out[a].flags.writeable = False
        return out


class Particles:
    """This rank's share of one distributed particle set; see the module docstring.

    `attributes` maps a name to its number of components (1: stored (n,), k > 1: (n, k));
    `dtypes` overrides the default float64 per attribute. `out_of_domain` decides what migrate
    does with particles beyond a non-periodic wall: "clamp" puts them just inside the wall,
    "remove" drops them; both are counted in `stats`.
    """

    def __init__(self, grid, attributes=None, dtypes=None, name="particles", out_of_domain="clamp",
                 capacity=0):
        if out_of_domain not in OUT_OF_DOMAIN:
            raise ValueError(f"out_of_domain = {out_of_domain!r}; allowed: {', '.join(OUT_OF_DOMAIN)}")
        attributes = dict(attributes or {})
        dtypes = dict(dtypes or {})
        for a in dtypes:
            if a not in attributes:
                raise ValueError(f"dtype given for {a!r}, which is not an attribute")
        self.grid, self.comm, self.name = grid, grid.comm, name
        self.out_of_domain = out_of_domain
        self._widths, self._dtypes = {}, {}
        for a, w in attributes.items():
            if not isinstance(a, str) or not a.isidentifier() or a in RESERVED:
                raise ValueError(f"attribute name {a!r}: use an identifier other than {sorted(RESERVED)}")
            if int(w) != w or int(w) < 1:
                raise ValueError(f"attribute {a!r} has {w} components; use a positive integer")
            self._widths[a] = int(w)
            self._dtypes[a] = np.dtype(dtypes.get(a, np.float64))
        self._n = 0
        self._cap = 0
        self._cols = {}
        self._allocate(int(capacity))
        self._next_id = 0
        self._version = 0  # bumped whenever the set of particles changes (a Halo checks it)
        self.stats = {"sent": 0, "received": 0, "crossed": 0, "clamped": 0, "removed": 0, "nonfinite": 0}
        self._geometry()
        fields = [("positions", np.float64, (3,)), ("id", np.int64)]
        for a in self._widths:
            fields.append((a, self._dtypes[a]) if self._widths[a] == 1 else
                          (a, self._dtypes[a], (self._widths[a],)))
        self._record = np.dtype(fields)  # packed: the wire format of one particle

    # -- geometry ----------------------------------------------------------------------------
    def _geometry(self):
        g = self.grid
        dim = g.dim
        self._origin = np.zeros(3)
        self._origin[:dim] = g.origin[:dim]
        self._length = np.zeros(3)
        self._length[:dim] = np.asarray(g.n[:dim]) * g.h
        self._periodic = np.zeros(3, dtype=np.bool_)
        self._periodic[:dim] = g.periodic[:dim]
        # cell index -> process coordinate along each axis, from the ownership ranges
        procs = [len(g.ranges[d]) if d < dim else 1 for d in range(3)]
        self._tabs = []
        starts = []
        for d in range(3):
            if d < dim:
                counts = np.asarray(g.ranges[d], dtype=np.int64)
                self._tabs.append(np.repeat(np.arange(len(counts), dtype=np.int64), counts))
                starts.append(np.concatenate([[0], np.cumsum(counts)]))
            else:
                self._tabs.append(np.zeros(1, dtype=np.int64))
                starts.append(np.array([0, 1]))
        # process coordinates -> rank, from every rank's own block (no assumption on PETSc's order)
        own = np.array(g.cells.own_start, dtype=np.int64)
        every = np.empty((self.comm.size, 3), dtype=np.int64)
        self.comm.Allgather(own, every)
        self._rank_of = np.full(procs[::-1], -1, dtype=np.int64)  # [pz, py, px]
        self._block_lo = np.zeros((self.comm.size, 3))
        self._block_hi = np.zeros((self.comm.size, 3))
        for r in range(self.comm.size):
            pc = [int(np.searchsorted(starts[d], every[r, d], side="right") - 1) for d in range(3)]
            self._rank_of[pc[2], pc[1], pc[0]] = r
            for d in range(dim):
                self._block_lo[r, d] = g.origin[d] + starts[d][pc[d]] * g.h
                self._block_hi[r, d] = g.origin[d] + starts[d][pc[d] + 1] * g.h
        if (self._rank_of < 0).any():
            raise RuntimeError("particles: the DMDA blocks do not tile the process grid")
        # This rank's block shrunk by a margin far above rounding: a position strictly inside
        # it is home for `kernels.particles.classify` (no wrap, clamp or send), so `advect`
        # can tell migrate that nothing left without the exact per-particle owner lookup.
        me = self.comm.rank
        self._safe_lo, self._safe_hi = np.full(3, -np.inf), np.full(3, np.inf)
        for d in range(dim):
            lo, hi = self._block_lo[me, d], self._block_hi[me, d]
            tol = max(1e-6 * g.h, 1e6 * np.spacing(max(abs(lo), abs(hi))))
            self._safe_lo[d], self._safe_hi[d] = lo + tol, hi - tol

    # -- storage -----------------------------------------------------------------------------
    def _columns(self):
        """(name, width, dtype) of every stored column, positions and id first."""
        return [("positions", 3, np.dtype(np.float64)), ("id", 1, np.dtype(np.int64))] + [
            (a, self._widths[a], self._dtypes[a]) for a in self._widths
        ]

    def _allocate(self, capacity):
        """Make room for `capacity` particles, keeping the first `count`."""
        if capacity <= self._cap and self._cols:
            return
        cap = max(capacity, 16)
        new = {}
        for name, w, dt in self._columns():
            a = np.empty((cap, w), dtype=dt)
            if name in self._cols:
                a[: self._n] = self._cols[name][: self._n]
            new[name] = a
        self._cols, self._cap = new, cap
        self._spare = None  # migrate's second buffers, reallocated at this capacity when needed

    def _reserve(self, count):
        if count > self._cap:
            self._allocate(max(count, self._cap + self._cap // 2))

    def _view(self, name):
        col = self._cols[name][: self._n]
        return col[:, 0] if col.shape[1] == 1 and name != "positions" else col

    @property
    def positions(self):
        """(n, 3) float64 view of this rank's positions (writable)."""
        return self._cols["positions"][: self._n]

    @property
    def ids(self):
        """(n,) int64 global ids (a read-only view)."""
        v = self._cols["id"][: self._n, 0]
        v.flags.writeable = False
        return v

    def __getitem__(self, name):
        if name not in self._widths:
            raise KeyError(f"{self.name} has no attribute {name!r} (it has {list(self._widths)})")
        return self._view(name)

    @property
    def attribute_names(self):
        return list(self._widths)

    @property
    def count(self):
        return self._n

    def __len__(self):
        return self._n

    @property
    def next_id(self):
        """The id the next added particle would get if it had key 0 (the same on every rank)."""
        return self._next_id

    def global_count(self):
        """Collective: the number of particles on all ranks."""
        return int(self.comm.allreduce(self._n))

    def __repr__(self):
        return (f"Particles({self.name!r}: {self._n} on rank {self.comm.rank}, attributes "
                f"{self._widths}, out_of_domain={self.out_of_domain!r})")

    # -- adding and removing -----------------------------------------------------------------
    def _check_rows(self, positions, attrs, m=None):
        """Positions as (m, 3) float64 (z = 0 in 2D) and attributes as (m, w) arrays, or an error."""
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim == 1 and pos.size == 0:
            pos = pos.reshape(0, 3)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3) or (pos.shape[1] == 2 and self.grid.dim == 3):
            return None, None, f"{self.name}: positions have shape {pos.shape}; expected (n, 3)"
        m = len(pos)
        full = np.zeros((m, 3))
        full[:, : min(pos.shape[1], self.grid.dim)] = pos[:, : self.grid.dim]
        out = {}
        for a, values in attrs.items():
            if a not in self._widths:
                return None, None, f"{self.name}: unknown attribute {a!r} (it has {list(self._widths)})"
            v = np.asarray(values)
            w = self._widths[a]
            if v.ndim == 0:
                v = np.broadcast_to(v, (m,) if w == 1 else (m, w))
            if v.shape not in (((m,), (m, 1)) if w == 1 else ((m, w),)):
                want = (m,) if w == 1 else (m, w)
                return None, None, f"{self.name}: attribute {a!r} has shape {v.shape}; expected {want}"
            out[a] = v.reshape(m, w)
        return full, out, None

    def add(self, positions, keys=None, key_space=None, **attrs):
        """Collective: append particles on this rank; returns their ids (in the order given).

        Attributes not given are zero. Without `keys` the ids of one call are numbered in rank
        order (exscan of the counts) from `next_id`, which then grows by the global count. With
        `keys` (int, unique on all ranks, 0 <= key < key_space, key_space the same everywhere)
        id = next_id + key and next_id grows by key_space.
        """
        pos, values, error = self._check_rows(positions, attrs)
        m = 0 if pos is None else len(pos)
        if error is None and (keys is None) != (key_space is None):
            error = f"{self.name}.add: give both keys and key_space, or neither"
        if error is None and keys is not None:
            keys = np.asarray(keys, dtype=np.int64).reshape(-1)
            key_space = int(key_space)
            if len(keys) != m:
                error = f"{self.name}.add: {len(keys)} keys for {m} particles"
            elif m and (keys.min() < 0 or keys.max() >= key_space):
                error = f"{self.name}.add: keys must lie in [0, key_space = {key_space})"
            elif m and len(np.unique(keys)) != m:
                error = f"{self.name}.add: keys are not unique"
        info = self.comm.allgather((m, error, key_space if keys is not None else None))
        errors = [e for _, e, _ in info if e]
        if errors:
            raise ValueError(errors[0])
        spaces = {s for _, _, s in info}
        if len(spaces) != 1:
            raise ValueError(f"{self.name}.add: ranks disagree on keys/key_space: {sorted(map(str, spaces))}")
        if keys is None:
            offset = sum(c for c, _, _ in info[: self.comm.rank])
            ids = self._next_id + offset + np.arange(m, dtype=np.int64)
            self._next_id += sum(c for c, _, _ in info)
        else:
            ids = self._next_id + keys
            self._next_id += key_space
        if m:
            order = np.argsort(ids, kind="stable") if keys is not None else slice(None)
            n = self._n
            self._reserve(n + m)
            self._cols["positions"][n : n + m] = pos[order]
            self._cols["id"][n : n + m, 0] = ids[order]
            for a in self._widths:
                col = self._cols[a]
                col[n : n + m] = values[a][order] if a in values else 0
            self._n = n + m
            self._version += 1
        return ids

    def remove(self, mask):
        """Local: drop the particles where `mask` (bool, length count) is True; returns how many."""
        mask = np.asarray(mask, dtype=np.bool_).reshape(-1)
        if len(mask) != self._n:
            raise ValueError(f"{self.name}.remove: mask has {len(mask)} entries for {self._n} particles")
        if not mask.any():
            return 0
        self._compact(~mask)
        return int(mask.sum())

    def _compact(self, keep):
        from hybrid_mp.kernels.particles import compact_rows

        keep = np.ascontiguousarray(keep, dtype=np.bool_)
        m = self._n
        for col in self._cols.values():
            m = compact_rows(col, self._n, keep)
        self._n = int(m)
        self._version += 1

    # -- migration ---------------------------------------------------------------------------
    def migrate(self, first=0):
        """Collective: send every particle to the rank that owns its cell; returns self.stats.

        Periodic axes wrap first; beyond a wall a particle is clamped or removed (counted in
        stats "clamped"/"removed", global); NaN/inf positions are always removed (counted in
        "removed" and "nonfinite"). stats "sent"/"received" are this rank's, "crossed" global.
        When no particle left this rank's block (one exact pass, `kernels.particles.all_home`)
        no per-particle work follows; every rank still reaches the same collectives.
        first: the caller knows the particles before it are home (migrated, not moved since;
        e.g. the rest of a set new particles were just added to): only the others are
        checked, so the cost follows what was added.
        """
        return self._migrate(home=False, first=first)

    def _migrate(self, home, first=0):
        """migrate(); home=True: the caller knows every particle is inside this rank's block
        (advect's safe-box count), so the all_home pass is skipped."""
        from hybrid_mp.kernels.particles import (
            CLAMPED,
            NONFINITE,
            REMOVED,
            all_home,
            classify,
        )

        MPI = _mpi()
        comm, n, me = self.comm, self._n, self.comm.rank
        pos = self._cols["positions"]
        geometry = (self.grid.dim, self._origin, self._length, self.grid.h, self._periodic)
        tables = (self._tabs[0], self._tabs[1], self._tabs[2], self._rank_of)
        first = min(max(int(first), 0), n)
        if home or all_home(pos[first:], n - first, *geometry, *tables, me):
            # Nothing left this block (the usual step): no per-particle arrays; the
            # collectives below are still reached (other ranks may send to us).
            counts = np.zeros(4, dtype=np.int64)
            keep = None
            send = np.empty(0, dtype=np.int64)
            sendcounts = np.zeros(comm.size, dtype=np.int64)
        else:
            dest = np.empty(n, dtype=np.int64)
            flags = np.empty(n, dtype=np.int8)
            classify(pos, n, *geometry, self.out_of_domain == "clamp", *tables, dest, flags)
            counts = np.bincount(flags, minlength=4)
            keep = dest == me
            send = np.flatnonzero(~keep & (dest >= 0))
            if len(send):
                send = send[np.argsort(dest[send], kind="stable")]
            sendcounts = np.bincount(dest[send], minlength=comm.size).astype(np.int64)
        sendbuf = self._pack(send)
        recvbuf = self._exchange(sendbuf, sendcounts)
        if len(send) or len(recvbuf) or counts[REMOVED] or counts[NONFINITE]:
            self._rebuild(np.ones(n, dtype=np.bool_) if keep is None else keep, recvbuf)
        local = np.array([counts[CLAMPED], counts[REMOVED] + counts[NONFINITE], counts[NONFINITE],
                          len(send)], dtype=np.int64)
        total = np.empty_like(local)
        comm.Allreduce(local, total, op=MPI.SUM)
        self.stats = {
            "sent": int(len(send)), "received": int(len(recvbuf)), "crossed": int(total[3]),
            "clamped": int(total[0]), "removed": int(total[1]), "nonfinite": int(total[2]),
        }
        return self.stats

    def _pack(self, idx, shift=None):
        """A record buffer of the particles `idx` (positions + shift[q] if given)."""
        buf = np.empty(len(idx), dtype=self._record)
        if len(idx):
            for name, w, _ in self._columns():
                col = self._cols[name]
                buf[name] = col[idx] if w > 1 or name == "positions" else col[idx, 0]
            if shift is not None:
                buf["positions"] += shift
        return buf

    def _exchange(self, sendbuf, sendcounts, recvcounts=None):
        """Alltoall of counts (unless the caller knows `recvcounts`), Alltoallv of records (of
        sendbuf's dtype); returns the received records (rank order)."""
        MPI = _mpi()
        comm = self.comm
        if recvcounts is None:
            recvcounts = np.empty(comm.size, dtype=np.int64)
            comm.Alltoall(sendcounts, recvcounts)
        recvbuf = np.empty(int(recvcounts.sum()), dtype=sendbuf.dtype)
        if comm.size == 1:
            recvbuf[...] = sendbuf
            return recvbuf
        rtype = MPI.BYTE.Create_contiguous(sendbuf.dtype.itemsize).Commit()
        try:
            sdispl = np.concatenate([[0], np.cumsum(sendcounts)[:-1]]).astype(np.int64)
            rdispl = np.concatenate([[0], np.cumsum(recvcounts)[:-1]]).astype(np.int64)
            if sendcounts.sum() + recvcounts.sum() >= 2**31 or max(sdispl.max(), rdispl.max()) >= 2**31:
                raise RankError(f"{self.name}: more than 2^31 particles in one exchange")
            comm.Alltoallv(
                [_bytes(sendbuf), sendcounts.astype(np.int32), sdispl.astype(np.int32), rtype],
                [_bytes(recvbuf), recvcounts.astype(np.int32), rdispl.astype(np.int32), rtype],
            )
        finally:
            rtype.Free()
        return recvbuf

    def _rebuild(self, keep, recv):
        """Storage := kept rows merged with the received records, sorted by id.

        One pass per column into a second set of buffers (kept between calls, so migration
        allocates nothing in the steady state; the price is twice the storage), then swapped.
        """
        from hybrid_mp.kernels.particles import apply_plan, merge_plan

        r = len(recv)
        recv = recv[np.argsort(recv["id"], kind="stable")] if r else recv
        recv_ids = np.ascontiguousarray(recv["id"])
        plan = np.empty(self._n + r, dtype=np.int64)
        count = merge_plan(self._cols["id"][:, 0], self._n, np.ascontiguousarray(keep), recv_ids, plan)
        spare = getattr(self, "_spare", None)
        need = max(count, 16)
        if spare is None or len(spare["id"]) < need or len(spare["id"]) != self._cap:
            cap = max(self._cap, need + need // 2 if need > self._cap else self._cap)
            spare = {name: np.empty((cap, w), dtype=dt) for name, w, dt in self._columns()}
        for name, w, dt in self._columns():
            src = np.ascontiguousarray(recv[name], dtype=dt).reshape(r, w)
            apply_plan(self._cols[name], src, plan, count, spare[name])
        self._spare, self._cols = self._cols, spare
        self._cap = len(spare["id"])
        self._n = int(count)
        self._version += 1

    # -- ghosts ------------------------------------------------------------------------------
    def ghosts(self, width):
        """Collective: copies of the particles of every rank within `width` of this rank's block
        (`halo(width).ghosts`; see there)."""
        return self.halo(width).ghosts

    def halo(self, width):
        """Collective: the ghost search, as a `Halo` that keeps its send plan.

        Its `ghosts` are copies of the particles of every rank within `width` of this rank's
        block: within = Euclidean distance from the particle (or its periodic image) to the
        block's box <= width. Periodic images come shifted into this rank's frame; a rank's own
        particles come back as images where the block touches a periodic seam of itself. Call
        after migrate (particles must sit in their owners' blocks to be found by the cheap
        interior test; others are tested against every block anyway). width must be the same on
        every rank and, on periodic axes, at most the domain length. `Halo.refresh` then sends
        new per-particle values (densities, forces) along the same plan, without a new search.
        """
        comm, g = self.comm, self.grid
        width = float(width)
        error = None
        if not np.isfinite(width) or width < 0:
            error = f"{self.name}.ghosts: width {width} must be finite and >= 0"
        else:
            for d in range(g.dim):
                if self._periodic[d] and width > self._length[d]:
                    error = (f"{self.name}.ghosts: width {width:g} exceeds the periodic "
                             f"{'xyz'[d]} length {self._length[d]:g}")
        widths = comm.allgather(width)
        if error is None and any(w != width for w in widths):
            error = f"{self.name}.ghosts: ranks pass different widths {widths}"
        _raise_collective(comm, error)

        from hybrid_mp.kernels.particles import not_interior

        dim, me = g.dim, comm.rank
        # candidates: particles not farther than width inside this rank's block (a kernel)
        cidx = np.empty(self._n, dtype=np.int64)
        cidx = cidx[: not_interior(self.positions, self._n, dim, self._block_lo[me],
                                   self._block_hi[me], width, cidx)]
        cpos = self.positions[cidx, :dim]
        shifts_per_axis = [
            (-self._length[d], 0.0, self._length[d]) if self._periodic[d] else (0.0,) for d in range(dim)
        ]
        sel_idx, sel_dest, sel_shift = [], [], []
        if len(cidx):
            bmin, bmax = cpos.min(axis=0), cpos.max(axis=0)
            for r in range(comm.size):
                for s in itertools.product(*shifts_per_axis):
                    s = np.array(s)
                    if r == me and not s.any():
                        continue
                    blo = self._block_lo[r, :dim] - s
                    bhi = self._block_hi[r, :dim] - s
                    if np.any(bmax < blo - width) or np.any(bmin > bhi + width):
                        continue
                    gap = np.maximum(np.maximum(blo - cpos, cpos - bhi), 0.0)
                    near = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) <= width * width)
                    if len(near):
                        sel_idx.append(cidx[near])
                        sel_dest.append(np.full(len(near), r, dtype=np.int64))
                        shift = np.zeros((len(near), 3))
                        shift[:, :dim] = s
                        sel_shift.append(shift)
        if sel_idx:
            idx, dest, shift = (np.concatenate(sel_idx), np.concatenate(sel_dest),
                                np.concatenate(sel_shift))
            order = np.argsort(dest, kind="stable")
            idx, dest, shift = idx[order], dest[order], shift[order]
        else:
            idx, dest, shift = np.empty(0, np.int64), np.empty(0, np.int64), np.zeros((0, 3))
        sendcounts = np.bincount(dest, minlength=comm.size).astype(np.int64)
        recvcounts = np.empty(comm.size, dtype=np.int64)
        comm.Alltoall(sendcounts, recvcounts)
        recv = self._exchange(self._pack(idx, shift), sendcounts, recvcounts)
        p = recv["positions"]
        order = np.lexsort((p[:, 2], p[:, 1], p[:, 0], recv["id"]))
        recv = recv[order]
        attrs = {a: np.ascontiguousarray(recv[a]) for a in self._widths}
        ghosts = Ghosts(np.ascontiguousarray(recv["positions"]), np.ascontiguousarray(recv["id"]), attrs)
        return Halo(self, idx, sendcounts, recvcounts, order, ghosts)

    # -- advection ---------------------------------------------------------------------------
    def _mac_geometry(self, velocity):
        g = self.grid
        arrays = velocity.arrays()
        org = np.zeros((3, 3))
        for c in range(g.dim):
            org[c] = g.local_origin(g.faces[c])
        return arrays, org

    def sample(self, velocity, positions=None):
        """Local: the MAC velocity (ghosts must be up to date) at `positions` (default: ours), (n, 3).

        Raises RankError (on this rank only: not collective; the command line aborts the
        job) if a point is outside the ghosted block.
        """
        from hybrid_mp.kernels.particles import sample_mac

        pos = self.positions if positions is None else np.ascontiguousarray(positions, dtype=np.float64)
        (u, v, w), org = self._mac_geometry(velocity)
        out = np.empty((len(pos), 3))
        outside = sample_mac(u, v, w, org, self.grid.h, self.grid.dim, pos, len(pos), out)
        if outside:
            raise RankError(f"{self.name}: {outside} sample points outside the ghosted block")
        return out

    def advect(self, velocity, dt, migrate=False):
        """Collective: move every particle by midpoint RK2 through the frozen MAC `velocity`.

        The velocity's ghosts must be up to date; particles must have been migrated and move
        less than the ghost width in one step (the stencil must stay in the ghosted block).
        If one rank finds a particle whose samples leave the block, every rank raises
        SolverError (the positions are still advanced, with clamped samples). migrate=False:
        does not migrate (call migrate() afterwards); migrate=True: migrates and returns its
        stats, skipping migrate's own "did any particle leave" pass when the advection kernel
        saw every new position well inside this rank's block (the same result).
        """
        from hybrid_mp.kernels.particles import (
            advect_rk2,
            exact_inverse,
            mac_axes_shared,
        )

        (u, v, w), org = self._mac_geometry(velocity)
        h = self.grid.h
        outside, away = advect_rk2(u, v, w, org, h, exact_inverse(h), self.grid.dim,
                                   self._cols["positions"], self._n, float(dt),
                                   mac_axes_shared(u, v, w, org, self.grid.dim),
                                   self._safe_lo, self._safe_hi)
        total = self.comm.allreduce(int(outside))
        if total:
            raise SolverError(
                f"{self.name}: {total} particles left the ghosted velocity block in one RK2 step "
                f"(dt = {dt:g}): reduce dt or widen the ghosts"
            )
        return self._migrate(home=away == 0) if migrate else None

    # -- output / checkpoint -----------------------------------------------------------------
    def particle_set(self):
        """An output.ParticleSet of this rank's particles: positions, "id" and every attribute.

        Its arrays are views of the storage: write it before the next add/remove/migrate/load.
        """
        attrs = {"id": self._view("id")}
        attrs.update((a, self._view(a)) for a in self._widths)
        return ParticleSet(self.positions, attrs)

    def load(self, ps, next_id=None):
        """Collective: replace this rank's particles by those of ParticleSet `ps` (needs "id").

        Attributes of the set that this container lacks are ignored; ones it has must be in
        the set (cast to our dtypes). `next_id` (e.g. from checkpoint meta) sets the id counter;
        default and minimum: the highest id on any rank + 1. Call migrate() afterwards.
        """
        error = None
        m = ps.count
        a = ps.attributes
        if m and "id" not in a:
            error = f"{self.name}.load: the particle set has no 'id' attribute"
        if error is None and m:
            missing = [name for name in self._widths if name not in a]
            if missing:
                error = f"{self.name}.load: the particle set lacks attributes {missing}"
        if error is None:
            values = {name: a[name] for name in self._widths if name in a} if m else {}
            pos, values, error = self._check_rows(ps.positions, values)
        ids = None
        if error is None:
            ids = np.asarray(a.get("id", np.empty(0)), dtype=np.int64).reshape(-1)
            if len(ids) != m:
                error = f"{self.name}.load: 'id' has {len(ids)} entries for {m} particles"
            elif m:
                order = np.argsort(ids, kind="stable")
                if (np.diff(ids[order]) == 0).any():
                    error = f"{self.name}.load: duplicate ids in the particle set"
                elif ids.min() < 0:
                    error = f"{self.name}.load: negative ids in the particle set"
        _raise_collective(self.comm, error)
        top = self.comm.allreduce(int(ids.max()) + 1 if m else 0, op=_mpi().MAX)
        if next_id is not None and int(next_id) < top:
            raise ValueError(f"{self.name}.load: next_id = {next_id} but ids go up to {top - 1}")
        self._n = 0
        self._reserve(m)
        order = np.argsort(ids, kind="stable")
        self._cols["positions"][:m] = pos[order]
        self._cols["id"][:m, 0] = ids[order]
        if m:
            for name in self._widths:
                self._cols[name][:m] = values[name][order]
        self._n = m
        self._version += 1
        self._next_id = top if next_id is None else int(next_id)
        return self

    @classmethod
    def from_particle_set(cls, grid, ps, name="particles", out_of_domain="clamp", attributes=None,
                          dtypes=None, next_id=None):
        """Collective: a container holding ParticleSet `ps` (not yet migrated: call migrate()).

        Without `attributes`, they and their dtypes are taken from the set (every attribute but
        "id"), agreed over the ranks that hold particles.
        """
        if attributes is None:
            layout, error = agreed_schema(grid.comm, {name: ps})
            if error:
                raise ValueError(error)
            _, _, schema = layout[name]
            attributes, dtypes = {}, dict(dtypes or {})
            for a, shape, dt in schema:
                if a == "id":
                    continue
                attributes[a] = 1 if not shape else int(shape[0])
                dtypes.setdefault(a, np.dtype(dt))
        p = cls(grid, attributes, dtypes, name=name, out_of_domain=out_of_domain)
        return p.load(ps, next_id=next_id)


def _bytes(buf):
    """A uint8 view of a record buffer (mpi4py wants a plain buffer)."""
    return buf.view(np.uint8) if len(buf) else np.empty(0, dtype=np.uint8)
