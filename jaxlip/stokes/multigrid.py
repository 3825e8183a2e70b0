"""Geometric multigrid V-cycle for the constrained viscous operator.

Levels halve the mesh while both element counts are even (72 x 48 -> 36 x 24 -> 18 x 12
-> 9 x 6). Coarse operators are exact Galerkin products built element by element: for
nested Q1 meshes the bilinear prolongation restricted to a child element depends only
on its parent's nodes, so ``K_parent = sum_children P_c^T K_child P_c`` equals the global
``P^T K P`` without any global matrix. Constrained rows and columns are zeroed in the
element matrices before coarsening, and the constrained dofs of every level (fine nodes
that coincide with coarse nodes) are masked in the restricted residual: otherwise
coarse constrained dofs pick up values and the cycle silently degrades.

Smoother: damped Jacobi with the assembled diagonal, the same number of sweeps before
and after the coarse correction so that the cycle is a symmetric operator (needed by
CG and by lineax's transposed solve). Coarsest level: dense Cholesky.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import fem, operators
from ..boundary import BoundaryConditions, fold, tie
from ..mesh import Mesh, gather_grid, scatter_grid


def _child_prolongations() -> np.ndarray:
    """``P[b, a]`` (8 x 8): child ``(a, b)``'s dofs from its parent's, ``a, b in {0, 1}``."""
    p = np.zeros((2, 2, 8, 8))
    for a in range(2):
        for b in range(2):
            parent_local = np.stack(
                [a + (fem.NODE_XI - 1.0) / 2.0, b + (fem.NODE_ETA - 1.0) / 2.0], axis=-1
            )
            with jax.ensure_compile_time_eval():
                n = np.asarray(fem.shape_functions(parent_local))  # (child node, parent node)
            p[b, a] = np.kron(n, np.eye(2))
    return p


_CHILD_PROLONGATION = _child_prolongations()


def galerkin_coarsen(matrices: Float[Array, "ny nx 8 8"]) -> Float[Array, "nyc nxc 8 8"]:
    """Exact Galerkin coarse element matrices of 2 x 2 blocks of fine elements."""
    ny, nx = matrices.shape[:2]
    blocks = matrices.reshape(ny // 2, 2, nx // 2, 2, 8, 8)
    return jnp.einsum("baik,JbIaij,bajl->JIkl", _CHILD_PROLONGATION, blocks, _CHILD_PROLONGATION)


def prolong(coarse: Float[Array, "nyc1 nxc1 k"]) -> Float[Array, "ny1 nx1 k"]:
    """Bilinear interpolation from a coarse grid to the grid with half the spacing."""

    def refine_axis(c, axis):
        c = jnp.moveaxis(c, axis, 0)
        mid = 0.5 * (c[:-1] + c[1:])
        interleaved = jnp.stack([c[:-1], mid], axis=1).reshape(-1, *c.shape[1:])
        return jnp.moveaxis(jnp.concatenate([interleaved, c[-1:]], axis=0), 0, axis)

    return refine_axis(refine_axis(coarse, 0), 1)


class ConstrainedOperator(eqx.Module):
    """``K`` on the unknowns, identity on fixed and periodic-slave dofs, as one stencil.

    The constraints are baked into the stencil (rows of fixed dofs replaced by identity
    rows, their columns zeroed through the element matrices), so applying it costs one
    stencil pass; periodic problems add a fold and an identity on the slaves.
    """

    stencil: Float[Array, "3 3 ny1 nx1 2 2"]
    slave: Float[Array, "ny1 nx1 2"]
    periodic_x: bool = eqx.field(static=True)
    periodic_y: bool = eqx.field(static=True)

    def __call__(self, u: Float[Array, "ny1 nx1 2"]) -> Float[Array, "ny1 nx1 2"]:
        ku = fold(self, operators.apply_stencil(self.stencil, tie(self, u)))
        if self.periodic_x or self.periodic_y:
            ku = ku + self.slave * u
        return ku


def mask_element_matrices(mesh: Mesh, matrices: Float[Array, "ny nx 8 8"], not_fixed) -> Float[Array, "ny nx 8 8"]:
    """Zero the rows and columns of fixed dofs in every element matrix."""
    element_mask = gather_grid(not_fixed).reshape(mesh.ny, mesh.nx, 8)
    return matrices * element_mask[..., :, None] * element_mask[..., None, :]


def constrained_operator(
    mesh: Mesh, masked_matrices: Float[Array, "ny nx 8 8"], not_fixed, slave, periodic_x: bool, periodic_y: bool
) -> ConstrainedOperator:
    """The constrained operator of element matrices whose fixed rows/columns are zeroed.

    ``not_fixed`` is 0 at fixed dofs (slaves of fixed masters included), ``slave`` is 1
    at periodic slave dofs (their rows are folded into the masters, then get identity).
    """
    stencil = operators.element_matrices_to_stencil(masked_matrices)
    stencil = stencil * not_fixed[None, None, :, :, :, None]
    identity_rows = (1.0 - not_fixed) * (1.0 - slave)  # fixed masters; slaves get theirs after the fold
    stencil = stencil.at[1, 1].add(identity_rows[..., :, None] * jnp.eye(2))
    return ConstrainedOperator(stencil, slave, periodic_x, periodic_y)


class Level(eqx.Module):
    """One grid of the hierarchy: masked element matrices, constrained operator, diagonal."""

    mesh: Mesh
    matrices: Float[Array, "ny nx 8 8"]  # fixed rows/columns zeroed
    apply: ConstrainedOperator
    free: Float[Array, "ny1 nx1 2"]  # 1 at unknowns, 0 at fixed and periodic-slave dofs
    inverse_diagonal: Float[Array, "ny1 nx1 2"]
    periodic_x: bool = eqx.field(static=True)
    periodic_y: bool = eqx.field(static=True)


def _make_level(mesh: Mesh, matrices, not_fixed, free, slave, periodic_x, periodic_y) -> Level:
    matrices = mask_element_matrices(mesh, matrices, not_fixed)
    diag = jnp.diagonal(matrices, axis1=-2, axis2=-1).reshape(mesh.ny, mesh.nx, 4, 2)
    flags = BoundaryConditions.none(mesh, periodic_x, periodic_y)
    diag = fold(flags, scatter_grid(diag))
    inverse_diagonal = jnp.where(free > 0, 1.0 / jnp.where(free > 0, diag, 1.0), 1.0)
    operator = constrained_operator(mesh, matrices, not_fixed, slave, periodic_x, periodic_y)
    return Level(mesh, matrices, operator, free, inverse_diagonal, periodic_x, periodic_y)


class Multigrid(eqx.Module):
    """A V-cycle preconditioner: ``levels[0]`` finest, dense Cholesky on the last."""

    levels: list[Level]
    coarse_cholesky: Float[Array, "n n"]
    sweeps: int = eqx.field(static=True, default=2)
    damping: float = eqx.field(static=True, default=0.8)

    def smooth(self, level: Level, x, b):
        def sweep(_, x):
            return x + self.damping * level.inverse_diagonal * (b - level.apply(x))

        return jax.lax.fori_loop(0, self.sweeps, sweep, x)

    def presmooth(self, level: Level, b):
        # From a zero guess the first sweep needs no operator application.
        x = self.damping * level.inverse_diagonal * b
        for _ in range(self.sweeps - 1):
            x = x + self.damping * level.inverse_diagonal * (b - level.apply(x))
        return x

    def _cycle(self, depth: int, b):
        level = self.levels[depth]
        if depth == len(self.levels) - 1:
            flat = jax.scipy.linalg.cho_solve((self.coarse_cholesky, True), b.ravel())
            return flat.reshape(b.shape)
        x = self.presmooth(level, b)
        coarse = self.levels[depth + 1]
        residual = level.free * (b - level.apply(x))
        restricted = coarse.free * fold(coarse, _restrict(residual, coarse.free))
        correction = self._cycle(depth + 1, restricted)
        x = x + level.free * prolong(tie(coarse, correction))
        return self.smooth(level, x, b)

    def __call__(self, b: Float[Array, "ny1 nx1 2"]) -> Float[Array, "ny1 nx1 2"]:
        """One V-cycle applied to a residual (zero initial guess): ``~ A^{-1} b``."""
        return self._cycle(0, b)


def _restrict(fine: Float[Array, "ny1 nx1 2"], coarse_template) -> Float[Array, "nyc1 nxc1 2"]:
    (coarse,) = jax.linear_transpose(prolong, coarse_template)(fine)
    return coarse


def build_multigrid(
    mesh: Mesh,
    bc: BoundaryConditions,
    matrices: Float[Array, "n_elements 8 8"],
    max_coarse_dofs: int = 5000,
    min_coarse_elements: int = 4,
    sweeps: int = 2,
    damping: float = 0.8,
) -> Multigrid:
    """Hierarchy from the fine element matrices and the boundary conditions.

    Coarsens while both counts are even and the coarse mesh keeps at least
    ``min_coarse_elements`` per side; raises if the coarsest level would exceed
    ``max_coarse_dofs`` for the dense solve (choose element counts with more factors of 2).
    """
    fixed = bc.fixed_grid_mask(mesh)
    free = bc.free_mask(mesh)
    slave = jnp.asarray(bc.slave_mask(mesh), dtype=free.dtype)
    level = _make_level(
        mesh, matrices.reshape(mesh.ny, mesh.nx, 8, 8), 1.0 - fixed, free, slave, bc.periodic_x, bc.periodic_y
    )
    levels = [level]
    while level.mesh.can_coarsen() and min(level.mesh.nx, level.mesh.ny) // 2 >= min_coarse_elements:
        coarse_mesh = level.mesh.coarsen()
        coarse_fixed = fixed[:: 2 ** len(levels), :: 2 ** len(levels)]
        coarse_free = free[:: 2 ** len(levels), :: 2 ** len(levels)]
        level = _make_level(
            coarse_mesh,
            galerkin_coarsen(level.matrices),
            1.0 - coarse_fixed,
            coarse_free,
            slave[:: 2 ** len(levels), :: 2 ** len(levels)],
            bc.periodic_x,
            bc.periodic_y,
        )
        levels.append(level)
    n_coarse = 2 * level.mesh.n_nodes
    if n_coarse > max_coarse_dofs:
        raise ValueError(
            f"multigrid: the {mesh.nx} x {mesh.ny} mesh coarsens only to "
            f"{level.mesh.nx} x {level.mesh.ny} ({n_coarse} dofs > max_coarse_dofs={max_coarse_dofs}); "
            "use element counts divisible by a higher power of 2"
        )
    dense = jax.vmap(lambda e: level.apply(e.reshape(level.free.shape)).ravel())(jnp.eye(n_coarse))
    cholesky = jnp.linalg.cholesky(0.5 * (dense + dense.T))
    return Multigrid(levels, cholesky, sweeps, damping)
