"""The bubble probe's sharp measure and the extremum fit of the Hysing figures."""

import math

import numpy as np
import pytest

from hybrid_mp.core.grid import Grid
from hybrid_mp.interface.phase import _simplex_positive, dual_air_fraction


def test_simplex_fraction_matches_sampling():
    """The exact fraction of a triangle / tetrahedron where a linear function is > 0 (every
    sign pattern) against 200,000 random barycentric samples."""
    rng = np.random.default_rng(3)
    for dim in (2, 3):
        for _ in range(12):
            v = rng.normal(size=dim + 1)
            w = rng.dirichlet(np.ones(dim + 1), size=200_000)
            sampled = float(((w @ v) > 0).mean())
            exact = float(_simplex_positive(np.sort(v)[None], dim)[0])
            assert abs(exact - sampled) < 4e-3, (dim, v, exact, sampled)


@pytest.mark.parametrize("dim", [2, 3])
def test_sharp_volume_of_a_ball_converges_at_second_order(dim):
    """The air volume of a ball (phi > 0 inside, a signed distance) from the dual cells'
    simplex fractions: the error falls about 4x when h halves."""
    errors = []
    for res in ((20, 40) if dim == 2 else (12, 24)):
        g = Grid((1.0,) * dim, res)
        phi = g.new_field("phi")
        X, Y, Z = g.coordinates(g.cells)
        c = (0.47, 0.52, 0.5)
        r = np.sqrt(sum((x - c0) ** 2 for x, c0 in zip((X, Y, Z)[:dim], c)))
        phi.data[...] = 0.3 - r
        vol = dual_air_fraction(phi.data, g.cells.owned_offset, g.cells.own_shape, dim).sum() \
            * g.cell_volume
        exact = math.pi * 0.09 if dim == 2 else 4.0 / 3.0 * math.pi * 0.027
        errors.append(abs(vol / exact - 1))
    assert errors[1] < errors[0] / 3, errors
    assert errors[1] < (2e-3 if dim == 2 else 1e-2), errors


@pytest.mark.parametrize("dim", [2, 3])
def test_dual_fraction_equals_every_box_through_the_simplices(dim):
    """dual_air_fraction sends only the boxes the interface cuts through the simplices: the
    result equals all boxes through them, bit for bit, on a field with whole-air, whole-water
    and cut boxes (and zeros, which count as water)."""
    from hybrid_mp.interface.phase import _KUHN

    rng = np.random.default_rng(7)
    shape = (1, 9, 11) if dim == 2 else (7, 9, 11)
    a = np.round(rng.normal(size=shape) + np.linspace(-2, 2, shape[2]), 1)
    own = (shape[2] - 1, shape[1] - 1, shape[0] - 1 if dim == 3 else 1)
    got = dual_air_fraction(a, (0, 0, 0), own, dim)
    nx, ny, nz = own
    total = 0.0
    for simplex in _KUHN[dim]:
        s = np.sort(np.stack([a[dz:dz + nz, dy:dy + ny, dx:dx + nx] for dx, dy, dz in simplex],
                             axis=-1), axis=-1)
        total = total + _simplex_positive(s, dim)
    want = total / len(_KUHN[dim])
    assert np.array_equal(got, want)
    assert (got == 1).any() and (got == 0).any() and ((got > 0) & (got < 1)).any()


def test_parabola_vertex_of_a_flat_noisy_maximum():
    """Samples of a flat maximum with noise of the size of its flatness: the parabola's vertex
    is far nearer the true one than the largest sample, in time and value."""
    from hybrid_mp.validation import parabola_extremum

    rng = np.random.default_rng(5)
    t = np.arange(0.0, 2.0, 0.01)
    y = 0.24 - 0.05 * (t - 0.921) ** 2 + rng.normal(scale=5e-5, size=t.size)
    i = int(np.argmax(y))
    tf, yf = parabola_extremum(t, y, i, 0.1)
    assert abs(tf - 0.921) < 0.01 and abs(tf - 0.921) < abs(t[i] - 0.921) + 1e-12
    assert abs(yf - 0.24) < 3e-5
    tm, ym = parabola_extremum(t, -y, int(np.argmin(-y)), 0.1)  # a minimum the same way
    assert abs(tm - tf) < 1e-12 and abs(ym + yf) < 1e-12


def test_contour_length_of_a_circle_and_a_saddle():
    """probes.contour_length (the 2D circularity's perimeter, marching squares over the
    quads with corners on both sides): a circle's 2 pi R within 0.2% at 12 cells a radius,
    the owned quads only (a quad whose lower-left corner is a ghost adds nothing), and a
    saddle quad's two segments."""
    from hybrid_mp.core.probes import contour_length

    h, R, n = 0.1, 1.2, 40
    x = (np.arange(n + 2) - 0.5) * h - 0.5 * n * h  # one ghost either side
    X, Y = np.meshgrid(x, x, indexing="xy")
    phi = (np.hypot(X, Y) - R)[None]
    length = contour_length(phi, (1, 1, 0), (n, n, 1), h)
    assert abs(length / (2 * np.pi * R) - 1) < 2e-3
    # the right half of the block as owned: half the circle (one column of quads either way)
    half = contour_length(phi, (1 + n // 2, 1, 0), (n // 2, n, 1), h)
    assert abs(half / length - 0.5) < 0.05
    # one saddle quad, corners + - / - +, crossed at its edges' midpoints: two segments of
    # sqrt(1/2) h whichever corners they cut off
    q = np.array([[[1.0, -1.0], [-1.0, 1.0]]])
    q = np.pad(q, ((0, 0), (0, 1), (0, 1)), mode="edge")  # the quad's upper corners: ghosts
    assert np.isclose(contour_length(q, (0, 0, 0), (1, 1, 1), h), 2 * np.sqrt(0.5) * h)
