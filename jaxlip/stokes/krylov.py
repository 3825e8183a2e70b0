"""Krylov building blocks with a relative 2-norm stopping test: preconditioned CG, and
restarted GMRES with its lineax wrapper ``RelativeGMRES``.

Why not ``lineax.CG`` / ``lineax.GMRES`` inside: their stopping test is element-wise
(``|r_i| <= atol + rtol |b_i|`` for every entry), which never passes where the right-hand
side has exact zeros (fixed dofs, quiet regions) unless ``atol`` is tuned to the units of
each problem; and ``lineax.GMRES`` tests only between restarts, so every cycle costs its
full ``restart`` products even when the residual fell below the tolerance after a few.
Differentiation never goes through these loops: the solvers that use them are ``lineax``
solvers, and lineax differentiates a solve implicitly (``stokes``, ``femlip``).
"""

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int


def dot(a, b):
    return jnp.sum(a * b)


def norm(x):
    """The 2-norm of all entries of ``x``."""
    return jnp.sqrt(dot(x, x))


def pcg(
    apply: Callable, precondition: Callable, b, rtol: float, max_steps: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Solve ``apply(x) = b`` for a symmetric positive (semi)definite ``apply``.

    Stops when ``|r| <= rtol |b|`` (2-norms) or after ``max_steps``. Returns the solution,
    the number of steps and whether the tolerance was met.
    """
    target = rtol * norm(b)
    x0 = jnp.zeros_like(b)
    z0 = precondition(b)

    def cond(carry):
        _, r, _, _, step = carry
        return (norm(r) > target) & (step < max_steps)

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
    return x, steps, norm(r) <= target


_BLOCK = 20  # basis vectors per block of Gram-Schmidt's products in ``gmres``


def _block(a, k: Int[Array, ""]):
    """Rows ``k _BLOCK`` to ``(k + 1) _BLOCK`` of ``a``."""
    return jax.lax.dynamic_slice_in_dim(a, k * _BLOCK, _BLOCK)


def gmres(
    apply: Callable, b: Float[Array, " n"], rtol: float, max_steps: int, restart: int
) -> tuple[Float[Array, " n"], Int[Array, ""], Bool[Array, ""]]:
    """Solve ``apply(x) = b`` for a general (nonsingular) linear ``apply``, from ``x = 0``.

    Restarted GMRES (Saad & Schultz 1986): Arnoldi with classical Gram-Schmidt applied
    twice (one product with the basis' blocks in use per pass, orthogonal to round-off), the
    Hessenberg matrix reduced by Givens rotations as it grows, so that the residual norm of
    the current iterate is known after every product and a cycle ends as soon as it is
    below ``rtol |b|`` (2-norms). At the end of a cycle (``restart`` products, or that
    estimate met) the iterate is formed and its true residual recomputed, which decides.

    Returns the solution, the number of products with ``apply`` (at most ``max_steps``,
    plus one per cycle for the true residual) and whether the tolerance was met.
    """
    n, m = b.shape[0], restart
    target = rtol * norm(b)
    tiny = jnp.finfo(b.dtype).tiny
    # The basis in blocks of _BLOCK vectors, so that Gram-Schmidt reads only the blocks in
    # use: with a large restart most of the basis is still empty in a typical solve.
    rows = -(-(m + 1) // _BLOCK) * _BLOCK

    def cycle(x, r, beta, used):
        basis = jnp.zeros((rows, n), b.dtype).at[0].set(r / beta)
        g = jnp.zeros(m + 1, b.dtype).at[0].set(beta)  # rotated right-hand side: |g[j]| = |r_j|
        zeros = jnp.zeros(m, b.dtype)

        def cond(c):
            j, _, _, g, _, _ = c
            return (j < m) & (jnp.abs(g[j]) > target) & (used + j < max_steps)

        def body(c):
            j, basis, hessenberg, g, cos, sin = c
            w = apply(basis[j])
            blocks = j // _BLOCK + 1

            def project(w):  # basis @ w on the blocks in use, 0 beyond column j
                def one(k, h):
                    return jax.lax.dynamic_update_slice_in_dim(h, _block(basis, k) @ w, k * _BLOCK, 0)

                h = jax.lax.fori_loop(0, blocks, one, jnp.zeros(rows, b.dtype))
                return jnp.where(jnp.arange(rows) <= j, h, 0.0)

            def subtract(w, projection):  # w - projection @ basis on the same blocks
                def one(k, w):
                    return w - _block(projection, k) @ _block(basis, k)

                return jax.lax.fori_loop(0, blocks, one, w)

            h = jnp.zeros(rows, b.dtype)
            for _ in range(2):
                projection = project(w)
                w = subtract(w, projection)
                h = h + projection
            h = h[: m + 1]
            size = norm(w)
            basis = basis.at[j + 1].set(w / jnp.where(size > tiny, size, 1.0))
            h = h.at[j + 1].set(size)

            def rotate(i, h):
                return h.at[i].set(cos[i] * h[i] + sin[i] * h[i + 1]).at[i + 1].set(-sin[i] * h[i] + cos[i] * h[i + 1])

            h = jax.lax.fori_loop(0, j, rotate, h)
            radius = jnp.sqrt(h[j] ** 2 + h[j + 1] ** 2)
            safe = jnp.where(radius > tiny, radius, 1.0)
            c_j, s_j = jnp.where(radius > tiny, h[j] / safe, 1.0), h[j + 1] / safe
            h = h.at[j].set(radius).at[j + 1].set(0.0)
            g = g.at[j + 1].set(-s_j * g[j]).at[j].set(c_j * g[j])
            return j + 1, basis, hessenberg.at[:, j].set(h[:m]), g, cos.at[j].set(c_j), sin.at[j].set(s_j)

        start = (jnp.asarray(0), basis, jnp.zeros((m, m), b.dtype), g, zeros, zeros)
        j, basis, hessenberg, g, _, _ = jax.lax.while_loop(cond, body, start)
        used_columns = jnp.arange(m) < j
        square = used_columns[:, None] & used_columns[None, :]
        triangle = jnp.where(square, hessenberg, jnp.eye(m, dtype=b.dtype))
        # A zero pivot (the operator singular on the Krylov space) gives inf / nan: not converged.
        y = jax.scipy.linalg.solve_triangular(triangle, jnp.where(used_columns, g[:m], 0.0), lower=False)
        y = jnp.zeros(rows, b.dtype).at[:m].set(y)

        def add(k, x):  # x + y @ basis on the blocks in use
            return x + _block(y, k) @ _block(basis, k)

        return jax.lax.fori_loop(0, -(-j // _BLOCK), add, x), j

    def outer_cond(c):
        _, _, residual, used = c
        return (residual > target) & (used < max_steps)

    def outer_body(c):
        x, r, residual, used = c
        x, products = cycle(x, r, residual, used)
        r = b - apply(x)
        return x, r, norm(r), used + products + 1

    start = (jnp.zeros_like(b), b, norm(b), jnp.asarray(0))
    x, _, residual, used = jax.lax.while_loop(outer_cond, outer_body, start)
    return x, used, residual <= target


class RelativeGMRES(lx.AbstractLinearSolver):
    """``gmres`` as a lineax solver: stops at ``|b - A x| <= rtol |b|`` (2-norm over the
    whole pytree), for the implicit adjoint of the nonlinear step (``femlip``).

    Attributes:
        rtol: relative residual [-].
        max_steps: products with the operator at most (static).
        restart: Krylov vectors kept per cycle (static); memory ``restart + 1`` (rounded
            up to a multiple of 20) times the vector's size.
    """

    rtol: float
    max_steps: int = eqx.field(static=True, default=400)
    restart: int = eqx.field(static=True, default=100)

    def init(self, operator, options):
        return operator

    def compute(self, state, vector, options):
        flat, unravel = ravel_pytree(vector)

        def apply(x):
            return ravel_pytree(state.mv(unravel(x)))[0]

        solution, products, converged = gmres(apply, flat, self.rtol, self.max_steps, self.restart)
        result = lx.RESULTS.where(converged, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return unravel(solution), result, {"num_steps": products, "max_steps": self.max_steps}

    def transpose(self, state, options):
        return state.transpose(), options

    def conj(self, state, options):
        return state, options  # real operators only

    def assume_full_rank(self):
        return True
