"""The parameters of the seed scenario (model.md section 7): ``MudflowParameters``, every
number with its unit, help and allowed range, and ``ParameterError``, what construction
raises for a value out of its range."""

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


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
    them can be differentiated (``jaxlip.mudflow.gradients``); geometry, mesh and step counts are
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
        False, "-", "soil points at the apex of the yield cone (torn open) fail and flow (not in model.md; docs/limitations.md)"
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
        0.0, "-", "FLIP share of the particle-velocity update (0: PIC; model.md 1, docs/limitations.md)"
    )
    courant: float = _parameter(
        0.5, "-",
        "Courant number on particle motion (above 1 a particle may cross elements in a step; 1e3: dt_max decides)",
    )
    dt_max: float = _parameter(0.02, "s", "largest flow time step")
    output_every: int = _parameter(10, "-", "steps per compiled chunk (outputs and checkpoints between chunks)")
    # Nonlinear and linear solver.
    nonlinear_solver: str = _parameter(
        "newton", "-", "nonlinear step: 'picard' (secant fixed point with Anderson mixing) or 'newton' "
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
    # Six halvings reach dt / 64: on 36 x 24 the ramp's increment 41 converges at dt / 8 only
    # (Newton finds no root at dt, dt / 2 or dt / 4 within its 40 iterations).
    retries: int = _parameter(6, "-", "retries of a failed step with half the time step")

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

