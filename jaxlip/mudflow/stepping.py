"""How the seed scenario advances in time and what each step records.

The time loop is :func:`advance`, one ``lax.scan`` over per-step inputs (gravity factor,
step cap, stop time) that the ramp and the flow share: both run the same compiled chunk.
:func:`observe` is what a step records (force on the obstacle, ``Dx(P)``, ``J(P')``, the
front, counts per state). ``jaxlip.mudflow.run`` drives it with files, checkpoints and figures.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..materials.state import FAILED, FLUID, REST, SOLID
from ..materials.tensors import second_invariant
from ..model import MATERIAL_STATE, Model, Series, State, step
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
