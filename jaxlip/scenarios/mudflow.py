"""The seed scenario (model.md section 7): a soil square that fails under its own weight on
a 27 degree slope, flows as a Bingham mud and stops against an elastic obstacle.

Frame aligned with the slope: x down the slope, y normal to it; gravity
``g (sin 27, -cos 27)``. Materials: ``AIR = 0`` (compressible, near-inviscid, weightless),
``SOIL = 1`` (Plasol -> second-order-work failure -> elastic-Bingham, ``materials.transition``),
``OBSTACLE = 2`` (linear elastic, weightless, its base nodes fixed).

Loading: gravity rises from 0 to ``gravity`` in ``gravity_steps`` equal increments, one
FEMLIP step of ``ramp_dt`` each (quasi-static: the elastic time step is then a numerical
parameter), then stays while the flow runs with a Courant-bounded step (bounded by the soil
and obstacle particles) until the soil is at rest or ``t_end``. Inertia is on unless
``quasi_static``. Time ``t`` is 0 at the end of the ramp and negative during it.

The time loop is :func:`advance`, one ``lax.scan`` over per-step inputs (gravity factor,
step cap, stop time) that the ramp and the flow share: both run the same compiled chunk.
:func:`observe` is what a step records (force on the obstacle, ``Dx(P)``, ``J(P')``, the
front, counts per state). ``jaxlip.runs`` drives it with files, checkpoints and figures.
"""

import dataclasses
import math
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..boundary import BoundaryConditions
from ..femlip import FemlipSettings, Newton
from ..materials import maxwell, transition, viscous
from ..materials.bingham import BinghamParams
from ..materials.elasticity import ElasticParams
from ..materials.maxwell import MaxwellParams
from ..materials.plasol import PlasolParams
from ..materials.state import FAILED, FLUID, REST, SOLID, MaterialState
from ..materials.tensors import second_invariant
from ..materials.transition import TransitionParams
from ..materials.viscous import ViscousParams
from ..mesh import Mesh
from ..model import MATERIAL_STATE, PARTICLE_VELOCITY, FemlipPhysics, Model, Series, State, step
from ..stokes import StokesSettings
from ..swarm import PopulationControl, assign_material, create_swarm, interpolate, max_speed, rectangle, regular_layout

AIR, SOIL, OBSTACLE = 0, 1, 2
MATERIAL_NAMES = ("air", "soil", "obstacle")
PHASE_NAMES = ("solid", "failed", "fluid", "rest")


STOKES_SOLVERS = ("minres", "schur_cg")
NONLINEAR_SOLVERS = ("picard", "newton")
NEWTON_MAX_ITERATIONS = 40


def _parameter(default, unit: str, help: str, needs: str | None = None):
    """A field of ``MudflowParameters``; ``needs`` names the switch (a bool field) without
    which the field has no effect."""
    return dataclasses.field(default=default, metadata={"unit": unit, "help": help, "needs": needs})


class ParameterError(ValueError):
    """A scenario parameter outside its allowed range.

    It keeps the field's ``name``, ``value``, ``unit`` (None for counts and choices) and the
    ``requirement`` apart, so that a front end can name the parameter its own way (the
    command line names the option, ``--phi-0``). Other fields that the requirement refers
    to are written ``{field}`` in it.
    """

    def __init__(self, name: str, value, unit: str | None, requirement: str):
        self.name, self.value, self.unit, self.requirement = name, value, unit, requirement
        super().__init__(f"mudflow: {self.describe()}")

    def describe(self, label=lambda name: name) -> str:
        """``name = value [unit] requirement``, every field named by ``label(field name)``."""
        unit = "" if self.unit is None else f" [{self.unit}]"
        labels = {f.name: label(f.name) for f in dataclasses.fields(MudflowParameters)}
        return f"{label(self.name)} = {_shown(self.value)}{unit} {self.requirement.format_map(labels)}"


@dataclasses.dataclass(frozen=True)
class MudflowParameters:
    """Every number of the scenario, with the defaults of model.md section 7.

    Floats may be JAX arrays (tracers) for the material parameters, so that a function of
    them can be differentiated (``jaxlip.simulate``); geometry, mesh and step counts are
    Python numbers. Construction checks every field's range (``ParameterError``, naming the
    field, its value, unit and allowed range); a traced value is not checked.
    """

    # Box and mesh.
    length: float = _parameter(3.6, "m", "box length along the slope")
    height: float = _parameter(2.4, "m", "box height normal to the slope")
    nx: int = _parameter(72, "-", "elements along x")
    ny: int = _parameter(48, "-", "elements along y")
    particles_per_side: int = _parameter(4, "-", "particles per element side (n x n per element)")
    # Gravity and slope.
    gravity: float = _parameter(9.8, "m/s^2", "gravity at the end of the ramp")
    slope: float = _parameter(27.0, "deg", "slope angle (gravity tilted by it)")
    # Soil geometry and its Plasol / Bingham / transition parameters.
    soil_x0: float = _parameter(0.0, "m", "upslope face of the soil (0: against the wall)")
    soil_length: float = _parameter(1.0, "m", "soil square, soil_x0 <= x <= soil_x0 + soil_length")
    soil_height: float = _parameter(1.0, "m", "soil square, 0 <= y <= soil_height")
    unit_weight: float = _parameter(16e3, "N/m^3", "soil unit weight rho g (at g = gravity)")
    youngs_modulus: float = _parameter(5e6, "Pa", "soil Young's modulus E")
    poisson_ratio: float = _parameter(0.29, "-", "soil Poisson ratio")
    phi_0: float = _parameter(8.0, "deg", "initial friction angle (compression = extension)")
    phi_f: float = _parameter(38.0, "deg", "final friction angle")
    psi_f: float = _parameter(5.0, "deg", "final dilatancy angle (Taylor's rule gives the initial)")
    cf: float = _parameter(10e3, "Pa", "final cohesion C_f")
    c0: float | None = _parameter(None, "Pa", "initial cohesion C_0 (default C_f / 5)")
    b_p: float = _parameter(0.01, "-", "friction hardening strain B_p")
    b_c: float = _parameter(0.02, "-", "cohesion hardening strain B_c")
    lode_exponent: float = _parameter(-0.229, "-", "Van Eekelen exponent n")
    eta: float = _parameter(150.0, "Pa s", "Bingham plastic viscosity")
    so: float = _parameter(1.5e3, "Pa", "Bingham yield stress s_o (norm J = II)")
    mud_tensile_strength: float = _parameter(
        0.0, "Pa", "largest mean stress tr(sigma)/3 of FLUID and REST soil points (model.md 6)"
    )
    d2w_threshold: float = _parameter(1e-3, "-", "failure when the normalised second-order work falls below")
    refluidize: bool = _parameter(True, "-", "REST particles may flow again")
    apex_fluidises: bool = _parameter(
        False, "-", "soil points at the apex of the yield cone (torn open) fail and flow (not in model.md; docs/notes.md)"
    )
    smooth_width: float = _parameter(0.0, "-", "sigmoid width of the smooth transition (0: sharp)")
    fluid_from_start: bool = _parameter(False, "-", "soil starts FLUID (the seed's pure viscous case)")
    # Obstacle.
    obstacle: bool = _parameter(True, "-", "include the obstacle")
    obstacle_x0: float = _parameter(2.40, "m", "obstacle upstream face", needs="obstacle")
    obstacle_x1: float = _parameter(2.65, "m", "obstacle downstream face", needs="obstacle")
    obstacle_height: float = _parameter(0.50, "m", "obstacle height", needs="obstacle")
    obstacle_youngs_modulus: float = _parameter(500e3, "Pa", "obstacle Young's modulus", needs="obstacle")
    obstacle_poisson_ratio: float = _parameter(0.29, "-", "obstacle Poisson ratio", needs="obstacle")
    # Air.
    air_viscosity: float = _parameter(1e-2, "Pa s", "air shear viscosity")
    air_bulk_viscosity: float | None = _parameter(
        None, "Pa s", "air bulk viscosity (div u = -p / it; model.md revision 1); default: incompressible air"
    )
    open_top: bool = _parameter(True, "-", "the top of the box is open (zero traction); off: free slip (revision 1)")
    # Loading and time stepping.
    gravity_steps: int = _parameter(50, "-", "gravity increments of the ramp")
    ramp_dt: float = _parameter(0.01, "s", "time step of each ramp increment")
    t_end: float = _parameter(4.0, "s", "physical time of the flow after the ramp, at most")
    stop_at_rest: bool = _parameter(True, "-", "end the run once the soil is at rest (rest_speed, rest_duration)")
    rest_speed: float = _parameter(
        0.01, "m/s", "the soil is at rest when its mass-weighted rms speed stays below this for rest_duration",
        needs="stop_at_rest",
    )
    rest_duration: float = _parameter(
        0.1, "s", "how long the soil's rms speed must stay below rest_speed (longer than t_end: the run goes to t_end)",
        needs="stop_at_rest",
    )
    quasi_static: bool = _parameter(
        False, "-", "drop the inertia term rho (u - u_old) / dt (the seed's formulation; no solution past failure)"
    )
    flip_fraction: float = _parameter(
        0.0, "-", "FLIP share of the particle-velocity update (0: PIC; model.md 1, docs/notes.md)"
    )
    courant: float = _parameter(
        0.5, "-",
        "Courant number on particle motion (above 1 a particle may cross elements in a step; 1e3: dt_max decides)",
    )
    dt_max: float = _parameter(0.02, "s", "largest flow time step")
    output_every: int = _parameter(10, "-", "steps per compiled chunk (outputs and checkpoints between chunks)")
    # Nonlinear and linear solver.
    nonlinear_solver: str = _parameter(
        "picard", "-", "nonlinear step: 'picard' (secant fixed point with Anderson mixing) or 'newton' "
        "(exact Jacobian, GMRES; relative residual nonlinear_residual, at most min(max_iterations, 40))"
    )
    nonlinear_rtol: float = _parameter(1e-5, "-", "relative velocity change to stop the nonlinear iteration")
    nonlinear_atol: float = _parameter(
        1e-9, "m/s", "velocity change (2-norm over the nodes) that also stops it: at rest the relative one is round-off"
    )
    nonlinear_residual: float = _parameter(1e-5, "-", "relative momentum residual to stop the nonlinear iteration")
    max_iterations: int = _parameter(300, "-", "nonlinear iterations per step at most")
    accelerated_iterations: int = _parameter(
        60, "-", "Anderson-accelerated iterations of a step; plain Picard ones after them"
    )
    stall_window: int = _parameter(
        25, "-", "plain iterations per window of the stall test: a step stops as failed (then retried) "
        "when a window brings no progress that could reach the tolerances by max_iterations (0: off)"
    )
    stokes_rtol: float = _parameter(1e-9, "-", "relative tolerance of each Stokes solve")
    stokes_solver: str = _parameter(
        "minres", "-", "Stokes solver: 'minres' (one V-cycle per iteration) or 'schur_cg' (inner solves)"
    )
    adjoint_rtol: float = _parameter(1e-6, "-", "relative tolerance of the implicit-gradient solve of each step")
    retries: int = _parameter(2, "-", "retries of a failed step with half the time step")

    def __post_init__(self):
        # Each range is what the scenario's laws accept (jaxlip.materials) or stricter, where
        # a wider one has no physical meaning. Relations between fields are checked on the
        # later field, once the earlier is known to be in range.
        for name in ("length", "height", "gravity", "unit_weight", "ramp_dt", "t_end", "rest_speed", "rest_duration",
                     "courant", "dt_max"):
            _check(self, name, 0.0)
        for name in ("nx", "ny", "particles_per_side", "gravity_steps", "output_every", "max_iterations",
                     "accelerated_iterations"):
            _check_count(self, name, 1)
        _check_count(self, "stall_window", 0, " (0: off)")
        _check_count(self, "retries", 0)
        _check(self, "slope", 0.0, 90.0, low_closed=True)
        _check(self, "soil_x0", 0.0, self.length, low_closed=True, why=": the soil lies in the box ({length})")
        _check(self, "soil_length", 0.0, self.length - self.soil_x0,
               why=": the soil, from {soil_x0}, lies in the box ({length})")
        _check(self, "soil_height", 0.0, self.height, why=": the soil lies in the box ({height})")
        # Elasticity: K = E / (3 (1 - 2 nu)) and G = E / (2 (1 + nu)) finite and > 0.
        for prefix in ("", "obstacle_"):
            _check(self, prefix + "youngs_modulus", 0.0)
            _check(self, prefix + "poisson_ratio", -1.0, 0.5, why=": 0.5 makes the bulk modulus infinite")
        # Plasol (model.md 4): the friction hardens from phi_0 to phi_f; the dilatancy angle
        # stays at or below the friction angle (the flow is at most associated), and
        # Taylor's rule psi_0 = phi_0 - (phi_f - psi_f) keeps it above -90 degrees.
        _check(self, "phi_f", 0.0, 90.0)
        _check(self, "phi_0", 0.0, self.phi_f, high_closed=True,
               why=": the friction angle hardens from {phi_0} up to {phi_f}")
        _check(
            self, "psi_f", self.phi_f - self.phi_0 - 90.0, self.phi_f, high_closed=True,
            why=": the dilatancy angle stays at or below the friction angle ({phi_f}), and Taylor's rule with "
            "{phi_0} keeps its initial value above -90",
        )
        _check(self, "cf", 0.0)
        if self.c0 is not None:
            _check(self, "c0", 0.0, why=" (None, the default: C_f / 5)")
        for name in ("b_p", "b_c", "eta"):
            _check(self, name, 0.0)
        _check(self, "lode_exponent", high=0.0)
        for name in ("so", "mud_tensile_strength", "smooth_width", "nonlinear_atol"):
            _check(self, name, 0.0, low_closed=True)
        _check(self, "flip_fraction", 0.0, 1.0, low_closed=True, high_closed=True)
        _check(self, "d2w_threshold", -1.0, 1.0, why=": the normalised second-order work lies in [-1, 1]")
        if self.obstacle:
            _check(self, "obstacle_x0", self.soil_x0 + self.soil_length, self.length,
                   why=": the obstacle stands past the soil ({soil_x0} + {soil_length}) in the box ({length})")
            _check(self, "obstacle_x1", self.obstacle_x0, self.length,
                   why=": the obstacle spans {obstacle_x0} to {obstacle_x1} in the box ({length})")
            _check(self, "obstacle_height", 0.0, self.height, why=": the obstacle stands in the box ({height})")
            self._check_obstacle_base()
        _check(self, "air_viscosity", 0.0)
        if self.air_bulk_viscosity is not None:
            _check(self, "air_bulk_viscosity", 0.0, why=" (None, the default: incompressible air)")
        for name in ("nonlinear_rtol", "nonlinear_residual", "stokes_rtol", "adjoint_rtol"):
            _check(self, name, 0.0, 1.0)
        if self.nonlinear_solver not in NONLINEAR_SOLVERS:
            raise ParameterError("nonlinear_solver", self.nonlinear_solver, None, f"must be one of {NONLINEAR_SOLVERS}")
        if self.stokes_solver not in STOKES_SOLVERS:
            raise ParameterError("stokes_solver", self.stokes_solver, None, f"must be one of {STOKES_SOLVERS}")

    def _check_obstacle_base(self):
        # mudflow() fixes the mesh nodes on the obstacle's base (Mesh.nodes_in_box, within
        # h / 1000): without one the obstacle would float.
        hx = self.length / self.nx
        tolerance = 1e-3 * min(hx, self.height / self.ny)
        first_node = math.ceil((self.obstacle_x0 - tolerance) / hx) * hx
        if first_node > self.obstacle_x1 + tolerance:
            raise ParameterError(
                "obstacle_x1", self.obstacle_x1, _unit("obstacle_x1"),
                f"must lie in [{_shown(first_node)}, {_shown(self.length)}): the obstacle's base, from "
                f"{{obstacle_x0}}, must hold a mesh node to fix (node spacing {{length}} / {{nx}} = {_shown(hx)} m)",
            )

    @property
    def iteration_limit(self) -> int:
        """Nonlinear iterations a step may take: ``max_iterations``, at most 40 with Newton."""
        return min(self.max_iterations, NEWTON_MAX_ITERATIONS) if self.nonlinear_solver == "newton" else self.max_iterations

    @property
    def inertia(self) -> bool:
        """Whether the momentum balance has the inertia term (model.md 1: unless quasi-static)."""
        return not self.quasi_static

    @property
    def cohesion_0(self):
        """``C_0`` [Pa]: given, or ``C_f / 5``."""
        return self.cf / 5.0 if self.c0 is None else self.c0

    @property
    def density(self):
        """Soil density [kg/m^3] from the unit weight at the nominal gravity."""
        return self.unit_weight / self.gravity

    def gravity_vector(self) -> Float[Array, "2"]:
        """``g (sin slope, -cos slope)`` [m/s^2]."""
        angle = math.radians(self.slope)
        return self.gravity * jnp.array([math.sin(angle), -math.cos(angle)])

    def as_dict(self) -> dict:
        """The parameters as plain numbers (for JSON and HDF5 attributes)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)} | {
            "cohesion_0_used": _plain(self.cohesion_0)
        }


def _plain(value):
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return float(value)


def _unit(name: str) -> str:
    return {f.name: f.metadata.get("unit", "") for f in dataclasses.fields(MudflowParameters)}[name]


def _shown(value) -> str:
    """A value as a message shows it: ``90`` for 90.0, ``inf``, ``'gmres'``."""
    if isinstance(value, (str, bool)) or value is None:
        return repr(value)
    if isinstance(value, numbers.Integral):
        return str(value)
    try:
        return f"{float(value):.15g}"
    except (TypeError, ValueError):
        return repr(value)


def _check(p: MudflowParameters, name: str, low=-math.inf, high=math.inf, *, low_closed=False, high_closed=False,
           why=""):
    """Raise ``ParameterError`` unless field ``name`` is a finite number between ``low`` and
    ``high`` (open ends unless ``low_closed`` / ``high_closed``; never closed at infinity).
    Skipped where the value or a bound is a JAX tracer (a parameter being differentiated):
    its value is not known."""
    value = getattr(p, name)
    if any(isinstance(v, jax.core.Tracer) for v in (value, low, high)):
        return
    low_ok = (lambda x: x >= low) if low_closed else (lambda x: x > low)
    high_ok = (lambda x: x <= high) if high_closed else (lambda x: x < high)
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    # The ends at infinity are open, so inf fails them (it passes "> 0"), as NaN fails every
    # comparison: the value is finite.
    if low_ok(number) and high_ok(number):
        return
    if high == math.inf:
        allowed = f"be {'>=' if low_closed else '>'} {_shown(low)} and finite"
    elif low == -math.inf:
        allowed = f"be {'<=' if high_closed else '<'} {_shown(high)} and finite"
    else:
        allowed = f"lie in {'[' if low_closed else '('}{_shown(low)}, {_shown(high)}{']' if high_closed else ')'}"
    raise ParameterError(name, value, _unit(name), f"must {allowed}{why}")


def _check_count(p: MudflowParameters, name: str, minimum: int, why=""):
    """Raise ``ParameterError`` unless field ``name`` is an integer >= ``minimum``."""
    value = getattr(p, name)
    if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= minimum):
        raise ParameterError(name, value, None, f"must be an integer >= {minimum}{why}")


class Tracking(eqx.Module):
    """Constants of the per-step observation."""

    obstacle_base: Float[Array, " n_nodes"]  # 1.0 at the obstacle's fixed base nodes
    point_p: Int[Array, ""]  # particle slot followed as P (obstacle's top upstream corner)
    point_p_prime: Int[Array, ""]  # particle slot followed as P' (its upstream base)
    p_initial_x: Float[Array, ""]  # [m]


class Mudflow(eqx.Module):
    """A built scenario: the model, its initial state, what a step records and the full
    gravity vector [m/s^2] (the ramp scales it). It holds no Python numbers of the
    parameters, so scenarios that differ only in material parameters compile once."""

    model: Model
    state: State
    tracking: Tracking
    gravity: Float[Array, "2"]


def _array(value):
    # Parameters as arrays are traced, not compiled in: runs that differ only in them
    # (a study, a calibration) share one compilation, and they can be differentiated.
    return jnp.asarray(value, dtype=float)


def soil_law_params(p: MudflowParameters, eta=None, so=None, cf=None) -> TransitionParams:
    """The soil's transition-law parameters; ``eta``, ``so``, ``cf`` override ``p``'s (they
    may be tracers). ``C_0`` stays ``C_f / 5`` unless ``p.c0`` is given."""
    eta = p.eta if eta is None else eta
    so = p.so if so is None else so
    cf = p.cf if cf is None else cf
    c0 = cf / 5.0 if p.c0 is None else p.c0
    elastic = ElasticParams(youngs_modulus=_array(p.youngs_modulus), poisson_ratio=_array(p.poisson_ratio))
    plasol = PlasolParams(
        elastic=elastic,
        phi_c0=_array(p.phi_0),
        phi_cf=_array(p.phi_f),
        phi_e0=_array(p.phi_0),
        phi_ef=_array(p.phi_f),
        psi_cf=_array(p.psi_f),
        psi_ef=_array(p.psi_f),
        cohesion_0=_array(c0),
        cohesion_f=_array(cf),
        b_p=_array(p.b_p),
        b_c=_array(p.b_c),
        lode_exponent=_array(p.lode_exponent),
    )
    bingham = BinghamParams(viscosity=_array(eta), yield_stress=_array(so))
    return TransitionParams(
        plasol=plasol,
        bingham=bingham,
        d2w_threshold=_array(p.d2w_threshold),
        refluidize=jnp.asarray(p.refluidize),
        mud_tensile_strength=_array(p.mud_tensile_strength),
        apex_fluidises=jnp.asarray(p.apex_fluidises),
        smooth_width=p.smooth_width,
    )


# The fields mudflow() builds the initial state from (mesh, particles and their materials,
# phases and fields, the clock of the ramp): a checkpoint holds a state built with them,
# which a run with other values cannot resume.
INITIAL_STATE_FIELDS = (
    "length", "height", "nx", "ny", "particles_per_side", "soil_x0", "soil_length", "soil_height", "obstacle",
    "obstacle_x0",
    "obstacle_x1", "obstacle_height", "fluid_from_start", "quasi_static", "gravity_steps", "ramp_dt",
)


def mudflow(parameters: MudflowParameters | None = None, **overrides) -> Mudflow:
    """Build the seed scenario; ``overrides`` replace fields of ``MudflowParameters``
    (e.g. ``mudflow(nx=36, ny=24, cf=15e3)``). Keep the parameters: :func:`step_inputs`
    and ``jaxlip.runs`` need them beside the returned ``Mudflow``."""
    p = dataclasses.replace(parameters or MudflowParameters(), **overrides)
    mesh = Mesh(p.nx, p.ny, p.length, p.height)
    walls = ("bottom", "right") if p.open_top else ("bottom", "right", "top")
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "left").free_slip(mesh, *walls)
    base = np.zeros(mesh.n_nodes)
    if p.obstacle:
        base_nodes = mesh.nodes_in_box(p.obstacle_x0, p.obstacle_x1, 0.0, 0.0)  # not empty (MudflowParameters checks)
        bc = bc.fix(base_nodes, (0, 1), 0.0)
        base[base_nodes] = 1.0

    positions = regular_layout(mesh, p.particles_per_side)
    rules = [(rectangle(p.soil_x0, p.soil_x0 + p.soil_length, 0.0, p.soil_height), SOIL)]
    if p.obstacle:
        rules.append((rectangle(p.obstacle_x0, p.obstacle_x1, 0.0, p.obstacle_height), OBSTACLE))
    material = assign_material(positions, rules, background=AIR)
    n = positions.shape[0]
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n))
    if p.fluid_from_start:
        fluid = jnp.where(material == SOIL, FLUID, SOLID).astype(jnp.int32)
        states = eqx.tree_at(lambda s: (s.phase, s.failure), states, (fluid, (fluid == FLUID).astype(float)))
    fields = {MATERIAL_STATE: states}
    if p.inertia:
        fields[PARTICLE_VELOCITY] = jnp.zeros((n, 2))
    swarm = create_swarm(positions, material, fields=fields, capacity_factor=1.5)

    counts = np.bincount(np.asarray(material), minlength=3)
    laws = (viscous.update, transition.update, maxwell.update)
    params = (
        ViscousParams(
            viscosity=_array(p.air_viscosity),
            bulk_viscosity=_array(math.inf if p.air_bulk_viscosity is None else p.air_bulk_viscosity),
        ),
        soil_law_params(p),
        MaxwellParams(
            elastic=ElasticParams(
                youngs_modulus=_array(p.obstacle_youngs_modulus), poisson_ratio=_array(p.obstacle_poisson_ratio)
            )
        ),
    )
    # The soil's return map runs on the soil only (compacted to its capacity); population
    # control may grow the soil to twice its initial particle count before a step reports
    # the shortage (as an unconverged material update).
    capacities = (
        None,
        min(swarm.capacity, 2 * max(int(counts[SOIL]), 1)),
        min(swarm.capacity, 2 * max(int(counts[OBSTACLE]), 1)),
    )
    settings = FemlipSettings(
        rtol=p.nonlinear_rtol,
        atol=p.nonlinear_atol,
        residual_rtol=p.nonlinear_residual,
        max_iterations=p.max_iterations,
        anderson_iterations=p.accelerated_iterations,
        stall_window=p.stall_window,
        on_failure="flag",
        adjoint_rtol=p.adjoint_rtol,
        # MINRES's test is on the preconditioned residual of the whole system; two orders
        # below stokes_rtol its velocities are as accurate as Schur CG's at stokes_rtol
        # (docs/stokes.md, "The mudflow's solves").
        # A Newton step that needs more than 40 iterations is failing: let the retry halve dt.
        newton=(
            Newton(rtol=p.nonlinear_residual, max_iterations=p.iteration_limit)
            if p.nonlinear_solver == "newton" else None
        ),
        stokes=StokesSettings(
            rtol=p.stokes_rtol,
            inner_rtol=p.stokes_rtol / 10,
            method=p.stokes_solver,
            minres_rtol=p.stokes_rtol / 100,
            on_failure="flag",
        ),
    )
    physics = FemlipPhysics(
        bc=bc,
        laws=laws,
        params=params,
        density=jnp.array([0.0, 1.0, 0.0]) * p.density,
        gravity=jnp.zeros(2),
        settings=settings,
        capacities=capacities,
        inertia=p.inertia,
        flip=_array(p.flip_fraction),
    )
    model = Model(
        mesh,
        physics,
        PopulationControl(p.particles_per_side),
        courant=jnp.asarray(p.courant, dtype=float),
        dt_max=jnp.asarray(p.dt_max, dtype=float),
        retries=p.retries,
        filler_materials=(AIR,),
        open_top=p.open_top,
    )
    zero = jnp.zeros((mesh.n_nodes, 2))
    state = State(
        swarm,
        zero,
        jnp.zeros(mesh.n_elements),
        jnp.asarray(-p.gravity_steps * p.ramp_dt),
        jnp.zeros((), jnp.int32),
        jnp.zeros(()),
        zero,
    )
    tracking = _tracking(p, swarm, base)
    return Mudflow(model, state, tracking, p.gravity_vector())


def _tracking(p: MudflowParameters, swarm, base) -> Tracking:
    positions = np.asarray(swarm.positions)
    obstacle = np.asarray(swarm.active & (swarm.material == OBSTACLE))

    def nearest(point):
        if not obstacle.any():
            return 0
        distance = np.linalg.norm(positions - np.asarray(point), axis=1)
        return int(np.argmin(np.where(obstacle, distance, np.inf)))

    p_slot = nearest((p.obstacle_x0, p.obstacle_height))
    return Tracking(
        obstacle_base=jnp.asarray(base),
        point_p=jnp.asarray(p_slot),
        point_p_prime=jnp.asarray(nearest((p.obstacle_x0, 0.0))),
        p_initial_x=jnp.asarray(positions[p_slot, 0]),
    )


class Observation(eqx.Module):
    """What one step records (model.md section 7, issue columns), SI units."""

    time: Float[Array, ""]  # [s] at the end of the step (0 at the end of the ramp)
    gravity: Float[Array, ""]  # [m/s^2] magnitude applied in the step
    force: Float[Array, "2"]  # [N/m] on the obstacle: minus the reactions at its base
    dx_p: Float[Array, ""]  # [m] x-displacement of P
    j_p_prime: Float[Array, ""]  # [Pa] stress norm J = II at P'
    front_x: Float[Array, ""]  # [m] largest x of a soil particle
    max_speed: Float[Array, ""]  # [m/s] largest soil particle speed
    mean_velocity: Float[Array, "2"]  # [m/s] soil velocity averaged over its area (smooth in the parameters)
    phase_counts: Int[Array, "4"]  # soil particles SOLID, FAILED, FLUID, REST
    n_plastic: Int[Array, ""]  # soil particles with plastic strain (eps_eq > 0)
    soil_area: Float[Array, ""]  # [m^2] integration weight of the soil
    soil_mass: Float[Array, ""]  # [kg/m] sum of weight x density of the soil particles
    soil_rms_speed: Float[Array, ""]  # [m/s] mass-weighted root-mean-square speed of the soil
    quiet_for: Float[Array, ""]  # [s] how long soil_rms_speed has stayed below the rest speed
    equilibrium: Float[Array, ""]  # |sum of all reactions + body force| / |body force| [-]


def observe(model: Model, tracking: Tracking, state: State, series: Series, quiet_for=0.0) -> Observation:
    """The recorded quantities after a step (``series``: that step's ``model.step`` output;
    ``quiet_for`` [s]: the rest tally after it, :func:`advance`)."""
    swarm = state.swarm
    soil = swarm.active & (swarm.material == SOIL)
    states = swarm.fields[MATERIAL_STATE]
    element, local, _ = model.mesh.locate(swarm.positions)
    velocities = interpolate(model.mesh, state.velocity, element, local)
    phase_counts = jnp.stack([jnp.sum(soil & (states.phase == k)) for k in (SOLID, FAILED, FLUID, REST)])
    force = -jnp.sum(tracking.obstacle_base[:, None] * state.reactions, axis=0)
    body = series.body_force
    body_size = jnp.linalg.norm(body)
    return Observation(
        time=state.time,
        gravity=jnp.linalg.norm(model.physics.gravity),
        force=force,
        dx_p=swarm.positions[tracking.point_p, 0] - tracking.p_initial_x,
        j_p_prime=second_invariant(states.stress[tracking.point_p_prime]),
        front_x=jnp.max(jnp.where(soil, swarm.positions[:, 0], 0.0)),
        max_speed=max_speed(velocities, soil),
        mean_velocity=series.material_flux[SOIL] / jnp.where(series.material_area[SOIL] > 0, series.material_area[SOIL], 1.0),
        phase_counts=phase_counts.astype(jnp.int32),
        n_plastic=jnp.sum(soil & (states.eps_eq > 0)).astype(jnp.int32),
        soil_area=series.material_area[SOIL],
        soil_mass=series.material_mass[SOIL],
        soil_rms_speed=soil_rms_speed(series),
        quiet_for=jnp.asarray(quiet_for, dtype=float),
        equilibrium=jnp.linalg.norm(series.reaction_total + body) / jnp.where(body_size > 0, body_size, 1.0),
    )


def soil_rms_speed(series: Series) -> Float[Array, ""]:
    """``sqrt(sum m_p |u_p|^2 / sum m_p)`` over the soil's integration points [m/s]."""
    mass = series.material_mass[SOIL]
    return jnp.sqrt(series.material_speed2[SOIL] / jnp.where(mass > 0, mass, 1.0))


class StepInputs(eqx.Module):
    """Per-step inputs of :func:`advance` (leading axis: steps)."""

    gravity_factor: Float[Array, " steps"]  # of the full gravity vector [-]
    dt_max: Float[Array, " steps"]  # step cap [s]
    t_stop: Float[Array, " steps"]  # steps starting at or after this time are skipped [s]
    end_of_ramp: Bool[Array, " steps"]  # the clock is set to t = 0 after this step
    # [m/s] the soil is quiet in a step whose rms speed is below this (0: never, as in the ramp)
    rest_speed: Float[Array, " steps"]
    rest_duration: Float[Array, " steps"]  # [s] quiet time after which the run is at rest


def step_inputs(p: MudflowParameters, first: int, count: int, t_stop: float) -> StepInputs:
    """Inputs of steps ``first .. first + count - 1`` of a run (0-based): the gravity ramp's
    ``gravity_steps`` increments of ``ramp_dt``, then flow steps at full gravity that stop
    at ``t_stop`` (at most ``t_end``), or once the soil is at rest (``stop_at_rest``)."""
    index = np.arange(first, first + count)
    ramp = index < p.gravity_steps
    return StepInputs(
        gravity_factor=jnp.asarray(np.where(ramp, (index + 1) / p.gravity_steps, 1.0)),
        dt_max=jnp.asarray(np.where(ramp, p.ramp_dt, p.dt_max)),
        t_stop=jnp.asarray(np.where(ramp, np.inf, min(t_stop, p.t_end))),
        end_of_ramp=jnp.asarray(index == p.gravity_steps - 1),
        rest_speed=jnp.asarray(np.where(ramp | (not p.stop_at_rest), 0.0, p.rest_speed)),
        rest_duration=jnp.asarray(np.full(count, p.rest_duration)),
    )


def step_ok(series: Series, ran: Bool[Array, "..."]) -> Bool[Array, "..."]:
    """A step is fine if it was skipped, or converged (after its retries) with finite values."""
    return ~ran | (series.converged & series.finite)


def advance(
    scenario: Mudflow, state: State, inputs: StepInputs, quiet_for: float | Float[Array, ""] = 0.0
) -> tuple[State, tuple[Series, Observation, jax.Array]]:
    """Steps of the scenario as one ``lax.scan`` (jit it with ``eqx.filter_jit``).

    Returns the final state and, per step, its ``Series``, ``Observation`` and whether it
    ran (steps that would start at or after ``t_stop`` are skipped, so that a fixed-length
    chunk can end a run at ``t_end``). A step never overshoots ``t_stop``. The soil is at
    rest (model.md 7) once its rms speed has stayed below ``rest_speed`` for
    ``rest_duration``: ``Observation.quiet_for`` counts that time (``quiet_for``: its value
    after the previous chunk), and the steps after it are skipped too. After a step that
    did not converge (after its retries) or produced non-finite values the rest of the chunk
    is skipped too: the run stops there, and stepping on from that state would cost up to
    ``(retries + 1) x max_iterations`` iterations per step for nothing. The final state is
    then that failed step's, where its NaN, if any, can be found.
    """
    model, tracking, gravity = scenario.model, scenario.tracking, scenario.gravity

    def one(s: State, quiet, x: StepInputs):
        cap = jnp.minimum(x.dt_max, x.t_stop - s.time)
        m = eqx.tree_at(lambda m: (m.physics.gravity, m.dt_max), model, (gravity * x.gravity_factor, cap))
        new, series = step(m, s)
        # The ramp's clock is numerical (quasi-static): the flow starts at t = 0.
        new = eqx.tree_at(lambda s: s.time, new, jnp.where(x.end_of_ramp, 0.0, new.time))
        quiet = jnp.where(soil_rms_speed(series) < x.rest_speed, quiet + series.dt, 0.0)
        return new, (series, observe(m, tracking, new, series, quiet))

    # The skipped branch needs the shapes of a step's records: through a jitted ``one`` its
    # trace is cached, so the step (the costliest part of tracing) is traced once, not twice.
    one = eqx.filter_jit(one)

    def body(carry, x: StepInputs):
        s, healthy, quiet = carry
        # Round-off guard: a remainder below 1e-9 s is the end.
        at_rest = (x.rest_speed > 0) & (quiet >= x.rest_duration - 1e-9)
        runs = (s.time < x.t_stop - 1e-9) & healthy & ~at_rest

        def skip(s, quiet, x):
            blank = jax.tree.map(jnp.zeros_like, eqx.filter_eval_shape(one, s, quiet, x)[1])
            return s, blank

        new, recorded = jax.lax.cond(runs, one, skip, s, quiet, x)
        series, observation = recorded
        healthy = healthy & step_ok(series, runs)
        quiet = jnp.where(runs, observation.quiet_for, quiet)
        return (new, healthy, quiet), (*recorded, runs)

    carry = (state, jnp.asarray(True), jnp.asarray(quiet_for, dtype=float))
    (state, _, _), recorded = jax.lax.scan(body, carry, inputs)
    return state, recorded
