"""Level-set reinitialisation (fast sweeping): accuracy, conservation, partition independence."""

import numpy as np
import pytest

from hybrid_mp.core.grid import Grid
from hybrid_mp.errors import SolverError, UsageError
from hybrid_mp.interface.reinit import Reinitializer

CENTRE = (0.5, 0.52, 0.47)
R = 0.3


def _sphere(grid, centre=CENTRE, radius=R):
    """A non-distance function with a sphere's zero set, and the exact signed distance."""
    X, Y, Z = grid.coordinates(grid.cells)
    r2 = sum((c - x0) ** 2 for c, x0 in zip((X, Y, Z)[: grid.dim], centre))
    phi = (r2 - radius**2) * (1.0 + 0.5 * X) * np.exp(Y)  # distorted, but the same zero set
    return phi, np.sqrt(r2) - radius


def _heaviside_volume(phi, eps):
    h = np.where(phi < -eps, 1.0, np.where(phi > eps, 0.0,
                 0.5 * (1 - phi / eps - np.sin(np.pi * phi / eps) / np.pi)))
    return h.sum()


def _grad_norm(grid, phi):
    """Central-difference |grad phi| on the owned block (ghosts refreshed)."""
    a, o = phi.data, grid.cells.owned
    g2 = 0.0
    for d in range(grid.dim):
        ax = 2 - d
        up = [slice(s.start, s.stop) for s in o]
        dn = [slice(s.start, s.stop) for s in o]
        up[ax] = slice(o[ax].start + 1, o[ax].stop + 1)
        dn[ax] = slice(o[ax].start - 1, o[ax].stop - 1)
        g2 = g2 + ((a[tuple(up)] - a[tuple(dn)]) / (2 * grid.h)) ** 2
    return np.sqrt(g2)


# bounds per case: (mean | |grad phi| - 1 | within 10h, relative smoothed-volume error)
@pytest.mark.parametrize("dim,res,grad_mean,vol_tol", [(2, 128, 0.01, 1e-3), (3, 64, 0.03, 5e-3)])
def test_distance_accuracy_and_volume(dim, res, grad_mean, vol_tol):
    g = Grid((1.0,) * dim, res)
    phi = g.new_field("phi")
    f0, exact = _sphere(g)
    phi.data[...] = f0
    water_before = int((phi.owned <= 0).sum())
    r = Reinitializer(g)
    r.reinitialize(phi)
    h, own = g.h, g.cells.owned
    ex = exact[own]
    err = np.abs(phi.owned - ex)
    near = np.abs(ex) < 3 * h
    band = np.abs(ex) < 10 * h
    gn = _grad_norm(g, phi)
    smooth = band & (np.abs(ex) > h)  # skip the interface cells' first-order kink
    vol_exact = np.pi * R**2 if dim == 2 else 4 / 3 * np.pi * R**3
    vol = _heaviside_volume(phi.owned, 1.5 * h) * g.cell_volume
    vol_in = _heaviside_volume(f0[own], 1.5 * h) * g.cell_volume
    print(f"\n{dim}D {res}^{dim}: max |phi - d| = {err[near].max() / h:.4f} h within 3h, "
          f"{err[band].max() / h:.4f} h within 10h, {err.max() / h:.4f} h everywhere; "
          f"| |grad phi| - 1 | within 10h: max {np.abs(gn[smooth] - 1).max():.4f}, "
          f"mean {np.abs(gn[smooth] - 1).mean():.2e}; max crossing shift "
          f"{r.stats['max_shift'] / h:.2e} h; smoothed volume rel. error "
          f"{vol / vol_exact - 1:+.2e} "
          f"(of the input {vol_in / vol_exact - 1:+.2e}); stats {r.stats}")
    assert err[near].max() < 0.15 * h
    assert err[band].max() < 0.5 * h
    assert err.max() < 1.5 * h  # first-order far field (the medial axis at the centre)
    assert np.abs(gn[smooth] - 1).max() < 0.1
    assert np.abs(gn[smooth] - 1).mean() < grad_mean
    assert r.stats["max_shift"] < 0.03 * h  # first-order: |grad phi| differs across an edge
    # signs never change, so the water cell count is exact; the smoothed volume is close
    assert int((phi.owned <= 0).sum()) == water_before
    assert abs(vol / vol_exact - 1) < vol_tol
    assert r.stats["iterations"] <= 4


def test_band_clamps_and_matches_full():
    g = Grid((1.0, 1.0), 96)
    full, banded = g.new_field("a"), g.new_field("b")
    f0, exact = _sphere(g)
    full.data[...] = f0
    banded.data[...] = f0
    Reinitializer(g).reinitialize(full)
    Reinitializer(g, band=5).reinitialize(banded)
    cap = 5 * g.h
    assert np.abs(banded.owned).max() <= cap
    # The second-order pass refines the first-order band, so a cell whose first-order value
    # reached the cap stays there even if its second-order distance is a little below it.
    inside = np.abs(full.owned) < cap - 0.1 * g.h
    np.testing.assert_array_equal(banded.owned[inside], full.owned[inside])
    edge = ~inside & (np.abs(full.owned) < cap)
    at_cap = np.abs(banded.owned[edge]) == cap
    assert (at_cap | (banded.owned[edge] == full.owned[edge])).all()
    np.testing.assert_array_equal(np.abs(banded.owned[np.abs(full.owned) >= cap]), cap)
    assert ((banded.owned <= 0) == (full.owned <= 0)).all()


def test_fixed_point_residual():
    """First order: every non-interface cell satisfies the Godunov equation to rounding (a
    converged sweep)."""
    g = Grid((1.0, 0.75), 80)
    rng = np.random.default_rng(3)
    X, Y, _ = g.coordinates(g.cells)
    f = np.zeros(np.broadcast_shapes(X.shape, Y.shape))
    for _ in range(12):  # a random field with several blobs and holes
        a, b, c = rng.uniform(0, 1, 3)
        f += np.cos(2 * np.pi * (3 * a * X + 3 * b * Y) + 6 * c)
    phi = g.new_field("phi")
    phi.data[...] = f - 0.3
    r = Reinitializer(g, order=1)
    r.reinitialize(phi)
    u, h, o = np.abs(phi.data), g.h, g.cells.owned
    k, j, i = o

    def sl(dj, di):
        return u[k, slice(j.start + dj, j.stop + dj), slice(i.start + di, i.stop + di)]

    a = np.minimum(sl(0, -1), sl(0, 1))
    b = np.minimum(sl(-1, 0), sl(1, 0))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    one = lo + h
    two = 0.5 * (lo + hi + np.sqrt(np.maximum(2 * h * h - (hi - lo) ** 2, 0)))
    god = np.where(one <= hi, one, two)
    sign_change = np.zeros(god.shape, bool)
    for dj, di in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        n = phi.data[k, slice(j.start + dj, j.stop + dj), slice(i.start + di, i.stop + di)]
        sign_change |= (n <= 0) != (phi.owned <= 0)
    res = np.abs(god - u[o])[~sign_change]
    print(f"\nrandom field: {sign_change.sum()} interface cells, stats {r.stats}, "
          f"max Godunov residual {res.max():.2e}")
    assert res.max() < 1e-12
    assert np.isfinite(phi.owned).all()
    assert r.stats["iterations"] <= 10


def test_no_interface_and_bounded_iterations():
    g = Grid((1.0, 1.0), 32)
    phi = g.new_field("phi")
    X, Y, _ = g.coordinates(g.cells)
    phi.data[...] = 1.0 + X + 0 * Y  # all air
    before = phi.owned.copy()
    Reinitializer(g).reinitialize(phi)
    np.testing.assert_array_equal(phi.owned, before)
    Reinitializer(g, band=4).reinitialize(phi)
    np.testing.assert_array_equal(phi.owned, np.minimum(before, 4 * g.h))
    # a cap on rounds is enforced rather than looping: one round cannot certify convergence
    f0, _ = _sphere(g)
    phi.data[...] = f0
    with pytest.raises(SolverError, match="did not converge"):
        Reinitializer(g, max_iterations=1).reinitialize(phi)
    with pytest.raises(UsageError):
        Reinitializer(g, band=0)
    phi.data[...] = f0
    phi.owned[0, 3, 4] = np.nan
    with pytest.raises(SolverError, match="non-finite"):
        Reinitializer(g).reinitialize(phi)


def test_second_order_stops_the_interface_drift(tmp_path):
    """A disc of radius 15 h rotated once with BFECC, reinitialised every step (plain level
    set): with first-order fast sweeping the cells next to the interface carry a bias that
    the advection feeds back into the interface, and the disc shrinks; second order keeps
    its area. Measured: order 1 loses 2.6%, order 2 0.014%."""
    import csv

    from conftest import run_hybrid

    loss = {}
    for order in (1, 2):
        out = tmp_path / f"order{order}"
        run_hybrid(["zalesak", "--output", out, "--quiet", "--frames", "1",
                    "--set", "initial.shape=sphere", "--set", "initial.center=[50.0, 75.0]",
                    "--set", "initial.radius=15.0", "--set", "levelset.method=plain",
                    "--set", f"levelset.reinit_order={order}"], timeout=240)
        rows = list(csv.DictReader(open(out / "diagnostics.csv")))
        loss[order] = 1.0 - float(rows[-1]["levelset.volume_ratio"])
    print(f"\ndisc after one revolution, area loss: order 1 {loss[1]:.3%}, order 2 {loss[2]:.3%}")
    assert loss[1] > 0.01  # the drift this guards against is real at first order
    assert abs(loss[2]) < 1e-3


MPI_SCRIPT = r'''
import sys
import numpy as np
from hybrid_mp.core.grid import Grid
from hybrid_mp.interface.reinit import Reinitializer

out = sys.argv[1]
CASES = {
    # name: (size, resolution, periodic, proc_sizes on 2 ranks, centre, radius, band)
    "2d_walls": ((1.0, 1.0), 64, None, (2, 1), (0.47, 0.52), 0.3, None),
    "2d_periodic_x_seam": ((1.0, 0.5), 64, (True, False), (2, 1), (0.05, 0.27), 0.15, None),
    "2d_rank_without_interface": ((1.0, 1.0), 64, None, (2, 1), (0.2, 0.4), 0.12, None),
    "2d_rank_without_interface_band": ((1.0, 1.0), 64, None, (2, 1), (0.2, 0.4), 0.12, 4),
    "2d_split_y_periodic_y": ((0.5, 1.0), 48, (False, True), (1, 2), (0.3, 0.9), 0.2, None),
    "3d_walls": ((1.0, 1.0, 1.0), 32, None, (1, 1, 2), (0.5, 0.45, 0.55), 0.3, None),
    "3d_periodic_z_seam": ((1.0, 1.0, 1.0), 32, (False, False, True), (1, 1, 2),
                           (0.5, 0.5, 0.08), 0.25, None),
    "3d_rank_without_interface": ((1.0, 1.0, 1.0), 32, None, (2, 1, 1),
                                  (0.25, 0.5, 0.5), 0.15, 5),
    "2d_no_interface": ((1.0, 1.0), 32, None, (2, 1), (3.0, 3.0), 0.1, 3),
    # centre None: a random multi-blob field (many interfaces crossing the rank boundary)
    "2d_random_periodic_xy": ((1.0, 1.0), 64, (True, True), (2, 1), None, 0.2, None),
    "3d_random_walls": ((1.0, 1.0, 1.0), 24, None, (1, 2, 1), None, 0.2, None),
}
results = {}
for name, (size, res, periodic, procs, centre, radius, band) in CASES.items():
    from mpi4py import MPI
    nranks = MPI.COMM_WORLD.size
    g = Grid(size, res, periodic=periodic, proc_sizes=procs if nranks > 1 else None)
    phi = g.new_field("phi")
    X, Y, Z = g.coordinates(g.cells)
    coords = (X, Y, Z)[: g.dim]
    r2 = 0.0
    for d, (c, x0) in enumerate(zip(coords, centre or (0.5,) * g.dim)):
        dx = c - x0
        if g.periodic[d]:
            dx = dx - size[d] * np.round(dx / size[d])
        r2 = r2 + dx**2
    phi.data[...] = (r2 - radius**2) * (1.0 + 0.4 * X)
    if centre is None:
        rng = np.random.default_rng(7)
        f = 0.0 * phi.data
        for _ in range(10):
            kvec = rng.integers(1, 4, g.dim) * rng.choice([-1, 1], g.dim)
            arg = sum(2 * np.pi * kk * c / L for kk, c, L in zip(kvec, coords, size))
            f = f + np.cos(arg + rng.uniform(0, 6.3))
        phi.data[...] = f - radius
    r = Reinitializer(g, band=band)
    r.reinitialize(phi)
    assert r.stats["iterations"] <= 8, (name, r.stats)  # terminates, in a few rounds
    # does this rank's block hold an interface cell? (diagnostic for the no-interface cases)
    local_water = bool((phi.owned <= 0).any())
    local_air = bool((phi.owned > 0).any())
    mixed = g.comm.allgather(local_water and local_air)
    parts = g.comm.gather((g.cells.owned_global, phi.owned.copy()), root=0)
    if g.comm.rank == 0:
        full = np.zeros(g.cells.global_shape[::-1])
        for sl, block in parts:
            full[sl] = block
        results[name] = full
        print(name, "ranks", nranks, "mixed blocks", mixed, "stats", r.stats, flush=True)
if MPI.COMM_WORLD.rank == 0:
    np.savez(out, **results)
'''


@pytest.mark.mpi
def test_one_rank_equals_two_ranks(mpi_script, tmp_path):
    run = mpi_script(MPI_SCRIPT, "reinit_mpi.py")
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    log1 = run(nprocs=1, timeout=240, args=(one,))
    log2 = run(nprocs=2, timeout=240, args=(two,))
    print("\n1 rank:\n" + log1 + "2 ranks:\n" + log2)
    a, b = np.load(one), np.load(two)
    assert sorted(a.files) == sorted(b.files) and len(a.files) == 11
    for name in a.files:
        diff = np.abs(a[name] - b[name]).max()
        print(f"{name}: max |phi_1 - phi_2| = {diff:.3e}")
        assert np.isfinite(a[name]).all(), name
        assert diff <= 1e-12, name
    # the cases named so really have a rank whose block is all one sign
    for line in log2.splitlines():
        if "without_interface" in line or "no_interface" in line:
            assert "False" in line.split("mixed blocks")[1].split("stats")[0], line
    # the no-interface case is clamped, not looped
    assert np.abs(a["2d_no_interface"]).max() <= 3 / 32 + 1e-15


def _disc_in_flow(keep, flow, steps, radius_cells):
    """An air disc (phi > 0 inside) advected by BFECC in a steady flow and reinitialised
    every step with keep_interface=keep (None: never); its sharp area over the initial."""
    from hybrid_mp.core.advection import Advector
    from hybrid_mp.interface.phase import dual_air_fraction

    g = Grid((1.0, 1.0), 64, periodic=(True, True))
    h = g.h
    phi = g.new_field("phi")
    X, Y, _ = g.coordinates(g.cells)
    phi.data[...] = radius_cells * h - np.hypot(X - 0.5, Y - 0.5)
    phi.update_ghosts()
    v = g.new_velocity()
    if flow == "strain":  # u = a (x - 1/2), v = -a (y - 1/2): 2% strain a step
        v.set_from(lambda d, X, Y, Z, t: 0.02 * ((X - 0.5) if d == 0 else -(Y - 0.5)), 0.0)
    else:  # translation by (0.13, 0.37) cells a step
        v.set_from(lambda d, X, Y, Z, t: (0.13, 0.37)[d] * h + 0.0 * X, 0.0)
    adv, re = Advector(g, "bfecc", True), Reinitializer(g, band=8.0)

    def area():
        return dual_air_fraction(phi.data, g.cells.owned_offset, g.cells.own_shape, 2).sum()

    a0 = area()
    for _ in range(steps):
        adv.advect_scalar(phi, v, 1.0)
        if keep is not None:
            re.reinitialize(phi, keep_interface=keep)
    return area() / a0


def test_rescaled_interface_cells_keep_a_strained_disc():
    """A disc of radius 10 h in a steady strain, 25 steps: held interface cells keep the
    slope the strain gives them, and the disc grows (measured +0.99%; never reinitialised:
    -0.02%); rescaling them to within 2% of slope 1 takes most of that away (+0.39%). On a
    disc of radius 5 h merely translated, rescaling adds nothing to what holding does
    (+0.71% both after 130 steps): the tolerance keeps it idempotent on a curved distance."""
    held = _disc_in_flow(True, "strain", 25, 10) - 1
    rescaled = _disc_in_flow("rescale", "strain", 25, 10) - 1
    never = _disc_in_flow(None, "strain", 25, 10) - 1
    print(f"\nstrained disc: held {held:+.3%}, rescaled {rescaled:+.3%}, never {never:+.3%}")
    assert held > 0.005  # the drift is real
    assert abs(rescaled) < 0.5 * held
    assert abs(never) < 1e-3
    t_held = _disc_in_flow(True, "translate", 130, 5) - 1
    t_rescaled = _disc_in_flow("rescale", "translate", 130, 5) - 1
    print(f"translated disc, radius 5 h: held {t_held:+.3%}, rescaled {t_rescaled:+.3%}")
    assert abs(t_rescaled - t_held) < 1e-3


BOX_SCRIPT = r'''
import sys
import numpy as np
from mpi4py import MPI
from hybrid_mp.core.grid import Grid
from hybrid_mp.interface.reinit import Reinitializer

n = MPI.COMM_WORLD.size
procs = {1: None, 2: (2, 1, 1), 3: (3, 1, 1)}[n]
g = Grid((1.0, 1.0, 1.0), 24, proc_sizes=procs, ghost=4)  # (fa = 2 divides the offsets)
X, Y, Z = g.coordinates(g.cells)
rng = np.random.default_rng(5)
f = 0.0 * X
for _ in range(8):
    k = rng.integers(1, 4, 3) * rng.choice([-1, 1], 3)
    f = f + np.cos(2 * np.pi * (k[0] * X + k[1] * Y + k[2] * Z) + rng.uniform(0, 6.3))
f = (f - 0.3) / 6.0  # far from a distance: the sweeps and second order have work
# global (x, y, z) cells: across the ranks (exchanges), and on rank 0 only at the x wall
# (no exchange: the box and its reach stay off the other ranks' cells)
BOXES = {"across": ([5, 3, 6], [19, 14, 17]), "rank 0": ([1, 9, 2], [4, 20, 11])}
start = np.array(g.cells.ghost_start)
bad = 0
for (where, (lo, hi)), fa, keep in [(b, fa, k) for b in BOXES.items() for fa in (1, 2)
                                    for k in (True, "rescale")]:
    box = tuple(slice(int(np.clip(lo[d] - start[d], 0, f.shape[2 - d])),
                      int(np.clip(hi[d] - start[d], 0, f.shape[2 - d]))) for d in (2, 1, 0))
    if True:
        fb = tuple(slice(s.start // fa * fa, -(-s.stop // fa) * fa) for s in box)
        region = np.zeros(f.shape, bool)
        region[fb] = True
        region &= np.abs(f) < 0.25  # holes: fixed cells inside the box
        mask = region.astype(np.uint8)
        if fa > 1:  # a block is active when any of its cells is in the region
            m = np.zeros(tuple(-(-s // fa) for s in f.shape), bool)
            for a in range(fa):
                for b in range(fa):
                    for c in range(fa):
                        part = region[a::fa, b::fa, c::fa]
                        m[tuple(slice(0, s) for s in part.shape)] |= part
            mask = m.astype(np.uint8)
        out = []
        for use_box in (False, True):
            phi = g.new_field("phi")
            phi.data[...] = f
            if use_box:  # nothing beyond the box and the ghost width may be read
                wide = tuple(slice(max(s.start - g.ghost, 0), s.stop + g.ghost) for s in fb)
                keepv = phi.data[wide].copy()
                phi.data[...] = np.nan
                phi.data[wide] = keepv
            r = Reinitializer(g, band=8)
            for _ in range(2):
                r.reinitialize(phi, keep_interface=keep, active=(fa, mask),
                               box=fb if use_box else None)
            stats = dict(r.stats)
            act = np.repeat(np.repeat(np.repeat(mask, fa, 0), fa, 1), fa, 2)[
                tuple(slice(0, s) for s in f.shape)].astype(bool)
            own = act[g.cells.owned]
            out.append((phi.owned.copy(), stats, own))
        (a, sa, own), (b, sb, _) = out
        same = bool(np.array_equal(a[own], b[own])) and sa == sb
        moved = MPI.COMM_WORLD.allreduce(int((a[own] != f[g.cells.owned][own]).sum()))
        ok = MPI.COMM_WORLD.allreduce(int(not same))
        if MPI.COMM_WORLD.rank == 0:
            print(f"{where}, fa {fa} keep {keep}: box == whole block on {n} ranks: {ok == 0}; "
                  f"cells moved {moved}; stats {sa}", flush=True)
        bad += ok
sys.exit(1 if bad else 0)
'''


@pytest.mark.mpi
@pytest.mark.parametrize("nprocs", [1, 2, 3])
def test_a_box_gives_the_whole_blocks_values_bit_for_bit(mpi_script, nprocs):
    """reinitialize(..., box=): the active cells of a box across the rank boundaries, and of
    one on rank 0 only (its ghost refreshes then skip the exchange), with holes of inactive
    cells inside them, per cell and per block of 2, get the values and stats of the
    whole-block reinitialisation bit for bit, with every cell farther than the ghost width
    from the box NaN (so none of them is read)."""
    run = mpi_script(BOX_SCRIPT, "reinit_box.py")
    log = run(nprocs=nprocs, timeout=240)
    print(log)
    assert log.count("box == whole block on") == 8 and "False" not in log
    assert all(int(line.split("cells moved ")[1].split(";")[0]) > 50
               for line in log.splitlines() if "cells moved" in line)
