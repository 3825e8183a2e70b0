"""``solve_stokes``: the Stokes solve of one set of element data and its implicit
differentiation.

Method: one ``lineax.linear_solve`` of the whole (symmetric, indefinite) saddle point
with the solver ``StokesSettings.solver`` passed explicitly, by default
``SchurComplementCG``. Inside it, the outer CG iterates on the pressure with
``S = G^T A^{-1} G - C`` (symmetric positive semi-definite), preconditioned by
``1 / (area / eta_e + area * c_e)``; every application of ``S`` is an inner CG on the
constrained velocity block ``A`` preconditioned by one multigrid V-cycle, and the velocity
is accumulated alongside the pressure (no final velocity solve). Because the solve is a
lineax solve, ``jax.grad`` and ``jax.jvp`` of anything computed from ``(u, p)`` use
lineax's implicit rules: one more saddle-point solve with the same (symmetric) operator,
never a differentiated Krylov iteration. The solver's data
(multigrid hierarchy, preconditioners) are ``stop_gradient``-ed copies of the operator's.

``StokesSettings(solver=BlockMINRES())`` solves the same system with MINRES instead
(MINRES preconditioned by one V-cycle and the same pressure scaling; no inner solves), which
is faster where the outer CG needs tens of iterations, as in the mudflow
(docs/stokes.md, docs/performance.md); differentiation is the same.

A closed box of incompressible material defines ``p`` up to a constant; then
(``remove_pressure_mean``) the outer operator, its preconditioner and its right-hand
side are projected onto zero-mean pressures, which also holds for the adjoint solve.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float

from .. import operators
from ..boundary import BoundaryConditions, fold, tie
from ..mesh import Mesh
from .krylov import norm
from .saddle_solvers import BlockMINRES
from .settings import StokesSettings, StokesSolution
from .multigrid import Multigrid
from .system import SaddlePoint, blocks


def solve_stokes(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    compressibility: Float[Array, " n_elements"] | None = None,
    continuity_rhs: Float[Array, " n_elements"] | None = None,
    settings: StokesSettings = StokesSettings(),
    remove_pressure_mean: bool | None = None,
    inertia: Float[Array, "n_elements 4"] | None = None,
    initial: tuple[Float[Array, "n_nodes 2"], Float[Array, " n_elements"]] | None = None,
) -> StokesSolution:
    """Solve the Stokes saddle point for one set of element data.

    Args:
        mesh, bc: the mesh and its velocity boundary conditions.
        moments: viscosity moments per element (``operators.viscous_moments``) [Pa s m^2].
        force: nodal right-hand side ``f`` [N/m] (body forces, stress-history forces).
        compressibility: element compressibility ``c`` [1/(Pa s)] (``1/(K dt)``,
            ``1/eta_bulk``); None for incompressible.
        continuity_rhs: ``h`` per element [m^2/s], e.g. ``-area * c * p_old``; None is 0.
        remove_pressure_mean: project out constant pressures; default: when
            ``compressibility`` is None (a closed incompressible box).
        inertia: lumped mass over the time step per element corner, ``m_ea / dt``
            [kg/(m s)] (``operators.lumped_mass``), added to the velocity block: the
            momentum balance becomes ``(K + M/dt) u + G p = f`` with the old momentum
            ``M u_old / dt`` in ``f`` (model.md section 8). None: quasi-static.
        initial: a guess (velocity [m/s], pressure [Pa]) for ``BlockMINRES``: MINRES
            starts from it where its residual is smaller than the right-hand side's (both
            in the preconditioner's norm), else from zero; the tolerance stays relative to
            the right-hand side, so a good guess saves iterations, not accuracy.
    """
    if initial is not None and not isinstance(settings.solver, BlockMINRES):
        raise ValueError(
            f"solve_stokes: an initial guess needs StokesSettings(solver=BlockMINRES(...)), not {settings.solver!r}"
        )
    if remove_pressure_mean is None:
        remove_pressure_mean = compressibility is None
    has_viscosity = jnp.all(moments[:, 0] > 0)
    if settings.on_failure == "raise":
        moments = _refuse_empty_elements(moments, has_viscosity)
    h = jnp.zeros(mesh.n_elements) if continuity_rhs is None else continuity_rhs
    system, multigrid, pressure_scale = blocks(
        mesh, bc, moments, compressibility, settings, remove_pressure_mean, inertia
    )

    # Lifting: prescribed velocities move to the right-hand sides.
    prescribed = bc.prescribed_grid(mesh)
    force_grid = fold(bc, mesh.to_grid(force))
    f0 = system.free * (force_grid - system.apply_k(prescribed))
    h0 = system.project(h - operators.apply_divergence(mesh, prescribed))

    solution = _linear_solve(mesh, settings, system, multigrid, pressure_scale, (f0, h0), initial, prescribed)
    velocity_free, pressure = solution.value
    velocity_grid = tie(bc, velocity_free) + prescribed

    momentum_residual, continuity_residual = _relative_residuals(
        mesh, bc, system, velocity_grid, pressure, force_grid, h
    )
    converged = (
        has_viscosity
        & (solution.result == lx.RESULTS.successful)
        & jnp.isfinite(momentum_residual)
        & jnp.isfinite(continuity_residual)
    )
    velocity = mesh.from_grid(velocity_grid)
    if settings.on_failure == "raise":
        velocity = eqx.error_if(
            velocity,
            ~converged,
            "Stokes solve did not converge (inner or outer CG reached its step limit or "
            "produced non-finite values); re-run with StokesSettings(on_failure='flag') and "
            "inspect StokesSolution.raise_if_failed() for iterations and residuals",
        )
    return StokesSolution(
        velocity=velocity,
        pressure=pressure,
        outer_iterations=solution.stats["outer_iterations"],
        inner_iterations=solution.stats["inner_iterations"],
        momentum_residual=momentum_residual,
        continuity_residual=continuity_residual,
        converged=converged,
    )


def _refuse_empty_elements(moments: Float[Array, "n_elements 6"], has_viscosity) -> Float[Array, "n_elements 6"]:
    # An element without integration points has no stiffness: refuse it here, naming the
    # likely cause, rather than failing later as a non-converged (singular) solve. (With
    # on_failure="flag" such a solve is flagged as not converged instead.)
    return eqx.error_if(
        moments,
        ~has_viscosity,
        "solve_stokes: an element has zero (or non-finite) integrated viscosity, i.e. no "
        "particle with positive weight and viscosity; check QuadratureReport.n_empty and "
        "refill the swarm (population control)",
    )


def _linear_solve(
    mesh: Mesh,
    settings: StokesSettings,
    system: SaddlePoint,
    multigrid: Multigrid,
    pressure_scale: Float[Array, " n_elements"],
    rhs,
    initial,
    prescribed,
) -> lx.Solution:
    """The lineax solve of ``system`` for the lifted right-hand sides ``rhs`` by the solver of
    ``settings``, from the caller's guess ``initial`` where there is one (``prescribed``: the
    lifted velocities)."""
    frozen = jax.lax.stop_gradient(system)
    structure = (
        jax.ShapeDtypeStruct(system.free.shape, system.free.dtype),
        jax.ShapeDtypeStruct((mesh.n_elements,), system.free.dtype),
    )
    operator = lx.FunctionLinearOperator(system.mv, structure, tags=lx.symmetric_tag)
    options = {"system": frozen, "multigrid": multigrid, "pressure_scale": pressure_scale}
    if initial is not None:
        guess_velocity, guess_pressure = jax.lax.stop_gradient(initial)
        options["initial"] = (
            system.free * (mesh.to_grid(guess_velocity) - prescribed),
            system.project(guess_pressure),
        )
    return lx.linear_solve(operator, rhs, settings.solver, options=options, throw=False)


def _relative_residuals(
    mesh: Mesh, bc: BoundaryConditions, system: SaddlePoint, velocity_grid, pressure, force_grid, h
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """True residuals of the full system at ``(velocity_grid, pressure)``, relative to the size
    of its terms: momentum (free dofs) and continuity."""
    ku = system.apply_k(velocity_grid)
    gp = fold(bc, operators.apply_gradient(mesh, pressure))
    momentum = system.free * (ku + gp - force_grid)
    # K u over all dofs: at the constrained ones it is the reactions, the size of the stresses
    # even where the free rows of K u cancel (a shear flow driven by a moving wall).
    momentum_scale = jnp.maximum(norm(system.free * force_grid), norm(ku))
    continuity = operators.apply_divergence(mesh, velocity_grid) + system.apply_c(pressure) - h
    continuity_scale = jnp.maximum(norm(h), norm(operators.divergence_magnitude(mesh, velocity_grid)))
    momentum_residual = norm(momentum) / jnp.where(momentum_scale > 0, momentum_scale, 1.0)
    continuity_residual = norm(continuity) / jnp.where(continuity_scale > 0, continuity_scale, 1.0)
    return momentum_residual, continuity_residual
