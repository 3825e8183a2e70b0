"""Interpolation of nodal fields (Q1) at particles, and their speed."""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ..fem import shape_functions, shape_gradients
from ..mesh import Mesh, gather_grid
from .swarm import Swarm


def _corner_values(mesh: Mesh, nodal: Float[Array, "n_nodes k"], element: Int[Array, " n"]) -> Float[Array, "n 4 k"]:
    return gather_grid(mesh.to_grid(nodal)).reshape(mesh.n_elements, 4, -1)[element]


def interpolate(
    mesh: Mesh, nodal: Float[Array, "n_nodes *k"], element: Int[Array, " n"], local: Float[Array, "n 2"]
) -> Float[Array, "n *k"]:
    """Q1 interpolant of a nodal field (e.g. velocity ``(n_nodes, 2)`` [m/s]) at particles
    given by ``mesh.locate``."""
    flat = nodal.reshape(mesh.n_nodes, -1)
    weights, corners = shape_functions(local), _corner_values(mesh, flat, element)
    # Summed corner by corner: XLA's CPU backend runs the equivalent einsum (a batched
    # product with 4-long axes) slower (docs/performance.md).
    values = sum(weights[:, a : a + 1] * corners[:, a, :] for a in range(4))
    return values.reshape(element.shape[0], *nodal.shape[1:])


def interpolate_gradient(
    mesh: Mesh, nodal: Float[Array, "n_nodes *k"], element: Int[Array, " n"], local: Float[Array, "n 2"]
) -> Float[Array, "n *k 2"]:
    """Gradient of the Q1 interpolant at particles, last axis ``d/dx, d/dy``: for velocity,
    ``L[p, i, j] = du_i/dx_j`` [1/s]."""
    flat = nodal.reshape(mesh.n_nodes, -1)
    gradients = shape_gradients(local, mesh.hx, mesh.hy)
    values = jnp.einsum("nad,nak->nkd", gradients, _corner_values(mesh, flat, element))
    return values.reshape(element.shape[0], *nodal.shape[1:], 2)


def particle_velocities(mesh: Mesh, swarm: Swarm, velocity: Float[Array, "n_nodes 2"]) -> Float[Array, "capacity 2"]:
    """The nodal ``velocity`` [m/s] interpolated at every slot's position (inactive ones
    included: they hold valid positions)."""
    return velocity_at(mesh, velocity, swarm.positions)


def velocity_at(mesh: Mesh, velocity: Float[Array, "n_nodes 2"], points: Float[Array, "n 2"]) -> Float[Array, "n 2"]:
    element, local, _ = mesh.locate(points)
    return interpolate(mesh, velocity, element, local)


def max_speed(velocities: Float[Array, "n 2"], where: Bool[Array, " n"]) -> Float[Array, ""]:
    """Largest ``|v|`` [m/s] of the rows of ``velocities`` selected by ``where`` (0 if none).

    The square root comes after the maximum (XLA's CPU code for ``linalg.norm`` over a
    2-long last axis runs far below the memory bandwidth; docs/performance.md) and is
    guarded at 0, so that the derivative stays finite when everything is at rest.
    """
    squared = jnp.max(jnp.where(where, velocities[:, 0] ** 2 + velocities[:, 1] ** 2, 0.0))
    return jnp.where(squared > 0, jnp.sqrt(jnp.where(squared > 0, squared, 1.0)), 0.0)

