"""The swarm: particles in fixed-capacity arrays with an ``active`` mask.

Every array keeps its shape for a whole run (one compilation of the time step). Inactive
slots hold stale copies and are ignored everywhere; population control reuses them for new
particles.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PyTree

# Key of the particles' masses [kg/m] in a dict of ``Swarm.fields``: the one field population
# control shares out instead of copying (a copy and its source split the source's mass; a
# removed particle's mass goes to a kept one), so that the swarm's mass is conserved.
PARTICLE_MASS = "mass"


class Swarm(eqx.Module):
    """Particles in fixed-capacity arrays.

    ``fields`` is any pytree of per-particle arrays whose leading axis is ``capacity``
    (stress, plastic strain, state flags, ...); population control copies all of them, except
    a dict's ``PARTICLE_MASS``, which it shares out.
    """

    positions: Float[Array, "capacity 2"]  # [m]
    active: Bool[Array, " capacity"]
    material: Int[Array, " capacity"]
    fields: PyTree

    @property
    def capacity(self) -> int:
        return self.positions.shape[0]

    @property
    def n_active(self) -> Int[Array, ""]:
        return jnp.sum(self.active)


def create_swarm(
    positions: Float[Array, "n 2"],
    material: Int[Array, " n"] | None = None,
    fields: PyTree = None,
    capacity_factor: float = 2.0,
) -> Swarm:
    """A swarm of the given particles with room for ``capacity_factor`` times as many.

    ``fields`` leaves have leading axis ``n``. Material defaults to 0 everywhere. The extra
    slots start inactive, filled with copies of the first particles in turn: valid positions,
    so nothing downstream sees garbage, and spread out rather than piled into one element.
    """
    n = positions.shape[0]
    capacity = int(np.ceil(capacity_factor * n))
    if n == 0 or capacity < n:
        raise ValueError(f"create_swarm: need n >= 1 particles and capacity_factor >= 1, got n={n}, factor={capacity_factor}")

    def pad(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.pad(leaf, [(0, capacity - n)] + [(0, 0)] * (leaf.ndim - 1), mode="wrap")

    if material is None:
        material = jnp.zeros(n, dtype=jnp.int32)
    return Swarm(
        positions=pad(positions),
        active=jnp.arange(capacity) < n,
        material=pad(jnp.asarray(material, dtype=jnp.int32)),
        fields=jax.tree_util.tree_map(pad, fields),
    )

