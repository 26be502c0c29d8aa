"""The matrix-free viscous operator (viscosity.matrix = "none") per call, at one rank's share
of the 128^3 bubble on 2 ranks (128 x 128 x 64 cells, walls all round, random mu and rho):
its product against a memory-bandwidth floor, its diagonal, one solve. One process, best of
9 (5, 3) calls; runs on any tree that has `Viscosity(..., matrix="none")`:

    python bench/bench_viscous_product.py
    PYTHONPATH=OLD/src python bench/bench_viscous_product.py   # another tree's

The floor: the bytes the product moves if every array it reads or writes passes once per
component (U, A, B, mu, the two edge arrays, 1/rho, x, y, and x copied into the ghosted
arrays) at the bandwidth of a = b + c on vectors of the operator's size.
"""

import time

import numpy as np

from hybrid_mp.core.grid import Grid
from hybrid_mp.flow.viscosity import Viscosity, explicit_limit


def best(fn, n=9):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main():
    g = Grid((1.0, 1.0, 0.5), 128)
    walls = {f"{a}_{s}": "no-slip" for a in "xyz" for s in ("lower", "upper")}
    visc = Viscosity(g, walls, scheme="implicit", matrix="none")
    rng = np.random.default_rng(3)
    mu = g.new_field("mu")
    mu.owned[...] = rng.uniform(1, 10, mu.owned.shape)
    mu.update_ghosts()
    inv_rho = [1.0 / rng.uniform(100, 1000, g.faces[d].array_shape) for d in range(3)]
    dt = 3 * explicit_limit(g.h, 3, 0.1)
    vel = g.new_velocity(boundary=walls)
    for c in vel.components:
        c.owned[...] = rng.standard_normal(c.owned.shape)
    vel.update_ghosts()
    visc._assemble(mu.data, inv_rho, dt)
    x, y = visc.A.createVecs()
    x.getArray()[...] = rng.standard_normal(x.getLocalSize())
    n = x.getLocalSize()
    a, b, c = np.empty(n), rng.random(n), rng.random(n)
    t = best(lambda: np.add(b, c, out=a))
    bw = 24 * n / t
    print(f"faces {n}; a = b + c: {t * 1e3:.2f} ms, {bw / 1e9:.1f} GB/s")
    face = sum(np.prod(g.faces[d].array_shape) for d in range(3)) * 8
    cell = np.prod(g.cells.array_shape) * 8
    moved = 3 * face + 9 * cell + face + 4 * 8 * n
    print(f"product: {moved / 1e6:.0f} MB if each array passes once a component -> floor "
          f"{moved / bw * 1e3:.1f} ms")
    t = best(lambda: visc.A.mult(x, y))
    print(f"A.mult {t * 1e3:.2f} ms ({t * bw / moved:.1f}x the floor)")
    diag = x.duplicate()
    print(f"getDiagonal {best(lambda: visc.A.getDiagonal(diag), 5) * 1e3:.2f} ms")
    t = best(lambda: visc.apply(vel, mu.data, inv_rho, dt), 3)
    print(f"apply (one solve, rtol 1e-8) {t * 1e3:.1f} ms, {visc.stats['iterations']} iterations")


if __name__ == "__main__":
    main()
