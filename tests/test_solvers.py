"""Krylov building blocks (``jaxlip.stokes.krylov``): restarted GMRES and its lineax wrapper."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from jaxlip.stokes.krylov import RelativeGMRES, gmres


def _nonsymmetric(n, seed=0):
    rng = np.random.default_rng(seed)
    return 3.0 * np.eye(n) + rng.normal(size=(n, n)) / np.sqrt(n)


def _relative_residual(matrix, x, b):
    return np.linalg.norm(matrix @ np.asarray(x) - b) / np.linalg.norm(b)


def test_gmres_meets_its_relative_tolerance_with_and_without_restarts():
    matrix = _nonsymmetric(60)
    b = np.random.default_rng(1).normal(size=60)
    b[:10] = 0.0  # exact zeros: the test is on the 2-norm, not per entry
    for restart in (4, 60):
        x, products, converged = jax.jit(
            lambda b: gmres(lambda v: jnp.asarray(matrix) @ v, b, 1e-10, 500, restart)
        )(jnp.asarray(b))
        assert bool(converged), restart
        assert _relative_residual(matrix, x, b) <= 1e-10, restart
        assert int(products) < 60, restart  # far fewer than the size: the spectrum is clustered


def test_gmres_stops_inside_a_cycle_when_the_residual_is_met():
    # I + rank 2: the Krylov space holds the solution after 3 products, so a cycle of 50
    # ends there (plus one product for the true residual), not after 50.
    rng = np.random.default_rng(2)
    u, v = rng.normal(size=(2, 40)), rng.normal(size=(2, 40))
    matrix = np.eye(40) + u.T @ v / 40
    b = rng.normal(size=40)
    x, products, converged = gmres(lambda w: jnp.asarray(matrix) @ w, jnp.asarray(b), 1e-12, 400, 50)
    assert bool(converged)
    assert int(products) <= 4
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(matrix, b), rtol=1e-10)


def test_gmres_reports_failure_within_its_step_limit():
    matrix = _nonsymmetric(60)
    x, products, converged = gmres(lambda v: jnp.asarray(matrix) @ v, jnp.ones(60), 1e-14, 5, 3)
    assert not bool(converged)
    assert int(products) <= 5 + 2  # one true residual per cycle on top of the limit


def test_gmres_of_a_zero_right_hand_side_is_zero_without_products():
    x, products, converged = gmres(lambda v: 2.0 * v, jnp.zeros(5), 1e-8, 10, 5)
    assert bool(converged) and int(products) == 0
    np.testing.assert_array_equal(np.asarray(x), 0.0)


def test_relative_gmres_solves_a_pytree_system_and_its_transpose_and_differentiates():
    n = 30
    base = _nonsymmetric(n, seed=3)
    direction = np.random.default_rng(4).normal(size=(n, n)) / n
    b = {"a": jnp.asarray(np.arange(n // 2, dtype=float)), "b": jnp.ones(n - n // 2)}
    flat_b = np.concatenate([np.asarray(b["a"]), np.asarray(b["b"])])
    solver = RelativeGMRES(rtol=1e-12)

    def matrix(theta):
        return jnp.asarray(base) + theta * jnp.asarray(direction)

    def operator(theta):
        def mv(x):
            y = matrix(theta) @ jnp.concatenate([x["a"], x["b"]])
            return {"a": y[: n // 2], "b": y[n // 2 :]}

        return lx.FunctionLinearOperator(mv, jax.eval_shape(lambda: b))

    def solve(theta, transposed=False):
        op = operator(theta).transpose() if transposed else operator(theta)
        x = lx.linear_solve(op, b, solver).value
        return jnp.concatenate([x["a"], x["b"]])

    for transposed in (False, True):
        m = base.T if transposed else base
        np.testing.assert_allclose(np.asarray(solve(0.0, transposed)), np.linalg.solve(m, flat_b), rtol=1e-10)

    # Reverse mode goes through lineax's implicit rule, i.e. the transposed solve.
    weights = np.linspace(-1.0, 1.0, n)

    def output(theta):
        return jnp.dot(jnp.asarray(weights), solve(theta))

    gradient = float(jax.grad(output)(0.0))
    h = 1e-5
    exact = (
        weights @ np.linalg.solve(base + h * direction, flat_b) - weights @ np.linalg.solve(base - h * direction, flat_b)
    ) / (2 * h)
    assert abs(gradient - exact) <= 1e-7 * abs(exact)
