"""The Q1-P0 Stokes saddle point of one set of element data: its blocks and their actions
(``SaddlePoint``), the V-cycle and the pressure scaling that precondition it, and the
residual forces of a solution."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import operators
from ..boundary import BoundaryConditions, fold, tie
from ..mesh import Mesh
from .multigrid import ConstrainedOperator, Multigrid, build_multigrid, constrained_operator, mask_element_matrices
from .settings import StokesSettings, StokesSolution


class SaddlePoint(eqx.Module):
    """The blocks of the constrained saddle point on grid arrays, and their actions."""

    mesh: Mesh
    bc: BoundaryConditions
    moments: Float[Array, "n_elements 6"]
    apply_a: ConstrainedOperator  # velocity block: K on the unknowns, identity elsewhere
    compressibility: Float[Array, " n_elements"]
    free: Float[Array, "ny1 nx1 2"]
    remove_pressure_mean: bool = eqx.field(static=True)
    inertia: Float[Array, "n_elements 4"] | None = None

    def project(self, p):
        return p - jnp.mean(p) if self.remove_pressure_mean else p

    def apply_k(self, u):
        """Unconstrained ``K u`` on the periodic dof space (lifting and residuals only)."""
        return fold(self.bc, _apply_velocity_block(self.mesh, self.moments, self.inertia, tie(self.bc, u)))

    def apply_g(self, p):
        return self.free * fold(self.bc, operators.apply_gradient(self.mesh, p))

    def apply_gt(self, u):
        return operators.apply_divergence(self.mesh, tie(self.bc, self.free * u))

    def gt_magnitude(self, u):
        """``|G^T| |u|``: the size of the terms of ``apply_gt(u)``."""
        return operators.divergence_magnitude(self.mesh, tie(self.bc, self.free * u))

    def apply_c(self, p):
        return -self.mesh.element_area * self.compressibility * p

    def mv(self, x):
        u, p = x
        p = self.project(p)
        return self.apply_a(u) + self.apply_g(p), self.project(self.apply_gt(u) + self.apply_c(p))


def _apply_velocity_block(mesh: Mesh, moments, inertia, u_grid):
    """``K u`` (plus ``M u / dt`` with inertia) on grid arrays, unconstrained."""
    ku = operators.apply_viscous(mesh, moments, u_grid)
    return ku if inertia is None else ku + operators.apply_lumped_mass(mesh, inertia, u_grid)


def blocks(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"] | None,
    settings: StokesSettings,
    remove_pressure_mean: bool,
    inertia: Float[Array, "n_elements 4"] | None,
) -> tuple[SaddlePoint, Multigrid, Float[Array, " n_elements"]]:
    """The saddle point of one set of element data, the V-cycle of its velocity block and
    the pressure scaling (``pressure_scaling``); the preconditioner's data carry no
    derivatives."""
    c = jnp.zeros(mesh.n_elements) if compressibility is None else compressibility
    matrices = operators.element_matrices(mesh, moments)
    if inertia is not None:
        matrices = matrices + operators.lumped_mass_matrices(inertia)
    matrices = matrices.reshape(mesh.ny, mesh.nx, 8, 8)
    not_fixed = 1.0 - bc.fixed_grid_mask(mesh)
    free = bc.free_mask(mesh)
    velocity_block = constrained_operator(
        mesh,
        mask_element_matrices(mesh, matrices, not_fixed),
        not_fixed,
        jnp.asarray(bc.slave_mask(mesh), dtype=free.dtype),
        bc.periodic_x,
        bc.periodic_y,
    )
    system = SaddlePoint(
        mesh=mesh,
        bc=bc,
        moments=moments,
        apply_a=velocity_block,
        compressibility=c,
        free=free,
        remove_pressure_mean=remove_pressure_mean,
        inertia=inertia,
    )
    multigrid: Multigrid = build_multigrid(
        mesh, bc, jax.lax.stop_gradient(matrices), sweeps=settings.mg_sweeps, damping=settings.mg_damping
    )
    return system, multigrid, pressure_scaling(mesh, moments, c, inertia)


def pressure_scaling(
    mesh: Mesh,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"],
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> Float[Array, " n_elements"]:
    """``1 / (area / eta_e + area c_e)`` [Pa s / m^2], the diagonal approximation of the
    inverse Schur complement that preconditions the pressure (no derivatives)."""
    eta_e = operators.element_viscosity(mesh, moments)
    if inertia is not None:
        # Where the mass term dominates, the Schur complement's diagonal is about
        # 2 dt / rho per element, i.e. that of a viscosity rho h^2 / (2 dt).
        eta_e = eta_e + 0.5 * jnp.sum(inertia, axis=-1)
    eta_e = jax.lax.stop_gradient(eta_e)
    area = mesh.element_area
    return 1.0 / (area / eta_e + area * jax.lax.stop_gradient(compressibility))


def residual_forces(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    solution: StokesSolution,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> Float[Array, "n_nodes 2"]:
    """Unconstrained nodal residual ``K u + G p - f`` [N/m] (``K + M/dt`` with ``inertia``);
    at fixed dofs, the reactions.

    Periodic slaves are folded into their masters (their rows are zero).
    """
    u_grid = mesh.to_grid(solution.velocity)
    ku = _apply_velocity_block(mesh, moments, inertia, u_grid)
    gp = operators.apply_gradient(mesh, solution.pressure)
    return mesh.from_grid(fold(bc, ku + gp - mesh.to_grid(force)))
