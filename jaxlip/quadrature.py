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

One segment sum over all particles gives every element's moments up to degree 4 (the
Gram matrices of both orders); the small solves are unrolled and vectorised over
elements; the refits and the linear fit run only on the particles of the elements whose
first quadratic fit failed.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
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


# Exponents ``(a, b)`` of the moments ``xi^a eta^b`` the fits need: degree <= 4, the
# entries of the Gram matrix of the quadratic basis. The first 6 are the basis itself.
_EXPONENTS = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)] + [(a, d - a) for d in (3, 4) for a in range(d, -1, -1)]
# Gram matrix entry (i, j) of the basis is the moment of exponent basis_i + basis_j.
_GRAM_INDEX = np.array([[_EXPONENTS.index((ai + aj, bi + bj)) for aj, bj in _EXPONENTS[:6]] for ai, bi in _EXPONENTS[:6]])
_ORDER_MOMENTS = {LINEAR: 3, QUADRATIC: 6}

# Performance notes (XLA CPU; the figures are in docs/performance.md). XLA's CPU code
# for these shapes is easily several times slower than the memory traffic: stacking
# columns into an (n, k) array inside a fusion, reducing over a small last axis, small
# matrix products and gathering one column at a time all are. So the moment rows are
# built by broadcasting (no stack), per-element tables are gathered as whole rows, and
# optimization barriers keep XLA from fusing the per-element solve into the per-particle
# gather (it would recompute the solve for every particle) or the row construction into
# the segment sum. Particles that are not kept go to an extra segment of the segment sums
# instead of being masked. The rows carry a 16th column (a spare ``1``, never read): XLA
# vectorises a 16-wide last axis and not a 15-wide one, so both building the rows and their
# segment sum are faster with 16 columns than with 15.
_ROW_EXPONENTS = _EXPONENTS + [(0, 0)]
_EXPONENT_XI = np.array([a for a, _ in _ROW_EXPONENTS])
_EXPONENT_ETA = np.array([b for _, b in _ROW_EXPONENTS])


def _moment_rows(local: Float[Array, "n 2"]) -> Float[Array, "n 16"]:
    """``xi^a eta^b`` for every exponent in ``_ROW_EXPONENTS`` (the first 6: ``monomials``)."""
    xi, eta = local[:, 0:1], local[:, 1:2]
    rows = jnp.ones((local.shape[0], len(_ROW_EXPONENTS)), local.dtype)
    for k in range(4):
        rows = rows * jnp.where(_EXPONENT_XI > k, xi, 1.0) * jnp.where(_EXPONENT_ETA > k, eta, 1.0)
    return rows


def _materialised(values: Array) -> Array:
    """``values``, written out by a scatter so that XLA cannot fuse the computation that
    produced them into a consumer (``lax.optimization_barrier`` is removed on CPU)."""
    index = jnp.arange(values.shape[0])
    return jnp.zeros_like(values).at[index].set(values, indices_are_sorted=True, unique_indices=True)


def _gather(values: Array, element: Int[Array, " n"]) -> Array:
    """``values[element]`` of per-element ``values`` computed once, not once per particle
    (XLA would otherwise fuse their computation into the gather: see the notes above)."""
    return _materialised(values)[element]


class _Particles(eqx.Module):
    """What every fit pass reads per particle."""

    element: Int[Array, " n"]
    rows: Float[Array, "n 16"]  # _moment_rows
    n_elements: int = eqx.field(static=True)
    area: float = eqx.field(static=True)


def _element_fit(moments: Float[Array, "m 16"], area: float, n_moments: int):
    """Per element, from the sums ``sum_p xi^a eta^b`` over its kept particles (in
    ``_EXPONENTS`` order): the equal weight ``w0 = area / count``, the coefficients ``c``
    of the weights ``w = w0 (phi^T c)``, the least change from ``w0`` that reproduces
    ``area * reference moments`` (``c = (1, 0, ...)`` when the fit is ill posed), and
    whether the fit is well posed.

    Scale-free test: the Gram matrix of monomials normalised by its diagonal, whose
    smallest Cholesky pivot bounds how close to singular (collinear particles) it is.
    """
    count = moments[:, 0]
    w0 = area / jnp.maximum(count, 1.0)
    index = _GRAM_INDEX[:n_moments, :n_moments]
    gram = moments[:, index]
    have = w0[:, None] * moments[:, :n_moments]
    want = area * _REFERENCE_MOMENTS[:n_moments]
    diag = jnp.sqrt(jnp.clip(moments[:, np.diagonal(index)], 1e-300))
    normalised = gram / (diag[:, :, None] * diag[:, None, :])
    scaled, smallest_pivot = _cholesky_solve(normalised, (want - have) / diag)
    well_posed = smallest_pivot > 1e-8
    lam = jnp.where(well_posed[:, None], scaled / diag, 0.0)
    coefficients = lam / w0[:, None] + jnp.eye(1, n_moments)
    return w0, coefficients, well_posed, count


def _element_sums(particles: _Particles, keep: Bool[Array, " n"]) -> Float[Array, "n_elements 16"]:
    """Per element, the sums of the moment columns over its kept particles."""
    segment = jnp.where(keep, particles.element, particles.n_elements)
    return jax.ops.segment_sum(particles.rows, segment, num_segments=particles.n_elements + 1)[:-1]


def _fit(particles: _Particles, keep, order, min_fraction, sums=None):
    """The moment fit of ``order`` over the kept particles of every element.

    Returns the particle weights (0 where not kept), a per-element flag (fit well posed
    and every kept weight at least ``min_fraction * w0``) and the kept count per element.
    """
    n_moments = _ORDER_MOMENTS[order]
    if sums is None:
        sums = _element_sums(particles, keep)
    w0, coefficients, well_posed, count = _element_fit(sums, particles.area, n_moments)
    element, rows = particles.element, particles.rows
    gathered = jax.lax.optimization_barrier(_gather(jnp.concatenate([coefficients, w0[:, None]], axis=-1), element))
    ratio = sum(gathered[:, k] * rows[:, k] for k in range(n_moments))  # w / w0
    smallest = jax.ops.segment_min(jnp.where(keep, ratio, jnp.inf), element, num_segments=particles.n_elements)
    weights = jnp.where(keep, gathered[:, n_moments] * ratio, 0.0)
    return weights, well_posed & (smallest >= min_fraction), count


def _refits(particles, first, active, order, min_fraction, relevant, passes=3):
    """Refits of ``order`` without the particles a fit gave negative weights.

    Random particle clouds often make the least-change fit push one or two crowded
    particles negative; dropping them (weight 0) and refitting recovers the order in
    most such elements while keeping every weight non-negative. A refit replaces an
    element's weights only where the element had failed and the refit succeeds with at
    least as many kept particles as moments. ``first`` is the first fit's weights and
    flags. A pass runs only when some failed element that is ``relevant`` has a particle
    to drop (``lax.cond``); otherwise it would change no weight that is used.
    """
    element = particles.element

    def refit(state):
        weights, ok, trial, keep = state
        keep = keep & (trial > 0)
        trial, ok_trial, count = _fit(particles, keep, order, min_fraction)
        use = ~ok & ok_trial & (count >= _ORDER_MOMENTS[order])
        return jnp.where(_gather(use, element), trial, weights), ok | use, trial, keep

    def needs_refit(state):
        _, ok, trial, keep = state
        return jnp.any(keep & (trial <= 0) & _gather(relevant & ~ok, element))

    weights, ok = first
    state = (weights, ok, weights, active)
    for _ in range(passes - 1):
        state = jax.lax.cond(needs_refit(state), refit, lambda state: state, state)
    return state[0], state[1]


def _repair(particles, w_quadratic, ok_quadratic, active, count, min_fraction):
    """Quadratic refits, then the linear fit (with its refits) where the quadratic one
    still fails, for the elements of ``particles`` (all their particles included).

    Returns the quadratic weights and flags (``count >= 6`` still to be applied) and the
    linear weights and flags (already restricted to the elements that want them).
    """
    n_elements = particles.n_elements
    w_quadratic, ok_quadratic = _refits(
        particles, (w_quadratic, ok_quadratic), active, QUADRATIC, min_fraction, jnp.ones(n_elements, dtype=bool)
    )
    # The linear fit matters only where the quadratic one failed.
    wants_linear = ~(ok_quadratic & (count >= 6)) & (count >= 3)

    def linear(_):
        first = _fit(particles, active, LINEAR, min_fraction)[:2]
        return _refits(particles, first, active, LINEAR, min_fraction, wants_linear)

    def no_linear(_):
        return jnp.zeros_like(w_quadratic), jnp.zeros(n_elements, dtype=bool)

    w_linear, ok_linear = jax.lax.cond(jnp.any(wants_linear), linear, no_linear, None)
    return w_quadratic, ok_quadratic, w_linear, ok_linear & wants_linear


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

    Each element takes the quadratic fit where it succeeds (possibly after refits),
    otherwise the linear one, otherwise equal weights. One segment sum of the moments
    over all particles and one quadratic evaluation serve every element; the refits and
    the linear fit run only on the particles of the elements that failed (``_repair``),
    and each of their passes only when some element needs it (``lax.cond``).
    """
    n_elements = mesh.n_elements
    area = mesh.element_area
    if active is None:
        active = jnp.ones(element.shape, dtype=bool)
    rows = jax.lax.optimization_barrier(_moment_rows(local))
    particles = _Particles(element, rows, n_elements, area)
    sums = _element_sums(particles, active)
    count = sums[:, 0]
    equal = jnp.where(active, _gather(area / jnp.maximum(count, 1.0), element), 0.0)

    w_quadratic, ok_first = _fit(particles, active, QUADRATIC, min_weight_fraction, sums)[:2]
    # Refits and the linear fit concern only the elements whose first quadratic fit
    # failed (none in a regular swarm, a few to a quarter of them in a developed flow):
    # they run on those elements' particles alone, gathered into the smallest of the
    # static-size rooms that holds them, or on all particles where none does.
    failing = ~(ok_first & (count >= 6)) & (count > 0)
    in_failed = active & _gather(failing, element)
    n_failing, n_in_failed = jnp.sum(failing), jnp.sum(in_failed)
    n = element.shape[0]

    def on_subset(n_room, p_room):
        def repaired(_):
            failed = jnp.nonzero(failing, size=n_room, fill_value=n_elements)[0]
            slot = jnp.full(n_elements, n_room, jnp.int32).at[failed].set(jnp.arange(n_room, dtype=jnp.int32), mode="drop")
            members = jnp.nonzero(in_failed, size=p_room, fill_value=n)[0]
            index = jnp.minimum(members, n - 1)
            valid = members < n
            subset = _Particles(jnp.where(valid, slot[element[index]], 0), rows[index], n_room, area)
            w_q, ok_q, w_l, ok_l = _repair(
                subset, w_quadratic[index], ok_first[jnp.minimum(failed, n_elements - 1)], valid & active[index],
                count[jnp.minimum(failed, n_elements - 1)] * (failed < n_elements), min_weight_fraction,
            )
            scatter = lambda full, part, where: full.at[where].set(part, mode="drop")  # noqa: E731
            return (
                scatter(w_quadratic, w_q, members),
                scatter(ok_first, ok_q, failed),
                scatter(jnp.zeros_like(w_quadratic), w_l, members),
                scatter(jnp.zeros_like(ok_first), ok_l, failed),
            )

        return repaired

    def everywhere(_):
        return _repair(particles, w_quadratic, ok_first, active, count, min_weight_fraction)

    def first_fit_holds(_):
        return w_quadratic, ok_first, jnp.zeros_like(w_quadratic), jnp.zeros_like(ok_first)

    # Rooms of 1/4 and, on meshes of at least 1024 elements, 1/64 of the elements and
    # particle slots. With a few failed elements the small room makes the repair cheaper
    # (docs/performance.md); a strongly sheared swarm needs the large one. On smaller meshes
    # the small room would save little and cost one more branch to compile.
    rooms = [(max(16, n_elements // 4), max(64, n // 4))]
    if n_elements >= 1024:
        rooms.insert(0, (n_elements // 64, max(64, n // 64)))
    branches = [first_fit_holds] + [on_subset(*room) for room in rooms] + [everywhere]
    # Branch 1 + the first room that holds the failed elements, else the last (everywhere).
    holds = jnp.array([(n_failing <= n_room) & (n_in_failed <= p_room) for n_room, p_room in rooms] + [True])
    choice = jnp.where(n_failing == 0, 0, 1 + jnp.argmax(holds))
    w_quadratic, ok_quadratic, w_linear, ok_linear = jax.lax.switch(choice, branches, None)
    ok_quadratic = ok_quadratic & (count >= 6)
    order = jnp.where(
        count == 0,
        EMPTY,
        jnp.where(ok_quadratic, QUADRATIC, jnp.where(ok_linear, LINEAR, CONSTANT)),
    )
    order_p = _gather(order, element)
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
