"""Numba kernel of `grid.Field.fill_wall_ghosts`: the wall-mirror planes of a ghosted array."""

from hybrid_mp.kernels import jit


@jit
def fill_planes(a, axis, dst, src, sign):
    """a[..., dst[p], ...] = sign[p] * a[..., src[p], ...] along numpy `axis`, for p in order;
    src[p] < 0 sets the plane dst[p] to 0.0 instead. Per row of the other two axes the planes
    are done in the listed order, so the result is that of the plane copies done one by one
    (the planes written are ghosts, read ones are inside, as `Field.fill_wall_ghosts` lists)."""
    nz, ny, nx = a.shape
    m = dst.shape[0]
    if axis == 0:
        for p in range(m):
            d, s, c = dst[p], src[p], sign[p]
            for j in range(ny):
                for i in range(nx):
                    a[d, j, i] = 0.0 if s < 0 else c * a[s, j, i]
    elif axis == 1:
        for k in range(nz):
            for p in range(m):
                d, s, c = dst[p], src[p], sign[p]
                for i in range(nx):
                    a[k, d, i] = 0.0 if s < 0 else c * a[k, s, i]
    else:
        for k in range(nz):
            for j in range(ny):
                for p in range(m):
                    d, s = dst[p], src[p]
                    a[k, j, d] = 0.0 if s < 0 else sign[p] * a[k, j, s]
