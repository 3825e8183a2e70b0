"""The time loop: a ``Model`` (what is fixed for a run) and a ``State`` (what evolves).

One step (model.md section 2, design.md data flow)::

    element, local, weights = integration_points(mesh, swarm)        # weights every step
    physics  -> nodal velocity, element pressure, updated particle fields (over dt)
    dt       = min(dt_max, courant * h / max |u at active particles|)
    swarm    = advect(mesh, swarm, velocity, dt)                      # Runge-Kutta
    swarm, _ = control_population(mesh, swarm, control)

Where the physics is instantaneous (``Physics.depends_on_dt`` False: viscous Stokes flow),
``dt`` is set on the velocity just solved, so the Courant bound holds exactly. Where the
physics needs ``dt`` before its solve (a viscoelastic material update), ``dt`` is set on
the previous step's velocity (the initial state holds one solve) so that the physics and
the advection use the same step; the Courant number then reached on the new velocity is
recorded (``Series.courant``), not hidden.

The physics is pluggable (``jaxlip.physics``): any ``eqx.Module`` with the ``Physics``
call signature.

Every run goes through :func:`advance`, one ``lax.scan`` of steps over a ``Schedule`` (per
step: gravity, step cap, stop time, clock restart) with an optional ``Observer`` (a record
per step and a tally that can end the run): ``run_chunk`` advances the model as it is,
``jaxlip.mudflow.stepping.advance`` adds the mudflow's load ramp, records and rest test.
``run`` is a Python loop over one jitted ``run_chunk`` of ``output_every`` steps: every chunk
has the same shapes and length, so it compiles once, and a run resumed from a checkpoint
taken at a chunk boundary executes the very same program (bit-identical results).
"""

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .mesh import Mesh, gather_grid
from .physics import Loads, Physics, PhysicsOutput
from .swarm import (
    RUNGE_KUTTA,
    PopulationControl,
    Swarm,
    advect,
    control_population,
    escaped_particles,
    integration_points,
    max_speed,
    particle_velocities,
)


class Model(eqx.Module):
    """Everything fixed during a run.

    Attributes:
        mesh, physics, control: the mesh, the per-step physics, the population bounds.
        courant: bound on the particle displacement per step in units of the smaller
            element size [-].
        dt_max: cap on the step [s]. ``courant`` and ``dt_max`` as Python floats are
            compiled into the step (changing one recompiles); as arrays they are traced.
        advection: a ``swarm.RUNGE_KUTTA`` method (static).
        periodic: directions (x, y) in which particles leaving the box re-enter at the
            opposite side (match the boundary conditions' ``periodic_x`` / ``periodic_y``).
        retries: where the physics depends on ``dt`` and a step does not converge, or its
            particles would move more than ``COURANT_SLACK`` times the Courant bound on
            the velocity just solved, retry it up to this many times, halving ``dt`` (or
            less, down to that bound) each time (static). The retries are a
            ``lax.while_loop``, which reverse-mode differentiation cannot pass: use 0 for
            runs under ``jax.grad``.
        check_escapes: stop (``eqx.error_if``) when an active particle leaves the box
            (static). Either way a step counts its escaped particles (``Series.n_escaped``)
            and a run that stops on failure (``advance(..., stop_on_failure=True)``) stops
            at such a step; off, that count is the only check, so the compiled program
            holds no host callback and JAX's persistent compilation cache can keep it
            (``jaxlip.mudflow`` runs so and names the particle on the host).
        filler_materials: ids of the materials that only fill the box (the air of
            model.md 2, static): their particles do not bound the time step (they may move
            faster than the Courant number allows), so one that overshoots a wall in a
            step is removed rather than an error, and with ``open_top`` they leave the box
            through its top and are removed too (population control refills behind them).
        open_top: the top of the box is open (zero traction, static): filler particles that
            cross it are removed; any other particle that leaves the box is still an error.
    """

    mesh: Mesh
    physics: Physics
    control: PopulationControl
    courant: float = 0.5
    dt_max: float = 1.0
    advection: str = eqx.field(static=True, default="rk2")
    periodic: tuple[bool, bool] = eqx.field(static=True, default=(False, False))
    retries: int = eqx.field(static=True, default=0)
    check_escapes: bool = eqx.field(static=True, default=True)
    filler_materials: tuple[int, ...] = eqx.field(static=True, default=())
    open_top: bool = eqx.field(static=True, default=False)

    def active_filler(self, swarm: Swarm) -> Bool[Array, " capacity"]:
        """Active particles of a filler material."""
        filler = jnp.zeros(swarm.capacity, bool)
        for material in self.filler_materials:
            filler = filler | (swarm.material == material)
        return swarm.active & filler

    def bounding(self, swarm: Swarm) -> Bool[Array, " capacity"]:
        """The particles whose speed bounds the time step: active, not filler."""
        return swarm.active & ~self.active_filler(swarm)

    def __check_init__(self):
        if isinstance(self.courant, float) and isinstance(self.dt_max, float):
            if not (self.courant > 0 and self.dt_max > 0):
                raise ValueError(f"Model: courant={self.courant} and dt_max={self.dt_max} must be > 0")
        if self.advection not in RUNGE_KUTTA:
            raise ValueError(f"Model: advection={self.advection!r} must be one of {sorted(RUNGE_KUTTA)}")
        if self.retries < 0:
            raise ValueError(f"Model: retries={self.retries} must be >= 0")


class State(eqx.Module):
    """Everything a step changes: the swarm and the fields of the last solve.

    Scalars are 0-d arrays so that every step sees the same types (no retrace).
    """

    swarm: Swarm
    velocity: Float[Array, "n_nodes 2"]  # [m/s] of the last solve
    pressure: Float[Array, " n_elements"]  # [Pa] of the last solve
    time: Float[Array, ""]  # [s]
    step: Int[Array, ""]
    dt: Float[Array, ""]  # [s] length of the last step (0 before the first)
    reactions: Float[Array, "n_nodes 2"]  # [N/m] support forces of the last solve


class Series(eqx.Module):
    """Per-step diagnostics (leading axis: steps; after ``run``, numpy arrays).

    The solve's ``loads`` are the physics' own record (``PhysicsOutput.loads``). Its
    iterations, residual and convergence flags are copied: every physics fills them from its
    own solver's record (a ``StokesSolution``, ``femlip.StepDiagnostics``), which also holds
    nodal fields that a per-step series should not stack.
    """

    time: Float[Array, " steps"]  # [s] at the end of the step
    dt: Float[Array, " steps"]  # [s]
    v_rms: Float[Array, " steps"]  # [m/s] of the step's velocity field
    courant: Float[Array, " steps"]  # max particle displacement / h reached on the step
    iterations: Int[Array, " steps"]
    linear_iterations: Int[Array, " steps"]  # the solve's linear work (PhysicsOutput.linear_iterations)
    # Solves thrown away for a shorter step (Model.retries) and their nonlinear iterations:
    # work the step cost beyond its own ``iterations``
    retries: Int[Array, " steps"]
    rejected_iterations: Int[Array, " steps"]
    converged: Bool[Array, " steps"]
    residual: Float[Array, " steps"]
    linear_converged: Bool[Array, " steps"]  # the step's Stokes solves all converged
    material_converged: Bool[Array, " steps"]  # the step's local material solves all converged
    n_active: Int[Array, " steps"]  # particles after population control
    n_still_starved: Int[Array, " steps"]  # elements below n_min after population control
    finite: Bool[Array, " steps"]  # velocity, pressure and particle fields all finite
    n_escaped: Int[Array, " steps"]  # active particles that ended the step outside the box
    reaction_total: Float[Array, "steps 2"]  # [N/m] sum of the reactions over all fixed dofs
    loads: Loads  # the step's solve: total body force, area, flux, mass, |u|^2 per material

    def then(self, later: "Series") -> "Series":
        """One step's record made of this step and the ``later`` one after it (a step that
        covers its time in parts, ``Schedule.cover``): time, fields and solve of the later,
        the two lengths added, the iterations summed, the flags of both."""
        both = lambda a, b: a & b  # noqa: E731
        return Series(
            time=later.time,
            dt=self.dt + later.dt,
            v_rms=later.v_rms,
            courant=jnp.maximum(self.courant, later.courant),
            iterations=self.iterations + later.iterations,
            linear_iterations=self.linear_iterations + later.linear_iterations,
            retries=self.retries + later.retries,
            rejected_iterations=self.rejected_iterations + later.rejected_iterations,
            converged=both(self.converged, later.converged),
            residual=jnp.maximum(self.residual, later.residual),
            linear_converged=both(self.linear_converged, later.linear_converged),
            material_converged=both(self.material_converged, later.material_converged),
            n_active=later.n_active,
            n_still_starved=later.n_still_starved,
            finite=both(self.finite, later.finite),
            n_escaped=jnp.maximum(self.n_escaped, later.n_escaped),
            reaction_total=later.reaction_total,
            loads=later.loads,
        )


def v_rms(mesh: Mesh, velocity: Float[Array, "n_nodes 2"]) -> Float[Array, ""]:
    """Root-mean-square speed ``sqrt(int |u|^2 dA / area)`` [m/s] of the Q1 field, exact.

    Over an element, ``int |u|^2 = area / 36 sum_ab m_ab u_a . u_b`` (the Q1 mass matrix:
    ``m_ab`` is 4 for a = b, 2 for corners sharing an edge, 1 across a diagonal), taken on
    the grid's corner values rather than at Gauss points (a quarter of the gathers).
    """
    corners = gather_grid(mesh.to_grid(velocity))  # (ny, nx, 4, 2), counter-clockwise

    def dot_with_shifted(shift):
        return jnp.sum(corners * jnp.roll(corners, -shift, axis=2))

    # Each edge pair once for shift 1, each diagonal pair twice for shift 2.
    total = 4.0 * dot_with_shifted(0) + 4.0 * dot_with_shifted(1) + dot_with_shifted(2)
    return jnp.sqrt(mesh.element_area / 36.0 * total / (mesh.lx * mesh.ly))


def _max_particle_speed(model: Model, swarm: Swarm, velocity: Float[Array, "n_nodes 2"]) -> Float[Array, ""]:
    return max_speed(particle_velocities(model.mesh, swarm, velocity), model.bounding(swarm))


def _courant_dt(model: Model, max_speed: Float[Array, ""]) -> Float[Array, ""]:
    h = min(model.mesh.hx, model.mesh.hy)
    # Guarded division: a speed too small to reach the bound (zero included) gives dt_max.
    bounded = max_speed * model.dt_max > model.courant * h
    return jnp.where(bounded, model.courant * h / jnp.where(bounded, max_speed, 1.0), model.dt_max)


def first_dt(model: Model, state: State) -> Float[Array, ""]:
    """The step [s] that ``step`` tries first where the physics depends on ``dt``: the
    Courant bound on the last solve's velocity at the particles, at most ``dt_max``."""
    return _courant_dt(model, _max_particle_speed(model, state.swarm, state.velocity))


# Named scopes label the compiled step's operations (``op_name`` in the optimised HLO, which
# a profiler trace names by fusion), so that its time can be split between the particle
# work and the physics inside the real program (``benchmarks/swarm_profile.py``).
PARTICLES_SCOPE, PHYSICS_SCOPE = "particles", "physics"


# Jitted so that a call with the same argument types is traced once: the retry loop's
# shapes, its body and the initial solve share one trace of the physics.
@eqx.filter_jit
def _solve(model: Model, swarm: Swarm, dt, velocity) -> PhysicsOutput:
    with jax.named_scope(PARTICLES_SCOPE):
        element, local, weights, _ = integration_points(model.mesh, swarm)
    with jax.named_scope(PHYSICS_SCOPE):
        return model.physics(model.mesh, swarm, element, local, weights, dt, velocity)


def initial_state(model: Model, swarm: Swarm) -> State:
    """The state at time 0: the swarm and one physics solve on it (``dt = dt_max``), which
    gives the first step its Courant bound where the physics depends on ``dt``."""
    dt = jnp.asarray(model.dt_max, dtype=float)
    out = _solve(model, swarm, dt, jnp.zeros((model.mesh.n_nodes, 2)))
    return State(
        out.swarm, out.velocity, out.pressure, jnp.zeros(()), jnp.zeros((), jnp.int32), jnp.zeros(()), out.reactions
    )


# A step whose particles would move more than this times the Courant bound on the velocity
# just solved is redone with a shorter step (where the physics depends on dt, the step is
# chosen on the previous velocity, which a sudden acceleration outruns).
COURANT_SLACK = 2.0


class Retries(eqx.Module):
    """The solves of a step thrown away for a shorter one (``Model.retries``)."""

    count: Int[Array, ""]
    iterations: Int[Array, ""]  # their nonlinear iterations, all together

    @staticmethod
    def none() -> "Retries":
        return Retries(jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def _solve_with_retries(
    model: Model, swarm: Swarm, dt, velocity
) -> tuple[PhysicsOutput, Float[Array, ""], Float[Array, "capacity 2"], Float[Array, ""], Retries]:
    """The physics over ``dt``, retried with a shorter step while it fails: half the last
    one, or less where the velocity just solved bounds it (``COURANT_SLACK``). Returns the
    output, the step used [s], its velocity at the particles [m/s] (the advection's first
    stage), their largest speed [m/s] and the solves thrown away."""

    def solved(dt):
        out = _solve(model, swarm, dt, velocity)
        with jax.named_scope(PARTICLES_SCOPE):
            at_particles = particle_velocities(model.mesh, out.swarm, out.velocity)
            return out, at_particles, max_speed(at_particles, model.bounding(swarm))

    if model.retries == 0:
        out, at_particles, speed = solved(dt)
        return out, dt, at_particles, speed, Retries.none()
    dt = jnp.asarray(dt, dtype=float)  # the same argument type in every call of _solve
    blank = jax.tree.map(jnp.zeros_like, eqx.filter_eval_shape(solved, dt))
    h = min(model.mesh.hx, model.mesh.hy)

    def again(carry):
        tries, used, (out, _, speed), _ = carry
        too_fast = used * speed > COURANT_SLACK * model.courant * h
        return (tries == 0) | ((tries <= model.retries) & (~out.converged | too_fast))

    def attempt(carry):
        tries, used, (rejected, _, speed), rejected_iterations = carry
        trial_dt = jnp.where(tries == 0, dt, jnp.minimum(0.5 * used, _courant_dt(model, speed)))
        # The blank's iterations are 0: only a solve thrown away for this one adds its own.
        return tries + 1, trial_dt, solved(trial_dt), rejected_iterations + rejected.iterations.astype(jnp.int32)

    start = (jnp.asarray(0), dt, blank, jnp.zeros((), jnp.int32))
    tries, used_dt, (out, at_particles, speed), rejected_iterations = jax.lax.while_loop(again, attempt, start)
    return out, used_dt, at_particles, speed, Retries((tries - 1).astype(jnp.int32), rejected_iterations)


def _all_finite(tree) -> Bool[Array, ""]:
    leaves = [leaf for leaf in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


def step(model: Model, state: State) -> tuple[State, Series]:
    """One time step (module docstring); returns the new state and its diagnostics."""
    mesh = model.mesh
    if model.physics.depends_on_dt:
        with jax.named_scope(PARTICLES_SCOPE):
            dt = first_dt(model, state)
        out, dt, at_particles, speed, retries = _solve_with_retries(model, state.swarm, dt, state.velocity)
    else:
        retries = Retries.none()
        out = _solve(model, state.swarm, jnp.asarray(model.dt_max, dtype=float), state.velocity)
        with jax.named_scope(PARTICLES_SCOPE):
            at_particles = particle_velocities(mesh, out.swarm, out.velocity)
            speed = max_speed(at_particles, model.bounding(out.swarm))
        dt = _courant_dt(model, speed)
    courant = dt * speed / min(mesh.hx, mesh.hy)
    with jax.named_scope(PARTICLES_SCOPE):
        filler = model.active_filler(out.swarm) if model.filler_materials else None
        swarm = advect(
            mesh, out.swarm, out.velocity, dt, model.advection, check=model.check_escapes, periodic=model.periodic,
            start_velocity=at_particles, leaves_top=filler if model.open_top else None, escapes_removed=filler,
        )
        n_escaped = jnp.sum(escaped_particles(mesh, swarm)).astype(jnp.int32)
        swarm, report = control_population(mesh, swarm, model.control)
    new = State(swarm, out.velocity, out.pressure, state.time + dt, state.step + 1, dt, out.reactions)
    series = Series(
        time=new.time,
        dt=dt,
        v_rms=v_rms(mesh, out.velocity),
        courant=courant,
        iterations=jnp.asarray(out.iterations, jnp.int32),
        linear_iterations=jnp.asarray(out.linear_iterations, jnp.int32),
        retries=retries.count,
        rejected_iterations=retries.iterations,
        converged=out.converged,
        residual=out.residual,
        linear_converged=jnp.asarray(out.linear_converged),
        material_converged=jnp.asarray(out.material_converged),
        n_active=swarm.n_active.astype(jnp.int32),
        n_still_starved=report.n_still_starved.astype(jnp.int32),
        finite=_all_finite((out.velocity, out.pressure, out.swarm.fields)),
        n_escaped=n_escaped,
        reaction_total=jnp.sum(out.reactions, axis=0),
        loads=out.loads,
    )
    return new, series


def step_ok(series: Series, ran: Bool[Array, "..."]) -> Bool[Array, "..."]:
    """A step is fine if it was skipped, or converged (after its retries) with finite values
    and every particle still in the box."""
    return ~ran | (series.converged & series.finite & (series.n_escaped == 0))


class Schedule(eqx.Module):
    """What changes from step to step in :func:`advance` (leading axis: steps).

    A field left None keeps the model's own value in every step (a ``Model.dt_max`` given as
    a Python float then stays compiled in); a schedule with no array at all needs the number
    of steps (``advance(..., length=n)``).
    """

    gravity: Float[Array, "steps 2"] | None = None  # [m/s^2] the physics' gravity in the step
    dt_max: Float[Array, " steps"] | None = None  # [s] cap on the step
    # [s] a step that would start at or after this time is skipped, and none overshoots it:
    # the last two steps before it share what remains evenly
    t_stop: Float[Array, " steps"] | None = None
    restart_clock: Bool[Array, " steps"] | None = None  # the clock is set to t = 0 after the step
    # The step covers the whole of its dt_max: where a retry or the Courant bound cuts it
    # short, more steps under the same loads follow until the time has advanced by dt_max
    # (a load increment keeps its duration), recorded as one step. Needs dt_max, and acts
    # only with retries (a loop of unknown length, which reverse mode cannot pass).
    cover: Bool[Array, " steps"] | None = None
    observer_inputs: Any = None  # per-step inputs of the Observer (a pytree, leading axis: steps)


class Observer(eqx.Module):
    """What :func:`advance` records after each step beyond its ``Series``, and a tally it
    carries from step to step that can end the run (a rest criterion, say). ``inputs`` is
    the step's row of ``Schedule.observer_inputs``; the tally keeps its types and shapes."""

    def finished(self, tally, inputs) -> Bool[Array, ""]:
        """Whether the run is over before a step: it and the steps after it are skipped."""
        return jnp.asarray(False)

    @abc.abstractmethod
    def __call__(self, model: Model, state: State, series: Series, tally, inputs) -> tuple[Any, Any]:
        """The tally and the record after a step: ``model`` with the step's loads, ``state``
        after it (its clock restarted where the schedule says so), ``series`` its diagnostics."""


# A covered step (``Schedule.cover``) gives up after this many parts: it is then recorded
# as not converged, and a run that stops on failure stops there.
MAX_PARTS = 64


def _covering(loaded: Model, state: State, cover) -> tuple[State, Series]:
    """The step of ``loaded`` from ``state``, continued where ``cover`` holds until it has
    covered ``loaded.dt_max`` (``Schedule.cover``); it counts as one step."""
    target = state.time + loaded.dt_max
    # A remainder below this is round-off: the step is covered.
    tolerance = 1e-9 * loaded.dt_max

    def again(carry):
        s, series, parts = carry
        short = cover & (s.time < target - tolerance) & step_ok(series, jnp.asarray(True))
        return (parts == 0) | (short & (parts < MAX_PARTS))

    def part(carry):
        s, series, parts = carry
        rest = eqx.tree_at(lambda m: m.dt_max, loaded, jnp.minimum(loaded.dt_max, target - s.time))
        new, later = step(rest, s)
        joined = jax.tree.map(lambda a, b: jnp.where(parts == 0, a, b), later, series.then(later))
        return new, joined, parts + 1

    blank = jax.tree.map(jnp.zeros_like, eqx.filter_eval_shape(step, loaded, state))
    new, series, _ = jax.lax.while_loop(again, part, (state, blank[1], jnp.asarray(0)))
    covered = ~cover | (new.time >= target - tolerance)
    series = eqx.tree_at(lambda se: se.converged, series, series.converged & covered)
    return eqx.tree_at(lambda s: s.step, new, state.step + 1), series


def _evenly_to(remaining: Float[Array, ""], bound: Float[Array, ""]) -> Float[Array, ""]:
    """The step [s] towards a stop ``remaining`` s away when no step may exceed ``bound``:
    where between one and two bounded steps remain, half of it, so that the last two steps
    before the stop are even (each at least ``bound / 2``) instead of a full step and then
    whatever sliver is left; farther away, ``remaining`` itself (the bound then decides), so
    that a stop does not change the steps before its last two."""
    # Round-off guard: a remainder of 1 + 1e-9 bounded steps is one step.
    two_left = jnp.isfinite(remaining) & (remaining > bound * (1 + 1e-9)) & (remaining < 2 * bound)
    return jnp.where(two_left, 0.5 * remaining, remaining)


def _loaded(model: Model, state: State, x: Schedule) -> Model:
    """The model with a step's loads: its gravity and its step cap, lowered so that the
    last two steps before ``t_stop`` reach it evenly (:func:`_evenly_to` on the Courant
    bound of the last velocity) rather than pass it."""
    if x.gravity is not None:
        model = eqx.tree_at(lambda m: m.physics.gravity, model, x.gravity)
    if x.dt_max is not None:
        model = eqx.tree_at(lambda m: m.dt_max, model, x.dt_max)
    if x.t_stop is not None:
        cap = jnp.minimum(model.dt_max, _evenly_to(x.t_stop - state.time, first_dt(model, state)))
        model = eqx.tree_at(lambda m: m.dt_max, model, cap)
    return model


def advance(
    model: Model,
    state: State,
    schedule: Schedule,
    observer: Observer | None = None,
    tally: Any = None,
    *,
    stop_on_failure: bool = False,
    length: int | None = None,
) -> tuple[State, tuple[Series, Any, Bool[Array, " steps"]]]:
    """The steps of ``schedule`` as one ``lax.scan``: the time loop of every run.

    Returns the final state and, per step, its ``Series``, the observer's record (None
    without an observer) and whether it ran; a skipped step's records are zeros. A step is
    skipped where it would start at or after ``Schedule.t_stop`` (so that a fixed-length
    chunk can end a run at a given time), once ``observer.finished`` holds (``tally``: the
    observer's tally before the first step), and, with ``stop_on_failure`` (static), after a
    step that did not converge (after its retries) or produced non-finite values: the final
    state is then that failed step's, where its NaN, if any, can be found, and the steps
    after it do not spend up to ``(retries + 1) x max_iterations`` iterations each for
    nothing. ``length`` (static): the number of steps where the schedule has no array.
    Jit it (``eqx.filter_jit``) or call it under a jitted function.
    """

    def scheduled(s: State, tally, x: Schedule):
        loaded = _loaded(model, s, x)
        if x.cover is not None and model.retries > 0:
            new, series = _covering(loaded, s, x.cover)
        else:
            new, series = step(loaded, s)
        if x.restart_clock is not None:
            # A quasi-static load ramp's clock is numerical: the flow after it starts at t = 0.
            new = eqx.tree_at(lambda s: s.time, new, jnp.where(x.restart_clock, 0.0, new.time))
        record = None
        if observer is not None:
            tally, record = observer(loaded, new, series, tally, x.observer_inputs)
        return new, (tally, series, record)

    can_skip = schedule.t_stop is not None or observer is not None or stop_on_failure
    # The skipped branch needs the shapes of a step's records: through a jitted step its
    # trace is cached, so the step (the costliest part of tracing) is traced once, not twice.
    one = eqx.filter_jit(scheduled) if can_skip else scheduled

    def skip(s: State, tally, x: Schedule):
        _, series, record = jax.tree.map(jnp.zeros_like, eqx.filter_eval_shape(one, s, tally, x)[1])
        return s, (tally, series, record)

    def body(carry, x: Schedule):
        s, healthy, tally = carry  # healthy: no step has failed (stays True without stop_on_failure)
        if not can_skip:  # every step runs: no branch around it
            new, (tally, series, record) = one(s, tally, x)
            return (new, healthy, tally), (series, record, jnp.asarray(True))
        runs = healthy
        if x.t_stop is not None:
            runs = runs & (s.time < x.t_stop - 1e-9)  # round-off guard: a remainder below 1e-9 s is the end
        if observer is not None:
            runs = runs & ~observer.finished(tally, x.observer_inputs)
        new, (tally, series, record) = jax.lax.cond(runs, one, skip, s, tally, x)
        if stop_on_failure:
            healthy = healthy & step_ok(series, runs)
        return (new, healthy, tally), (series, record, runs)

    (state, _, _), recorded = jax.lax.scan(body, (state, jnp.asarray(True), tally), schedule, length=length)
    return state, recorded


@eqx.filter_jit
def run_chunk(model: Model, state: State, n_steps: int) -> tuple[State, Series]:
    """``n_steps`` (static) steps of the model as it is, as one ``lax.scan`` (:func:`advance`)."""
    state, (series, _, _) = advance(model, state, Schedule(), length=n_steps)
    return state, series


def run(
    model: Model,
    state: State,
    n_steps: int,
    output_every: int,
    on_output: Callable[[State], Any] | None = None,
) -> tuple[State, Series, list]:
    """Advance ``n_steps`` steps in jitted chunks of ``output_every`` steps.

    After every chunk ``on_output(state)`` is called (e.g. writing a snapshot and a
    checkpoint, ``jaxlip.io``) and its results are returned in order. ``n_steps`` must be a
    multiple of ``output_every``: one chunk length means one compilation, and checkpoints
    fall where a resumed run restarts the same program. Returns the final state, the
    per-step ``Series`` (numpy) and the list of ``on_output`` results.
    """
    if output_every < 1 or n_steps % output_every:
        raise ValueError(f"run: n_steps={n_steps} must be a positive multiple of output_every={output_every}")
    chunks, outputs = [], []
    for _ in range(n_steps // output_every):
        state, series = run_chunk(model, state, output_every)
        chunks.append(jax.device_get(series))
        if on_output is not None:
            outputs.append(on_output(state))
    series = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks) if chunks else None
    return state, series, outputs
