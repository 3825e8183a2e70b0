"""Where particles start: ``per_side`` x ``per_side`` per element, at the centres of the
element's sub-cells (``regular_layout``) or moved at random within them (``jittered_layout``)."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from ..mesh import Mesh


def subcell_centres(per_side: int) -> np.ndarray:
    """Local coordinates ``(per_side**2, 2)`` of the centres of a ``per_side`` x ``per_side``
    split of the reference square, x fastest (sub-cell ``b * per_side + a``)."""
    offsets = -1.0 + (2.0 * np.arange(per_side) + 1.0) / per_side
    xi, eta = np.meshgrid(offsets, offsets)
    return np.stack([xi.ravel(), eta.ravel()], axis=-1)


def element_points(mesh: Mesh, element: Int[Array, " m"], local: Float[Array, "k 2"]) -> Float[Array, "m k 2"]:
    """Physical positions [m] of local points ``local`` in each listed element."""
    half = jnp.array([mesh.hx, mesh.hy]) / 2.0
    return mesh.element_centres()[element][:, None, :] + local[None, :, :] * half


def regular_layout(mesh: Mesh, per_side: int) -> Float[Array, "n 2"]:
    """``per_side**2`` particles per element at its sub-cell centres, element by element [m]."""
    points = element_points(mesh, jnp.arange(mesh.n_elements), jnp.asarray(subcell_centres(per_side)))
    return points.reshape(-1, 2)


def jittered_layout(
    mesh: Mesh, per_side: int, key: PRNGKeyArray, amplitude: float = 0.5
) -> Float[Array, "n 2"]:
    """``regular_layout`` with each particle moved uniformly within ``amplitude`` times its
    sub-cell's half size (``0 <= amplitude <= 1`` keeps it in its sub-cell) [m]."""
    if not 0.0 <= amplitude <= 1.0:
        raise ValueError(f"jittered_layout: amplitude={amplitude} must lie in [0, 1]")
    points = regular_layout(mesh, per_side)
    half_subcell = jnp.array([mesh.hx, mesh.hy]) / (2.0 * per_side)
    shift = jax.random.uniform(key, points.shape, minval=-amplitude, maxval=amplitude)
    return points + shift * half_subcell

