"""Two-phase incompressible Navier-Stokes on the MAC grid (the seed's section 3.1).

Reads `state.interface` (already advanced to the new time by the level-set stage): the water
fraction of the base cells (density, viscosity, surface-tension force) and the face
coefficients from `Interface.water_fraction` / `face_coefficients` (from phi_leaf's sub-cell
information when grid.levels > 0), the curvature from the base `phi`; and `state.forces`.
Writes `velocity` and `pressure`. One step of Chorin's splitting:

1. advect the velocity by itself (BFECC or the configured scheme); with flow.transport =
   "momentum", where the face density of the old time varies over a face's interpolation
   stencil (beside the interface) and the face is on the heavy side at the new time, the new
   velocity is the transported momentum over the transported mass, sum w rho u / sum w rho,
   on the same back-trace and weights (kernels/momentum.py; the face densities are the
   projection's, 1/beta^n and 1/beta^(n+1));
2. gravity, u += dt g on every face that is not a wall; then the accelerations other stages
   added to `state.forces` (`simulation.Forces`), u += dt a on the same faces, in the order
   they were added; the forces are cleared;
3. viscosity, the full stress div(mu (grad u + grad u^T)) / rho with mu and rho blended by
   the smeared Heaviside of phi, explicit (then mu/rho never exceeds the larger phase's
   kinematic viscosity, which sets the stable step) or backward Euler (viscosity.py);
4. surface tension, balanced with the projection's face coefficients (surface_tension.py):
   the continuum force sigma kappa grad H or the ghost-fluid jump sigma kappa at the faces
   the interface crosses, kappa from phi;
5. inflow: the patch's faces get the prescribed velocity;
6. the variable-density projection (pressure.Projection, hypre BoomerAMG), with the face
   coefficients 1/rho from phi (ghost fluid or harmonic).

Steps are limited by the advective CFL number, the explicit viscous limit (not with
viscosity.scheme = "implicit"), the capillary limit
sqrt((rho_w + rho_a) h^3 / (4 pi sigma)) and gravity (a body at rest falls cfl cells).
"""

import math

import numpy as np
from mpi4py import MPI

from hybrid_mp.core.advection import Advector
from hybrid_mp.core.grid import AXES, FACES
from hybrid_mp.core.simulation import Stage
from hybrid_mp.flow.pressure import Projection
from hybrid_mp.flow.surface_tension import capillary_acceleration
from hybrid_mp.flow.viscosity import Viscosity, explicit_limit, interior_faces


# the fastest face's figures (`TwoPhaseFlow._fastest_face`): its signed velocity, axis,
# centre, face density and phi / h
FASTEST = ("u", "axis", "x", "y", "z", "rho", "phi")
# the largest |u_d| after each sub-step of `TwoPhaseFlow.step`: which one makes a spike
SUBSTEPS = ("advected", "forced", "viscous", "capillary", "projected")


def _local_peak(vel):
    return max(float(np.abs(c.owned).max(initial=0.0)) for c in vel.components)


class TwoPhaseFlow(Stage):
    name = "flow"

    def __init__(self, config):
        self.config = config
        f = config["fluid"]
        self.rho_w, self.rho_a = f["rho_water"], f["rho_air"]
        self.mu_w, self.mu_a = f["mu_water"], f["mu_air"]
        self.sigma, self.gravity = f["sigma"], list(f["gravity"])
        self.cfl = config["time"]["cfl"]
        self.density = config["pressure"]["density"]
        self.surface_tension = config["surface_tension"]["method"]
        v = config["viscosity"]
        self.mu_blend, self.viscous_density = v["mu_blend"], v["density"]
        self.inflow = config["inflow"] if config["inflow"]["face"] != "none" else None
        self.transport = config["flow"]["transport"]
        self._face_density = None  # flow.transport = "momentum": rho^n on the faces
        self._figures = {}

    # -- set-up ---------------------------------------------------------------------------------
    def setup(self, state, restart=False):
        g = state.grid
        self.boundary = {face: self.config["boundary"][face] for face in FACES[: 2 * g.dim]}
        prescribed = (self.inflow["face"],) if self.inflow else ()
        state.fields["velocity"] = g.new_velocity(boundary=self.boundary, prescribed=prescribed)
        self.projection = Projection(g, self.boundary, prefix="pressure_",
                                     rtol=self.config["pressure"]["rtol"],
                                     amg_reuse=self.config["pressure"]["amg_reuse"],
                                     div_tol=self.config["pressure"]["div_tol"],
                                     max_div=self.config["pressure"]["max_div"],
                                     preconditioner=self.config["pressure"]["preconditioner"],
                                     inflow=self._inflow_patch(g))
        state.fields["pressure"] = self.projection.pressure
        self.advector = Advector(g, self.config["advection"]["scheme"],
                                 self.config["advection"]["limiter"])
        self._rest = {d: interior_faces(g, d) for d in range(g.dim)}
        v = self.config["viscosity"]
        self.viscosity = Viscosity(g, self.boundary, prescribed, v["scheme"], v["rtol"],
                                   matrix=v["matrix"], tol=v["tol"])
        self._viscous_rate = None  # the implicit solve's last increment / dt: its first guess
        if v["scheme"] == "implicit" and v["first_guess"] == "last":  # a state field, so a
            rate = self._viscous_rate = g.new_velocity("viscous_rate")  # restart starts
            state.fields["viscous_rate"] = rate  # from the same one
            state.rebuildable.update(c.name for c in rate.components)  # zero if missing
        self._figures = {k: math.nan for k in ("iterations", "residual", "div_max", "setup_s",
                                               "solve_s", "amg_rebuilt", "kinetic_energy",
                                               "viscous_iterations", "momentum_faces")}
        self._figures.update({f"umax_{k}": math.nan for k in FASTEST + SUBSTEPS})
        self._figures["dt_limit"] = ""
        if self.transport == "momentum":
            self._face_density = [g.new_field(f"face_density_{AXES[d]}", g.faces[d])
                                  for d in range(g.dim)]
            if not restart:
                self._keep_face_density(g, self._beta(state))

    def restored(self, state):
        """After a checkpoint was read: the pressure solve's warm start (the previous
        solution, `Projection.x`) is the restored pressure, and the momentum transport's face
        density is that of the restored phi, as in the uninterrupted run."""
        p = self.projection
        p.x.getArray()[...] = p.pressure.owned.ravel()
        if self._face_density is not None:
            self._keep_face_density(state.grid, self._beta(state))

    def _beta(self, state):
        return state.interface.face_coefficients(self.rho_w, self.rho_a, self.density)

    def _keep_face_density(self, g, beta):
        """rho = 1/beta on the faces, kept for the next step's momentum transport."""
        for d, rho in enumerate(self._face_density):
            rho.owned[...] = 1.0 / beta[d][g.faces[d].owned]
            rho.update_ghosts()

    def _inflow_patch(self, g):
        """{face: boolean mask over the face's owned plane of face points} of the inflow patch."""
        if not self.inflow:
            return {}
        face = self.inflow["face"]
        d = AXES.index(face[0])
        X = g.coordinates(g.faces[d], ghosted=False)
        r2 = sum((X[e] - self.inflow["center"][e]) ** 2 for e in range(g.dim) if e != d)
        shape = list(g.faces[d].own_shape[::-1])
        shape[2 - d] = 1
        return {face: np.ascontiguousarray(np.broadcast_to(r2 <= self.inflow["radius"] ** 2,
                                                           shape))}

    # -- time step ----------------------------------------------------------------------------
    def max_dt(self, state):
        g = state.grid
        h = g.h
        limits = {}
        speed = state.velocity.max_component()
        limits["advective"] = self.cfl * h / speed if speed > 0 else math.inf
        if self.viscosity.scheme == "explicit":
            nu = max(self.mu_w / self.rho_w, self.mu_a / self.rho_a)
            if self.viscous_density == "projection" or self.mu_blend == "harmonic":
                # a face may see the larger mu with the smaller density
                nu = max(self.mu_w, self.mu_a) / min(self.rho_w, self.rho_a)
            limits["viscous"] = explicit_limit(h, g.dim, nu)
        limits["capillary"] = (math.sqrt((self.rho_w + self.rho_a) * h**3 / (4 * math.pi * self.sigma))
                               if self.sigma > 0 else math.inf)
        gmag = math.sqrt(sum(x * x for x in self.gravity))
        limits["gravity"] = math.sqrt(2 * self.cfl * h / gmag) if gmag > 0 else math.inf
        if self.inflow:
            limits["inflow"] = self.cfl * h / self.inflow["speed"] if self.inflow["speed"] else math.inf
        self.limit = min(limits, key=limits.get)
        return limits[self.limit]

    def step(self, state, dt):
        g = state.grid
        vel, phi = state.velocity, state.fields["phi"]
        beta = self._beta(state)  # of the new phi: the level set has moved already
        if self._face_density is None:
            self.advector.advect_velocity(vel, dt)
        else:
            self.advector.advect_velocity(vel, dt, (self._face_density, [1.0 / b for b in beta]))
            self._keep_face_density(g, beta)
        peaks = [_local_peak(vel)]  # the largest |u_d| after each sub-step (SUBSTEPS)
        hw = state.interface.water_fraction()
        self._add_gravity(g, vel, dt)
        self._add_forces(g, vel, state.forces, dt)
        peaks.append(_local_peak(vel))
        self._add_viscosity(g, vel, hw, beta, dt)
        peaks.append(_local_peak(vel))
        self._add_surface_tension(g, vel, phi, hw, beta, dt)
        self._set_inflow(g, vel, state.time + dt)
        peaks.append(_local_peak(vel))
        vel.update_ghosts()  # the forces wrote owned faces; the projection reads the block
        stats = self.projection.project(vel, beta, dt)
        peaks.append(_local_peak(vel))
        self._figures = {k: stats[k] for k in ("iterations", "residual", "div_max", "setup_s",
                                               "solve_s", "amg_rebuilt")}
        self._figures["kinetic_energy"] = self._kinetic_energy(g, vel, hw)
        self._figures["viscous_iterations"] = self.viscosity.stats["iterations"]
        self._figures["momentum_faces"] = self.advector.stats.get("weighted", 0)
        self._figures["dt_limit"] = self.limit
        peaks = np.array(peaks)
        g.comm.Allreduce(MPI.IN_PLACE, peaks, op=MPI.MAX)
        self._figures.update(zip((f"umax_{k}" for k in SUBSTEPS), peaks.tolist()))
        self._figures.update({f"umax_{k}": v for k, v in
                              self._fastest_face(g, vel, beta, phi).items()})

    def _fastest_face(self, g, vel, beta, phi):
        """Where the largest |u_d| (the next step's advective limit) is, and in which phase:
        {FASTEST key: value} of the face holding it (the first rank's on a tie), its axis, its
        centre, the projection's face density 1/beta there and phi of the two cells beside it
        in cells (negative: water). Collective."""
        best = (-1.0,)
        for d, comp in enumerate(vel.components):
            u = np.abs(comp.owned)
            if u.size == 0:
                continue
            k, j, i = np.unravel_index(int(np.argmax(u)), u.shape)
            if u[k, j, i] <= best[0]:
                continue
            lay = g.faces[d]
            ox, oy, oz = lay.owned_offset
            idx = (k + oz, j + oy, i + ox)
            below, above = g.cells_beside_face(phi.data, d, idx)
            x = [g.origin[e] + (lay.own_start[e] + (i, j, k)[e] + lay.stagger[e]) * g.h
                 for e in range(g.dim)] + [0.0] * (3 - g.dim)
            best = (float(u[k, j, i]), float(comp.data[idx]), d, *x,
                    float(1.0 / beta[d][idx]), float(0.5 * (below + above) / g.h))
        everyone = g.comm.allgather(best)
        top = max(range(len(everyone)), key=lambda r: (everyone[r][0], -r))
        if everyone[top][0] < 0:
            return {k: math.nan for k in FASTEST}
        return dict(zip(FASTEST, everyone[top][1:]))

    def _add_gravity(self, g, vel, dt):
        for d in range(g.dim):
            if self.gravity[d]:
                i0, i1, j0, j1, k0, k1 = self._rest[d]
                vel[d].data[k0:k1, j0:j1, i0:i1] += dt * self.gravity[d]

    def _add_forces(self, g, vel, forces, dt):
        """u += dt a for every acceleration of `state.forces` (arrays on the owned faces) on
        the interior faces; then the forces are cleared (they are added anew every step)."""
        for name, components in forces.items():
            for d in range(g.dim):
                i0, i1, j0, j1, k0, k1 = self._rest[d]
                ox, oy, oz = g.faces[d].owned_offset
                a = np.broadcast_to(components[d], g.faces[d].own_shape[::-1])
                vel[d].data[k0:k1, j0:j1, i0:i1] += dt * a[k0 - oz:k1 - oz, j0 - oy:j1 - oy,
                                                           i0 - ox:i1 - ox]
        forces.clear()

    def _add_viscosity(self, g, vel, hw, beta, dt):
        if self.mu_w == 0 and self.mu_a == 0:
            return
        inv_rho = [self._viscous_inv_rho(g, d, hw, beta) for d in range(g.dim)]
        self.viscosity.apply(vel, self._viscosity(hw), inv_rho, dt, rate=self._viscous_rate)

    def _viscosity(self, hw):
        """mu on the cells from the water indicator (viscosity.mu_blend): arithmetic,
        harmonic, or sharp (the phase holding at least half the cell)."""
        w, a = self.mu_w, self.mu_a
        if self.mu_blend == "harmonic" and w > 0 and a > 0:
            return 1.0 / (hw / w + (1.0 - hw) / a)
        if self.mu_blend == "sharp":
            return np.where(hw >= 0.5, w, a)
        return a + (w - a) * hw

    def _viscous_inv_rho(self, g, d, hw, beta):
        """1/rho on the faces of axis d that the viscous acceleration divides by
        (viscosity.density): the projection's coefficient, so every force on a face sees
        the same density, or the Heaviside blend of the two cells."""
        if self.viscous_density == "projection":
            return beta[d]
        return 1.0 / self._face_blend(g, d, hw, self.rho_w, self.rho_a)

    @staticmethod
    def _face_blend(g, d, hw, water, air):
        """water/air property blended by the mean Heaviside of the two cells beside each face,
        on the face array's index space (faces at the edge of the block reuse their cell)."""
        below, above = g.cells_beside_faces(hw, d)
        hf = 0.5 * (below + above)
        return air + (water - air) * hf

    def _add_surface_tension(self, g, vel, phi, hw, beta, dt):
        if self.sigma == 0:
            return
        acc = capillary_acceleration(g, phi, hw, beta, self.sigma, self.surface_tension,
                                     self._rest)
        for d in range(g.dim):
            vel[d].data[...] += dt * acc[d]

    def _set_inflow(self, g, vel, t):
        if not self.inflow:
            return
        face = self.inflow["face"]
        d = AXES.index(face[0])
        on = self.inflow["t_start"] <= t <= self.inflow["t_stop"]
        speed = self.inflow["speed"] if on else 0.0
        sign = 1.0 if face.endswith("lower") else -1.0  # into the domain
        plane = self.projection.boundary_plane(d, face.split("_")[1])
        if plane is not None:
            idx = list(g.faces[d].owned)
            idx[2 - d] = plane
            sub = vel[d].data[tuple(idx)]
            mask = self.projection.inflow[face].reshape(sub.shape)
            sub[mask] = sign * speed

    def _kinetic_energy(self, g, vel, hw):
        uc = vel.cell_centered()
        rho = self.rho_a + (self.rho_w - self.rho_a) * hw[g.cells.owned]
        return g.comm.allreduce(float(0.5 * np.sum(rho * np.sum(uc * uc, axis=-1)))) * g.cell_volume

    def figures(self):
        return dict(self._figures)

    def cell_outputs(self, state):
        g = state.grid
        hw = state.interface.water_fraction()[g.cells.owned]
        return {"velocity": state.velocity.cell_centered(),
                "pressure": self.projection.pressure.owned,
                "density": self.rho_a + (self.rho_w - self.rho_a) * hw}
