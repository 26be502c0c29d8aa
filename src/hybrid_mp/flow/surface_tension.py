"""Surface tension of the two-phase flow: the capillary acceleration on the MAC faces.

    acc = capillary_acceleration(grid, phi, hw, beta, sigma, method)   # per axis, face arrays
    u_f += dt * acc[d][f]

Both methods are balanced-force (Francois et al., J. Comput. Phys. 213 (2006)): the force is a
face difference of a cell quantity times the projection's own face coefficient beta = 1/rho,
exactly as the pressure gradient beta (p_hi - p_lo) / h, so a pressure p = sigma kappa H can
cancel it to solver precision when kappa is constant.

- "csf" (Brackbill, Kothe, Zemach 1992): sigma kappa_f (H_hi - H_lo) / h with H the smeared
  water indicator (`hw`, half-width 1.5 cells) and kappa_f the mean of the two cells' kappa.
  The pressure jump is spread over the smeared band.
- "ghost-fluid" (the jump condition [p] = sigma kappa of Kang, Fedkiw, Liu, J. Sci. Comput. 15
  (2000), in the balanced form of Francois et al.): only the faces the interface crosses (phi
  changes sign between the two cells) get sigma kappa_I / h, signed towards the water, with
  kappa_I the curvature at the interface: each cell's curvature of its level-set contour moved
  to phi = 0 (principal curvatures k / (1 - phi k)), then interpolated linearly to the
  crossing (phi_lo / (phi_lo - phi_hi) along the face normal). The pressure jumps by
  sigma kappa_I within one cell, as the ghost-fluid density of the projection does.
"""

import numpy as np

from hybrid_mp.kernels import tension as _kernels

METHODS = ("csf", "ghost-fluid")


def curvature(phi, h):
    """kappa = div(grad phi / |grad phi|) at cells (central differences), on the ghosted block
    less its outer layer (zero there); positive where the water is convex (a droplet). A level
    set resolves no curvature radius below a cell: kappa is clamped to +-1/h."""
    k = np.zeros_like(phi.data)
    _kernels.curvature(phi.data, k, 2 * h, h**2, 4 * h**2, -1.0 / h, 1.0 / h)
    return k


def interface_curvature(kappa, phi, dim):
    """Each cell's contour curvature moved to the interface: with dim - 1 equal principal
    curvatures k = kappa / (dim - 1) at distance phi, the interface's are k / (1 - phi k)
    (phi > 0 in air; kept as is where the shift would pass a centre of curvature)."""
    k = kappa / (dim - 1)
    den = 1.0 - phi * k
    ok = den > 0.5
    return np.where(ok, (dim - 1) * k / np.where(ok, den, 1.0), kappa)


def _at_crossings(phi_lo, phi_hi, kappa_lo, kappa_hi):
    """(faces the interface crosses, kappa interpolated linearly to each crossing) for faces
    between cells lo and hi."""
    cross = (phi_lo <= 0) != (phi_hi <= 0)
    t = np.divide(phi_lo, phi_lo - phi_hi, out=np.zeros_like(phi_lo), where=cross)
    return cross, (1 - t) * kappa_lo + t * kappa_hi


def crossing_curvatures(g, phi):
    """kappa_I of the ghost-fluid jump at every owned face the interface crosses (this rank's;
    a diagnostic: its spread is the curvature noise the jump sees). phi: Field, ghosts valid."""
    kappa = interface_curvature(curvature(phi, g.h), phi.data, g.dim)
    out = []
    for d in range(g.dim):
        ax = 2 - d
        box = g.cells.owned  # each face once: with the owned cell above it
        below = list(box)
        below[ax] = slice(box[ax].start - 1, box[ax].stop - 1)
        below = tuple(below)
        cross, k_i = _at_crossings(phi.data[below], phi.data[box], kappa[below], kappa[box])
        out.append(k_i[cross])
    return np.concatenate(out)


def capillary_acceleration(g, phi, hw, beta, sigma, method, bounds):
    """Per axis d the capillary acceleration on the faces bounds[d] (i0, i1, j0, j1, k0, k1,
    local indices of the face array; zero elsewhere). phi: Field (ghosts valid); hw: ghosted
    water indicator; beta: the projection's face coefficients 1/rho."""
    kappa = curvature(phi, g.h)
    if method == "ghost-fluid":
        kappa = interface_curvature(kappa, phi.data, g.dim)
    out = []
    for d in range(g.dim):
        acc = np.zeros(g.faces[d].array_shape)
        i0, i1, j0, j1, k0, k1 = bounds[d]
        ax = 2 - d
        box = (slice(k0, k1), slice(j0, j1), slice(i0, i1))
        below = list(box)
        below[ax] = slice(box[ax].start - 1, box[ax].stop - 1)
        below = tuple(below)
        if method == "csf":
            force = sigma * 0.5 * (kappa[box] + kappa[below]) * (hw[box] - hw[below]) / g.h
        else:
            lo, hi = phi.data[below], phi.data[box]
            cross, k_i = _at_crossings(lo, hi, kappa[below], kappa[box])
            jump = np.where(cross, np.where(hi <= 0, 1.0, -1.0), 0.0)  # H_hi - H_lo, sharp
            force = sigma * k_i * jump / g.h
        acc[box] = beta[d][box] * force
        out.append(acc)
    return out
