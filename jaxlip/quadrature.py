"""Particle integration weights per element (the "LIP" in FEMLIP).

Each element's particles get weights that sum to the element's area and reproduce as
many exact moments of the element as the particles allow, chosen as the smallest change
(least squares) from equal weights:

* ``QUADRATIC`` (at least 6 well-spread particles): the moments of ``1, xi, eta, xi^2,
  xi eta, eta^2``. Q1 element matrices on rectangles are quadratic in the local
  coordinates, so with element-constant coefficients these weights give the exact (Gauss)
  element matrix.
* ``LINEAR`` (at least 3 non-collinear particles): ``1, xi, eta``: linear functions are
  integrated exactly.
* ``CONSTANT`` (1 or 2 particles, collinear ones, or when a higher order would make a
  weight smaller than ``min_weight_fraction`` times the equal weight): equal weights.
* ``EMPTY``: no particle. Such elements get no weight at all; they are counted in the
  report and the caller decides (the Stokes assembly refuses them).

Everything is vectorised over particles with segment sums; one small batched solve per
element and order.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .fem import GAUSS_2X2_POINTS, GAUSS_2X2_WEIGHTS
from .mesh import Mesh

EMPTY, CONSTANT, LINEAR, QUADRATIC = 0, 1, 2, 3

# Exact moments of the reference square divided by its area 4: mean of
# 1, xi, eta, xi^2, xi*eta, eta^2 over [-1, 1]^2.
_REFERENCE_MOMENTS = jnp.array([1.0, 0.0, 0.0, 1.0 / 3.0, 0.0, 1.0 / 3.0])


def monomials(local: Float[Array, "n 2"]) -> Float[Array, "n 6"]:
    """``[1, xi, eta, xi^2, xi eta, eta^2]`` at local coordinates."""
    xi, eta = local[:, 0], local[:, 1]
    return jnp.stack([jnp.ones_like(xi), xi, eta, xi * xi, xi * eta, eta * eta], axis=-1)


class QuadratureReport(eqx.Module):
    """Counts of elements by the order their particle weights achieve."""

    n_empty: Int[Array, ""]
    n_constant: Int[Array, ""]
    n_linear: Int[Array, ""]
    n_quadratic: Int[Array, ""]
    order: Int[Array, " n_elements"]  # EMPTY, CONSTANT, LINEAR or QUADRATIC per element


def _cholesky_solve(a: Float[Array, "m k k"], b: Float[Array, "m k"]):
    """Batched solve of small symmetric positive definite systems, unrolled in ``jnp``.

    Returns the solutions and each system's smallest pivot (``L_jj^2``). Batched LAPACK
    calls (SVD, LU) are avoided on purpose: with XLA's CPU thread pool they deadlocked in
    long scanned runs (two pool threads waiting on each other in ParallelBatchMap).
    """
    k = a.shape[-1]
    lower = [[None] * k for _ in range(k)]
    pivots = []
    for j in range(k):
        pivot = a[:, j, j] - sum(lower[j][m] ** 2 for m in range(j))
        pivots.append(pivot)
        root = jnp.sqrt(jnp.where(pivot > 0, pivot, 1.0))
        lower[j][j] = root
        for i in range(j + 1, k):
            lower[i][j] = (a[:, i, j] - sum(lower[i][m] * lower[j][m] for m in range(j))) / root
    y = []
    for i in range(k):  # forward substitution L y = b
        y.append((b[:, i] - sum(lower[i][m] * y[m] for m in range(i))) / lower[i][i])
    x = [None] * k
    for i in reversed(range(k)):  # back substitution L^T x = y
        x[i] = (y[i] - sum(lower[m][i] * x[m] for m in range(i + 1, k))) / lower[i][i]
    return jnp.stack(x, axis=-1), jnp.min(jnp.stack(pivots, axis=-1), axis=-1)


def _moment_fit(phi, base_weight, element, n_elements, area, active, n_moments, min_fraction):
    """Weights ``w = w0 + phi^T lam`` with ``sum_p w phi = area * reference moments``.

    Returns the weights and a per-element flag: True where the fit exists (Gram matrix
    well conditioned) and keeps every weight above ``min_fraction * w0``.
    """
    phi = phi[:, :n_moments]
    masked = jnp.where(active[:, None], phi, 0.0)
    gram = jax.ops.segment_sum(
        masked[:, :, None] * masked[:, None, :], element, num_segments=n_elements
    )
    have = jax.ops.segment_sum(masked * base_weight[:, None], element, num_segments=n_elements)
    want = area * _REFERENCE_MOMENTS[:n_moments]
    # Scale-free test: the Gram matrix of monomials normalised by its diagonal, whose
    # smallest Cholesky pivot bounds how close to singular (collinear particles) it is.
    diag = jnp.sqrt(jnp.clip(jnp.diagonal(gram, axis1=1, axis2=2), 1e-300))
    normalised = gram / (diag[:, :, None] * diag[:, None, :])
    scaled, smallest_pivot = _cholesky_solve(normalised, (want - have) / diag)
    well_posed = smallest_pivot > 1e-8
    lam = jnp.where(well_posed[:, None], scaled / diag, 0.0)
    weights = base_weight + jnp.sum(phi * lam[element], axis=-1)
    smallest = jax.ops.segment_min(
        jnp.where(active, weights / base_weight, jnp.inf), element, num_segments=n_elements
    )
    return weights, well_posed & (smallest >= min_fraction)


def _fit_with_refit(phi, base_weight, element, n_elements, area, active, n_moments, min_fraction, passes=3):
    """``_moment_fit``, then refits without the particles a fit gave negative weights.

    Random particle clouds often make the least-change fit push one or two crowded
    particles negative; dropping them (weight 0) and refitting recovers the order in
    most such elements while keeping every weight non-negative.
    """
    weights, ok = _moment_fit(phi, base_weight, element, n_elements, area, active, n_moments, min_fraction)
    trial, keep = weights, active
    for _ in range(passes - 1):
        keep = keep & (trial > 0)
        count = jax.ops.segment_sum(keep.astype(jnp.int32), element, num_segments=n_elements)
        base = jnp.where(keep, area / jnp.maximum(count[element], 1), 1.0)
        trial, ok_trial = _moment_fit(phi, base, element, n_elements, area, keep, n_moments, min_fraction)
        trial = jnp.where(keep, trial, 0.0)
        use_trial = ~ok & ok_trial & (count >= n_moments)
        weights = jnp.where(use_trial[element], trial, weights)
        ok = ok | use_trial
    return weights, ok


def particle_weights(
    mesh: Mesh,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    active: Bool[Array, " n"] | None = None,
    min_weight_fraction: float = 0.0,
) -> tuple[Float[Array, " n"], QuadratureReport]:
    """Integration weights [m^2] of particles given their element and local coordinates.

    Inactive particles get weight 0. The local coordinates carry gradients (the weights
    depend smoothly on particle positions within the order an element achieves).
    """
    n_elements = mesh.n_elements
    area = mesh.element_area
    if active is None:
        active = jnp.ones(element.shape, dtype=bool)
    count = jax.ops.segment_sum(active.astype(jnp.int32), element, num_segments=n_elements)
    equal = jnp.where(active, area / jnp.maximum(count[element], 1), 0.0)
    phi = monomials(local)
    w_linear, ok_linear = _fit_with_refit(
        phi, equal, element, n_elements, area, active, 3, min_weight_fraction
    )
    w_quadratic, ok_quadratic = _fit_with_refit(
        phi, equal, element, n_elements, area, active, 6, min_weight_fraction
    )
    ok_linear = ok_linear & (count >= 3)
    ok_quadratic = ok_quadratic & (count >= 6)
    order = jnp.where(
        count == 0,
        EMPTY,
        jnp.where(ok_quadratic, QUADRATIC, jnp.where(ok_linear, LINEAR, CONSTANT)),
    )
    order_p = order[element]
    weights = jnp.where(
        order_p == QUADRATIC, w_quadratic, jnp.where(order_p == LINEAR, w_linear, equal)
    )
    weights = jnp.where(active, weights, 0.0)
    report = QuadratureReport(
        n_empty=jnp.sum(order == EMPTY),
        n_constant=jnp.sum(order == CONSTANT),
        n_linear=jnp.sum(order == LINEAR),
        n_quadratic=jnp.sum(order == QUADRATIC),
        order=order,
    )
    return weights, report


def gauss_points(mesh: Mesh) -> tuple[Int[Array, " n"], Float[Array, "n 2"], Float[Array, " n"]]:
    """The 2 x 2 Gauss points of every element as a "swarm": element, local, weights [m^2].

    Feeding these to the particle assembly gives the exact Gauss-quadrature operators; it
    is the reference the particle path is tested against.
    """
    element = jnp.repeat(jnp.arange(mesh.n_elements), 4)
    local = jnp.tile(jnp.asarray(GAUSS_2X2_POINTS), (mesh.n_elements, 1))
    weights = jnp.tile(jnp.asarray(GAUSS_2X2_WEIGHTS) * mesh.element_area / 4.0, mesh.n_elements)
    return element, local, weights
