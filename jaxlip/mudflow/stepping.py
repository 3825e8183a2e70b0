"""How the seed scenario advances in time and what each step records.

The time loop is :func:`advance`: the model's (``jaxlip.model.advance``, one ``lax.scan``)
over the schedule of :func:`step_inputs` (per step: gravity, step cap, stop time, the clock
restarted at the end of the ramp), which the ramp and the flow share: both run the same
compiled chunk. :class:`SoilObserver` adds what a step records (:func:`observe`: force on
the obstacle, ``Dx(P)``, ``J(P')``, the front, counts per state) and the rest test.
``jaxlip.mudflow.run`` drives it with files, checkpoints and figures.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..materials.state import FAILED, FLUID, REST, SOLID
from ..materials.tensors import second_invariant
from ..model import Model, Observer, Schedule, Series, State
from ..physics import MATERIAL_STATE
from ..model import advance as advance_model
from ..swarm import interpolate, max_speed
from .parameters import MudflowParameters
from .scenario import SOIL, Mudflow, Tracking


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
    soil_mass: Float[Array, ""]  # [kg/m] sum of the soil particles' masses
    soil_rms_speed: Float[Array, ""]  # [m/s] mass-weighted root-mean-square speed of the soil
    soil_kinetic_energy: Float[Array, ""]  # [J/m] of the soil's integration points, sum m |u|^2 / 2
    soil_potential_energy: Float[Array, ""]  # [J/m] the gravity's, -sum m g . x (x at the end of the step, from the slope frame's origin)
    quiet_for: Float[Array, ""]  # [s] how long soil_rms_speed has stayed below the rest speed
    equilibrium: Float[Array, ""]  # |sum of all reactions + body force| / |body force| [-]


def observe(model: Model, tracking: Tracking, state: State, series: Series, quiet_for=0.0) -> Observation:
    """The recorded quantities after a step (``series``: that step's ``model.step`` output;
    ``quiet_for`` [s]: the rest tally after it, :class:`SoilObserver`)."""
    swarm = state.swarm
    soil = swarm.active & (swarm.material == SOIL)
    states = swarm.fields[MATERIAL_STATE]
    element, local, _ = model.mesh.locate(swarm.positions)
    velocities = interpolate(model.mesh, state.velocity, element, local)
    phase_counts = jnp.stack([jnp.sum(soil & (states.phase == k)) for k in (SOLID, FAILED, FLUID, REST)])
    force = -jnp.sum(tracking.obstacle_base[:, None] * state.reactions, axis=0)
    loads = series.loads
    body = loads.body_force
    body_size = jnp.linalg.norm(body)
    return Observation(
        time=state.time,
        gravity=jnp.linalg.norm(model.physics.gravity),
        force=force,
        dx_p=swarm.positions[tracking.point_p, 0] - tracking.p_initial_x,
        j_p_prime=second_invariant(states.stress[tracking.point_p_prime]),
        front_x=jnp.max(jnp.where(soil, swarm.positions[:, 0], 0.0)),
        max_speed=max_speed(velocities, soil),
        mean_velocity=loads.material_flux[SOIL] / jnp.where(loads.material_area[SOIL] > 0, loads.material_area[SOIL], 1.0),
        phase_counts=phase_counts.astype(jnp.int32),
        n_plastic=jnp.sum(soil & (states.eps_eq > 0)).astype(jnp.int32),
        soil_area=loads.material_area[SOIL],
        soil_mass=loads.material_mass[SOIL],
        soil_rms_speed=soil_rms_speed(series),
        soil_kinetic_energy=0.5 * loads.material_speed2[SOIL],
        soil_potential_energy=-jnp.dot(model.physics.gravity, loads.material_moment[SOIL]),
        quiet_for=jnp.asarray(quiet_for, dtype=float),
        equilibrium=jnp.linalg.norm(series.reaction_total + body) / jnp.where(body_size > 0, body_size, 1.0),
    )


def soil_rms_speed(series: Series) -> Float[Array, ""]:
    """``sqrt(sum m_p |u_p|^2 / sum m_p)`` over the soil's integration points [m/s]."""
    mass = series.loads.material_mass[SOIL]
    return jnp.sqrt(series.loads.material_speed2[SOIL] / jnp.where(mass > 0, mass, 1.0))


class RestCriterion(eqx.Module):
    """Per-step inputs of the rest test (model.md 7; leading axis: steps)."""

    # [m/s] the soil is quiet in a step whose rms speed is below this (0: never, as in the ramp)
    rest_speed: Float[Array, " steps"]
    rest_duration: Float[Array, " steps"]  # [s] quiet time after which the run is at rest


class SoilObserver(Observer):
    """The mudflow's records (:func:`observe`) and its rest tally: how long [s] the soil's
    rms speed has stayed below the rest speed. The run is over once that reaches the rest
    duration."""

    tracking: Tracking

    def finished(self, quiet_for, rest: RestCriterion):
        # Round-off guard: a remainder below 1e-9 s is the end.
        return (rest.rest_speed > 0) & (quiet_for >= rest.rest_duration - 1e-9)

    def __call__(self, model, state, series, quiet_for, rest: RestCriterion):
        quiet_for = jnp.where(soil_rms_speed(series) < rest.rest_speed, quiet_for + series.dt, 0.0)
        return quiet_for, observe(model, self.tracking, state, series, quiet_for)


def step_inputs(p: MudflowParameters, first: int, count: int, t_stop: float) -> Schedule:
    """The schedule of steps ``first .. first + count - 1`` of a run (0-based): the gravity
    ramp's ``gravity_steps`` increments of ``ramp_dt`` each (an increment that a retry or the
    Courant bound cuts short goes on in more parts until it has lasted ``ramp_dt``:
    ``Schedule.cover``; the clock set to 0 after the last),
    then flow steps at full gravity that stop at ``t_stop`` (at most ``t_end``), or once the
    soil is at rest (``stop_at_rest``; ``Schedule.observer_inputs`` is the ``RestCriterion``)."""
    index = np.arange(first, first + count)
    ramp = index < p.gravity_steps
    gravity_factor = jnp.asarray(np.where(ramp, (index + 1) / p.gravity_steps, 1.0))
    return Schedule(
        gravity=gravity_factor[:, None] * p.gravity_vector(),
        dt_max=jnp.asarray(np.where(ramp, p.ramp_dt, p.dt_max)),
        t_stop=jnp.asarray(np.where(ramp, np.inf, min(t_stop, p.t_end))),
        restart_clock=jnp.asarray(index == p.gravity_steps - 1),
        cover=jnp.asarray(ramp),
        observer_inputs=RestCriterion(
            rest_speed=jnp.asarray(np.where(ramp | (not p.stop_at_rest), 0.0, p.rest_speed)),
            rest_duration=jnp.asarray(np.full(count, p.rest_duration)),
        ),
    )


def advance(
    scenario: Mudflow, state: State, schedule: Schedule, quiet_for: float | Float[Array, ""] = 0.0
) -> tuple[State, tuple[Series, Observation, jax.Array]]:
    """Steps of the scenario (``schedule``: :func:`step_inputs`) as one ``lax.scan``, the
    model's time loop (``jaxlip.model.advance``) with the mudflow's records and rest test
    (:class:`SoilObserver`); jit it with ``eqx.filter_jit`` and pass ``quiet_for`` as a
    float64 array (``jnp.asarray(t, dtype=float)``): a Python float is a static argument and
    a weakly typed array another cache key, either of which compiles the chunk anew.

    Returns the final state and, per step, its ``Series``, ``Observation`` and whether it
    ran. Steps that would start at or after ``t_stop`` are skipped (a step never overshoots
    it), and so are the steps once the soil is at rest (model.md 7: its rms speed has stayed
    below ``rest_speed`` for ``rest_duration``; ``Observation.quiet_for`` counts that time,
    ``quiet_for`` is its value after the previous chunk) and those after a step that did not
    converge (after its retries) or produced non-finite values: the run stops there, its
    final state that failed step's.
    """
    quiet_for = jnp.asarray(quiet_for, dtype=float)
    return advance_model(
        scenario.model, state, schedule, SoilObserver(scenario.tracking), quiet_for, stop_on_failure=True
    )
