"""``femlip_step``: one nonlinear FEMLIP step, by the fixed-point iteration or by Newton's
method, and its outputs: the new states, the Stokes solution and the diagnostics."""

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float, Int

from ..boundary import BoundaryConditions, reaction_forces
from ..materials.state import MaterialState
from ..mesh import Mesh
from ..stokes import StokesSolution, residual_forces
from . import fixed_point, newton
from .assembly import Problem, assemble, material_response, stokes, with_pressure
from .settings import FemlipSettings, Materials, Newton, StepDiagnostics


def femlip_step(
    mesh: Mesh,
    bc: BoundaryConditions,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    weights: Float[Array, " n"],
    materials: Materials,
    states: MaterialState,
    body_force: Float[Array, "n_nodes 2"],
    dt: float | Float[Array, ""],
    settings: FemlipSettings = FemlipSettings(),
    initial_velocity: Float[Array, "n_nodes 2"] | None = None,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> tuple[MaterialState, StokesSolution, StepDiagnostics]:
    """One nonlinear FEMLIP step over ``dt`` with the particles held where they are.

    Args:
        mesh, bc: the mesh and its velocity boundary conditions.
        element, local, weights: the particles as integration points (``mesh.locate``,
            ``quadrature.particle_weights``); inactive particles need weight 0 and finite data.
        materials: laws and parameters per particle.
        states: batched ``MaterialState`` at the start of the step (leading axis ``n``).
        body_force: nodal body force [N/m], ``(n_nodes, 2)``: ``sum_p m_p N_a(x_p) g`` of the
            particles' masses ``m_p`` (``operators.body_force``).
        dt: the step [s].
        settings: tolerances and options.
        initial_velocity: first Picard iterate [m/s] (e.g. the previous step's velocity);
            zero by default.
        inertia: lumped mass over ``dt`` per element corner [kg/(m s)]
            (``operators.lumped_mass`` / dt) for a dynamic step (``solve_stokes``); the old
            momentum ``m u_old / dt`` then belongs in ``body_force``. None:
            quasi-static (model.md section 1).

    Returns:
        The particles' new states (stress with the solved pressure where incompressible),
        the Stokes solution at the converged material data, and the diagnostics. Pure and
        jit-able (``eqx.filter_jit``); differentiable by the implicit function theorem.
    """
    problem = Problem(
        bc, element, local, weights, materials, states, body_force, jnp.asarray(dt, dtype=float), inertia
    )
    u0 = jnp.zeros((mesh.n_nodes, 2)) if initial_velocity is None else initial_velocity
    if isinstance(settings.solver, Newton):
        return _newton_step(mesh, settings, problem, u0)
    velocity, loop_result, loop_iterations, loop_change, loop_residual, loop_stokes_converged, loop_restarts = (
        fixed_point.solve(mesh, settings, problem, u0)
    )
    # Recompute from the converged velocity with derivatives (the loop's aux carries none).
    new_states, infos = material_response(mesh, settings, problem, velocity)
    system = assemble(mesh, problem, infos)
    solution = stokes(mesh, settings, problem, system)
    return _step_result(
        mesh, settings, problem, new_states, infos, system, solution,
        iterations=loop_iterations,
        velocity_change=loop_change,
        residual=loop_residual,
        loop_converged=loop_result == optx.RESULTS.successful,
        stokes_converged=loop_stokes_converged & solution.converged,
        restarts=loop_restarts,
        stalled=loop_result == optx.RESULTS.nonlinear_divergence,
    )


def _newton_step(mesh: Mesh, settings: FemlipSettings, problem: Problem, u0):
    """``femlip_step`` by Newton's method (``newton``)."""
    velocity, pressure, found, residual, change, iterations, stokes_converged, stats = newton.solve(
        mesh, settings, problem, u0
    )
    new_states, infos = material_response(mesh, settings, problem, velocity)
    system = assemble(mesh, problem, infos)
    # Newton's (u, p) is the solution of the converged element data: no further Stokes solve.
    # Its residuals are Newton's (momentum and weighted continuity together).
    solution = StokesSolution(velocity, pressure, stats.linear_products, jnp.asarray(1.0), residual, residual, found)
    return _step_result(
        mesh, settings, problem, new_states, infos, system, solution,
        iterations=iterations,
        velocity_change=change,
        residual=residual,
        loop_converged=found,
        stokes_converged=stokes_converged,
        restarts=stats.picard_steps,
        stalled=jnp.asarray(False),
        newton=stats,
    )


def _step_result(
    mesh: Mesh, settings: FemlipSettings, problem: Problem, new_states, infos, system, solution, *,
    iterations, velocity_change, residual, loop_converged, stokes_converged, restarts, stalled, newton=None,
) -> tuple[MaterialState, StokesSolution, StepDiagnostics]:
    """``femlip_step``'s outputs from the converged states, element data and solution."""
    new_states = with_pressure(solution, new_states, infos, problem.element)
    diagnostics = StepDiagnostics(
        iterations=iterations,
        velocity_change=velocity_change,
        residual=residual,
        stokes_converged=stokes_converged,
        material_converged=jnp.all(infos.converged),
        converged=loop_converged & stokes_converged & jnp.all(infos.converged),
        reactions=reaction_forces(
            mesh, problem.bc, residual_forces(mesh, problem.bc, system.moments, system.force, solution, system.inertia)
        ),
        restarts=restarts,
        stalled=stalled,
        newton=newton,
    )
    if settings.on_failure == "raise":
        new_states = eqx.error_if(
            new_states,
            ~diagnostics.converged,
            "FEMLIP step did not converge (nonlinear iteration limit, a Stokes solve or a local "
            "material solve failed); re-run with FemlipSettings(on_failure='flag') and inspect "
            "StepDiagnostics.raise_if_failed() for iterations and residuals",
        )
    return new_states, solution, diagnostics
