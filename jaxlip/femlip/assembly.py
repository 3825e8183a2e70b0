"""The residual and assembly of a FEMLIP step: the law response to a nodal velocity, the
element data of its Stokes solve, that solve, and the nonlinear momentum residual.

Each law splits its new stress as (``materials.state.MaterialInfo``)

    sigma = 2 eta_eff dev(d) + tr(d) / c * I + H - P,      c = inverse_bulk_viscosity

so the assembly puts ``eta_eff`` in the viscous operator, ``c`` in the continuity block and
``S = H - P`` (history minus plastic correction) on the right-hand side. ``S`` splits in
turn: its deviator becomes the nodal force ``-int B^T dev(S)`` (``operators.stress_force``:
the weak form of ``+div dev(S)``, i.e. ``-div(tau_trial - tau_returned)`` for the plastic
part), and its mean ``-p_ref = tr(S) / 3`` enters continuity: for a compressible point the
law's pressure is ``p = p_ref - tr(d) / c`` (model.md section 1, ``p_ref = p_old`` for
elasticity), whose element form is ``G^T u + C p = h`` with ``C = -area c_e`` and
``h = -sum_p w_p c_p p_ref,p``. The pressure of incompressible points (``c = 0``) is the
solve's element pressure; the stored stress of such a point gets that pressure.

The linearisation (``FemlipSettings.linearisation``, ``Secant()``) is ``eta_eff`` as the law
gives it (plain Picard), plastic points softened to their secant viscosity
(``_plastic_secant_split``; same fixed point). For Bingham the contraction factor at a point
is ``s_o / J``, so points near the yield surface converge slowly; Newton's method
(``newton``) solves the same step without that limit.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .. import fem, operators
from ..boundary import BoundaryConditions
from ..materials.state import MaterialInfo, MaterialState
from ..materials.tensors import (
    VOIGT_IDENTITY,
    deviator,
    mean_pressure,
    strain_increment_and_rotation,
    stress_norm,
)
from ..mesh import Mesh
from ..stokes import BlockMINRES, StokesSolution, residual_forces, solve_stokes
from ..stokes.krylov import norm
from .settings import FemlipSettings, Materials


class Problem(eqx.Module):
    """The dynamic data of a step (everything gradients may flow through)."""

    bc: BoundaryConditions
    element: Int[Array, " n"]
    local: Float[Array, "n 2"]
    weights: Float[Array, " n"]
    materials: Materials
    states: MaterialState
    body_force: Float[Array, "n_nodes 2"]  # [N/m]
    dt: Float[Array, ""]
    inertia: Float[Array, "n_elements 4"] | None


class System(eqx.Module):
    """Element data of one Stokes solve, assembled from the particles' MaterialInfo."""

    moments: Float[Array, "n_elements 6"]
    force: Float[Array, "n_nodes 2"]
    compressibility: Float[Array, " n_elements"]
    continuity_rhs: Float[Array, " n_elements"]
    inertia: Float[Array, "n_elements 4"] | None


def velocity_gradient(
    mesh: Mesh, element: Int[Array, " n"], local: Float[Array, "n 2"], velocity: Float[Array, "n_nodes 2"]
) -> Float[Array, "n 2 2"]:
    """``L[i, j] = d v_i / d x_j`` [1/s] of the Q1 velocity at particles."""
    corner_velocity = velocity[mesh.element_nodes()[element]]  # (n, 4, 2)
    gradients = fem.shape_gradients(local, mesh.hx, mesh.hy)  # (n, 4, 2)
    return jnp.einsum("nai,naj->nij", corner_velocity, gradients)


def _with_viscosity(infos: MaterialInfo, eta, deviatoric_rate) -> MaterialInfo:
    """``infos`` with the viscosity ``eta`` and the history term shifted by
    ``2 (eta_eff - eta) dev(d)``, so that the stress at the rate ``d`` is unchanged."""
    shift = 2.0 * (infos.effective_viscosity - eta)[:, None] * deviatoric_rate * jnp.array([1.0, 1.0, 1.0, 0.5])
    return eqx.tree_at(
        lambda i: (i.effective_viscosity, i.history_stress), infos, (eta, infos.history_stress + shift)
    )


def _plastic_secant_split(infos: MaterialInfo, strain_increment, dt, floor) -> MaterialInfo:
    """Soften the viscosity of plastic points to their secant, keeping ``sigma(d)``.

    A returned point's deviatoric stress is ``|dev(sigma)| / |dev(trial)|`` of its elastic
    trial's (0 at the apex of the cone); the elastic ``eta_eff`` with the plastic
    correction as a force (model.md 4) makes the iteration a slow initial-stress method
    where large zones sit on the surface. The secant viscosity ``ratio * eta_eff``
    (floored at ``floor * eta_eff``), with the difference moved into the history term,
    has the same fixed point and a linearisation much closer to the points' response: on
    the Plasol strip footing at collapse (``tests/test_boundary_value.py``) the Picard
    iteration does not converge without it, and Newton's preconditioner built without it
    takes 36 GMRES products per iteration instead of 17 (docs/performance.md).
    """
    rate = strain_increment / dt
    returned = jax.vmap(MaterialInfo.stress_at)(infos, rate)
    trial = returned + infos.plastic_correction
    deviator_size = jax.vmap(lambda s: stress_norm(deviator(s)))  # differentiable at 0 (the apex)
    size_trial, size_returned = deviator_size(trial), deviator_size(returned)
    plastic = jnp.any(infos.plastic_correction != 0.0, axis=-1) & (size_trial > 0.0)
    ratio = jnp.clip(size_returned / jnp.where(plastic, size_trial, 1.0), floor, 1.0)
    eta = jnp.where(plastic, ratio * infos.effective_viscosity, infos.effective_viscosity)
    return _with_viscosity(infos, eta, jax.vmap(deviator)(rate))


# Jitted so that its trace is cached: a step calls it from the Picard map (which the
# fixed-point solver traces several times), the residual and the final update, and a retry
# loop traces the step twice; with equal argument shapes the return maps (the costliest
# part of tracing a step) are traced once instead of about ten times.
@eqx.filter_jit
def material_responses(mesh: Mesh, settings: FemlipSettings, problem: Problem, velocity):
    """New states for a nodal velocity (from the step's old states), their MaterialInfo as
    the laws split the stress, and the split of the step's linearisation (same stresses)."""
    gradient = velocity_gradient(mesh, problem.element, problem.local, velocity)
    strain_increment, rotation = jax.vmap(strain_increment_and_rotation, in_axes=(0, None))(
        gradient, problem.dt
    )
    states, infos = problem.materials.update(problem.states, strain_increment, problem.dt, rotation)
    linearisation = settings.linearisation
    if linearisation.plastic:
        linearised = _plastic_secant_split(infos, strain_increment, problem.dt, linearisation.floor)
    else:
        linearised = infos
    return states, infos, linearised


def material_response(mesh: Mesh, settings: FemlipSettings, problem: Problem, velocity):
    """New states and the MaterialInfo of the step's linearisation for a nodal velocity."""
    states, _, infos = material_responses(mesh, settings, problem, velocity)
    return states, infos


def assemble(mesh: Mesh, problem: Problem, infos: MaterialInfo) -> System:
    """Element data of the Stokes solve from the particles' split of their stress."""
    element, local, weights = problem.element, problem.local, problem.weights
    known = infos.history_stress - infos.plastic_correction  # S = H - P
    c = infos.inverse_bulk_viscosity
    force = problem.body_force + operators.stress_force(mesh, element, local, weights, jax.vmap(deviator)(known)[:, (0, 1, 3)])
    reference_pressure = jax.vmap(mean_pressure)(known)
    return System(
        moments=operators.viscous_moments(mesh, element, local, weights, infos.effective_viscosity),
        force=force,
        compressibility=operators.element_compressibility(mesh, element, weights, c),
        continuity_rhs=-jax.ops.segment_sum(weights * c * reference_pressure, element, num_segments=mesh.n_elements),
        inertia=problem.inertia,
    )


def stokes(mesh: Mesh, settings: FemlipSettings, problem: Problem, system: System, initial=None) -> StokesSolution:
    """The Stokes solve of ``system``. ``initial`` (velocity, pressure) is a first guess for
    MINRES, which starts from it where it is nearer than zero (the loop passes its previous
    solution; the tolerance stays relative to the right-hand side). Zeros stand in for a
    missing guess, so that every call has the same argument types (one trace)."""
    if not isinstance(settings.stokes.solver, BlockMINRES):
        initial = None
    elif initial is None:
        initial = (jnp.zeros((mesh.n_nodes, 2)), jnp.zeros(mesh.n_elements))
    return _solve_stokes(mesh, settings, problem, system, initial)


@eqx.filter_jit  # traced once per step, as material_response
def _solve_stokes(mesh: Mesh, settings: FemlipSettings, problem: Problem, system: System, initial) -> StokesSolution:
    return solve_stokes(
        mesh,
        problem.bc,
        system.moments,
        system.force,
        system.compressibility,
        system.continuity_rhs,
        settings=dataclasses.replace(settings.stokes, on_failure="flag"),
        remove_pressure_mean=settings.remove_pressure_mean,
        inertia=system.inertia,
        initial=initial,
    )


def lifting_force(mesh: Mesh, bc: BoundaryConditions, moments, inertia=None) -> Float[Array, "n_nodes 2"]:
    """``K u_b`` [N/m]: the nodal force of the prescribed boundary velocity alone (free dofs
    at rest), at every node.

    With no body force it is what drives the flow (a moving wall), so the stopping tests
    take it into their force scale: ``|f|`` alone vanishes there, and so does ``|K u|`` on
    the free dofs at the solution of a wall-driven flow.
    """
    zero = jnp.zeros(())
    prescribed = StokesSolution(
        mesh.from_grid(bc.prescribed_grid(mesh)), jnp.zeros(mesh.n_elements), zero, zero, zero, zero, jnp.asarray(True)
    )
    return residual_forces(mesh, bc, moments, jnp.zeros((mesh.n_nodes, 2)), prescribed, inertia)


def momentum_residual(
    mesh: Mesh, bc: BoundaryConditions, system: System, velocity, pressure
) -> Float[Array, ""]:
    """Relative momentum residual ``|K u + G p - f| / max(|f - K u_b|, |K u|)`` on the free
    dofs (``K u_b``: :func:`lifting_force`)."""
    free = ~bc.fixed
    zero = jnp.zeros(())

    def residual(force, p):
        state = StokesSolution(velocity, p, zero, zero, zero, zero, jnp.asarray(True))
        return jnp.where(free, residual_forces(mesh, bc, system.moments, force, state, system.inertia), 0.0)

    full = residual(system.force, pressure)
    ku = residual(jnp.zeros_like(system.force), jnp.zeros_like(pressure))
    external = system.force - lifting_force(mesh, bc, system.moments, system.inertia)
    scale = jnp.maximum(norm(jnp.where(free, external, 0.0)), norm(ku))
    return norm(full) / jnp.where(scale > 0, scale, 1.0)


def system_at(mesh: Mesh, settings: FemlipSettings, problem: Problem, velocity) -> System:
    """The Stokes solve's element data at the material response to ``velocity``."""
    _, infos = material_response(mesh, settings, problem, velocity)
    return assemble(mesh, problem, infos)


def with_pressure(solution: StokesSolution, states: MaterialState, infos: MaterialInfo, element):
    """Incompressible points take the solve's element pressure (their law carried the old one)."""
    incompressible = infos.inverse_bulk_viscosity <= 0.0
    solved = -solution.pressure[element][:, None] * VOIGT_IDENTITY
    stress = jnp.where(incompressible[:, None], jax.vmap(deviator)(states.stress) + solved, states.stress)
    return eqx.tree_at(
        lambda s: (s.stress, s.stress_increment),
        states,
        (stress, states.stress_increment + stress - states.stress),
    )


def given_root(inputs):
    """The primal of an implicit adjoint's ``apply``: the root was found beforehand, without
    derivatives, and comes first in ``inputs`` (the fixed point's and Newton's adjoints)."""
    return inputs[0], None
