"""Krylov building blocks: a preconditioned CG loop with a relative 2-norm stopping test.

Why not ``lineax.CG`` inside: its stopping test is element-wise (``|r_i| <= atol + rtol
|b_i|`` for every entry), which never passes where the right-hand side has exact zeros
(fixed dofs, quiet regions) unless ``atol`` is tuned to the units of each problem.
Differentiation never goes through these loops: the saddle-point solver that uses them is
a ``lineax`` solver, and lineax differentiates the solve implicitly (``stokes``).
"""

from typing import Callable

import jax
import jax.numpy as jnp


def dot(a, b):
    return jnp.sum(a * b)


def pcg(
    apply: Callable, precondition: Callable, b, rtol: float, max_steps: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Solve ``apply(x) = b`` for a symmetric positive (semi)definite ``apply``.

    Stops when ``|r| <= rtol |b|`` (2-norms) or after ``max_steps``. Returns the solution,
    the number of steps and whether the tolerance was met.
    """
    target = rtol * jnp.sqrt(dot(b, b))
    x0 = jnp.zeros_like(b)
    z0 = precondition(b)

    def cond(carry):
        _, r, _, _, step = carry
        return (jnp.sqrt(dot(r, r)) > target) & (step < max_steps)

    def body(carry):
        x, r, p, gamma, step = carry
        ap = apply(p)
        alpha = gamma / dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        z = precondition(r)
        gamma_new = dot(r, z)
        return x, r, z + (gamma_new / gamma) * p, gamma_new, step + 1

    x, r, _, _, steps = jax.lax.while_loop(cond, body, (x0, b, z0, dot(b, z0), jnp.array(0)))
    return x, steps, jnp.sqrt(dot(r, r)) <= target
