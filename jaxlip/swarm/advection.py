"""Advection: particles moved through a nodal velocity by explicit Runge-Kutta, walls checked.

Differentiable with respect to positions and velocity.
"""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..mesh import Mesh
from .interpolation import velocity_at
from .swarm import Swarm

# Explicit Runge-Kutta tableaus: stage coefficients a (row i uses stages 0..i-1) and weights b.
RUNGE_KUTTA = {
    "rk2": (((), (0.5,)), (0.0, 1.0)),  # midpoint rule, second order
    "rk4": (((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
}

# A particle outside the box by less than this (times the smaller element size) is rounding
# and is put back on the wall; farther out it is an error.
ESCAPE_TOLERANCE = 1e-6


def _weighted_sum(coefficients, stages):
    # Zero tableau entries are skipped rather than multiplied (0 * inf would be NaN).
    return sum(c * k for c, k in zip(coefficients, stages) if c != 0.0)


def _runge_kutta_step(velocity_at, x, dt, method, first_stage=None):
    a, b = RUNGE_KUTTA[method]
    stages = [] if first_stage is None else [first_stage]
    for row in a[len(stages):]:
        stages.append(velocity_at(x + dt * _weighted_sum(row, stages)))
    return x + dt * _weighted_sum(b, stages)


def _box_bounds(mesh: Mesh) -> tuple[Float[Array, "2"], Float[Array, "2"]]:
    lower = jnp.array([mesh.x0, mesh.y0])
    return lower, lower + jnp.array([mesh.lx, mesh.ly])


def escaped_particles(mesh: Mesh, swarm: Swarm, tolerance: float = ESCAPE_TOLERANCE) -> Bool[Array, " capacity"]:
    """Active particles farther than ``tolerance`` element sizes outside the box."""
    lower, upper = _box_bounds(mesh)
    x, y = swarm.positions[:, 0], swarm.positions[:, 1]
    # Column by column: XLA's CPU code for a max over a 2-long last axis is several times slower.
    distance_outside = jnp.maximum(
        jnp.maximum(lower[0] - x, x - upper[0]), jnp.maximum(lower[1] - y, y - upper[1])
    )
    return swarm.active & (distance_outside > tolerance * min(mesh.hx, mesh.hy))


def box_text(mesh: Mesh) -> str:
    """The box ``[x0, x1] x [y0, y1] m`` as messages print it."""
    return f"[{mesh.x0}, {mesh.x0 + mesh.lx}] x [{mesh.y0}, {mesh.y0 + mesh.ly}] m"


def escape_report(
    mesh: Mesh, swarm: Swarm, tolerance: float = ESCAPE_TOLERANCE, name: Callable[[int], str] = lambda i: ""
) -> str | None:
    """Eager (outside ``jit``): how many particles are out of the box and which is the
    first, where (``name(index)`` is added after its number); None if none is."""
    escaped = np.flatnonzero(np.asarray(escaped_particles(mesh, swarm, tolerance)))
    if not escaped.size:
        return None
    index = int(escaped[0])
    x, y = np.asarray(swarm.positions[index])
    return (
        f"{escaped.size} particle(s) left the box {box_text(mesh)}; the first is particle {index}"
        f"{name(index)} at ({x:.6g}, {y:.6g}) m"
    )


def raise_if_outside(mesh: Mesh, swarm: Swarm, tolerance: float = ESCAPE_TOLERANCE) -> None:
    """Eager check (outside ``jit``): raise ``ValueError`` naming the first escaped particle."""
    report = escape_report(mesh, swarm, tolerance)
    if report is not None:
        raise ValueError(report)


def advect(
    mesh: Mesh,
    swarm: Swarm,
    velocity: Float[Array, "n_nodes 2"],
    dt: float | Float[Array, ""],
    method: str = "rk4",
    check: bool = True,
    periodic: tuple[bool, bool] = (False, False),
    start_velocity: Float[Array, "capacity 2"] | None = None,
    leaves_top: Bool[Array, " capacity"] | None = None,
    escapes_removed: Bool[Array, " capacity"] | None = None,
) -> Swarm:
    """Move active particles over ``dt`` [s] through the nodal ``velocity`` [m/s] (held fixed
    over the step) with an explicit Runge-Kutta ``method``: ``"rk4"`` (default) or ``"rk2"``
    (midpoint).

    Walls with zero normal velocity keep particles in (the Q1 interpolant is exactly zero
    there); positions within ``ESCAPE_TOLERANCE`` element sizes outside the box are rounding
    and are clamped onto it. A particle farther out is an error and is left outside: with
    ``check=True`` an ``eqx.error_if`` stops the run (also under ``jit``); its message is
    static, so to name the particle rerun the step eagerly with ``check=False`` and call
    ``raise_if_outside``. Stage positions slightly outside the box are fine: ``locate``
    clamps the element and the bilinear field is extended linearly. Along a ``periodic``
    direction (x, y) a particle leaving one side re-enters at the other.

    ``start_velocity``, the velocity at the current positions (``particle_velocities``), is
    the first Runge-Kutta stage: a caller that has it already (for a Courant bound) saves
    one location and interpolation of every particle by passing it.

    ``leaves_top`` marks the particles that may leave through an open top (the air of
    model.md 2): those that end above it are deactivated instead of being an error or
    clamped back (population control refills the starved elements behind them).
    ``escapes_removed`` marks the particles that are deactivated instead of being an error
    where they end outside the box through any wall: the air, whose speed the Courant bound
    of the mudflow does not follow (model.md 2 bounds the step by the soil and the obstacle),
    so that an air particle squeezed out of a corner at many times the soil's speed can
    overshoot a wall in one step.
    """

    def stage_velocity(x):
        return velocity_at(mesh, velocity, x)

    moved = _runge_kutta_step(stage_velocity, swarm.positions, dt, method, start_velocity)
    moved = jnp.where(swarm.active[:, None], moved, swarm.positions)
    lower, upper = _box_bounds(mesh)
    if any(periodic):
        wrapped = lower + jnp.mod(moved - lower, upper - lower)
        moved = jnp.where(jnp.asarray(periodic), wrapped, moved)
    active = swarm.active
    if leaves_top is not None:
        active = active & ~(leaves_top & (moved[:, 1] > upper[1]))
    escaped = escaped_particles(mesh, eqx.tree_at(lambda s: (s.positions, s.active), swarm, (moved, active)))
    if escapes_removed is not None:
        active = active & ~(escapes_removed & escaped)
        escaped = escaped & ~escapes_removed
    # Escaped particles stay where they went, so that raise_if_outside can find them.
    moved = jnp.where(escaped[:, None], moved, jnp.clip(moved, lower, upper))
    if check:
        moved = eqx.error_if(
            moved,
            jnp.any(escaped),
            "swarm.advect: an active particle left the box (its wall lets material through, or dt "
            "is too large); rerun advect(..., check=False) eagerly and call "
            "swarm.raise_if_outside(mesh, result) to name it",
        )
    return eqx.tree_at(lambda s: (s.positions, s.active), swarm, (moved, active))

