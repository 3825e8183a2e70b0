"""The Q1-P0 Stokes saddle-point solve and its implicit differentiation.

Unknowns: nodal velocity ``u`` and element pressure ``p``. With the sign conventions of
``operators``::

    K u + G p = f          (momentum, free dofs; fixed dofs take prescribed values)
    G^T u + C p = h        (continuity; C = -area * compressibility <= 0)

Method: Schur-complement reduction. The outer CG iterates on the pressure with
``S = G^T A^{-1} G - C`` (symmetric positive semi-definite), preconditioned by
``1 / (area / eta_e + area * c_e)``; every application of ``S`` is an inner CG on the
constrained velocity block ``A`` preconditioned by one multigrid V-cycle. Both are
``lineax.linear_solve`` calls with ``solvers.PreconditionedCG`` passed explicitly, so
``jax.grad`` and ``jax.jvp`` of anything computed from ``(u, p)`` go through lineax's
implicit rules (transposed solves with the same, symmetric operators); the Krylov
iterations are never differentiated. Preconditioners are built from
``stop_gradient``-ed data.

A closed box of incompressible material defines ``p`` up to a constant; then
(``remove_pressure_mean``) the outer operator, its preconditioner and its right-hand
side are projected onto zero-mean pressures, which also holds for the adjoint solve.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Bool, Float, Int

from . import operators
from .boundary import BoundaryConditions, fold, tie
from .mesh import Mesh
from .multigrid import Multigrid, build_multigrid
from .solvers import PreconditionedCG

_SPD = (lx.symmetric_tag, lx.positive_semidefinite_tag)


class StokesSolution(eqx.Module):
    """Velocity [m/s] ``(n_nodes, 2)``, pressure [Pa] ``(n_elements,)`` and solver diagnostics.

    ``momentum_residual`` and ``continuity_residual`` are true relative residuals of the
    full system recomputed from ``(u, p)``; ``converged`` says whether both Krylov levels
    met their tolerance and the residuals are finite.
    """

    velocity: Float[Array, "n_nodes 2"]
    pressure: Float[Array, " n_elements"]
    outer_iterations: Int[Array, ""]
    inner_iterations: Int[Array, ""]
    momentum_residual: Float[Array, ""]
    continuity_residual: Float[Array, ""]
    converged: Bool[Array, ""]

    def raise_if_failed(self) -> "StokesSolution":
        """Eager check with the figures in the message (outside ``jit``)."""
        if not bool(self.converged):
            raise RuntimeError(
                "Stokes solve did not converge: "
                f"outer iterations {int(self.outer_iterations)}, inner iterations "
                f"{int(self.inner_iterations)}, relative momentum residual "
                f"{float(self.momentum_residual):.3e}, continuity residual "
                f"{float(self.continuity_residual):.3e}"
            )
        return self


class StokesSettings(eqx.Module):
    """Solver tolerances and limits (all dimensionless counts or ratios)."""

    rtol: float = 1e-8  # outer (pressure) relative residual
    inner_rtol: float = 1e-10  # inner (velocity) relative residual
    max_outer: int = eqx.field(static=True, default=200)
    max_inner: int = eqx.field(static=True, default=300)
    on_failure: str = eqx.field(static=True, default="raise")  # "raise" or "flag"
    mg_sweeps: int = eqx.field(static=True, default=3)
    mg_damping: float = eqx.field(static=True, default=0.6)

    def __check_init__(self):
        if self.on_failure not in ("raise", "flag"):
            raise ValueError(f"StokesSettings: on_failure={self.on_failure!r} must be 'raise' or 'flag'")
        for name in ("rtol", "inner_rtol"):
            value = getattr(self, name)
            if isinstance(value, float) and not 0.0 < value < 1.0:
                raise ValueError(f"StokesSettings: {name}={value} must lie in (0, 1)")


def _norm(x):
    return jnp.sqrt(jnp.sum(x * x))


def solve_stokes(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    compressibility: Float[Array, " n_elements"] | None = None,
    continuity_rhs: Float[Array, " n_elements"] | None = None,
    settings: StokesSettings = StokesSettings(),
    remove_pressure_mean: bool | None = None,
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
    """
    if remove_pressure_mean is None:
        remove_pressure_mean = compressibility is None
    area = mesh.element_area
    c = jnp.zeros(mesh.n_elements) if compressibility is None else compressibility
    h = jnp.zeros(mesh.n_elements) if continuity_rhs is None else continuity_rhs
    free = bc.free_mask(mesh)
    not_fixed = 1.0 - bc.fixed_grid_mask(mesh)
    prescribed = bc.prescribed_grid(mesh)
    force_grid = fold(bc, mesh.to_grid(force))

    def apply_k_raw(u_grid):
        return fold(bc, operators.apply_viscous(mesh, moments, tie(bc, u_grid)))

    def apply_a(u_grid):
        return free * apply_k_raw(not_fixed * u_grid) + (1.0 - free) * u_grid

    def apply_g(p):
        return free * fold(bc, operators.apply_gradient(mesh, p))

    def apply_gt(u_grid):
        return operators.apply_divergence(mesh, tie(bc, u_grid))

    def project(p):
        return p - jnp.mean(p) if remove_pressure_mean else p

    grid_struct = jax.ShapeDtypeStruct(free.shape, free.dtype)
    p_struct = jax.ShapeDtypeStruct((mesh.n_elements,), free.dtype)
    frozen = jax.lax.stop_gradient(moments)
    multigrid: Multigrid = build_multigrid(
        mesh,
        bc,
        operators.element_matrices(mesh, frozen),
        sweeps=settings.mg_sweeps,
        damping=settings.mg_damping,
    )
    a_operator = lx.FunctionLinearOperator(apply_a, grid_struct, tags=_SPD)
    velocity_options = {"preconditioner": lx.FunctionLinearOperator(multigrid, grid_struct, tags=_SPD)}
    inner = PreconditionedCG(rtol=settings.inner_rtol, max_steps=settings.max_inner)

    def solve_velocity(rhs):
        return lx.linear_solve(a_operator, rhs, inner, options=velocity_options, throw=False)

    def apply_schur(p):
        p = project(p)
        return project(apply_gt(solve_velocity(apply_g(p)).value) + area * c * p)

    # Lifting: the prescribed velocities move to the right-hand sides.
    f0 = free * (force_grid - apply_k_raw(prescribed))
    h0 = h - apply_gt(prescribed)
    first = solve_velocity(f0)
    schur_rhs = project(apply_gt(first.value) - h0)

    eta_e = jax.lax.stop_gradient(operators.element_viscosity(mesh, moments))
    c_frozen = jax.lax.stop_gradient(c)
    pressure_scale = 1.0 / (area / eta_e + area * c_frozen)
    schur_options = {
        "preconditioner": lx.FunctionLinearOperator(
            lambda r: project(pressure_scale * project(r)), p_struct, tags=_SPD
        )
    }
    outer = PreconditionedCG(rtol=settings.rtol, max_steps=settings.max_outer)
    schur = lx.linear_solve(
        lx.FunctionLinearOperator(apply_schur, p_struct, tags=_SPD),
        schur_rhs,
        outer,
        options=schur_options,
        throw=False,
    )
    pressure = schur.value
    last = solve_velocity(f0 - apply_g(pressure))
    velocity_grid = tie(bc, last.value) + prescribed

    # True residuals of the full system, relative to the size of its terms.
    ku = apply_k_raw(velocity_grid)
    gp = fold(bc, operators.apply_gradient(mesh, pressure))
    momentum = free * (ku + gp - force_grid)
    momentum_scale = jnp.maximum(_norm(free * force_grid), _norm(free * ku))
    continuity = apply_gt(velocity_grid) - area * c * pressure - h
    continuity_scale = jnp.maximum(
        _norm(h), _norm(operators.apply_divergence(mesh, jnp.abs(velocity_grid)))
    )
    momentum_residual = _norm(momentum) / jnp.where(momentum_scale > 0, momentum_scale, 1.0)
    continuity_residual = _norm(continuity) / jnp.where(continuity_scale > 0, continuity_scale, 1.0)
    converged = (
        (schur.result == lx.RESULTS.successful)
        & (first.result == lx.RESULTS.successful)
        & (last.result == lx.RESULTS.successful)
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
        outer_iterations=schur.stats["num_steps"],
        inner_iterations=last.stats["num_steps"],
        momentum_residual=momentum_residual,
        continuity_residual=continuity_residual,
        converged=converged,
    )


def residual_forces(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    solution: StokesSolution,
) -> Float[Array, "n_nodes 2"]:
    """Unconstrained nodal residual ``K u + G p - f`` [N/m]; at fixed dofs, the reactions.

    Periodic slaves are folded into their masters (their rows are zero).
    """
    u_grid = mesh.to_grid(solution.velocity)
    ku = operators.apply_viscous(mesh, moments, u_grid)
    gp = operators.apply_gradient(mesh, solution.pressure)
    return mesh.from_grid(fold(bc, ku + gp - mesh.to_grid(force)))
