"""The particles as the integration points of the element assembly."""

from jaxtyping import Array, Float, Int

from ..mesh import Mesh
from ..quadrature import QuadratureReport, particle_weights
from .swarm import Swarm


def integration_points(
    mesh: Mesh, swarm: Swarm, min_weight_fraction: float = 0.0
) -> tuple[Int[Array, " capacity"], Float[Array, "capacity 2"], Float[Array, " capacity"], QuadratureReport]:
    """Element, local coordinates and integration weights [m^2] (0 for inactive slots) of
    the swarm's particles: what the element assembly needs, recomputed every step."""
    element, local, _ = mesh.locate(swarm.positions)
    weights, report = particle_weights(mesh, element, local, swarm.active, min_weight_fraction)
    return element, local, weights, report
