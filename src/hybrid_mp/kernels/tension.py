"""Numba kernel of `surface_tension.curvature`: the same central differences in the same
order as the numpy form it replaced (no FMA, the same libm pow), so the same bits; one pass
instead of some 30 array operations on the ghosted block (0.5 ms a step at 40 x 80)."""

from hybrid_mp.kernels import kernel


@kernel
def curvature(a, out, two_h, h2, four_h2, lo, hi):
    """out[interior] = div(grad a / |grad a|) clipped to [lo, hi]; the interior is the ghosted
    block less its outer layer (in z too when the block has more than one plane)."""
    nz, ny, nx = a.shape
    z0 = 1 if nz > 1 else 0
    for k in range(z0, nz - z0):
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                p = a[k, j, i]
                e, w, n, s = a[k, j, i + 1], a[k, j, i - 1], a[k, j + 1, i], a[k, j - 1, i]
                px = (e - w) / two_h
                py = (n - s) / two_h
                pxx = (e - 2 * p + w) / h2
                pyy = (n - 2 * p + s) / h2
                pxy = (a[k, j + 1, i + 1] - a[k, j + 1, i - 1] - a[k, j - 1, i + 1]
                       + a[k, j - 1, i - 1]) / four_h2
                if z0:
                    u, d = a[k + 1, j, i], a[k - 1, j, i]
                    pz = (u - d) / two_h
                    pzz = (u - 2 * p + d) / h2
                    pxz = (a[k + 1, j, i + 1] - a[k + 1, j, i - 1] - a[k - 1, j, i + 1]
                           + a[k - 1, j, i - 1]) / four_h2
                    pyz = (a[k + 1, j + 1, i] - a[k + 1, j - 1, i] - a[k - 1, j + 1, i]
                           + a[k - 1, j - 1, i]) / four_h2
                    num = (pxx * (py * py + pz * pz) + pyy * (px * px + pz * pz)
                           + pzz * (px * px + py * py)
                           - 2 * (px * py * pxy + px * pz * pxz + py * pz * pyz))
                    g2 = px * px + py * py + pz * pz
                else:
                    num = pxx * (py * py) - 2 * px * py * pxy + pyy * (px * px)
                    g2 = px * px + py * py
                m = 1e-12 if g2 < 1e-12 else g2  # np.maximum (a NaN stays NaN)
                kappa = num / m ** 1.5
                out[k, j, i] = lo if kappa < lo else (hi if kappa > hi else kappa)
