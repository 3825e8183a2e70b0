"""The local Newton solver of Plasol's return map (:func:`.plasol.return_map`).

Backward Euler on ``x = (sigma, dlambda, eps_eq)``: the scaled residual (:func:`_residual`),
its Jacobian built block by block in closed form (:func:`_jacobian`), solved by unrolled
pivoted elimination (:func:`_solve`).

Differentiation: by the implicit-function theorem at the converged point
(:func:`_converged_return`'s ``custom_jvp``); the Newton iterations carry no derivatives.

Batching: under ``vmap`` the Newton iterations step only the points still iterating
(:func:`_newton_compacted`), not every lane until the slowest has converged.

Continuation: where Newton from the start fails (next to the apex, where the returned
deviator nearly vanishes and its Lode angle is ill-conditioned), :func:`_solved_return`
follows the returns along the ray of trials from the yield surface to the trial, each
Newton solve starting from the last converged one (:func:`_continued_return`).
"""

import jax
import jax.numpy as jnp

from jaxlip.materials import vaneekelen
from jaxlip.materials._plasol_surface import (
    PlasolParams,
    _coefficients,
    _materialise,
    _surface_and_flow,
    _yield_and_flow,
    equivalent_strain_rate,
    yield_function,
)
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    StressVector,
    deviator,
    second_invariant,
    strain_norm,
    stress_norm,
    trace,
)

RETURN_TOLERANCE = 1e-12  # Newton's target on the scaled residual
# Accepted as converged: |f| / stress scale <= 1e-10 (model.md section 4). Newton can stall
# a little above its 1e-12 target in round-off (ill-conditioned Jacobians near the apex);
# flagging those points failed whole mudflow steps whose every point met model.md's 1e-10.
RETURN_ACCEPTED = 1e-10
RETURN_MAX_ITERATIONS = 30
# Points stepped together by the batched Newton iteration, at least (_newton_compacted),
# and the most blocks of them per sweep over a batch.
NEWTON_BLOCK = 64
NEWTON_MAX_BLOCKS = 16
# Continuation along the ray of trials (_continued_return): the most Newton solves, and the
# shortest step along the ray (as a fraction of the ray from the surface to the trial).
CONTINUATION_MAX_SOLVES = 60
CONTINUATION_MIN_STEP = 1e-9
# Newton iterations of one continuation solve, at most: it starts next to its solution,
# and a solve that has not converged by then is cheaper to repeat from a shorter step (in
# a batch every solve waits for the slowest).
CONTINUATION_MAX_ITERATIONS = 12


def _strain_rate_gradient(direction: StrainVector) -> StrainVector:
    """Gradient of :func:`equivalent_strain_rate` (0 at a zero deviator, like ``safe_sqrt``)."""
    d = deviator(direction)
    size = strain_norm(d)
    inverse = jnp.where(size > 0.0, 1.0 / jnp.where(size > 0.0, size, 1.0), 0.0)
    return jnp.sqrt(2.0 / 3.0) * inverse * jnp.stack([d[0], d[1], d[2], 0.5 * d[3]])


def _stiffness_times(elastic: ElasticParams, strain: StrainVector) -> StressVector:
    """``D @ strain`` without forming ``D`` (isotropic: ``lambda tr 1 + 2 G e``, shear ``G``)."""
    g = elastic.shear_modulus
    lame = elastic.bulk_modulus - 2.0 * g / 3.0
    return lame * trace(strain) * VOIGT_IDENTITY + jnp.stack(
        [2.0 * g * strain[0], 2.0 * g * strain[1], 2.0 * g * strain[2], g * strain[3]]
    )


def _scale_and_one(params: PlasolParams, trial: StressVector):
    """The stress scale of the residuals [Pa] and a 1.0 known only at run time (see
    :func:`._plasol_surface._materialise`)."""
    scale = stress_norm(trial) + params.cohesion_f
    scale = jnp.where(scale > 0.0, scale, 1.0)
    one = jax.lax.stop_gradient(scale)
    return scale, one / one


def _residual(x, inputs):
    """Scaled backward-Euler residual of :func:`.plasol.return_map` (6,) at
    ``x = (sigma, dlambda, eps_eq)``."""
    params, trial, eps_eq_old = inputs
    scale, one = _scale_and_one(params, trial)
    stress, dlambda, eps_eq = x[:4], x[4], x[5]
    f, direction = _materialise(_yield_and_flow(params, stress, eps_eq, one), one)
    residual = jnp.concatenate(
        [
            (stress - trial + dlambda * _stiffness_times(params.elastic, direction)) / scale,
            jnp.stack([f / scale, eps_eq - eps_eq_old - dlambda * equivalent_strain_rate(direction)]),
        ]
    )
    return _materialise(residual, one)


def _solve(matrix, rhs):
    """``matrix^-1 rhs`` for one small system: Gaussian elimination with partial pivoting,
    unrolled into elementwise operations (vectorises under ``vmap``; no batched LAPACK)."""
    n = rhs.shape[0]
    rows = [[matrix[i, j] for j in range(n)] + [rhs[i]] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):  # bring the largest |pivot| of column k to row k
            swap = jnp.abs(rows[i][k]) > jnp.abs(rows[k][k])
            top = [jnp.where(swap, b, a) for a, b in zip(rows[k][k:], rows[i][k:])]
            bottom = [jnp.where(swap, a, b) for a, b in zip(rows[k][k:], rows[i][k:])]
            rows[k] = rows[k][:k] + top
            rows[i] = rows[i][:k] + bottom
        inverse_pivot = 1.0 / rows[k][k]
        for i in range(k + 1, n):
            factor = rows[i][k] * inverse_pivot
            rows[i] = rows[i][: k + 1] + [
                rows[i][j] - factor * rows[k][j] for j in range(k + 1, n + 1)
            ]
    solution = [None] * n
    for k in reversed(range(n)):
        acc = rows[k][n]
        for j in range(k + 1, n):
            acc = acc - rows[k][j] * solution[j]
        solution[k] = acc / rows[k][k]
    return jnp.stack(solution)


def _jacobian(x, inputs, plastic):
    """``d residual / dx`` (6, 6) of :func:`_residual`; identity where elastic.

    Block by block: the stress Hessian of ``g`` and the gradient of ``f`` by forward mode
    over the closed-form surface with the hardened coefficients held fixed (4 tangents),
    their ``eps_eq`` derivatives by one tangent through the coefficients.
    """
    params, trial, eps_eq_old = inputs
    scale, one = _scale_and_one(params, trial)
    stress, dlambda, eps_eq = x[:4], x[4], x[5]
    n = params.lode_exponent
    coefficients, d_coefficients = _materialise(
        jax.jvp(lambda e: _coefficients(params, e), (eps_eq,), (jnp.ones_like(eps_eq),)), one
    )
    surface = lambda s, c: _surface_and_flow(c, n, s, one)  # noqa: E731
    (f, direction), (df_ds, hessian) = _materialise(
        (surface(stress, coefficients), jax.jacfwd(lambda s: surface(s, coefficients))(stress)),
        one,
    )
    _, (df_de, dg_de) = _materialise(
        jax.jvp(lambda c: surface(stress, c), (coefficients,), (d_coefficients,)), one
    )
    dh_dg = _strain_rate_gradient(direction)
    stiffness = params.elastic.stiffness()
    d_hessian = stiffness @ hessian
    top = jnp.concatenate(
        [
            (jnp.eye(4) + dlambda * d_hessian) / scale,
            (stiffness @ direction / scale)[:, None],
            (dlambda * (stiffness @ dg_de) / scale)[:, None],
        ],
        axis=1,
    )
    yield_row = jnp.concatenate([df_ds / scale, jnp.zeros(1), (df_de / scale)[None]])
    hardening_row = jnp.concatenate(
        [
            -dlambda * (dh_dg @ hessian),
            -equivalent_strain_rate(direction)[None],
            (1.0 - dlambda * (dh_dg @ dg_de))[None],
        ]
    )
    jac = jnp.concatenate([top, yield_row[None], hardening_row[None]], axis=0)
    return jnp.where(plastic, _materialise(jac, one), jnp.eye(6))


def _is_plastic(inputs):
    params, trial, eps_eq_old = inputs
    return yield_function(params, trial, eps_eq_old) > 0.0


def _newton_update(x, inputs, plastic):
    """One Newton step from ``x``: the new iterate and the residual at ``x`` (its max norm)."""
    res = jnp.where(plastic, _residual(x, inputs), 0.0)
    step = _solve(_jacobian(x, inputs, plastic), res)
    return x - step, jnp.max(jnp.abs(res))


def accepted(x, err):
    """A return ``x = (sigma, dlambda, eps_eq)`` with residual ``err`` counts as converged:
    ``err <= RETURN_ACCEPTED`` and ``dlambda >= 0`` up to round-off (points a hair outside
    the surface)."""
    return (err <= RETURN_ACCEPTED) & (x[4] >= -1e-14)


def _needs_step(err, iterations, max_iterations):
    return (err > RETURN_TOLERANCE) & (iterations < max_iterations)


@jax.custom_batching.custom_vmap
def _newton(inputs, start, max_iterations):
    """Newton on :func:`_residual` from ``start`` at one point, at most ``max_iterations``
    steps: ``(x, err, iterations)``, ``err`` being the residual at the iterate of the last
    step (0 where elastic)."""
    plastic = _is_plastic(inputs)

    def newton_step(carry):
        x, err, k = carry
        x, err = _newton_update(x, inputs, plastic)
        return x, err, k + 1

    first = (start, jnp.where(plastic, jnp.inf, 0.0), jnp.asarray(0, dtype=jnp.int32))
    return jax.lax.while_loop(lambda carry: _needs_step(*carry[1:], max_iterations), newton_step, first)


@_newton.def_vmap
def _newton_compacted(axis_size, in_batched, inputs, start, max_iterations):
    """:func:`_newton` on a batch, paying only for the points still iterating.

    A vmapped ``while_loop`` steps every lane until the slowest has converged: on the
    mudflow's soil most points are elastic, most plastic ones converge in 4-6 steps and a
    few take 30, so about five lane-steps in six were wasted. Here each sweep gathers the
    points still iterating into the front (``nonzero``) and steps them a block of lanes at
    a time (:func:`_block_size`); every point takes the same steps as alone.
    """
    inputs_batched, start_batched, limit_batched = in_batched
    if limit_batched:
        raise NotImplementedError("the iteration limit of the return map's Newton is one for a batch")
    axes = jax.tree.map(lambda batched: 0 if batched else None, inputs_batched)
    if not start_batched:
        start = jnp.broadcast_to(start, (axis_size, *start.shape))
    plastic = jax.vmap(_is_plastic, in_axes=(axes,))(inputs)
    block_size = _block_size(axis_size)
    n_blocks = -(-axis_size // block_size)
    step_lanes = jax.vmap(_newton_update, in_axes=(0, axes, 0))

    def sweep(carry):
        x, err, k = carry
        going = _needs_step(err, k, max_iterations)
        (lanes,) = jnp.nonzero(going, size=n_blocks * block_size, fill_value=axis_size)

        def block(b, x_and_err):
            x, err = x_and_err
            these = jax.lax.dynamic_slice(lanes, (b * block_size,), (block_size,))
            take = lambda a: jnp.take(a, these, axis=0, mode="clip")  # noqa: E731
            lane_inputs = jax.tree.map(lambda a, batched: take(a) if batched else a, inputs, inputs_batched)
            new_x, new_err = step_lanes(take(x), lane_inputs, take(plastic))
            # Fill lanes (index axis_size) are dropped.
            return x.at[these].set(new_x, mode="drop"), err.at[these].set(new_err, mode="drop")

        needed = (jnp.sum(going) + block_size - 1) // block_size
        x, err = jax.lax.fori_loop(0, needed, block, (x, err))
        return x, err, k + going.astype(k.dtype)

    first = (start, jnp.where(plastic, jnp.inf, 0.0), jnp.zeros(axis_size, jnp.int32))
    result = jax.lax.while_loop(lambda carry: jnp.any(_needs_step(*carry[1:], max_iterations)), sweep, first)
    return result, (True, True, True)


def _block_size(axis_size: int) -> int:
    """Lanes stepped together: at least ``NEWTON_BLOCK``, and few enough blocks per sweep
    (``NEWTON_MAX_BLOCKS``) that a large batch does not pay a loop trip per 64 points."""
    return min(axis_size, max(NEWTON_BLOCK, -(-axis_size // NEWTON_MAX_BLOCKS)))


def _continued_return(params: PlasolParams, trial: StressVector, eps_eq_old):
    """The return of ``trial`` by continuation along its ray: ``(x, err, reached,
    iterations)``, ``x = (sigma, dlambda, eps_eq)``.

    The trials ``t trial`` share the trial's Lode angle, and along them ``f = t (II + m_f
    I) - m_f apex`` is linear in ``t``: it crosses zero at ``t_0 = m_f apex / (II + m_f I)``
    (inside ``(0, 1)`` for a plastic trial and ``C > 0``), where the return is the trial
    itself. From there each step solves the return at a larger ``t`` by Newton from the
    last converged one (``dlambda >= 0``, at most ``CONTINUATION_MAX_ITERATIONS``),
    doubling the step after a success and halving it after a failure. ``reached``: the
    continuation got to ``t = 1``, ``x`` is then the return and ``err`` its residual; it
    stops short where the cone return ceases to exist (past the apex) or after
    ``CONTINUATION_MAX_SOLVES`` solves. An elastic trial costs no Newton step.
    """
    a_f, b_f, _, _, apex = _coefficients(params, eps_eq_old)
    m_f = vaneekelen.lode_factor(trial, a_f, b_f, params.lode_exponent)
    slope = second_invariant(trial) + m_f * trace(trial)  # df / dt along the ray
    plastic = slope > m_f * apex
    t_0 = jnp.where(plastic, m_f * apex / jnp.where(plastic, slope, 1.0), 1.0)
    length = 1.0 - t_0

    def going(carry):
        t, _, _, step, solves, _ = carry
        return (t < 1.0) & (step >= CONTINUATION_MIN_STEP * length) & (solves < CONTINUATION_MAX_SOLVES)

    def solve(carry):
        t, x, err, step, solves, iterations = carry
        active = going(carry)
        target = jnp.minimum(t + step, 1.0)
        # Finished lanes solve an elastic (zero) trial: no Newton step in a batch.
        inputs = (params, jnp.where(active, target * trial, 0.0), eps_eq_old)
        x_new, err_new, k = _newton(inputs, x, CONTINUATION_MAX_ITERATIONS)
        ok = active & accepted(x_new, err_new)
        return (
            jnp.where(ok, target, t),
            jnp.where(ok, x_new, x),
            jnp.where(ok, err_new, err),
            jnp.where(ok, jnp.minimum(2.0 * step, length), 0.5 * step),
            solves + active,
            iterations + k,
        )

    x_0 = jnp.concatenate([t_0 * trial, jnp.stack([jnp.zeros_like(eps_eq_old), eps_eq_old])])
    zero = jnp.asarray(0, jnp.int32)
    first = (t_0, x_0, jnp.zeros_like(t_0), 0.25 * length, zero, zero)
    t, x, err, _, _, iterations = jax.lax.while_loop(going, solve, first)
    return x, err, t >= 1.0, iterations


def _solved_return(inputs, start):
    """Newton from ``start``, and where it fails, the continuation along the ray
    (:func:`_continued_return`): ``(x, err, iterations)`` of the outcome, the iterations
    of both counted."""
    params, trial, eps_eq_old = inputs
    x, err, iterations = _newton(inputs, start, RETURN_MAX_ITERATIONS)
    failed = ~accepted(x, err)
    # The other points continue an elastic (zero) trial: no Newton step in a batch.
    continued, continued_err, reached, more = _continued_return(params, jnp.where(failed, trial, 0.0), eps_eq_old)
    take = failed & reached
    return jnp.where(take, continued, x), jnp.where(take, continued_err, err), iterations + more


@jax.custom_jvp
def _converged_return(inputs, start):
    """The return from ``start`` (Newton, then continuation where it fails:
    :func:`_solved_return`): ``(x, [err, iterations])``.

    Differentiated by the implicit-function theorem (its ``custom_jvp``): the iterations
    never carry derivatives, and ``dx = -J^-1 (d residual / d inputs) d inputs`` at the
    converged point, whatever the start. Batched, the iterations run compacted
    (:func:`_newton_compacted`).
    """
    x, err, iterations = jax.lax.stop_gradient(_solved_return(inputs, start))
    return x, jnp.stack([err, iterations.astype(err.dtype)])


@_converged_return.defjvp
def _converged_return_jvp(primals, tangents):
    (inputs, start), (d_inputs, _) = primals, tangents
    x, status = _converged_return(inputs, start)  # itself differentiable: higher orders stay exact
    plastic = _is_plastic(inputs)
    _, d_res = jax.jvp(lambda i: _residual(x, i), (inputs,), (d_inputs,))
    d_x = -_solve(_jacobian(x, inputs, plastic), jnp.where(plastic, d_res, 0.0))
    return (x, status), (d_x, jnp.zeros_like(status))
