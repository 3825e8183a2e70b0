"""Velocity boundary conditions as masks on the nodal grid, periodicity, reactions.

A ``BoundaryConditions`` holds, per node and component, whether the velocity is fixed
and to what value. Periodicity in x (y) identifies the last node column (row) with the
first: the first is the *master*, the last a *slave* that is tied to it. Operators work
on full grid arrays ``(ny + 1, nx + 1, 2)``; ``tie`` copies masters to slaves before an
element gather and ``fold`` adds slave rows into their masters after a scatter, so that
``fold(K(tie(u)))`` is the operator on the periodic dof space. Fixed and slave dofs carry
identity rows in the solver (see ``free_mask``).

Free slip on a wall fixes the normal component only; no slip fixes both.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .mesh import Mesh

_NORMAL_COMPONENT = {"left": 0, "right": 0, "bottom": 1, "top": 1}


class BoundaryConditions(eqx.Module):
    """Fixed velocity components and periodicity of one mesh.

    ``fixed`` and ``values`` have shape ``(n_nodes, 2)``; ``values`` [m/s] matter only
    where ``fixed`` is True. Build with ``BoundaryConditions.none(mesh)`` and the
    ``no_slip`` / ``free_slip`` / ``fix`` methods, each returning a new object.
    """

    fixed: Bool[Array, "n_nodes 2"]
    values: Float[Array, "n_nodes 2"]
    periodic_x: bool = eqx.field(static=True, default=False)
    periodic_y: bool = eqx.field(static=True, default=False)

    @classmethod
    def none(cls, mesh: Mesh, periodic_x: bool = False, periodic_y: bool = False):
        shape = (mesh.n_nodes, 2)
        return cls(jnp.zeros(shape, bool), jnp.zeros(shape), periodic_x, periodic_y)

    def fix(self, nodes, components=(0, 1), values=0.0) -> "BoundaryConditions":
        """Fix ``components`` (0 = x, 1 = y) of ``nodes`` to ``values`` [m/s].

        ``values`` broadcasts to ``(len(nodes), len(components))``.
        """
        nodes = np.asarray(nodes, dtype=np.int64)
        if nodes.size and (nodes.min() < 0 or nodes.max() >= self.fixed.shape[0]):
            raise ValueError(
                f"fix: node indices must lie in [0, {self.fixed.shape[0] - 1}], "
                f"got range [{nodes.min()}, {nodes.max()}]"
            )
        components = np.atleast_1d(np.asarray(components, dtype=np.int64))
        if not set(components.tolist()) <= {0, 1}:
            raise ValueError(f"fix: components={components.tolist()} must be 0 (x) and/or 1 (y)")
        values = jnp.broadcast_to(jnp.asarray(values, dtype=float), (nodes.size, components.size))
        rows, cols = np.meshgrid(nodes, components, indexing="ij")
        return eqx.tree_at(
            lambda bc: (bc.fixed, bc.values),
            self,
            (self.fixed.at[rows, cols].set(True), self.values.at[rows, cols].set(values)),
        )

    def _wall_nodes(self, mesh: Mesh, wall: str) -> np.ndarray:
        if (wall in ("left", "right") and self.periodic_x) or (
            wall in ("bottom", "top") and self.periodic_y
        ):
            raise ValueError(f"wall {wall!r} is periodic and cannot also carry a wall condition")
        return mesh.boundary_nodes(wall)

    def no_slip(self, mesh: Mesh, *walls: str, velocity=(0.0, 0.0)) -> "BoundaryConditions":
        """Both components fixed on the named walls (default at rest; else ``velocity`` [m/s])."""
        bc = self
        for wall in walls:
            bc = bc.fix(self._wall_nodes(mesh, wall), (0, 1), jnp.asarray(velocity)[None, :])
        return bc

    def free_slip(self, mesh: Mesh, *walls: str) -> "BoundaryConditions":
        """Zero normal velocity, free tangential slip on the named walls."""
        bc = self
        for wall in walls:
            bc = bc.fix(self._wall_nodes(mesh, wall), _NORMAL_COMPONENT[wall], 0.0)
        return bc

    # Grid-level operations used by the operators and the multigrid.

    def slave_mask(self, mesh: Mesh) -> np.ndarray:
        """True at periodic slave dofs, grid shape ``(ny + 1, nx + 1, 2)`` (NumPy, static)."""
        slave = np.zeros((mesh.ny + 1, mesh.nx + 1, 2), bool)
        if self.periodic_x:
            slave[:, -1] = True
        if self.periodic_y:
            slave[-1, :] = True
        return slave

    def free_mask(self, mesh: Mesh) -> Float[Array, "ny1 nx1 2"]:
        """1.0 at the unknowns the solver iterates on, 0.0 at fixed and slave dofs."""
        fixed = mesh.to_grid(self.fixed) | jnp.asarray(self.slave_mask(mesh))
        return jnp.where(fixed, 0.0, 1.0)

    def fixed_grid_mask(self, mesh: Mesh) -> Float[Array, "ny1 nx1 2"]:
        """1.0 where a component is fixed (after tying, so slaves of fixed masters count)."""
        return tie(self, jnp.where(mesh.to_grid(self.fixed), 1.0, 0.0))

    def prescribed_grid(self, mesh: Mesh) -> Float[Array, "ny1 nx1 2"]:
        """Prescribed velocity where fixed, 0 elsewhere, tied across periodic boundaries."""
        return tie(self, mesh.to_grid(jnp.where(self.fixed, self.values, 0.0)))


def tie(bc: BoundaryConditions, grid: Float[Array, "ny1 nx1 k"]) -> Float[Array, "ny1 nx1 k"]:
    """Copy periodic master values onto their slaves."""
    if bc.periodic_x:
        grid = grid.at[:, -1].set(grid[:, 0])
    if bc.periodic_y:
        grid = grid.at[-1, :].set(grid[0, :])
    return grid


def fold(bc: BoundaryConditions, grid: Float[Array, "ny1 nx1 k"]) -> Float[Array, "ny1 nx1 k"]:
    """Add slave contributions into their masters and zero the slaves (transpose of ``tie``)."""
    if bc.periodic_y:
        grid = grid.at[0, :].add(grid[-1, :]).at[-1, :].set(0.0)
    if bc.periodic_x:
        grid = grid.at[:, 0].add(grid[:, -1]).at[:, -1].set(0.0)
    return grid


def reaction_forces(
    mesh: Mesh, bc: BoundaryConditions, residual: Float[Array, "n_nodes 2"]
) -> Float[Array, "n_nodes 2"]:
    """Reaction forces [N/m] at fixed dofs, zero elsewhere.

    At a fixed dof the discrete momentum balance ``K u + G p = f`` needs an extra
    force from the support; ``R = K u + G p - f`` is that force, exerted by the support
    on the material. The force the material exerts on a support (such as the
    obstacle's base, model.md section 7) is ``-R`` summed over its nodes.
    ``residual`` is ``K u + G p - f`` with the unconstrained operator.
    """
    return jnp.where(bc.fixed, residual, 0.0)
