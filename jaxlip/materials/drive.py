"""Run one law at one material point along a laboratory path (no mesh).

``law`` is any ``update(params, state, strain_increment, dt, rotation) -> (state, info)``
of this package. The triaxial paths are axisymmetric about ``y``: axial = yy, the two
lateral directions are xx and zz (the laws are written for the full ``[xx, yy, zz, xy]``
set, so a zz strain is allowed here even though the FEM solve is plane strain).
Compression is negative: pass a negative ``axial_strain`` for triaxial compression.
"""

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxlip.materials.state import MaterialState
from jaxlip.materials.tensors import (
    deviatoric_stress_measure,
    mean_pressure,
    strain_increment_and_rotation,
    stress_norm,
)
from jaxlip.materials.transition import second_order_work

LATERAL = jnp.array([0, 2])  # xx, zz


class History(eqx.Module):
    """Values after each of the ``n`` increments of a path.

    Attributes:
        stress: (n, 4) [Pa]; strain: (n, 4) total strain [-];
        q: (n,) von Mises ``sqrt(3) II`` [Pa]; p: (n,) mean pressure [Pa];
        d2w: (n,) normalised second-order work of each increment (NaN where undefined);
        phase: (n,) phase flag; eps_eq: (n,) equivalent plastic strain [-];
        converged: (n,) the law's local solve and the path's own control both converged.
    """

    stress: Float[Array, "n 4"]
    strain: Float[Array, "n 4"]
    q: Float[Array, " n"]
    p: Float[Array, " n"]
    d2w: Float[Array, " n"]
    phase: Int[Array, " n"]
    eps_eq: Float[Array, " n"]
    converged: Bool[Array, " n"]


def _record(state: MaterialState, strain, converged):
    d2w, _ = second_order_work(state.stress_increment, state.strain_increment)
    return History(
        stress=state.stress,
        strain=strain,
        q=deviatoric_stress_measure(state.stress),
        p=mean_pressure(state.stress),
        d2w=d2w,
        phase=state.phase,
        eps_eq=state.eps_eq,
        converged=converged,
    )


def strain_path(law: Callable, params, state: MaterialState, increments, rotations, dt) -> History:
    """Impose (n, 4) strain ``increments`` and (n,) spin angles ``rotations`` [rad], step ``dt`` [s]."""

    def step(carry, increment_and_rotation):
        state, strain = carry
        increment, rotation = increment_and_rotation
        state, info = law(params, state, increment, dt, rotation)
        strain = strain + increment
        return (state, strain), _record(state, strain, info.converged)

    _, history = jax.lax.scan(step, (state, jnp.zeros(4)), (increments, rotations))
    return history


def isochoric_triaxial(law, params, state, axial_strain, steps: int, dt=1.0) -> History:
    """Undrained (volume-preserving) triaxial test: axial yy to ``axial_strain`` in ``steps``."""
    d = axial_strain / steps
    increments = jnp.tile(jnp.array([-0.5 * d, d, -0.5 * d, 0.0]), (steps, 1))
    return strain_path(law, params, state, increments, jnp.zeros(steps), dt)


def simple_shear(law, params, state, shear_strain, steps: int, dt=1.0) -> History:
    """Simple shear ``v_x = gamma_dot y`` to engineering ``shear_strain``; the stress
    rotates with the spin ``gamma_dot / 2``."""
    gradient = jnp.array([[0.0, shear_strain / (steps * dt)], [0.0, 0.0]])
    increment, rotation = strain_increment_and_rotation(gradient, dt)
    return strain_path(
        law, params, state, jnp.tile(increment, (steps, 1)), jnp.full(steps, rotation), dt
    )


def drained_triaxial(
    law, params, state, axial_strain, steps: int, dt=1.0, newton_iterations: int = 12,
    tolerance=1e-10,
) -> History:
    """Drained triaxial test at constant lateral stress (that of the initial ``state``).

    Mixed control: each step imposes the axial increment and finds the lateral strain
    increments ``(xx, zz)`` that keep the lateral stresses by ``newton_iterations`` Newton
    steps (Jacobian by ``jax.jacfwd`` through the law); a lateral residual above
    ``tolerance`` relative to the stress norm marks the step not converged.
    """
    lateral_stress = state.stress[LATERAL]
    d = axial_strain / steps
    scale = stress_norm(state.stress) + 1.0

    def step(carry, _):
        state, strain = carry

        def lateral_residual(lateral):
            increment = jnp.array([lateral[0], d, lateral[1], 0.0])
            new_state, info = law(params, state, increment, dt, 0.0)
            res = new_state.stress[LATERAL] - lateral_stress
            return res, (res, new_state, info)

        def newton(_, lateral):
            jac, (res, _, _) = jax.jacfwd(lateral_residual, has_aux=True)(lateral)
            return lateral - jnp.linalg.solve(jac, res)

        lateral = jax.lax.fori_loop(0, newton_iterations, newton, jnp.zeros(2))
        res, (_, state, info) = lateral_residual(lateral)
        converged = info.converged & (jnp.max(jnp.abs(res)) <= tolerance * scale)
        strain = strain + jnp.array([lateral[0], d, lateral[1], 0.0])
        return (state, strain), _record(state, strain, converged)

    _, history = jax.lax.scan(step, (state, jnp.zeros(4)), None, length=steps)
    return history
