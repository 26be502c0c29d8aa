"""Run configuration: a cascade of package defaults, the scene file, --config, --set and flags.

A config is a nested dict {section: {key: value}} of plain TOML values. Every key has a `Param`
in the schema (type, range, allowed values, one line of help); the schema of the `initial` and
`velocity` sections depends on the shape and field chosen there (see `hybrid_mp.app.registry`).
Anything not in the schema is refused with a one-line `UsageError` naming the key and the
closest valid one.
"""

import tomli_w
import tomllib

from hybrid_mp.app.params import Param, _closest, show_value
from hybrid_mp.app.registry import INITIAL_CONDITIONS, VELOCITY_FIELDS
from hybrid_mp.core.advection import SCHEMES
from hybrid_mp.core.grid import FACES
from hybrid_mp.errors import UsageError
from hybrid_mp.flow.pressure import PRECONDITIONERS as PRESSURE_PRECONDITIONERS
from hybrid_mp.flow.surface_tension import METHODS as SURFACE_TENSION_METHODS
from hybrid_mp.flow.viscosity import GUESSES as VISCOSITY_GUESSES
from hybrid_mp.flow.viscosity import MATRICES as VISCOSITY_MATRICES
from hybrid_mp.flow.viscosity import SCHEMES as VISCOSITY_SCHEMES
from hybrid_mp.interface.phase import METHODS as FACE_DENSITY_METHODS
from hybrid_mp.particles.coupling import COUPLINGS

BOUNDARY_KINDS = ("free-slip", "no-slip", "periodic", "open")
FLOW_MODELS = ("prescribed", "navier-stokes")
# What frames can hold: the cell fields the stages write (phi_leaf: phi on the leaf grid when
# grid.levels > 0) and the particle sets ("burst": the bubble stage's hand-over to the conversion
# stage, taken every step, so at most an empty set). FrameOutput refuses an output not listed here.
OUTPUT_FIELDS = ("rank", "phi", "refinement", "velocity", "pressure", "density", "phi_leaf",
                 "pocket_class")
# the conversion's cell classes at its last search (a leaf field with grid.levels > 0): in
# frames only when named
FRAME_FIELDS = OUTPUT_FIELDS[:-1]
PARTICLE_SETS = ("markers", "escaped", "bubbles", "burst")


def base_schema():
    """The schema of every section but the registry-driven parameters of initial and velocity."""
    boundary = {
        face: Param("free-slip", "str", f"boundary condition on the {face.replace('_', ' ')} face",
                    choices=BOUNDARY_KINDS)
        for face in FACES
    }
    return {
        "scene": {
            "name": Param("", "str", "scene name (informational)"),
            "description": Param("", "str", "one line shown by --list"),
        },
        "domain": {
            "size": Param([1.0, 1.0], "floats", "box side lengths; 2 entries for 2D, 3 for 3D",
                          low=0.0, low_open=True, lengths=(2, 3)),
            "origin": Param([], "floats", "lower corner of the box (default: zeros)",
                            lengths=(0, 2, 3)),
        },
        "grid": {
            "resolution": Param(64, "int", "cells along the domain's largest side (cubic cells)",
                                low=4, high=8192),
            "levels": Param(0, "int", "refinement levels of the level-set mask: the level set "
                            "and its markers live on leaf cells of cell / 2^levels near the "
                            "interface (0: the uniform grid)", low=0, high=7),
        },
        "boundary": boundary,
        "flow": {
            "model": Param("prescribed", "str", "prescribed velocity (velocity.field) or the "
                           "two-phase Navier-Stokes solver", choices=FLOW_MODELS),
            "transport": Param("velocity", "str", "navier-stokes: how the velocity is advected "
                               "across the interface: velocity (the advection scheme on u) or "
                               "momentum (where the face density varies over a back-trace's "
                               "stencil and the face is on the heavy side, the transported "
                               "momentum over the transported mass on the same trace, after "
                               "Raessi and Pitsch 2012; the scheme's value elsewhere)", choices=("velocity", "momentum")),
        },
        "fluid": {
            "rho_water": Param(1000.0, "float", "density of water (phi <= 0)", low=0.0,
                               low_open=True),
            "rho_air": Param(1.0, "float", "density of air (phi > 0)", low=0.0, low_open=True),
            "mu_water": Param(1e-3, "float", "dynamic viscosity of water", low=0.0),
            "mu_air": Param(1.8e-5, "float", "dynamic viscosity of air", low=0.0),
            "sigma": Param(0.0, "float", "surface tension coefficient", low=0.0),
            "gravity": Param([0.0, -9.81, 0.0], "floats", "gravitational acceleration",
                             lengths=(2, 3)),
        },
        "pressure": {
            "rtol": Param(1e-8, "float", "relative tolerance of the pressure solve",
                          low=0.0, high=0.1, low_open=True),
            "density": Param("ghost-fluid", "str", "face density across the interface: "
                             "ghost-fluid (the water fraction of the segment between the two "
                             "cell centres), harmonic (of the two cells' sharp densities) or "
                             "heaviside (smeared over 1.5 cells either side, Sussman et al. "
                             "1994: air films thinner than a cell are not accelerated 1000x "
                             "faster than the water beside them) or fraction (the water "
                             "fraction of the face's dual cell, Basilisk's rule: ghost-fluid "
                             "across the interface, a sub-cell air film between water surfaces "
                             "gets its share of water) or film (ghost-fluid but in air films "
                             "between two water surfaces, which get fraction's share; "
                             "interface/phase.py)",
                             choices=FACE_DENSITY_METHODS),
            "div_tol": Param(0.0, "float", "also stop the pressure solve once the RMS over "
                             "the cells of dt * div u (the relative volume change per step) is "
                             "below this (0: off; the solve then stops at rtol only)", low=0.0),
            "max_div": Param(0.0, "float", "also stop the pressure solve once the largest "
                             "|dt * div u| over the cells (the relative volume change of a cell "
                             "per step) is at most this, Basilisk's TOLERANCE test (0: off; the "
                             "solve then stops at rtol only; a warm start that meets it skips the "
                             "solve)", low=0.0),
            "preconditioner": Param("boomeramg", "str", "preconditioner of the pressure's CG: "
                                    "boomeramg (hypre's algebraic multigrid, a new hierarchy "
                                    "each step) or gmg (a geometric multigrid V-cycle on the "
                                    "grid's own cell-centred hierarchy: coarse levels halve "
                                    "every axis while the sizes are even, trilinear "
                                    "interpolation, Galerkin coarse operators, SOR smoothing, "
                                    "the coarsest grid by LU up to 4096 cells, by BoomerAMG "
                                    "above; flow/multigrid.py), gmg-ptap (the same operators "
                                    "by PETSc's MatPtAP on every level: 0.54 GB more a rank "
                                    "at 128^3 on 2 ranks) or gmg-rediscretised (the same with "
                                    "Basilisk's face-averaged coarse coefficients: cheaper "
                                    "set-up, more iterations at 1000:1)",
                                    choices=PRESSURE_PRECONDITIONERS),
            "amg_reuse": Param(0.0, "float", "keep the BoomerAMG hierarchy while a solve "
                               "needs at most this factor times the iterations of the last solve "
                               "on a fresh one, else rebuild it and continue (0: rebuild every "
                               "solve; else >= 1)", low=0.0),
        },
        "viscosity": {
            "scheme": Param("explicit", "str", "viscous stress in time: explicit (limits the "
                            "step to h^2 / (2 (dim + 1) nu)) or backward Euler, solved with "
                            "CG + SSOR on the assembled matrix (no viscous step limit; flow/viscosity.py)",
                            choices=VISCOSITY_SCHEMES),
            "rtol": Param(1e-8, "float", "relative tolerance of the implicit viscous solve",
                          low=0.0, high=0.1, low_open=True),
            "tol": Param(0.0, "float", "also stop the implicit viscous solve once the "
                         "velocity's residual, max over the faces of |rho (u_new - u) - dt "
                         "S(u_new)| / rho, is at most this (m/s; Basilisk's viscous "
                         "TOLERANCE; 0: off, the solve then stops at rtol only)", low=0.0),
            "matrix": Param("sbaij", "str", "the implicit step's operator: assembled as "
                            "sbaij (symmetric, its upper triangle: half the memory of aij) or "
                            "aij (every entry; for -viscosity_pc_type choices that need it, "
                            "e.g. hypre or gamg), or none (matrix-free: the stress kernel "
                            "applied each iteration, CG + Jacobi; no matrix held)",
                            choices=VISCOSITY_MATRICES),
            "first_guess": Param("explicit", "str", "the implicit viscous solve's first "
                                 "guess: the explicit increment dt S(u) / rho, or last: the "
                                 "last step's increment rescaled to dt (zero on the first "
                                 "step; fewer iterations, kept in the checkpoint as the field "
                                 "viscous_rate so a restart is exact)",
                                 choices=VISCOSITY_GUESSES),
            "mu_blend": Param("arithmetic", "str", "viscosity of the cells across the "
                              "interface from the water indicator: arithmetic, harmonic, or "
                              "sharp (the phase holding at least half the cell)",
                              choices=("arithmetic", "harmonic", "sharp")),
            "density": Param("heaviside", "str", "the density the viscous acceleration "
                             "divides by: the Heaviside blend of the face's two cells, or the "
                             "projection's face density (the same as the pressure gradient "
                             "and surface tension see; explicit: a smaller viscous step)",
                             choices=("heaviside", "projection")),
        },
        "surface_tension": {
            "method": Param("csf", "str", "capillary force, balanced with the pressure "
                            "gradient: the continuum force sigma kappa grad H (Brackbill et al. "
                            "1992) or the ghost-fluid jump sigma kappa at the faces the "
                            "interface crosses (Francois et al. 2006; flow/surface_tension.py)",
                            choices=SURFACE_TENSION_METHODS),
        },
        "inflow": {
            "face": Param("none", "str", "face with an inflow patch (none: no inflow)",
                          choices=("none",) + FACES),
            "center": Param([], "floats", "centre of the patch (its coordinate along the "
                            "face normal is ignored)", lengths=(0, 2, 3)),
            "radius": Param(0.1, "float", "radius of the round patch", low=0.0,
                            low_open=True),
            "speed": Param(1.0, "float", "speed of the water entering through the patch",
                           low=0.0),
            "t_start": Param(0.0, "float", "inflow starts at this time", low=0.0),
            "t_stop": Param(1e30, "float", "inflow stops at this time", low=0.0),
        },
        "diagnostics": {
            "bubble": Param(False, "bool", "benchmark figures of the air bubble: centroid, "
                            "rise velocity, circularity"),
            "front": Param(False, "bool", "dam-break front: the largest x of water on the floor"),
        },
        "initial": {
            "shape": Param("sphere", "str", "initial level set (registry name)",
                           choices=tuple(INITIAL_CONDITIONS)),
        },
        "velocity": {
            "field": Param("zero", "str", "prescribed velocity field (registry name)",
                           choices=tuple(VELOCITY_FIELDS)),
        },
        "render": {
            "width": Param(960, "int", "hybrid-mp render: picture width in pixels", low=16,
                           high=8192),
            "height": Param(720, "int", "hybrid-mp render: picture height in pixels", low=16,
                            high=8192),
            "camera_position": Param([], "floats", "hybrid-mp render: camera position (default: "
                                     "in front of the box, above and to the right)",
                                     lengths=(0, 3)),
            "camera_focus": Param([], "floats", "hybrid-mp render: the point the camera looks "
                                  "at (default: the box centre)", lengths=(0, 3)),
            "view_up": Param([0.0, 1.0, 0.0], "floats", "hybrid-mp render: the direction that is "
                             "up in the picture", lengths=(3,)),
            "color": Param("height", "str", "hybrid-mp render: colour of the water surface: "
                           "by height (y), by the flow speed there, or one colour",
                           choices=("height", "speed", "none")),
            "fps": Param(12, "int", "hybrid-mp render: frames per second of the MP4 movie",
                         low=1, high=240),
            "water_opacity": Param(0.55, "float", "hybrid-mp render: opacity of the water "
                                   "surface (1 opaque; below 1 the bubbles under it show, "
                                   "drawn in order by depth peeling)", low=0.0, high=1.0,
                                   low_open=True),
        },
        "time": {
            "t_end": Param(1.0, "float", "simulated end time", low=0.0, low_open=True),
            "cfl": Param(1.0, "float", "advective CFL number (cells a back-trace may cross)",
                         low=0.0, high=4.0, low_open=True),
        },
        "advection": {
            "scheme": Param("bfecc", "str", "advection scheme", choices=SCHEMES),
            "limiter": Param(True, "bool", "revert to first order where new extrema would appear"),
        },
        "levelset": {
            "method": Param("particle", "str", "particle level set (Enright et al. 2002) or the "
                            "plain grid level set", choices=("particle", "plain")),
            "markers_per_cell": Param(0, "int", "particle level set: markers per band cell "
                                      "(0: 16 in 2D, 64 in 3D)", low=0, high=1024),
            "reseed_every": Param(20, "int", "particle level set: reseed markers every N steps "
                                  "(0: never)", low=0),
            "seed_band": Param(3.0, "float", "particle level set: markers live in cells with "
                               "|phi| < this many cells", low=1.0, high=8.0),
            "radius_min": Param(0.1, "float", "particle level set: smallest marker radius, "
                                "in cells", low=0.0, low_open=True, high=1.0),
            "radius_max": Param(0.5, "float", "particle level set: largest marker radius, "
                                "in cells", low=0.0, low_open=True, high=1.0),
            "escape_cells": Param(1.0, "float", "particle level set: a marker this many cells "
                                  "on the wrong side leaves the level set (air markers become "
                                  "escaped bubbles); measured as levelset.escape_rule says",
                                  low=0.0),
            "escape_rule": Param("depth", "str", "particle level set: when a marker leaves the "
                                 "level set. depth: an air marker still beyond its radius after the "
                                 "last correction and more than escape_cells deep in the water "
                                 "in phi before it (air carried into the water; water markers "
                                 "as distance); distance: more than "
                                 "escape_cells on the wrong side after the last correction (the "
                                 "correction lifts phi to within 0.87 h of a marker, so in 3D "
                                 "this never fires at escape_cells >= 1)",
                                 choices=("depth", "distance")),
            "reinit_every": Param(1, "int", "reinitialise phi every N steps (0: never)", low=0),
            "reinit_order": Param(2, "int", "order of the reinitialisation's upwind scheme "
                                  "(1: first-order fast sweeping; 2: refined to second order "
                                  "near the interface, which stops the interface drift)",
                                  low=1, high=2),
            "reinit_interface": Param("hold", "str", "what the reinitialisation does with the "
                                      "interface cells (hold: keep their values while |grad phi| "
                                      "is in [0.5, 2]; rescale: bring their central |grad phi| "
                                      "back to within 2% of 1, which keeps a strained bubble's "
                                      "air)", choices=("hold", "rescale")),
            "reinit_band": Param(8.0, "float", "distances needed within this many cells of the "
                                 "interface; |phi| is clamped beyond (0: whole domain)", low=0.0),
        },
        "bubbles": {
            "enabled": Param(False, "bool", "sub-grid air bubbles as SPH particles (stage "
                             "bubbles, between the level set and the flow): escaped air markers "
                             "and a source make them; they rise, drag and burst at the surface"),
            "radius_min": Param(0.3, "float", "radius of a bubble made from the smallest "
                                "escaped marker, in leaf cells", low=0.0, low_open=True),
            "radius_max": Param(0.8, "float", "radius of a bubble made from the largest "
                                "escaped marker, in leaf cells", low=0.0, low_open=True),
            "support": Param(3.0, "float", "SPH kernel support in bubble radii (a pair "
                             "interacts within the larger of its two supports)", low=1.0,
                             high=16.0),
            "drag": Param("tomiyama-pure", "str", "drag law: Tomiyama's for pure, slightly or "
                          "fully contaminated water (SI), the seed's k_drag r^2 |w| w (not SI), "
                          "or none", choices=("tomiyama-pure", "tomiyama-slight",
                                              "tomiyama-full", "seed", "none")),
            "lift": Param("tomiyama", "str", "lift law: Tomiyama's C_L, the seed's k_lift, or "
                          "none", choices=("tomiyama", "seed", "none")),
            "k_drag": Param(6000.0, "float", "the seed's drag coefficient (drag = \"seed\")",
                            low=0.0),
            "k_lift": Param(200.0, "float", "the seed's lift coefficient (lift = \"seed\")"),
            "sigma": Param(0.0728, "float", "surface tension of the bubbles' surface, for the "
                           "Eotvos number of Tomiyama's laws", low=0.0, low_open=True),
            "added_mass": Param(0.5, "float", "added-mass coefficient: the bubble's inertia is "
                                "its air plus this fraction of the displaced water", low=0.0),
            "buoyancy": Param(True, "bool", "buoyancy (rho_water - rho_air) V g on every bubble"),
            "coupling": Param("two-way", "str", "two-way: the water gets the reaction of the "
                              "drag and lift on the bubbles, spread on the faces around each "
                              "(particles/coupling.py; not the buoyancy, which the grid's water "
                              "already carries); one-way: the bubbles follow the water and do not "
                              "push it (a prescribed flow is always one-way)",
                              choices=COUPLINGS),
            "k_pressure": Param(0.25, "float", "SPH pressure P = k rho between bubbles, seed eq. "
                                "9 (m^2/s^2, chosen for mm bubbles in SI units; 0: off)",
                                low=0.0),
            "k_cohesion": Param(0.005, "float", "cohesion between bubbles, Becker and Teschner "
                                "(m^3/s^2, chosen for mm bubbles in SI units; 0: off)", low=0.0),
            "confinement": Param(0.0, "float", "SPH vorticity confinement epsilon, seed eq. 12 "
                                 "(m/s; 0: off)", low=0.0),
            "max_substeps": Param(64, "int", "most SPH sub-steps per step (beyond, the stage "
                                  "limits the step)", low=1, high=100000),
            "source": Param("none", "str", "bubble source: a box region, a patch on the floor "
                            "(below gravity), or none", choices=("none", "box", "floor")),
            "source_lower": Param([], "floats", "lower corner of the source box (floor: its "
                                  "coordinate along gravity is ignored)", lengths=(0, 2, 3)),
            "source_upper": Param([], "floats", "upper corner of the source box",
                                  lengths=(0, 2, 3)),
            "source_rate": Param(0.0, "float", "bubbles injected per unit time", low=0.0),
            "source_radius": Param([5e-4, 5e-4], "floats", "smallest and largest radius of an "
                                   "injected bubble (length units, uniformly drawn)",
                                   low=0.0, low_open=True, lengths=(2,)),
            "source_seed": Param(0, "int", "seed of the source's random draw", low=0),
            "source_t_start": Param(0.0, "float", "the source starts at this time", low=0.0),
            "source_t_stop": Param(1e30, "float", "the source stops at this time", low=0.0),
        },
        "conversion": {
            "enabled": Param(False, "bool", "SPH <-> level-set conversion (stage conversion, "
                             "after the bubbles, before the flow; needs bubbles.enabled): bubble "
                             "clusters become level-set air, small air pockets become bubbles "
                             "(docs/conversion.md); false keeps every bubble SPH"),
            "to_levelset": Param(3.0, "float", "a bubble cluster whose equivalent diameter "
                                 "reaches this many leaf cells is written into the level set "
                                 "(3: a sphere of radius 1.5 cells, the smeared interface's "
                                 "half-width, the smallest pocket the level set keeps; single "
                                 "bubbles, at most 2 bubbles.radius_max across, stay SPH)",
                                 low=1.0),
            "hold": Param(False, "bool", "each search shifts the phi of every pocket that is "
                          "what pockets of the last search became (not split, not joined to "
                          "the open air, not pinched off from it) by one constant until its air "
                          "is theirs after that search's conversions: the level set's own loss "
                          "of pockets a few cells across (some percent a step) does not enter "
                          "the air budget (docs/conversion.md). Off by default; pour has it on"),
            "to_bubbles": Param(2.0, "float", "a level-set air pocket inside the water whose "
                                "equivalent diameter is below this many leaf cells becomes "
                                "bubbles of the same air (smaller than to_levelset, so nothing "
                                "flips back and forth; 0: never)", low=0.0),
            "every": Param(1, "int", "label pockets and clusters and convert every N steps "
                           "(between, bubbles that enter air count as burst)", low=1),
        },
        "output": {
            "frames": Param(20, "int", "output frames over [0, t_end] (besides frame 0)", low=1),
            "interval": Param(0.0, "float", "simulated time between frames (0: t_end / frames)",
                              low=0.0),
            "checkpoint_every": Param(0, "int", "checkpoint every K frames (0: only at the end)",
                                      low=0),
            "fields": Param(list(FRAME_FIELDS), "strs", "cell fields the frames hold (those "
                            "the scene has; phi_leaf, phi at leaf resolution when grid.levels "
                            "> 0, is the XDMF block 'leaf'; pocket_class, the conversion's "
                            "cell classes, only when named); checkpoints hold everything",
                            choices=OUTPUT_FIELDS),
            "particles": Param(["escaped", "bubbles"], "strs", "particle sets every frame "
                               "holds (those the scene has); checkpoints hold every set",
                               choices=PARTICLE_SETS),
            "markers_every": Param(0, "int", "also write the markers on every Nth frame "
                                   "(frames 0, N, 2N, ...; 0: only if output.particles "
                                   "names them)", low=0),
            "progress_seconds": Param(2.0, "float", "wall seconds between progress lines",
                                      low=0.0),
        },
    }


def full_schema(config):
    """The schema with the parameters of the chosen initial shape and velocity field."""
    schema = base_schema()
    shape = config.get("initial", {}).get("shape", schema["initial"]["shape"].default)
    field = config.get("velocity", {}).get("field", schema["velocity"]["field"].default)
    schema["initial"]["shape"].check("initial.shape", shape)
    schema["velocity"]["field"].check("velocity.field", field)
    schema["initial"].update(INITIAL_CONDITIONS[shape].params)
    schema["velocity"].update(VELOCITY_FIELDS[field].params)
    return schema


def defaults(schema):
    return {sec: {k: p.default for k, p in params.items()} for sec, params in schema.items()}


# Sections whose other keys are the parameters of the entry one key selects.
SELECTORS = {"initial": "shape", "velocity": "field"}


def merge(base, override, origin):
    """Deep-merge `override` into a copy of `base`; `origin` names the source in errors.

    Choosing another initial shape or velocity field drops the parameters of the old one.
    """
    out = {sec: dict(vals) for sec, vals in base.items()}
    if not isinstance(override, dict):
        raise UsageError(f"{origin}: expected TOML tables")
    for sec, vals in override.items():
        if not isinstance(vals, dict):
            raise UsageError(f"{origin}: '{sec}' must be a table [{sec}], not a value")
        key = SELECTORS.get(sec)
        if key in vals and vals[key] != out.get(sec, {}).get(key):
            out[sec] = {}
        out.setdefault(sec, {}).update(vals)
    return out


def validate(config):
    """Check every key and value; return the config with every default filled in and coerced."""
    schema = full_schema(config)
    known = {f"{s}.{k}" for s, ps in schema.items() for k in ps}
    for sec, vals in config.items():
        if sec not in schema:
            raise UsageError(f"unknown section [{sec}]{_closest(sec, schema)}; "
                             f"allowed: {', '.join(schema)}")
        for key in vals:
            if key not in schema[sec]:
                full = f"{sec}.{key}"
                raise UsageError(f"unknown key {full}{_closest(full, known)}")
    resolved = defaults(schema)
    for sec, vals in config.items():
        for key, value in vals.items():
            resolved[sec][key] = schema[sec][key].check(f"{sec}.{key}", value)
    _check_consistency(resolved)
    return resolved


def _check_consistency(cfg):
    dim = len(cfg["domain"]["size"])
    origin = cfg["domain"]["origin"]
    if origin and len(origin) != dim:
        raise UsageError(f"domain.origin has {len(origin)} entries but domain.size has {dim}")
    for d, axis in enumerate("xyz"[:dim]):
        lo, hi = cfg["boundary"][f"{axis}_lower"], cfg["boundary"][f"{axis}_upper"]
        if (lo == "periodic") != (hi == "periodic"):
            raise UsageError(f"boundary.{axis}_lower = '{lo}' and boundary.{axis}_upper = '{hi}': "
                             "periodic must be set on both faces of an axis")
    inflow = cfg["inflow"]
    if inflow["face"] != "none":
        face = inflow["face"]
        if "xyz".index(face[0]) >= dim:
            raise UsageError(f"inflow.face = '{face}' is not a face of a {dim}D box")
        if cfg["boundary"][face] == "periodic":
            raise UsageError(f"inflow.face = '{face}' but boundary.{face} is periodic")
        if len(inflow["center"]) != dim:
            raise UsageError(f"inflow.center needs {dim} entries (it has {len(inflow['center'])})")
        if cfg["flow"]["model"] != "navier-stokes":
            raise UsageError("inflow needs flow.model = 'navier-stokes'")
    gravity = cfg["fluid"]["gravity"]
    if len(gravity) < dim or any(gravity[dim:]):
        raise UsageError(f"fluid.gravity = {show_value(gravity)}: expected {dim} entries in {dim}D")
    cfg["fluid"]["gravity"] = gravity[:dim]
    _check_bubbles(cfg, dim)
    _check_conversion(cfg)
    if cfg["output"]["interval"] > cfg["time"]["t_end"]:
        raise UsageError(f"output.interval = {cfg['output']['interval']:g} exceeds "
                         f"time.t_end = {cfg['time']['t_end']:g}")


def _check_bubbles(cfg, dim):
    b = cfg["bubbles"]
    if b["radius_min"] > b["radius_max"]:
        raise UsageError(f"bubbles.radius_min = {b['radius_min']:g} exceeds "
                         f"bubbles.radius_max = {b['radius_max']:g}")
    r0, r1 = b["source_radius"]
    if r0 > r1:
        raise UsageError(f"bubbles.source_radius = {show_value(b['source_radius'])}: the smallest "
                         "radius comes first")
    if b["source"] == "none":
        return
    size = cfg["domain"]["size"]
    origin = cfg["domain"]["origin"] or [0.0] * dim
    for key in ("source_lower", "source_upper"):
        if len(b[key]) != dim:
            raise UsageError(f"bubbles.source = '{b['source']}' needs bubbles.{key} with {dim} "
                             f"entries (it has {len(b[key])})")
    for d in range(dim):
        lo, hi = b["source_lower"][d], b["source_upper"][d]
        if not origin[d] <= lo <= hi <= origin[d] + size[d]:
            raise UsageError(f"bubbles.source_lower/upper along {'xyz'[d]} = [{lo:g}, {hi:g}] "
                             f"is not an interval inside the domain [{origin[d]:g}, "
                             f"{origin[d] + size[d]:g}]")
    if b["source_t_start"] > b["source_t_stop"]:
        raise UsageError("bubbles.source_t_start exceeds bubbles.source_t_stop")


def _check_conversion(cfg):
    c = cfg["conversion"]
    if c["to_bubbles"] >= c["to_levelset"]:
        raise UsageError(f"conversion.to_bubbles = {c['to_bubbles']:g} must be smaller than "
                         f"conversion.to_levelset = {c['to_levelset']:g} (else air flips back "
                         "and forth)")
    if c["enabled"] and not cfg["bubbles"]["enabled"]:
        raise UsageError("conversion.enabled = true needs bubbles.enabled = true (or set "
                         "conversion.enabled = false)")


def parse_assignment(text):
    """'grid.resolution=64' -> ('grid', 'resolution', 64). Values are TOML; bare words are strings."""
    if "=" not in text:
        raise UsageError(f"--set {text}: expected KEY=VALUE, e.g. grid.resolution=64")
    key, raw = (s.strip() for s in text.split("=", 1))
    if key.count(".") != 1 or not all(key.split(".")):
        raise UsageError(f"--set {text}: the key must be SECTION.NAME, e.g. grid.resolution")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    sec, name = key.split(".")
    return sec, name, value


def load_toml(path, what):
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise UsageError(f"{what} {path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{what} {path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise UsageError(f"{what} {path}: {exc.strerror}") from None


def dumps(config, header=""):
    """The config as a TOML document (tomli_w, so any string survives: a multi-line scene
    description, quotes, backslashes), with `header` as comment lines."""
    lines = "".join(f"# {line}\n" for line in header.splitlines())
    return lines + tomli_w.dumps(config)
