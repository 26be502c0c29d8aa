"""Numba kernels of the SPH <-> level-set conversion (`conversion.transfer`)."""

import math

from hybrid_mp.kernels import kernel
from hybrid_mp.kernels.clusters import _find, _union
from hybrid_mp.kernels.sph import _w


@kernel
def splat(pos, volume, support, n, org, h, out):
    """Seed eq. 14: out[k, j, i] += V_p W(x_ijk - x_p, H_p) over the cells within each
    bubble's support (cell (i, j, k) of the block at org + (i, j, k) h; 2D blocks are one cell
    thick and bubbles stay spheres). The cells a flood fill from the cells holding bubbles
    would reach are exactly these."""
    nz, ny, nx = out.shape
    for p in range(n):
        H = support[p]
        lo0 = max(0, int(math.floor((pos[p, 0] - H - org[0]) / h)))
        hi0 = min(nx - 1, int(math.ceil((pos[p, 0] + H - org[0]) / h)))
        lo1 = max(0, int(math.floor((pos[p, 1] - H - org[1]) / h)))
        hi1 = min(ny - 1, int(math.ceil((pos[p, 1] + H - org[1]) / h)))
        lo2, hi2 = 0, 0
        if nz > 1:
            lo2 = max(0, int(math.floor((pos[p, 2] - H - org[2]) / h)))
            hi2 = min(nz - 1, int(math.ceil((pos[p, 2] + H - org[2]) / h)))
        for k in range(lo2, hi2 + 1):
            dz = org[2] + k * h - pos[p, 2] if nz > 1 else 0.0
            for j in range(lo1, hi1 + 1):
                dy = org[1] + j * h - pos[p, 1]
                for i in range(lo0, hi0 + 1):
                    dx = org[0] + i * h - pos[p, 0]
                    out[k, j, i] += volume[p] * _w(dx * dx + dy * dy + dz * dz, H)


@kernel
def air_pieces(phi, band_width, parent, label):
    """The pockets `interface.pockets.find_pockets` would make of one block that holds no
    open air (`transfer.eq14_pieces`): the air cells (phi > 0) joined across faces (a
    union-find, each piece labelled by its smallest flat index), then two layers of growth
    into the smeared band (-band_width < phi <= 0), each band cell taking the smallest label
    of a face neighbour labelled before that layer; label -1 elsewhere. parent, label: flat
    int64 scratch and result, phi.size long."""
    nz, ny, nx = phi.shape
    n = nz * ny * nx
    for a in range(n):
        parent[a] = a
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                if phi[k, j, i] <= 0.0:
                    continue
                a = (k * ny + j) * nx + i
                if i > 0 and phi[k, j, i - 1] > 0.0:
                    _union(parent, a, a - 1)
                if j > 0 and phi[k, j - 1, i] > 0.0:
                    _union(parent, a, a - nx)
                if k > 0 and phi[k - 1, j, i] > 0.0:
                    _union(parent, a, a - nx * ny)
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                a = (k * ny + j) * nx + i
                label[a] = _find(parent, a) if phi[k, j, i] > 0.0 else -1
    for layer in range(2):  # parent holds the labels before this layer
        for a in range(n):
            parent[a] = label[a]
        for k in range(nz):
            for j in range(ny):
                for i in range(nx):
                    a = (k * ny + j) * nx + i
                    v = phi[k, j, i]
                    if parent[a] >= 0 or v > 0.0 or v <= -band_width:
                        continue
                    best = -1
                    for b, ok in ((a - 1, i > 0), (a + 1, i < nx - 1), (a - nx, j > 0),
                                  (a + nx, j < ny - 1), (a - nx * ny, k > 0),
                                  (a + nx * ny, k < nz - 1)):
                        if ok and parent[b] >= 0 and (best < 0 or parent[b] < best):
                            best = parent[b]
                    label[a] = best
