"""Refinement mask (grid.levels > 0): leaf grid, transfers, mask, whole runs on 1 and 2 ranks."""

import numpy as np
import pytest
from conftest import checkpoint, run_hybrid
from test_output import arrays, read_xdmf


def leaf_checkpoint(outdir, name="phi_leaf"):
    return checkpoint(outdir)["fields"][name]


def last_row(outdir):
    import csv

    with open(outdir / "diagnostics.csv") as f:
        return list(csv.DictReader(f))[-1]


# -- in-process, one rank -----------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
def test_refined_grid_shares_the_partition(dim):
    from hybrid_mp.core.grid import Grid

    g = Grid((1.0,) * (dim - 1) + (0.5,), 8, ghost=3)  # ghost_width(CFL 1)
    assert g.refined(0) is g
    leaf = g.refined(2)
    # the leaf ghost is what a leaf back-trace of CFL 1 (base) needs: ghost_width(4) = 6
    assert leaf.h == g.h / 4 and leaf.levels == 2 and leaf.ghost == 6
    # leaf refreshes mirror 2 layers beyond walls (what the leaf kernels read), or all
    assert g.wall_depth is None and leaf.wall_depth == 2
    a = leaf.new_field("a")
    a.owned[...] = np.random.default_rng(1).random(a.owned.shape)
    a.update_ghosts()
    lo = a.layout.owned_offset[0]
    assert np.array_equal(a.data[..., lo - 2:lo], a.data[..., lo:lo + 2][..., ::-1])
    assert not a.data[..., : lo - 2].any()
    a.fill_wall_ghosts(depth=leaf.ghost)
    assert np.array_equal(a.data[..., :lo], a.data[..., lo:2 * lo][..., ::-1])
    for d in range(dim):
        assert leaf.n[d] == 4 * g.n[d]
        assert np.array_equal(leaf.ranges[d], 4 * g.ranges[d])
        assert leaf.cells.own_start[d] == 4 * g.cells.own_start[d]
        assert leaf.cells.own_shape[d] == 4 * g.cells.own_shape[d]


@pytest.mark.parametrize("dim", [2, 3])
def test_transfers_are_exact_for_linear_fields(dim):
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.refinement import Refinement

    g = Grid((1.0,) * dim, 8, ghost=2)
    r = Refinement(g, 1)
    leaf = r.leaf
    lin = lambda d, X, Y, Z, t: 0.3 + (d + 1) * X - 0.5 * Y + (0.25 * Z if dim == 3 else 0)  # noqa
    vel, lvel = g.new_velocity(), leaf.new_velocity()
    vel.set_from(lin, 0.0)
    r.prolong(vel, lvel)
    for d in range(dim):
        X, Y, Z = leaf.coordinates(leaf.faces[d], ghosted=False)
        inner = [slice(None)] * 3
        inner[2 - d] = slice(1, -1)  # wall faces: zero normal velocity (the ghost rule)
        inner = tuple(inner)
        exact = np.broadcast_to(lin(d, X, Y, Z, 0), lvel[d].owned.shape)
        assert np.allclose(lvel[d].owned[inner], exact[inner], atol=1e-13)
    # restriction: the value at the base centres
    phi_l, phi_b = leaf.new_field("phi_leaf"), g.new_field("phi")
    X, Y, Z = leaf.coordinates(leaf.cells)
    phi_l.data[...] = X - 0.4 + 0 * Y + 0 * Z
    r.restrict(phi_l, phi_b)
    Xb, Yb, Zb = g.coordinates(g.cells, ghosted=False)
    assert np.allclose(phi_b.owned, Xb - 0.4 + 0 * Yb + 0 * Zb, atol=1e-14)
    # water fraction and face coefficients of a plane x = 0.4 (water below): volume fractions
    hw = r.water_fraction(phi_l)[g.cells.owned]
    assert np.allclose(hw[..., 1], 1.0) and np.allclose(hw[..., 5], 0.0)
    assert np.allclose(hw[..., 3], 0.2, atol=0.03)  # cell [0.375, 0.5]: 1/5 of it is water
    beta = r.face_coefficients(phi_l, 1000.0, 1.0)
    own = g.faces[0].owned
    b = beta[0][own]
    assert np.allclose(b[..., 1], 1e-3) and np.allclose(b[..., 6], 1.0)
    assert 1e-3 < b[..., 3].min() and b[..., 4].max() < 1.0


def test_mask_covers_the_interface_and_clamps_outside():
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.refinement import Refinement

    g = Grid((1.0, 1.0), 16, ghost=2)
    r = Refinement(g, 2, band=3.0, dilate=1, cap=8.0)
    leaf = r.leaf
    phi = leaf.new_field("phi_leaf")
    X, Y, Z = leaf.coordinates(leaf.cells)
    phi.data[...] = np.sqrt((X - 0.5) ** 2 + (Y - 0.5) ** 2) - 0.25
    n = r.update(phi)
    # about 2 pi r / h = 25 base cells along the circle, a band about 5 cells wide
    assert 60 < n < 160
    Xb, Yb, _ = g.coordinates(g.cells, ghosted=False)
    dist = np.abs(np.sqrt((Xb - 0.5) ** 2 + (Yb - 0.5) ** 2) - 0.25)[0]
    assert r.mask[0][dist < 0.5 * g.h].all()
    assert not r.mask[0][dist > 3 * g.h].any()
    r.clamp(phi)
    out = np.repeat(np.repeat(r.mask[0] == 0, 4, axis=0), 4, axis=1)
    assert np.all(np.abs(phi.owned[0][out]) == r.cap)
    assert np.all(np.abs(phi.owned[0][~out]) <= r.cap + 4 * g.h)


@pytest.mark.parametrize("dim,levels,tile", [(2, 0, 2), (3, 0, 2), (2, 1, 2), (2, 2, 2), (2, 2, 4), (2, 3, 2),
                                             (3, 1, 2), (3, 2, 2), (3, 2, 4)])
def test_masked_kernels_agree_with_unmasked_on_the_mask(dim, levels, tile):
    """The prolongation, the three advection schemes and the reinitialisation restricted to
    the nested masks (tiles of `tile` leaf cells) give the unmasked values on the masked
    cells (bit for bit) and leave the cells outside the mask untouched; the mask holds the
    advected interface (it does not lag)."""
    from hybrid_mp.core.advection import Advector, ghost_width
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.phase import water_volume
    from hybrid_mp.interface.refinement import Refinement
    from hybrid_mp.interface.reinit import Reinitializer

    # levels = 0: the band mask of the uniform grid (Interface.mask), tiles of one cell
    g = Grid((1.0,) * dim, 16 if levels else 32, ghost=ghost_width(1.0))
    r = Refinement(g, levels, dilate=1, nested=4, tile=tile)
    assert r.tile == min(tile, 2 ** levels)
    leaf = r.leaf
    phi = leaf.new_field("phi_leaf")
    X, Y, Z = leaf.coordinates(leaf.cells)
    phi.data[...] = np.sqrt((X - 0.4) ** 2 + (Y - 0.45) ** 2
                            + ((Z - 0.5) ** 2 if dim == 3 else 0)) - 0.2
    phi.update_ghosts()
    Reinitializer(leaf, band=8).reinitialize(phi)
    r.update(phi)
    r.clamp(phi)
    vel = g.new_velocity()
    vel.set_from(lambda d, X, Y, Z, t: (np.sin(3 * Y + 1) + 0.3 * Z) if d == 0
                 else (0.8 * np.cos(2 * X) if d == 1 else 0.5 * X), 0.0)
    dt = 1.0 * g.h / vel.max_component()  # CFL 1 on the base grid, as the level-set stage
    full, part = leaf.new_velocity("full"), leaf.new_velocity("part")
    r.prolong(vel, full)
    r.prolong(vel, part, masked=True)
    t = r.tile
    fz = t if dim == 3 else 1

    def on_leaf(blocks):
        b = blocks[:-1, :-1, :-1]
        return np.repeat(np.repeat(np.repeat(b, fz, 0), t, 1), t, 2).astype(bool)

    for d in range(dim):  # faces of the widest mask (the lower face of each of its cells)
        cells = on_leaf(r.blocks[-1])[leaf.cells.owned]
        sl = tuple(slice(0, n) for n in cells.shape)
        assert np.array_equal(part[d].owned[sl][cells], full[d].owned[sl][cells])
    inside = on_leaf(r.blocks[0])[leaf.cells.owned]
    assert 0.05 < inside.mean() < 0.6
    for scheme, passes in (("semi-lagrangian", 1), ("maccormack", 2), ("bfecc", 3)):
        a, b = leaf.new_field("a"), leaf.new_field("b")
        a.data[...] = phi.data
        b.data[...] = phi.data
        Advector(leaf, scheme).advect_scalar(a, full, dt)
        adv = Advector(leaf, scheme)
        adv.advect_scalar(b, part, dt, active=(t, r.blocks[:passes]))
        assert np.array_equal(b.owned[inside], a.owned[inside]), scheme
        assert inside[np.abs(a.owned) < 1.5 * leaf.h].all(), scheme  # the new interface
        assert np.array_equal(b.owned[~inside], phi.owned[~inside]), scheme
        assert adv.stats["points"] == inside.sum() == r.leaf_cells(0)
        # reinitialisation: outside the mask the unmasked one computes distances that the
        # clamp then overwrites; the masked one takes the clamped values there as boundary
        # data. The mask holds the band (|phi| < 3 leaf cells) of the new interface, so
        # within it both agree; beyond, near the mask's edge, they may differ a little
        # (measured: equal below 5.4 leaf cells, at most 0.07 leaf cells apart; cap 8)
        Reinitializer(leaf, band=8).reinitialize(a, keep_interface=True)
        Reinitializer(leaf, band=8).reinitialize(b, keep_interface=True, active=(t, r.blocks[0]))
        near = inside & (np.abs(a.owned) < r.band)
        assert np.abs(b.owned[near] - a.owned[near]).max() <= 1e-12, scheme
        assert np.abs(b.owned[inside] - a.owned[inside]).max() <= 0.25 * leaf.h, scheme
        r.clamp(a)
        r.clamp(b)
        assert np.abs(b.owned[~inside] - a.owned[~inside]).max() <= 1e-12, scheme
    v = water_volume(phi)
    assert abs(r.water_volume(phi) - v) <= 1e-12 * v


# -- whole runs ---------------------------------------------------------------------------
ZALESAK = ["zalesak", "--frames", "1", "--quiet"]


def test_zalesak_on_a_coarse_base_matches_the_uniform_leaf_grid(tmp_path):
    """Area loss after one revolution with a base grid 1 and 2 levels coarser than the leaf
    stays within 1.5x of the uniform leaf grid's (plus 0.5% absolute for tiny losses)."""
    losses = {}
    for res, levels in ((100, 0), (50, 1), (25, 2)):
        out = tmp_path / f"z{res}-{levels}"
        run_hybrid([*ZALESAK, "--set", f"grid.resolution={res}", "--set", f"grid.levels={levels}",
                    "--output", out])
        losses[levels] = abs(1.0 - float(last_row(out)["levelset.volume_ratio"]))
    print("zalesak leaf 100 area loss by levels:", losses)
    for levels in (1, 2):
        assert losses[levels] <= 1.5 * losses[0] + 0.005


@pytest.mark.mpi
def test_one_and_two_ranks_agree_with_levels_and_output_has_the_mask(tmp_path):
    args = [*ZALESAK, "--set", "grid.resolution=32", "--set", "grid.levels=1", "--t-end", "60"]
    run_hybrid([*args, "--output", tmp_path / "one"])
    run_hybrid([*args, "--output", tmp_path / "two"], nprocs=2)
    a, b = leaf_checkpoint(tmp_path / "one"), leaf_checkpoint(tmp_path / "two")
    assert a.shape == (1, 64, 64)
    print("max |dphi_leaf| 1 vs 2 ranks:", np.abs(a - b).max())
    assert np.abs(a - b).max() <= 1e-10
    series = read_xdmf(tmp_path / "two" / "zalesak.xdmf")
    img = series[max(series)]["fluid"]
    assert img.GetDimensions() == (33, 33, 2)  # base nodes
    mask = arrays(img)["refinement"]
    assert mask.shape == (32 * 32,) and set(np.unique(mask)) == {0.0, 1.0}
    assert 0 < mask.sum() < 0.6 * mask.size


@pytest.mark.mpi
def test_rising_bubble_runs_with_levels_on_two_ranks(tmp_path):
    out = tmp_path / "rb"
    run_hybrid(["rising-bubble", "--set", "grid.resolution=16", "--set", "grid.levels=1",
                "--steps", "4", "--quiet", "--output", out], nprocs=2, timeout=240)
    row = last_row(out)
    assert int(row["step"]) == 4 and abs(float(row["levelset.volume_ratio"]) - 1) < 0.01
    assert int(row["levelset.refined_cells"]) > 0


def test_levels_out_of_range_is_one_line_error(tmp_path):
    proc = run_hybrid([*ZALESAK, "--set", "grid.levels=8", "--output", tmp_path / "c"],
                      check=False)
    assert proc.returncode == 2 and "grid.levels" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("method", ["plain", "particle"])
def test_uniform_grid_band_restriction_keeps_the_narrow_band(tmp_path, monkeypatch, method):
    """grid.levels = 0: the level set advected and reinitialised in the band only (the mask on
    the base grid, `Interface.mask`) against the whole grid (LevelSet.MASKED = False, as
    before): 60 steps of Zalesak's disk give the same phi within 1.5 cells of the interface
    (measured: bit for bit) and the same area, with the work restricted to the band."""
    from conftest import simulate

    from hybrid_mp.interface.levelset import LevelSet

    sets = ["grid.resolution=50", f"levelset.method={method}", "output.frames=1"]
    runs = {}
    for masked in (False, True):
        monkeypatch.setattr(LevelSet, "MASKED", masked)
        runs[masked] = simulate("zalesak", tmp_path / f"m{masked}", sets=sets, steps=60)
    full, band = (runs[k].state.interface for k in (False, True))
    assert full.mask is None and band.mask is not None and band.refinement is None
    h = full.base.h
    a, b = full.phi.owned, band.phi.owned
    near = np.abs(a) < 1.5 * h
    diff = np.abs(a - b)[near].max() / h
    cells = band.mask.active_cells / a.size
    ratio = [r.figures()["levelset.volume_ratio"] for r in (runs[False], runs[True])]
    print(f"{method}: max |phi_band - phi_full| within 1.5 h: {diff:.2e} h; band cells "
          f"{100 * cells:.1f}% of the grid; area ratio {ratio[0]:.6f} (full) {ratio[1]:.6f}")
    assert diff <= 1e-12
    assert abs(ratio[0] - ratio[1]) <= 1e-12
    assert cells < 0.25
    # outside the band phi is its clamped sign
    outside = band.mask.tile_mask == 0
    assert np.all(np.abs(b[outside]) == band.mask.cap)


@pytest.mark.parametrize("dim, levels", [(2, 1), (3, 1), (3, 2)])
def test_face_coefficients_equal_their_definition_bit_for_bit(dim, levels):
    """refinement.face_coefficients (H once for all axes, the dual cells' means by explicit
    adds) equals the definition written out: per axis H of the dual cells' leaf cells and
    numpy's mean over each block; water_fraction likewise; heaviside_water equals its formula
    on every cell (band, clip, exactly +-1.5 h, NaN) of arrays and views."""
    from hybrid_mp.core.grid import Grid
    from hybrid_mp.interface.interface import Interface
    from hybrid_mp.interface.phase import HALF_WIDTH, heaviside_water
    from hybrid_mp.interface.refinement import _blocks, face_coefficients, water_fraction

    def formula(phi, h):
        p = np.clip(phi / (HALF_WIDTH * h), -1.0, 1.0)
        return 0.5 * (1.0 - p - np.sin(np.pi * p) / np.pi)

    base = Grid([0.4] * dim, 16)
    leaf = Interface(base, levels=levels).phi_leaf
    h, f = leaf.grid.h, 2**levels
    X = leaf.grid.coordinates(leaf.layout)
    rng = np.random.default_rng(4)
    phi = X[1] - 0.15 + 0.02 * np.sin(30 * X[0]) + rng.normal(0, 0.3 * h, leaf.data.shape)
    leaf.data[...] = np.clip(phi, -8 * h, 8 * h)
    leaf.data.flat[:4] = [1.5 * h, -1.5 * h, 0.0, np.nextafter(1.5 * h, 0)]
    leaf.update_ghosts()
    got = face_coefficients(base, leaf, 1000.0, 1.2)
    lay = leaf.layout
    o, n = lay.owned_offset, lay.own_shape
    for d in range(dim):
        sl = [slice(o[e], o[e] + n[e]) for e in range(3)][::-1]
        sl[2 - d] = slice(o[d] - f // 2, o[d] + n[d] + f // 2)
        theta = _blocks(formula(leaf.data[tuple(sl)], h), f, dim).mean(axis=(1, 3, 5))
        t = base.new_field("t", base.faces[d])
        t.owned[...] = theta[tuple(slice(0, m) for m in base.faces[d].own_shape[::-1])]
        t.update_ghosts()
        np.testing.assert_array_equal(got[d], 1.0 / (t.data * 1000.0 + (1.0 - t.data) * 1.2))
    w = base.new_field("w")
    w.owned[...] = _blocks(formula(leaf.owned, h), f, dim).mean(axis=(1, 3, 5))
    w.update_ghosts()
    np.testing.assert_array_equal(water_fraction(base, leaf), w.data)
    z = leaf.data.copy()
    z.flat[4] = np.nan
    for a in (z, z[..., 1:], z[0]):
        np.testing.assert_array_equal(heaviside_water(a, h), formula(a, h))


def test_pad_edge_is_numpys_edge_pad():
    """grid.pad_edge (the mask's block arrays, cells_beside_faces, phase._rows_beside)
    returns np.pad(mode="edge")'s array: values, corners, dtype, on degenerate axes too."""
    from hybrid_mp.core.grid import pad_edge

    rng = np.random.default_rng(3)
    for shape in ((1, 12, 7), (5, 6, 7), (1, 1, 4)):
        a = rng.standard_normal(shape)
        for widths in (((0, 0), (0, 0), (1, 1)), ((0, 0), (1, 1), (0, 0)), ((0, 1),) * 3,
                       ((2, 1), (0, 3), (1, 2))):
            for arr in (a, a > 0):
                got, want = pad_edge(arr, widths), np.pad(arr, widths, mode="edge")
                assert got.dtype == want.dtype
                assert np.array_equal(got, want)


@pytest.mark.parametrize("dim", [2, 3])
def test_cells_beside_one_face_are_the_arrays_values(dim):
    """Grid.cells_beside_face (the flow's fastest-face figures) reads what
    cells_beside_faces puts at that face, at every face of every axis, edges included."""
    from hybrid_mp.core.grid import Grid

    g = Grid((1.0,) * (dim - 1) + (0.5,), 6, ghost=2)
    a = np.random.default_rng(5).standard_normal(g.cells.ghost_shape[::-1])
    for d in range(dim):
        below, above = g.cells_beside_faces(a, d)
        for idx in np.ndindex(below.shape):
            assert g.cells_beside_face(a, d, idx) == (below[idx], above[idx])
