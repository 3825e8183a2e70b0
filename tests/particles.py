"""Particle sets the step tests share: a regular layout per element and virgin states."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxlip import quadrature
from jaxlip.materials.state import MaterialState


def regular_particles(mesh, per_side: int = 3):
    """``per_side^2`` particles at the sub-cell centres of every element, with their weights."""
    sub = (np.arange(per_side) + 0.5) / per_side * 2 - 1
    cell = np.stack(np.meshgrid(sub, sub), axis=-1).reshape(-1, 2)
    element = jnp.repeat(jnp.arange(mesh.n_elements), cell.shape[0])
    local = jnp.tile(jnp.asarray(cell), (mesh.n_elements, 1))
    weights, _ = quadrature.particle_weights(mesh, element, local)
    return element, local, weights


def virgin_states(n: int):
    """``n`` batched SOLID states at zero stress."""
    return jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n))
