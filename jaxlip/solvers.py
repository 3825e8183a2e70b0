"""A preconditioned conjugate-gradient solver for ``lineax.linear_solve``.

Why not ``lineax.CG``: its stopping test is element-wise (``|r_i| <= atol + rtol |b_i|``
for every entry, and the same on the update), which never passes where the right-hand
side has exact zeros (fixed dofs, quiet regions) unless ``atol`` is tuned to the units of
each problem. Here the test is the usual relative 2-norm ``|r| <= rtol |b|``. Being a
lineax solver, it inherits lineax's implicit differentiation: ``jax.grad``/``jax.jvp``
through ``linear_solve`` solve one transposed (here: the same, symmetric) system and
never differentiate the iterations.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx


def _dot(a, b):
    return jnp.vdot(a, b).real


class PreconditionedCG(lx.AbstractLinearSolver):
    """CG for symmetric positive (semi)definite operators, relative 2-norm stopping test.

    ``options`` may hold ``preconditioner`` (a symmetric positive definite
    ``lineax.AbstractLinearOperator``; wrap its data in ``jax.lax.stop_gradient``) and
    ``y0`` (initial guess). ``stats`` reports ``num_steps`` and ``relative_residual``
    (of the recursively updated residual). The result is ``max_steps_reached`` when the
    tolerance was not met.
    """

    rtol: float
    max_steps: int = eqx.field(static=True, default=500)

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]):
        if operator.in_structure() != operator.out_structure():
            raise ValueError("PreconditionedCG needs a square operator")
        return operator

    def compute(self, state, vector, options):
        operator = state
        preconditioner = options.get("preconditioner", None)
        apply_m = (lambda r: r) if preconditioner is None else preconditioner.mv
        y0 = options.get("y0", jnp.zeros_like(vector))
        b_norm = jnp.sqrt(_dot(vector, vector))
        target = self.rtol * b_norm
        r0 = vector - operator.mv(y0)
        z0 = apply_m(r0)
        gamma0 = _dot(r0, z0)

        def cond(carry):
            _, r, _, _, step = carry
            return (jnp.sqrt(_dot(r, r)) > target) & (step < self.max_steps)

        def body(carry):
            y, r, p, gamma, step = carry
            ap = operator.mv(p)
            alpha = gamma / _dot(p, ap)
            y = y + alpha * p
            r = r - alpha * ap
            z = apply_m(r)
            gamma_new = _dot(r, z)
            p = z + (gamma_new / gamma) * p
            return y, r, p, gamma_new, step + 1

        y, r, _, _, steps = jax.lax.while_loop(cond, body, (y0, r0, z0, gamma0, jnp.array(0)))
        r_norm = jnp.sqrt(_dot(r, r))
        converged = r_norm <= target
        result = lx.RESULTS.where(converged, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        relative = r_norm / jnp.where(b_norm > 0, b_norm, 1.0)
        return y, result, {"num_steps": steps, "relative_residual": relative}

    def transpose(self, state, options):
        transposed = dict(options)
        if "preconditioner" in options:
            transposed["preconditioner"] = options["preconditioner"].transpose()
        transposed.pop("y0", None)
        return state.transpose(), transposed

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True
