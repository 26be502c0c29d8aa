"""SPH <-> level-set transfers on plain arrays (conversion/transfer.py): the air of a bubble
cluster written into phi (seed eq. 14) is kept within 1% as the pockets measure it; a pocket
turned into bubbles and back keeps its air within 2%."""

import math

import numpy as np
import pytest

from hybrid_mp.conversion.transfer import (
    air_volume,
    bubble_air,
    bubbles_to_phi,
    pocket_to_bubbles,
    write_clusters,
)

N = 32
H = 1.0 / N
SURFACE = 0.9  # open air above


def block(dim, pocket=None):
    """A grid, phi = water below SURFACE (open air above) with an optional spherical pocket
    (centre, radius)."""
    from hybrid_mp.core.grid import Grid

    grid = Grid([1.0] * dim, N)
    phi = grid.new_field("phi")
    X, Y, Z = grid.coordinates(grid.cells)
    up = Z if dim == 3 else Y
    phi.data[...] = up - SURFACE
    if pocket is not None:
        c, r = pocket
        d = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + ((Z - c[2]) ** 2 if dim == 3 else 0.0))
        phi.data[...] = np.maximum(phi.data, r - d)
    phi.update_ghosts()
    return grid, phi


def pockets_of(phi):
    from hybrid_mp.interface.pockets import find_pockets

    return find_pockets(phi, ("z_upper",) if phi.grid.dim == 3 else ("y_upper",))


def convert(grid, phi, positions, radii):
    new, c, added = bubbles_to_phi(phi.data, grid.cells.owned, grid.local_origin(grid.cells),
                                   grid.h, grid.dim, positions, radii, 3.0 * radii)
    return new, added


def cluster(dim, centre, count=40, seed=5, spread=3.0):
    """Bubbles of 0.3-0.8 leaf cells packed in a ball of `spread` cells around centre."""
    rng = np.random.default_rng(seed)
    pos = np.zeros((count, 3))
    d = rng.normal(size=(count, dim))
    d *= (spread * H * rng.random(count) ** (1.0 / dim) / np.linalg.norm(d, axis=1))[:, None]
    pos[:, :dim] = np.asarray(centre[:dim]) + d
    return pos, H * rng.uniform(0.3, 0.8, count)


@pytest.mark.parametrize("dim, count, spread", [(3, 40, 2.5), (3, 40, 3.0), (2, 40, 3.0)])
def test_cluster_to_phi_keeps_air_within_1_percent(dim, count, spread):
    """A dense cluster becomes one pocket; a loose one (3D, 3 cells) may leave a few outlying
    bubbles as pockets of their own: the air is kept in total (measured: 0.9986). Not met (see
    docs/conversion.md): 12 bubbles in 3 cells in 2D split in two and keep 98.8%."""
    grid, phi = block(dim)
    centre = np.array([0.5, 0.45, 0.4])
    pos, radii = cluster(dim, centre, count=count, spread=spread)
    before = phi.data.copy()
    new, added = convert(grid, phi, pos, radii)
    target = bubble_air(radii, dim).sum()
    assert np.all(new >= before)  # air where either says air
    far = np.linalg.norm(np.stack(np.broadcast_arrays(*grid.coordinates(grid.cells)), -1)[..., :dim]
                         - centre[:dim], axis=-1) > 3.0 * H + 3.0 * 0.8 * H + H
    np.testing.assert_array_equal(new[far], before[far])  # untouched beyond the supports
    phi.data[...] = new
    phi.update_ghosts()
    table = pockets_of(phi).table  # measured independently of the bisection
    assert abs(table["volume"].sum() / target - 1.0) < 0.01, (table["volume"], target)
    if spread < 3.0 or dim == 2:
        assert len(table) == 1, table
        vol = bubble_air(radii, dim)
        mean = (vol[:, None] * pos).sum(0) / vol.sum()
        assert np.linalg.norm(table[0]["centre"][:dim] - mean[:dim]) < 0.5 * H


@pytest.mark.parametrize("dim", [2, 3])
def test_pocket_to_bubbles_and_back_within_2_percent(dim):
    centre, r = np.array([0.5, 0.5, 0.45]), 2.5 * H
    grid, phi = block(dim, (centre, r))
    found = pockets_of(phi)
    assert len(found.table) == 1
    row = found.table[0]
    X, Y, Z = grid.coordinates(grid.cells, ghosted=False)
    from hybrid_mp.interface.pockets import _global_index

    index, _ = _global_index(grid, grid.cells)
    index = index[grid.cells.owned]
    pos, radii, water = pocket_to_bubbles(phi.owned, found.labels, row["label"], (X, Y, Z),
                                          index, grid.h, dim, row["volume"], 0.8 * H)
    air = bubble_air(radii, dim)
    assert len(pos) == math.ceil(row["volume"] / bubble_air(0.8 * H, dim)) > 1
    np.testing.assert_allclose(air.sum(), row["volume"], rtol=1e-12)
    assert np.all(np.linalg.norm(pos[:, :dim] - centre[:dim], axis=1) < r)  # inside the pocket
    phi.owned[...] = water
    phi.update_ghosts()
    assert len(pockets_of(phi).table) == 0  # the pocket is water now
    _, open_only = block(dim)  # all the pocket's air is gone, its smeared band included
    left = air_volume(phi.owned, grid.h, dim) - air_volume(open_only.owned, grid.h, dim)
    assert abs(left) < 1e-3 * row["volume"], left / row["volume"]
    new, added = convert(grid, phi, pos, radii)
    phi.data[...] = new
    phi.update_ghosts()
    back = pockets_of(phi).table
    assert len(back) == 1
    assert abs(back[0]["volume"] / row["volume"] - 1.0) < 0.02, (back[0]["volume"], row["volume"])
    assert np.linalg.norm(back[0]["centre"][:dim] - centre[:dim]) < H


class _CountingComm:
    """A stand-in for a 2-rank communicator whose other rank holds nothing: sums and maxima
    are this rank's own, and it counts the reductions."""

    size = 2

    def __init__(self):
        self.calls = 0

    def allreduce(self, value, op=None):
        self.calls += 1
        return value

    def Allreduce(self, send, recv=None, op=None):
        self.calls += 1
        if recv is not None and not isinstance(send, type(recv)):  # IN_PLACE: nothing to do
            return
        if recv is not None:
            recv[...] = send


def test_clusters_written_together_equal_one_by_one_with_fewer_reductions():
    """write_clusters with seven clusters (two of them overlapping an earlier one, one
    reaching a forbidden cell) gives phi bit for bit
    as bubbles_to_phi one after the other in the same order (each on the previous result,
    skipping those that fail keep or forbid), and its reductions do not grow with the number
    of clusters: one per bisection iteration of the slowest cluster of each round, plus two."""
    grid, phi = block(3)
    owned, origin = grid.cells.owned, grid.local_origin(grid.cells)
    # A, A' (overlapping A), B, C, D, D' (overlapping D), E (under the surface)
    centres = [(0.2, 0.2, 0.3), (0.23, 0.21, 0.31), (0.8, 0.25, 0.35), (0.25, 0.8, 0.3),
               (0.8, 0.8, 0.3), (0.78, 0.82, 0.32), (0.5, 0.5, 0.86)]
    groups = []
    for i, c in enumerate(centres):
        pos, radii = cluster(3, np.array(c), count=30, seed=10 + i, spread=2.5)
        groups.append((pos, radii, 3.0 * radii))
    forbid = np.zeros(phi.data.shape, dtype=bool)
    forbid[owned] = phi.owned > -1.5 * H  # the surface's band: the last cluster reaches it
    comm = _CountingComm()
    together = phi.data.copy()
    c, added, written, cells = write_clusters(together, owned, origin, H, 3, groups, comm,
                                              forbid=forbid, keep=0.01)
    one = phi.data.copy()
    calls = []
    for j, (pos, radii, support) in enumerate(groups):
        counter = _CountingComm()
        new, c1, a1 = bubbles_to_phi(one, owned, origin, H, 3, pos, radii, support, counter,
                                     forbid=forbid)
        calls.append(counter.calls)
        target = bubble_air(radii, 3).sum()
        np.testing.assert_equal((c[j], added[j]), (c1, a1))
        if abs(a1 - target) <= 0.01 * target:
            one = new
            assert written[j]
        else:
            assert not written[j]
    assert math.isnan(c[-1]) and not written[-1]  # the one at the surface
    assert written[:-1].sum() >= 4
    np.testing.assert_array_equal(together, one)
    moved = np.flatnonzero((together[owned] != phi.owned).reshape(-1))
    np.testing.assert_array_equal(np.unique(cells), moved)
    # rounds: {0, 2, 3, 5, 6} together, then {1, 4} (each overlaps an earlier one)
    rounds = [[0, 2, 3, 5, 6], [1, 4]]
    expected = sum(max(calls[j] for j in r) for r in rounds)
    print(f"reductions: together {comm.calls}, one by one {sum(calls)} ({calls})")
    assert comm.calls <= expected, (comm.calls, expected)
    assert comm.calls < 0.5 * sum(calls)


def test_pockets_turned_together_equal_one_by_one():
    """The stage's pockets -> bubbles for several small pockets at once (conversion.stage:
    _pocket_cells + transfer.pockets_to_bubbles) equals one pocket after the other (each
    pocket's cells plus the band water cells one face step beyond them that an earlier pocket
    has not taken, then pocket_to_bubbles): the same bubbles and the same water cells."""
    from hybrid_mp.conversion.stage import _dilate, _pocket_cells
    from hybrid_mp.conversion.transfer import pockets_to_bubbles
    from hybrid_mp.interface.phase import HALF_WIDTH
    from hybrid_mp.interface.pockets import WATER, _global_index

    grid, phi = block(3)
    X, Y, Z = grid.coordinates(grid.cells)
    for c, r in [((0.3, 0.3, 0.4), 1.1 * H), ((0.3 + 3.0 * H, 0.3, 0.4), 0.9 * H),
                 ((0.6, 0.5, 0.3), 1.3 * H), ((0.7, 0.7, 0.5), 0.8 * H)]:
        d = np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2)
        phi.data[...] = np.maximum(phi.data, r - d)
    phi.update_ghosts()
    found = pockets_of(phi)
    small = found.table
    assert len(small) == 4
    labels, own = found.labels, phi.owned
    index = _global_index(grid, grid.cells)[0][grid.cells.owned]
    Xo, Yo, Zo = grid.coordinates(grid.cells, ghosted=False)
    work = own.copy()
    one_pos, one_water = [], np.zeros(own.shape, dtype=bool)
    for row in small:
        region = labels == row["label"]
        region |= _dilate(region, 3) & (labels == WATER) & (work > -HALF_WIDTH * H)
        pos, _, work = pocket_to_bubbles(work, region.astype(np.int64), 1, (Xo, Yo, Zo), index,
                                         H, 3, row["volume"], 0.8 * H)
        one_pos.append(pos)
        one_water |= region
    cells, owner = _pocket_cells(labels, own, small["label"], 3, H)
    assert len(np.unique(cells)) == len(cells)
    flat = lambda a: np.broadcast_to(a, own.shape).reshape(-1)[cells]  # noqa: E731
    xyz = np.stack([flat(Xo), flat(Yo), flat(Zo)], axis=1)
    pos, which, gone = pockets_to_bubbles(own.reshape(-1)[cells], owner, flat(index), xyz,
                                          small["volume"], H, 3, 0.8 * H)
    np.testing.assert_array_equal(pos, np.concatenate(one_pos))
    np.testing.assert_array_equal(np.sort(cells), np.flatnonzero(one_water.reshape(-1)))
    assert np.all(np.diff(which) >= 0) and len(np.unique(which)) == 4
    lost = air_volume(own, H, 3) - air_volume(work, H, 3)  # what one by one took
    np.testing.assert_allclose(gone.sum(), lost, rtol=1e-12)


# -- on several ranks: `python tests/test_conversion.py OUT.npz` under mpirun --------------------
def script(out):
    """A cluster across the rank boundaries written into phi, and a pocket across them turned
    into bubbles and back; rank 0 saves the gathered phi and the figures."""
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.pockets import _global_index, find_pockets
    from hybrid_mp.stack import petsc

    size = petsc().COMM_WORLD.getSize()
    grid = Grid([1.0, 1.0, 1.0], N, proc_sizes=(size, 1, 1))
    comm = grid.comm
    phi = grid.new_field("phi")
    X, Y, Z = grid.coordinates(grid.cells)
    centre, r = np.array([0.34, 0.5, 0.3]), 2.5 * H  # the pocket: across x = 1/3
    phi.data[...] = np.maximum(Z - SURFACE, r - np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2
                                                       + (Z - centre[2]) ** 2))
    phi.update_ghosts()
    pos, radii = cluster(3, np.array([0.5, 0.45, 0.6]), spread=2.5)  # across x = 1/2
    new, c, added = bubbles_to_phi(phi.data, grid.cells.owned, grid.local_origin(grid.cells),
                                   grid.h, 3, pos, radii, 3.0 * radii, comm=comm)
    phi.data[...] = new
    phi.update_ghosts()
    found = find_pockets(phi, ("z_upper",))
    pocket = found.table[np.argmin(np.abs(found.table["centre"][:, 0] - centre[0]))]
    index = _global_index(grid, grid.cells)[0][grid.cells.owned]
    Xo, Yo, Zo = grid.coordinates(grid.cells, ghosted=False)
    bpos, bradii, water = pocket_to_bubbles(phi.owned, found.labels, pocket["label"], (Xo, Yo, Zo),
                                            index, grid.h, 3, pocket["volume"], 0.8 * H, comm=comm)
    phi.owned[...] = water
    phi.update_ghosts()
    back, _, _ = bubbles_to_phi(phi.data, grid.cells.owned, grid.local_origin(grid.cells),
                                grid.h, 3, bpos, bradii, 3.0 * bradii, comm=comm)
    phi.data[...] = back
    phi.update_ghosts()
    final = find_pockets(phi, ("z_upper",)).table
    blocks = comm.allgather((grid.cells.owned_global, phi.owned.copy()))
    if comm.rank == 0:
        whole = np.zeros(grid.n[::-1])
        for where, b in blocks:
            whole[where] = b
        np.savez(out, phi=whole, c=c, added=added, target=bubble_air(radii, 3).sum(),
                 tables=found.table, final=final, bubbles=bpos, pocket=pocket["volume"])


@pytest.mark.mpi
def test_transfers_same_on_1_2_3_ranks(tmp_path):
    from conftest import run

    runs = {}
    for n in (1, 2, 3):
        out = tmp_path / f"t{n}.npz"
        run([__file__, out], nprocs=n, timeout=240)
        runs[n] = dict(np.load(out))
    one = runs[1]
    assert abs(one["added"] / one["target"] - 1.0) < 1e-3
    assert len(one["tables"]) == 2  # the initial pocket and the converted cluster
    assert len(one["final"]) == 2  # the round trip made the pocket again
    for n in (2, 3):
        np.testing.assert_array_equal(runs[n]["bubbles"], one["bubbles"])
        np.testing.assert_allclose(runs[n]["phi"], one["phi"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(runs[n]["final"]["volume"], one["final"]["volume"], rtol=1e-10)
    kept = one["final"]["volume"].sum() / one["tables"]["volume"].sum()
    assert abs(kept - 1.0) < 0.02, kept


if __name__ == "__main__":
    import sys

    script(sys.argv[1])


@pytest.mark.parametrize("dim, count, spread", [(3, 40, 2.5), (3, 40, 3.0), (3, 60, 5.0),
                                                (2, 40, 3.0), (2, 30, 5.0)])
def test_eq14_pieces_are_the_pockets_the_write_makes(dim, count, spread):
    """`eq14_pieces` (the cluster alone on a box of its own, no collective) names the pockets
    find_pockets labels after the cluster is written into the pool: the same diameters, one
    for a dense cluster, several for the loose ones (which the stage then keeps as SPH)."""
    from hybrid_mp.conversion.transfer import eq14_pieces

    grid, phi = block(dim)
    pos, radii = cluster(dim, np.array([0.5, 0.45, 0.4]), count=count, spread=spread)
    new, _ = convert(grid, phi, pos, radii)
    phi.data[...] = new
    phi.update_ghosts()
    written = np.sort(pockets_of(phi).table["diameter"])
    pieces = np.sort(eq14_pieces(pos, radii, 3.0 * radii, np.zeros(3), H, dim))
    print(np.round(pieces / H, 3))
    assert len(pieces) == len(written) >= 1
    np.testing.assert_allclose(pieces, written, rtol=1e-12)
    assert (len(pieces) == 1) == (spread < 3.0 or (dim, spread) == (2, 3.0))
