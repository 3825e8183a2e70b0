"""Material assignment: a region is any function positions (n, 2) -> (n,) bool, and
``assign_material`` gives each particle the id of the last region that holds it."""

from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

Region = Callable[[Float[Array, "n 2"]], Bool[Array, " n"]]


def rectangle(xmin: float, xmax: float, ymin: float, ymax: float) -> Region:
    """Points with ``xmin <= x <= xmax`` and ``ymin <= y <= ymax`` [m]."""

    def contains(p):
        return (p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax)

    return contains


def half_plane(point: Sequence[float], normal: Sequence[float]) -> Region:
    """Points on the side of the line through ``point`` that ``normal`` points away from:
    ``(p - point) . normal <= 0``. ``half_plane((0, 0.3), (0, 1))`` is ``y <= 0.3``."""
    point, normal = np.asarray(point, dtype=float), np.asarray(normal, dtype=float)

    def contains(p):
        return (p - point) @ normal <= 0.0

    return contains


def polygon(vertices: Sequence[Sequence[float]]) -> Region:
    """Points inside a simple polygon given by its vertices ``(m, 2)`` [m] in either order.

    Even-odd rule: a ray to +x crosses the boundary an odd number of times. Points exactly
    on an edge may land on either side.
    """
    start = np.asarray(vertices, dtype=float)
    end = np.roll(start, -1, axis=0)
    dy = end[:, 1] - start[:, 1]
    # Horizontal edges never cross the ray; a safe divisor keeps their unused slope finite.
    inverse_slope = (end[:, 0] - start[:, 0]) / np.where(dy == 0.0, 1.0, dy)

    def contains(p):
        x, y = p[:, 0:1], p[:, 1:2]
        straddles = (start[:, 1] > y) != (end[:, 1] > y)
        x_crossing = start[:, 0] + (y - start[:, 1]) * inverse_slope
        return jnp.sum(straddles & (x < x_crossing), axis=1) % 2 == 1

    return contains


def assign_material(
    positions: Float[Array, "n 2"], rules: Sequence[tuple[Region, int]], background: int = 0
) -> Int[Array, " n"]:
    """Material id per particle: ``background``, then each ``(region, id)`` rule in turn
    (later rules override earlier ones)."""
    material = jnp.full(positions.shape[0], background, dtype=jnp.int32)
    for region, material_id in rules:
        material = jnp.where(region(positions), material_id, material)
    return material

