"""Frame output: one parallel HDF5 file per frame plus an XDMF index that ParaView opens.

Layout on disk (DIRECTORY, BASENAME as given to FrameWriter):

    DIRECTORY/BASENAME.xdmf                the index: every complete frame so far
    DIRECTORY/frames/BASENAME_NNNNN.h5     one file per frame
        /           attrs: format="hybrid_mp frame", frame, time, dim, n (x, y, z), h, origin
        /fields/NAME                       cell data, global (z, y, x) or (z, y, x, 3)
        /leaf/NAME                         cell data on the leaf grid (grid.levels > 0), if any
        /particles/SET/positions           (count, 3), x y z
        /particles/SET/ATTR                (count,) or (count, 3); attrs: count on the group

Choices made for ParaView's XDMF reader (vtkXdmfReader, "XDMF Reader" in ParaView):
- The Domain holds one temporal collection per block: "fluid" (the grid) and one per particle set.
  The reader gives a multiblock whose block names stay the same in every frame (a temporal
  collection of spatial collections renames the blocks "fluid[1]", "fluid[2]", ...).
- The grid is a 3DCoRectMesh with node dimensions "Nz+1 Ny+1 Nx+1", ORIGIN_DXDYDZ in z y x order
  and Center="Cell" attributes of dimensions "Nz Ny Nx". A 2D grid is written one cell thick,
  z in [-h, 0], so it lies in the x-y plane with its top face at z = 0, where 2D particles sit.
- Fields on the leaf grid (phi_leaf) form a second grid block "leaf": its own 3DCoRectMesh at
  the leaf spacing over the same box (2D: one leaf cell thick, z in [-h_leaf, 0]), so the reader
  shows them at leaf resolution with the domain's bounds.
- A frame in which a particle set has no particles at all is left out of that set's collection:
  the reader then shows no block for that time (a zero-size DataItem makes it print errors, and a
  placeholder point would be drawn). The collection itself is kept, so the block list is stable.
- The index is rewritten by rank 0 only after the frame's HDF5 file is closed, through a
  temporary file and os.replace, so a run killed at any moment leaves a readable series.
"""

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from hybrid_mp.errors import OutputError
from hybrid_mp.io.collective import agreed, ensure_space, on_root
from hybrid_mp.stack import h5py as _h5py

GRID_BLOCK = "fluid"
LEAF_BLOCK = "leaf"
_FRAME_DIGITS = 5
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")

# numpy dtype -> (stored dtype, XDMF NumberType, Precision)
_XDMF_TYPES = {
    np.dtype(np.float64): ("Float", 8),
    np.dtype(np.float32): ("Float", 4),
    np.dtype(np.int64): ("Int", 8),
    np.dtype(np.int32): ("Int", 4),
    np.dtype(np.int8): ("Char", 1),
    np.dtype(np.uint8): ("UChar", 1),
    np.dtype(np.uint32): ("UInt", 4),
}


def _storable_dtype(dtype):
    """The dtype a field is stored with: one the XDMF reader knows."""
    dtype = np.dtype(dtype)
    if dtype in _XDMF_TYPES:
        return dtype
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    if dtype.kind in "iu" and dtype.itemsize <= 4:
        return np.dtype(np.int32)
    if dtype.kind in "iu":
        return np.dtype(np.int64)
    return np.dtype(np.float64)


def _check_name(kind, name):
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"{kind} name {name!r}: use letters, digits, '_', '.', '-'")


class ParticleSet:
    """This rank's particles of one set: positions (n, 3) and per-particle attributes.

    `attributes` maps a name to an (n,) or (n, 3) array. n may be 0. 2D positions may be given
    as (n, 2); z = 0 is added.
    """

    def __init__(self, positions, attributes=None):
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim == 1 and pos.size == 0:
            pos = pos.reshape(0, 3)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise ValueError(f"particle positions must have shape (n, 3), not {pos.shape}")
        if pos.shape[1] == 2:
            pos = np.concatenate([pos, np.zeros((len(pos), 1))], axis=1)
        self.positions = np.ascontiguousarray(pos)
        self.attributes = {}
        for name, values in (attributes or {}).items():
            _check_name("particle attribute", name)
            a = np.asarray(values)
            if a.shape not in ((len(pos),), (len(pos), 3)):
                raise ValueError(
                    f"particle attribute {name!r} has shape {a.shape}; expected ({len(pos)},) "
                    f"or ({len(pos)}, 3)"
                )
            self.attributes[name] = np.ascontiguousarray(a)

    @property
    def count(self):
        return len(self.positions)

    def __len__(self):
        return len(self.positions)

    def schema(self):
        """(name, trailing shape, dtype string) of every attribute: what ranks must agree on."""
        return tuple(
            (name, a.shape[1:], _storable_dtype(a.dtype).str) for name, a in self.attributes.items()
        )

    def __repr__(self):
        return f"ParticleSet({self.count} particles, attributes {list(self.attributes)})"


def create_particle_sets(f, particle_sets, layout, group_attrs=None):
    """Collective: the datasets of every particle set in file `f`, in the one layout frames and
    checkpoints share: /particles/SET/positions (count, 3) and /particles/SET/ATTR (count,) or
    (count, 3), attrs `count` (and `group_attrs[SET]`) on the set's group. `layout` is
    `agreed_schema`'s. Returns what `write_particle_rows` writes."""
    pg = f.create_group("particles")
    created = []
    for name, ps in particle_sets.items():
        total, offset, schema = layout[name]
        sg = pg.create_group(name)
        sg.attrs["count"] = total
        for key, value in (group_attrs or {}).get(name, {}).items():
            sg.attrs[key] = value
        columns = [("positions", (3,), "<f8", ps.positions)]
        columns += [(a, shape, dt, ps.attributes.get(a)) for a, shape, dt in schema]
        created += [
            (sg.create_dataset(col, shape=(total,) + tuple(shape), dtype=np.dtype(dt)),
             data, offset, ps.count)
            for col, shape, dt, data in columns
        ]
    return created


def write_particle_rows(created):
    """This rank's rows of the datasets `create_particle_sets` made: independent writes, so a
    rank without particles writes nothing (a collective write would hang on it)."""
    for ds, data, offset, count in created:
        if count:
            ds[offset : offset + count] = data.astype(ds.dtype, copy=False)


def agreed_schema(comm, particle_sets):
    """Per set name, the attribute schema taken from the ranks that hold particles.

    Ranks with no particles may pass any attributes (or none); ranks with particles must agree.
    Returns ({name: (total, offset, schema)}, error or None), the same on every rank.
    """
    local = {name: (ps.count, ps.schema()) for name, ps in particle_sets.items()}
    gathered = comm.allgather(local)
    names = list(gathered[0])
    result, error = {}, None
    for r, g in enumerate(gathered):
        if list(g) != names:
            error = f"particle sets differ between ranks: rank 0 has {names}, rank {r} {list(g)}"
            return {}, error
    for name in names:
        counts = [g[name][0] for g in gathered]
        schemas = [g[name][1] for g in gathered if g[name][0] > 0]
        schema = schemas[0] if schemas else gathered[0][name][1]
        if any(s != schema for s in schemas):
            error = f"particle set {name!r}: ranks pass different attributes or dtypes"
            return {}, error
        result[name] = (sum(counts), sum(counts[: comm.rank]), schema)
    return result, error


class FrameWriter:
    """Writes frames of cell fields and particle sets; see the module docstring for the layout.

    Every method is collective over grid.comm. Constructing a writer on an existing directory
    picks up the frames its index lists, so a restart can `truncate(frame)` and go on; writing
    frame f forgets any listed frame >= f first, and the writer's first write deletes their files
    (a fresh run over old output starts clean).
    """

    def __init__(self, grid, directory, basename):
        _check_name("output basename", basename)
        self.grid, self.comm = grid, grid.comm
        self.directory = Path(directory)
        self.basename = basename
        self.index_path = self.directory / f"{basename}.xdmf"
        self.frame_dir = self.directory / "frames"
        # rank 0 only: ordered block names -> {frame: (time, xml text of that frame's grid)}
        self._blocks = {GRID_BLOCK: {}}
        self._times = {}
        self._written = False
        on_root(self.comm, f"cannot create output directory {self.frame_dir}",
                lambda: (self.frame_dir.mkdir(parents=True, exist_ok=True), self._load_index()))

    # -- public ------------------------------------------------------------------------------
    def frame_path(self, frame):
        return self.frame_dir / f"{self.basename}_{int(frame):0{_FRAME_DIGITS}d}.h5"

    def reading_hint(self):
        return (
            f"open the time series in ParaView: paraview {self.index_path}  "
            f"(choose 'XDMF Reader' if asked; blocks: {GRID_BLOCK} = cell fields, one per particle set)"
        )

    def frames(self):
        """Frame numbers listed in the index (rank 0; other ranks get the broadcast)."""
        listed = sorted(self._blocks[GRID_BLOCK]) if self.comm.rank == 0 else None
        return self.comm.bcast(listed, root=0)

    def write(self, frame, time, cell_fields, particle_sets=None, leaf_fields=None):
        """Collective: frame `frame` at `time`: owned cell arrays by name, ParticleSets by name,
        and Fields on one leaf grid (`Grid.refined`) by name, written as the block "leaf"."""
        frame, time = int(frame), float(time)
        particle_sets = dict(particle_sets or {})
        leaf_fields = dict(leaf_fields or {})
        grid, comm = self.grid, self.comm
        own = grid.cells.own_shape[::-1]

        # Check locally, agree globally: a rank that raised alone would leave the others hung.
        error = None
        fields = {}
        try:
            for name, arr in cell_fields.items():
                _check_name("field", name)
                a = np.asarray(arr)
                if a.shape not in (own, own + (3,)):
                    raise ValueError(
                        f"field {name!r} has shape {a.shape} on rank {comm.rank}; expected the "
                        f"owned cell block {own} or {own + (3,)}"
                    )
                fields[name] = np.ascontiguousarray(a, dtype=_storable_dtype(a.dtype))
            for name, ps in particle_sets.items():
                _check_name("particle set", name)
                if name == GRID_BLOCK:
                    raise ValueError(f"particle set name {GRID_BLOCK!r} is taken by the grid")
                if not isinstance(ps, ParticleSet):
                    raise ValueError(f"particle set {name!r} is a {type(ps).__name__}, not a ParticleSet")
                if name == LEAF_BLOCK:
                    raise ValueError(f"particle set name {LEAF_BLOCK!r} is taken by the leaf grid")
            leaf = None
            for name, field in leaf_fields.items():
                _check_name("field", name)
                if leaf is not None and field.grid is not leaf:
                    raise ValueError(f"leaf field {name!r} is on another grid than the others")
                leaf = field.grid
                if field.layout is not leaf.cells or field.grid.size.tolist() != grid.size.tolist():
                    raise ValueError(f"leaf field {name!r} is not a cell field over the domain")
        except ValueError as exc:
            error = str(exc)
        field_schema = tuple((n, a.shape[3:], a.dtype.str) for n, a in fields.items())
        field_schema += tuple(leaf_fields)
        errors = comm.allgather((error, field_schema))
        for r, (e, s) in enumerate(errors):
            _raise_if(e, ValueError)
            if s != errors[0][1]:
                raise ValueError(f"cell fields differ between rank 0 and rank {r}: {errors[0][1]} vs {s}")
        layout, error = agreed_schema(comm, particle_sets)
        _raise_if(error, ValueError)

        # Forget listed frames >= this one before overwriting any file they point to. The first
        # write of a writer also deletes those files: they belong to a run this one replaces.
        self._forget_from(frame, delete_files=not self._written)
        self._written = True

        path = self.frame_path(frame)
        what = f"cannot write frame {path}"
        ensure_space(comm, self.frame_dir, payload_bytes(fields.values(), particle_sets.values()), what)
        with agreed(comm, what):
            f = _h5py().File(path, "w", driver="mpio", comm=comm)
        try:
            try:
                self._write_contents(f, what, frame, time, fields, particle_sets, layout,
                                     leaf_fields)
            finally:
                with agreed(comm, what, also=(RuntimeError,)):
                    f.close()
        except OutputError:
            if comm.rank == 0:  # the index never listed it; free the space
                path.unlink(missing_ok=True)
            raise
        on_root(comm, f"cannot write the XDMF index {self.index_path}",
                lambda: (self._record(frame, time, fields, layout, leaf_fields),
                         self._write_index()))

    def _write_contents(self, f, what, frame, time, fields, particle_sets, layout, leaf_fields):
        """The frame's datasets; each collective write agreed (see io.collective)."""
        comm = self.comm
        nglob = self.grid.cells.global_shape[::-1]
        with agreed(comm, what):
            self._write_header(f, frame, time)
            g = f.create_group("fields")
            dsets = [
                (g.create_dataset(name, shape=nglob + a.shape[3:], dtype=a.dtype), a)
                for name, a in fields.items()
            ]
        sl = self.grid.cells.owned_global
        for ds, a in dsets:  # every rank owns a non-empty cell block: collective is safe
            with agreed(comm, what), ds.collective:
                ds[sl + (slice(None),) * (a.ndim - 3)] = a
        if leaf_fields:
            with agreed(comm, what):
                lg = f.create_group(LEAF_BLOCK)
                lsets = [(lg.create_dataset(name, shape=field.layout.global_shape[::-1],
                                            dtype=np.float64), field)
                         for name, field in leaf_fields.items()]
            for ds, field in lsets:
                with agreed(comm, what), ds.collective:
                    ds[field.layout.owned_global] = field.owned
        with agreed(comm, what):
            created = create_particle_sets(f, particle_sets, layout)
        with agreed(comm, what):
            write_particle_rows(created)

    def truncate(self, frame):
        """Forget frames >= `frame` (restart): drop them from the index and delete their files."""
        self._forget_from(int(frame), delete_files=True)

    # -- HDF5 --------------------------------------------------------------------------------
    def _write_header(self, f, frame, time):
        g = self.grid
        f.attrs["format"] = "hybrid_mp frame"
        f.attrs["frame"] = frame
        f.attrs["time"] = time
        f.attrs["dim"] = g.dim
        f.attrs["n"] = np.array(g.n, dtype=np.int64)
        f.attrs["h"] = g.h
        f.attrs["origin"] = np.array(self._origin_xyz())

    def _origin_xyz(self, grid=None):
        g = grid or self.grid
        o = [float(v) for v in g.origin[: g.dim]]
        return o + [-g.h] * (3 - g.dim)  # 2D: the one-cell slab spans z in [-h, 0]

    # -- index (rank 0) ----------------------------------------------------------------------
    def _forget_from(self, frame, delete_files):
        """Collective: rank 0 drops frames >= `frame` from the index (and their files)."""
        on_root(self.comm, f"cannot rewrite the XDMF index {self.index_path}",
                self._forget_local, frame, delete_files)

    def _forget_local(self, frame, delete_files):
        stale = [f for f in self._times if f >= frame]
        for block in self._blocks.values():
            for f in [f for f in block if f >= frame]:
                del block[f]
        for f in stale:
            del self._times[f]
        if stale or not self.index_path.exists():
            self._write_index()
        if delete_files:
            pattern = re.compile(rf"^{re.escape(self.basename)}_(\d+)\.h5$")
            for p in self.frame_dir.glob(f"{self.basename}_*.h5"):
                m = pattern.match(p.name)
                if m and int(m.group(1)) >= frame:
                    p.unlink()

    def _grid_xml(self, block, grid, frame, time, fields, ref):
        """The XML of one grid block at one frame: a 3DCoRectMesh of `grid`'s cells with the
        cell arrays `fields` (name -> array of the global shape, ndim 3 or 4) at `ref`/NAME."""
        nx, ny, nz = grid.n
        ox, oy, oz = self._origin_xyz(grid)
        h = grid.h
        lines = [
            _frame_head(block, frame, time),
            f'  <Topology TopologyType="3DCoRectMesh" Dimensions="{nz + 1} {ny + 1} {nx + 1}"/>',
            '  <Geometry GeometryType="ORIGIN_DXDYDZ">',
            f'   <DataItem Dimensions="3" NumberType="Float" Precision="8" Format="XML">'
            f"{oz!r} {oy!r} {ox!r}</DataItem>",
            f'   <DataItem Dimensions="3" NumberType="Float" Precision="8" Format="XML">'
            f"{h!r} {h!r} {h!r}</DataItem>",
            "  </Geometry>",
        ]
        for name, (ndim, dtype) in fields.items():
            dims = f"{nz} {ny} {nx}" + (" 3" if ndim == 4 else "")
            lines.append(_attribute(name, "Cell", ndim == 4, dims, dtype, f"{ref}/{name}"))
        lines.append(" </Grid>")
        return "\n".join(lines)

    def _record(self, frame, time, fields, layout, leaf_fields):
        rel = f"frames/{self.frame_path(frame).name}"
        shapes = {name: (a.ndim, a.dtype) for name, a in fields.items()}
        self._blocks[GRID_BLOCK][frame] = (
            time, self._grid_xml(GRID_BLOCK, self.grid, frame, time, shapes, f"{rel}:/fields"))
        self._times[frame] = time
        if leaf_fields:
            leaf = next(iter(leaf_fields.values())).grid
            shapes = {name: (3, np.dtype(np.float64)) for name in leaf_fields}
            self._blocks.setdefault(LEAF_BLOCK, {})[frame] = (
                time, self._grid_xml(LEAF_BLOCK, leaf, frame, time, shapes, f"{rel}:/{LEAF_BLOCK}"))
        for name, (total, _, schema) in layout.items():
            block = self._blocks.setdefault(name, {})
            if total == 0:
                continue  # see the module docstring: no block for this time
            base = f"{rel}:/particles/{name}"
            lines = [
                _frame_head(name, frame, time),
                f'  <Topology TopologyType="Polyvertex" NumberOfElements="{total}" NodesPerElement="1"/>',
                '  <Geometry GeometryType="XYZ">',
                f'   <DataItem Dimensions="{total} 3" NumberType="Float" Precision="8" Format="HDF">'
                f"{base}/positions</DataItem>",
                "  </Geometry>",
            ]
            for attr, shape, dt in schema:
                vector = shape == (3,)
                dims = f"{total}" + (" 3" if vector else "")
                lines.append(_attribute(attr, "Node", vector, dims, np.dtype(dt), f"{base}/{attr}"))
            lines.append(" </Grid>")
            block[frame] = (time, "\n".join(lines))

    def _write_index(self):
        out = ['<?xml version="1.0" ?>', '<Xdmf Version="2.0">', "<Domain>"]
        for name, frames in self._blocks.items():
            out.append(f'<Grid Name="{name}" GridType="Collection" CollectionType="Temporal">')
            out.extend(frames[f][1] for f in sorted(frames))
            out.append("</Grid>")
        out += ["</Domain>", "</Xdmf>", ""]
        # No fsync: a killed run's page cache still reaches the disk, and against a machine
        # crash it would not help, the frame files it lists being written without one (it
        # cost 4-12 ms a frame here, 30 a Hysing run: docs/performance.md, session 9).
        tmp = self.index_path.with_name(self.index_path.name + ".tmp")
        with open(tmp, "w") as fh:
            fh.write("\n".join(out))
        os.replace(tmp, self.index_path)

    def _load_index(self):
        """Pick up the frames an existing index lists (a restart), keeping their XML as is."""
        if not self.index_path.exists():
            return
        try:
            root = ET.parse(self.index_path).getroot()
        except ET.ParseError:
            return  # not ours or damaged: the next write replaces it
        domain = root.find("Domain")
        for coll in domain.findall("Grid") if domain is not None else ():
            name = coll.get("Name")
            block = self._blocks.setdefault(name, {})
            for child in coll.findall("Grid"):
                info = child.find("Information[@Name='frame']")
                t = child.find("Time")
                if info is None or t is None:
                    continue
                frame, time = int(info.get("Value")), float(t.get("Value"))
                block[frame] = (time, " " + ET.tostring(child, encoding="unicode").strip())
                if name == GRID_BLOCK:
                    self._times[frame] = time


def _frame_head(name, frame, time):
    return (
        f' <Grid Name="{name}" GridType="Uniform">\n'
        f'  <Time Value="{time!r}"/>\n'
        f'  <Information Name="frame" Value="{frame}"/>'
    )


def _attribute(name, center, vector, dims, dtype, ref):
    ntype, prec = _XDMF_TYPES[np.dtype(dtype)]
    kind = "Vector" if vector else "Scalar"
    return (
        f'  <Attribute Name="{name}" AttributeType="{kind}" Center="{center}">\n'
        f'   <DataItem Dimensions="{dims}" NumberType="{ntype}" Precision="{prec}" Format="HDF">'
        f"{ref}</DataItem>\n"
        "  </Attribute>"
    )


def payload_bytes(arrays, particle_sets):
    """The bytes this rank puts in a file: its cell arrays and particles."""
    total = sum(a.nbytes for a in arrays)
    for ps in particle_sets:
        total += ps.positions.nbytes + sum(a.nbytes for a in ps.attributes.values())
    return total


def _raise_if(error, cls):
    if error:
        raise cls(error)
