"""Differentiable runs of the mudflow: outputs as functions of ``eta``, ``s_o`` and ``C_f``.

``simulate(params, scenario, parameters, n_flow_steps)`` runs the gravity ramp and a fixed
number of flow steps (steps past ``t_end`` are skipped) and returns a ``Result`` of time
series; ``jax.grad``, ``jax.jacfwd`` and ``jax.jvp`` work on any function of it, through the
ramp, the flow, the particle advection and the state machine:

- the nonlinear step by the implicit function theorem (``femlip``), every Stokes solve by
  lineax's implicit rules, the return map by one Newton step with derivatives at its
  converged point;
- the time loop is a scan of ``checkpoint_every``-step chunks, each under
  ``jax.checkpoint``: reverse mode keeps one state per chunk and recomputes a chunk's
  steps on the way back, so memory grows like ``n / checkpoint_every + checkpoint_every``
  states instead of ``n`` (``checkpoint_every ~ sqrt(n)`` gives ``sqrt`` growth). The replay
  skips the nonlinear iterations: each step's converged velocity is stored (one nodal
  field per step, ``femlip.FIXED_POINT``, the only part that grows linearly);
- what is not differentiable, by construction: which element a particle is in (its
  local coordinates carry the gradient), the discrete state switches of the sharp
  transition (zero derivative across a switch: use ``smooth_width > 0`` for gradient work)
  and the population control's choice of which particles to add or remove. A finite
  difference whose perturbation moves a particle across an element edge or switches its
  state sees a jump the derivative does not have: :func:`count_switches` counts both.

Step retries are a ``while_loop`` that reverse mode cannot pass: the scenario must be
built with ``retries=0``. A step that does not converge (or produces non-finite values)
stops the computation with an error by default (``on_failure="raise"``; under ``jit`` too)
rather than returning series computed from it; ``on_failure="flag"`` returns them with
``Result.converged`` False from that step on.
"""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..femlip import FIXED_POINT
from ..model import step_ok
from ..physics import MATERIAL_STATE
from .parameters import MudflowParameters
from .scenario import Mudflow, soil_law_params
from .stepping import Observation, advance, step_inputs


class MaterialParameters(eqx.Module):
    """The soil parameters a gradient is taken with respect to.

    Attributes:
        eta: Bingham plastic viscosity [Pa s].
        so: Bingham yield stress ``s_o`` [Pa].
        cf: final cohesion ``C_f`` [Pa] (``C_0 = C_f / 5`` unless the scenario gives ``c0``).
    """

    eta: Float[Array, ""]
    so: Float[Array, ""]
    cf: Float[Array, ""]

    @classmethod
    def of(cls, parameters: MudflowParameters) -> "MaterialParameters":
        """The values of a scenario's parameters."""
        return cls(jnp.asarray(parameters.eta, float), jnp.asarray(parameters.so, float), jnp.asarray(parameters.cf, float))


def _observed(name: str, doc: str) -> property:
    return property(lambda self: getattr(self.observation, name), doc=doc)


class Result(eqx.Module):
    """Per-step time series of a simulated run (leading axis: steps; skipped steps past
    ``t_end`` repeat the last step's values and have ``ran = False``). ``converged`` is
    False from the first step that did not converge (or was not finite) on: the steps after
    it in its chunk are skipped, and later chunks start from its state.

    ``observation`` holds every quantity a step records (``stepping.Observation``, stacked
    over the steps); the most used ones are attributes of the result too.
    """

    observation: Observation
    ran: Bool[Array, " steps"]
    converged: Bool[Array, " steps"]

    time = _observed("time", "[s], 0 at the end of the ramp")
    gravity = _observed("gravity", "[m/s^2]")
    force = _observed("force", "[N/m] on the obstacle, (steps, 2)")
    dx_p = _observed("dx_p", "[m]")
    j_p_prime = _observed("j_p_prime", "[Pa]")
    front_x = _observed("front_x", "[m]")
    max_speed = _observed("max_speed", "[m/s]")
    mean_velocity = _observed("mean_velocity", "[m/s] of the soil, area-averaged, (steps, 2)")
    phase_counts = _observed("phase_counts", "soil particles per state, (steps, 4)")

    @property
    def run_out(self) -> Float[Array, ""]:
        """Final front position [m]."""
        return self.front_x[-1]

    def force_at(self, t) -> Float[Array, ""]:
        """Along-slope force [N/m] at time ``t`` [s], linear between steps."""
        return jnp.interp(t, self.time, self.force[:, 0])


def with_material(scenario: Mudflow, parameters: MudflowParameters, params: MaterialParameters) -> Mudflow:
    """``scenario`` with the soil's ``eta``, ``s_o``, ``C_f`` replaced by ``params`` (tracers allowed)."""
    law = soil_law_params(parameters, eta=params.eta, so=params.so, cf=params.cf)
    return eqx.tree_at(lambda s: s.model.physics, scenario, scenario.model.physics.with_law_params("soil", law))


def _hold_last(values, ran):
    """Skipped steps (blank rows) take the last step's value, so series stay continuous."""
    index = jnp.maximum(jnp.cumsum(ran) - 1, 0)
    positions = jnp.nonzero(ran, size=ran.shape[0], fill_value=0)[0]
    return jax.tree.map(lambda v: v[positions[index]], values)


def default_checkpoint_every(total_steps: int) -> int:
    """Steps per checkpointed chunk of :func:`simulate` by default: about ``sqrt`` of them."""
    return max(1, int(round(np.sqrt(total_steps))))


def simulate(
    params: MaterialParameters,
    scenario: Mudflow,
    parameters: MudflowParameters,
    n_flow_steps: int,
    checkpoint_every: int | None = None,
    on_failure: str = "raise",
) -> Result:
    """Run the ramp (``parameters.gravity_steps``) and ``n_flow_steps`` flow steps.

    ``scenario`` is ``jaxlip.mudflow.mudflow(parameters)`` built once outside (with
    ``retries=0``); ``params`` replaces its soil parameters and may be traced. Steps are
    grouped in chunks of ``checkpoint_every`` (default about ``sqrt`` of the total), each
    recomputed in reverse mode. Pure and jit-able given the static step counts. A step
    that does not converge raises (``eqx.error_if``, ``on_failure="raise"``) or is flagged
    in ``Result.converged`` (``"flag"``).
    """
    if on_failure not in ("raise", "flag"):
        raise ValueError(f"simulate: on_failure={on_failure!r} must be 'raise' or 'flag'")
    if scenario.model.retries:
        raise ValueError(
            f"simulate: the scenario has retries={scenario.model.retries}; build it with retries=0 "
            "(a retry is a while_loop, which reverse-mode differentiation cannot pass)"
        )
    total = parameters.gravity_steps + n_flow_steps
    every = checkpoint_every or default_checkpoint_every(total)
    n_chunks = -(-total // every)
    inputs = step_inputs(parameters, 0, n_chunks * every, parameters.t_end)
    # Steps past the requested count are skipped (their stop time is -inf).
    beyond = np.arange(n_chunks * every) >= total
    inputs = eqx.tree_at(lambda x: x.t_stop, inputs, jnp.where(beyond, -jnp.inf, inputs.t_stop))
    chunks = jax.tree.map(lambda a: a.reshape(n_chunks, every, *a.shape[1:]), inputs)
    model_scenario = with_material(scenario, parameters, params)

    # Reverse mode replays a chunk's steps from its first state, but not their nonlinear
    # iterations: the converged velocity of each step is kept (``femlip.FIXED_POINT``).
    @ft.partial(jax.checkpoint, policy=jax.checkpoint_policies.save_only_these_names(FIXED_POINT))
    def chunk(state, x):
        state, (series, observation, ran) = advance(model_scenario, state, x)
        return state, (observation, ran, step_ok(series, ran))

    _, (observation, ran, good) = jax.lax.scan(chunk, scenario.state, chunks)
    observation, ran, good = jax.tree.map(
        lambda a: a.reshape(n_chunks * every, *a.shape[2:])[:total], (observation, ran, good)
    )
    result = Result(_hold_last(observation, ran), ran, jnp.cumprod(good).astype(bool))
    if on_failure == "raise":
        result = eqx.error_if(
            result,
            ~result.converged[-1],
            "simulate: a step did not converge (nonlinear iteration, Stokes or return-map limit) or "
            "was not finite; rerun with on_failure='flag' and look at Result.converged for the "
            "step, or run the same parameters with `jaxlip run mudflow` for its iterations and residual",
        )
    return result


def obstacle_force(
    params: MaterialParameters,
    scenario: Mudflow,
    parameters: MudflowParameters,
    n_flow_steps: int,
    output: str = "final",
    t: float | None = None,
) -> Float[Array, ""]:
    """The along-slope force on the obstacle [N/m]: ``"final"``, ``"peak"`` (its maximum
    over the run) or ``"at"`` time ``t`` [s]. Differentiable in ``params``."""
    if output not in ("final", "peak", "at"):
        raise ValueError(f"obstacle_force: output={output!r} must be 'final', 'peak' or 'at'")
    if output == "at" and t is None:
        raise ValueError("obstacle_force: output='at' needs the time t [s]")
    result = simulate(params, scenario, parameters, n_flow_steps)
    if output == "final":
        return result.force[-1, 0]
    if output == "peak":
        return jnp.max(result.force[:, 0])
    return result.force_at(t)


def final_particles(params: MaterialParameters, scenario: Mudflow, parameters: MudflowParameters, n_flow_steps: int):
    """Phase, element and ``active`` flag of every particle slot at the end of the run
    (for :func:`count_switches`)."""
    total = parameters.gravity_steps + n_flow_steps
    inputs = step_inputs(parameters, 0, total, parameters.t_end)
    state, _ = advance(with_material(scenario, parameters, params), scenario.state, inputs)
    element, _, _ = scenario.model.mesh.locate(state.swarm.positions)
    return state.swarm.fields[MATERIAL_STATE].phase, element, state.swarm.active


class Switches(eqx.Module):
    """Particles whose discrete choices differ between two runs (counts of active slots)."""

    state: int  # final state (SOLID / FAILED / FLUID / REST) differs
    element: int  # final element differs


def count_switches(
    params: MaterialParameters,
    perturbation: MaterialParameters,
    scenario: Mudflow,
    parameters: MudflowParameters,
    n_flow_steps: int,
) -> Switches:
    """Particles whose final state or element differs between ``params - perturbation`` and
    ``params + perturbation``.

    Both are piecewise constant in the parameters and carry no derivative, so where a
    count is not 0 a finite difference straddles a jump that the gradient does not see:
    a state switch (zero derivative across it in the sharp model) or a particle crossing an
    element edge, which changes the quadrature weights of two elements and makes the force
    on the obstacle jump. Measured on notebook 02's small case (4 flow steps of up to
    0.01 s): with a relative step of 1e-3 in ``eta`` one particle crosses an edge and the
    central difference of the force at ``t = 0.0166 s`` is 120 N/m per Pa s against an
    exact 1.45; at 1e-4 none does and they agree within 1% (docs/limitations.md). Only the end
    state is compared, so a particle that crosses and comes back is not counted.
    """
    run = eqx.filter_jit(final_particles)
    minus = jax.tree.map(lambda a, b: a - b, params, perturbation)
    plus = jax.tree.map(lambda a, b: a + b, params, perturbation)
    phase_minus, element_minus, active_minus = run(minus, scenario, parameters, n_flow_steps)
    phase_plus, element_plus, active_plus = run(plus, scenario, parameters, n_flow_steps)
    both = np.asarray(active_minus & active_plus)
    return Switches(
        state=int(np.sum(np.asarray(phase_minus != phase_plus) & both)),
        element=int(np.sum(np.asarray(element_minus != element_plus) & both)),
    )
