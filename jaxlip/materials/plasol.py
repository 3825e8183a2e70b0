"""Plasol: Van Eekelen elasto-plasticity with hardening and non-associated flow.

model.md section 4. Friction angles and cohesion harden with the equivalent plastic
strain ``eps_eq`` (hyperbolic laws with ``B_p``, ``B_c``); the dilatancy angles follow
Taylor's rule ``phi - psi = const``. The plastic strain increment is ``dlambda dg/dsigma``
with the potential ``g = II + m'(I - 3 C / tan phi_c)``, where ``m'`` uses the dilatancy
angles. The return map is backward Euler, solved by a local Newton iteration on
``(sigma, dlambda, eps_eq)`` with its Jacobian built block by block (:func:`_jacobian`). Trial
stresses in tension beyond the reach of the cone return to its apex (:func:`apex_return`,
closed form).

Tension cut-off with gap closure (model.md section 6): the apex is Plasol's cut-off. The
positive volumetric strain of an apex return is an opening (``MaterialState.opening_strain``,
the voids of the torn soil), not a plastic dilation: a later compression closes it at the
apex before it loads the point. :func:`update` does that by returning the trial with the
old opening closed (``trial + K eps_o I``, :func:`jaxlip.materials.tension.closed_trial`):
where that trial still lies beyond the apex the point stays open (the opening is what the
apex return removes), otherwise the gap has closed and the point is elastic or on the cone.

Differentiation: by the implicit-function theorem at the converged point
(:func:`_converged_return`'s ``custom_jvp``); the Newton iterations carry no derivatives.

Batching: under ``vmap`` the Newton iterations step only the points still iterating
(:func:`_newton_compacted`), not every lane until the slowest has converged.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxlip.materials import tension, vaneekelen
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.maxwell import viscoelastic_stress
from jaxlip.materials.state import MaterialInfo, MaterialState, advance
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    StressVector,
    deviator,
    invariants_and_gradients,
    second_invariant,
    strain_norm,
    stress_norm,
    trace,
)
from jaxlip.materials.validation import check_range

RETURN_TOLERANCE = 1e-12  # Newton's target on the scaled residual
# Accepted as converged: |f| / stress scale <= 1e-10 (model.md section 4). Newton can stall
# a little above its 1e-12 target in round-off (ill-conditioned Jacobians near the apex);
# flagging those points failed whole mudflow steps whose every point met model.md's 1e-10.
RETURN_ACCEPTED = 1e-10
RETURN_MAX_ITERATIONS = 30
# A failed cone return whose predicted deviator is below this fraction of the trial's
# goes to the apex (return_map).
APEX_FALLBACK = 0.25
# Newton starts from the predicted return where it removes more than this fraction of
# the trial's deviator (_converged_return).
NEAR_APEX = 0.5
# Points stepped together by the batched Newton iteration, at least (_newton_compacted),
# and the most blocks of them per sweep over a batch.
NEWTON_BLOCK = 64
NEWTON_MAX_BLOCKS = 16


class PlasolParams(eqx.Module):
    """Plasol parameters (defaults: the seed's soil, model.md section 7).

    Attributes:
        elastic: ``E`` [Pa], ``nu`` [-].
        phi_c0, phi_cf: initial / final friction angle on the compression meridian [deg],
            in (0, 90).
        phi_e0, phi_ef: the same on the extension meridian [deg], in (0, 90).
        psi_cf, psi_ef: final dilatancy angles [deg], in (-90, 90); the initial ones follow
            from Taylor's rule, ``psi_0 = phi_0 - (phi_f - psi_f)``, also in (-90, 90).
        cohesion_0, cohesion_f: initial / final cohesion ``C`` [Pa], >= 0.
        b_p, b_c: hardening strains of friction and cohesion [-], > 0.
        lode_exponent: ``n`` [-], < 0.
    """

    elastic: ElasticParams = ElasticParams()
    phi_c0: float = 8.0
    phi_cf: float = 38.0
    phi_e0: float = 8.0
    phi_ef: float = 38.0
    psi_cf: float = 5.0
    psi_ef: float = 5.0
    cohesion_0: float = 2e3
    cohesion_f: float = 10e3
    b_p: float = 0.01
    b_c: float = 0.02
    lode_exponent: float = -0.229

    def __check_init__(self):
        for name in ("phi_c0", "phi_cf", "phi_e0", "phi_ef"):
            check_range(name, getattr(self, name), 0.0, 90.0)
        for name in ("psi_cf", "psi_ef"):
            check_range(name, getattr(self, name), -90.0, 90.0)
        check_range("psi_c0 (Taylor's rule)", self.phi_c0 - self.phi_cf + self.psi_cf, -90.0, 90.0)
        check_range("psi_e0 (Taylor's rule)", self.phi_e0 - self.phi_ef + self.psi_ef, -90.0, 90.0)
        check_range("cohesion_0", self.cohesion_0, 0.0, low_inclusive=True)
        check_range("cohesion_f", self.cohesion_f, 0.0, low_inclusive=True)
        check_range("b_p", self.b_p, 0.0)
        check_range("b_c", self.b_c, 0.0)
        check_range("lode_exponent", self.lode_exponent, high=0.0)


def _hardened(initial, final, eps_eq, scale):
    return initial + (final - initial) * eps_eq / (scale + eps_eq)


def friction_angles(params: PlasolParams, eps_eq) -> tuple:
    """``(phi_c, phi_e)`` [rad] after hardening to ``eps_eq``."""
    phi_c = _hardened(params.phi_c0, params.phi_cf, eps_eq, params.b_p)
    phi_e = _hardened(params.phi_e0, params.phi_ef, eps_eq, params.b_p)
    return jnp.deg2rad(phi_c), jnp.deg2rad(phi_e)


def dilatancy_angles(params: PlasolParams, eps_eq) -> tuple:
    """``(psi_c, psi_e)`` [rad] by Taylor's rule: ``phi - psi`` stays ``phi_f - psi_f``."""
    phi_c, phi_e = friction_angles(params, eps_eq)
    return (
        phi_c - jnp.deg2rad(params.phi_cf - params.psi_cf),
        phi_e - jnp.deg2rad(params.phi_ef - params.psi_ef),
    )


def cohesion(params: PlasolParams, eps_eq):
    """``C`` [Pa] after hardening to ``eps_eq``."""
    return _hardened(params.cohesion_0, params.cohesion_f, eps_eq, params.b_c)


def yield_function(params: PlasolParams, stress: StressVector, eps_eq):
    """Van Eekelen ``f`` [Pa] with the angles and cohesion hardened to ``eps_eq``."""
    phi_c, phi_e = friction_angles(params, eps_eq)
    return vaneekelen.yield_function(
        stress, phi_c, phi_e, cohesion(params, eps_eq), params.lode_exponent
    )


def flow_direction(params: PlasolParams, stress: StressVector, eps_eq) -> StrainVector:
    """``dg/dsigma`` as an engineering strain vector (the plastic strain per ``dlambda``)."""
    phi_c, _ = friction_angles(params, eps_eq)
    psi_c, psi_e = dilatancy_angles(params, eps_eq)
    a, b = vaneekelen.dilatancy_coefficients(psi_c, psi_e, params.lode_exponent)
    apex = 3.0 * cohesion(params, eps_eq) / jnp.tan(phi_c)
    return jax.grad(vaneekelen.cone)(stress, a, b, params.lode_exponent, apex)


def equivalent_strain_rate(direction: StrainVector):
    """``sqrt(2/3 dev(g) : dev(g))``: ``eps_eq`` grows by this times ``dlambda``."""
    return jnp.sqrt(2.0 / 3.0) * strain_norm(deviator(direction))


class ReturnResult(eqx.Module):
    """Outcome of :func:`return_map`.

    Attributes:
        stress: returned stress [Pa] (the trial stress where elastic).
        eps_eq: equivalent plastic strain at the end of the step [-].
        dlambda: plastic multiplier [-], >= 0 (0 where elastic or at the apex).
        plastic_strain_increment: engineering plastic strain of the step [-], without the
            opening.
        opening_strain: opening at the end of the step [-], >= 0: the positive volumetric
            strain of an apex return (0 elsewhere). ``trial - D (plastic_strain_increment +
            opening_strain I / 3)`` is the returned stress.
        plastic: the trial stress was outside the surface.
        at_apex: returned to the apex of the cone (:func:`apex_return`).
        converged: Newton met ``RETURN_ACCEPTED`` with ``dlambda >= 0`` (True if elastic
            or at the apex).
        iterations: Newton iterations used.
    """

    stress: StressVector
    eps_eq: Float[Array, ""]
    dlambda: Float[Array, ""]
    plastic_strain_increment: StrainVector
    opening_strain: Float[Array, ""]
    plastic: Bool[Array, ""]
    at_apex: Bool[Array, ""]
    converged: Bool[Array, ""]
    iterations: Int[Array, ""]


def _materialise(tree, one):
    """``tree / one`` with ``one == 1.0`` known only at run time: the values are unchanged, but
    XLA counts a division as expensive and so stores the results instead of re-evaluating
    the whole expression tree inside every consumer (on CPU ``optimization_barrier`` is
    removed before fusion; without this the Newton step of the return map is ~5x slower)."""
    return jax.tree.map(lambda v: v / one, tree)


def _power(x, n):
    """``x ** n`` for ``x > 0`` as ``exp(n log x)``: its derivative ``n x^n / x`` reuses the
    value, where ``jnp.power`` would evaluate ``x ** (n - 1)`` (transcendentals dominate
    the cost of the return map on CPU)."""
    return jnp.exp(n * jnp.log(x))


def _lode_coefficients(sine, radius_ratio, n):
    """:func:`vaneekelen.lode_coefficients` from ``sin(angle)``, by :func:`_power`."""
    r_c = 2.0 * sine / (jnp.sqrt(3.0) * (3.0 - sine))
    k = jnp.exp(jnp.log(radius_ratio) / n)
    b = (k - 1.0) / (k + 1.0)
    return r_c * _power(1.0 + b, -n), b


def _coefficients(params: PlasolParams, eps_eq) -> tuple:
    """``(a_f, b_f, a_g, b_g, apex)`` of the yield surface and the potential at ``eps_eq``.

    The values of :func:`vaneekelen.friction_coefficients`,
    :func:`vaneekelen.dilatancy_coefficients` and ``3 C / tan(phi_c)`` with the fewest
    transcendentals: the dilatancy sines follow from Taylor's rule ``psi = phi - delta``
    by the angle-difference formula.
    """
    phi_c, phi_e = friction_angles(params, eps_eq)
    n = params.lode_exponent
    sin_c, cos_c, sin_e, cos_e = jnp.sin(phi_c), jnp.cos(phi_c), jnp.sin(phi_e), jnp.cos(phi_e)
    delta_c = jnp.deg2rad(params.phi_cf - params.psi_cf)
    delta_e = jnp.deg2rad(params.phi_ef - params.psi_ef)
    sin_psi_c = sin_c * jnp.cos(delta_c) - cos_c * jnp.sin(delta_c)
    sin_psi_e = sin_e * jnp.cos(delta_e) - cos_e * jnp.sin(delta_e)
    # r_c / r_e of the friction surface: sin_c (3 + sin_e) / (sin_e (3 - sin_c))
    a_f, b_f = _lode_coefficients(sin_c, sin_c * (3.0 + sin_e) / (sin_e * (3.0 - sin_c)), n)
    a_g, b_g = _lode_coefficients(sin_psi_c, (3.0 + sin_psi_e) / (3.0 - sin_psi_c), n)
    apex = 3.0 * cohesion(params, eps_eq) * cos_c / sin_c
    return a_f, b_f, a_g, b_g, apex


def _surface_and_flow(coefficients, n, stress: StressVector, one=None) -> tuple:
    """``(f, dg/dsigma)`` in closed form from the hardened ``coefficients``, sharing the
    invariants: ``dg/dsigma = dII + m_g 1 + (I - apex) m_g'(L) dL``."""
    invariants = invariants_and_gradients(stress)
    if one is not None:
        invariants = _materialise(invariants, one)
    a_f, b_f, a_g, b_g, apex = coefficients
    ii, lode, d_ii, d_lode = invariants
    offset = trace(stress) - apex
    f = ii + a_f * _power(1.0 + b_f * lode, n) * offset
    base = 1.0 + b_g * lode
    m_g = a_g * _power(base, n)
    slope = n * b_g * m_g / base  # dm_g / dL
    direction = d_ii + m_g * VOIGT_IDENTITY + (offset * slope) * d_lode
    return f, direction


def _yield_and_flow(params: PlasolParams, stress: StressVector, eps_eq, one=None) -> tuple:
    """``(f, dg/dsigma)`` without autodiff: the same values as :func:`yield_function` and
    :func:`flow_direction` (the test suite compares them)."""
    coefficients = _coefficients(params, eps_eq)
    if one is not None:
        coefficients = _materialise(coefficients, one)
    return _surface_and_flow(coefficients, params.lode_exponent, stress, one)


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
    :func:`_materialise`)."""
    scale = stress_norm(trial) + params.cohesion_f
    scale = jnp.where(scale > 0.0, scale, 1.0)
    one = jax.lax.stop_gradient(scale)
    return scale, one / one


def _residual(x, inputs):
    """Scaled backward-Euler residual of :func:`return_map` (6,) at ``x = (sigma, dlambda, eps_eq)``."""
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


def _cone_predictor(params: PlasolParams, trial: StressVector, eps_eq_old) -> tuple:
    """Drucker-Prager estimate of the cone return at the trial's Lode angle, hardening held:
    ``(proximity, x_estimate)``.

    The cone return lowers ``II`` by ``G dlambda`` and moves ``I`` by ``-9 K m_g dlambda``,
    so ``dlambda = f_tr / (G + 9 K m_f m_g)``. ``proximity`` is the predicted
    ``1 - II_returned / II_trial``: >= 1 where the return would pass the apex (inf where
    the denominator is <= 0, strongly contractant flow: no cone return at all).
    ``x_estimate = (sigma, dlambda, eps_eq)`` is the predicted return, a Newton start that
    does not overshoot the apex the way the trial stress does.
    """
    a_f, b_f, a_g, b_g, _ = _coefficients(params, eps_eq_old)
    ii, lode, _, _ = invariants_and_gradients(trial)
    n = params.lode_exponent
    m_f = a_f * _power(1.0 + b_f * lode, n)
    m_g = a_g * _power(1.0 + b_g * lode, n)
    g, k = params.elastic.shear_modulus, params.elastic.bulk_modulus
    denominator = g + 9.0 * k * m_f * m_g
    exists = (denominator > 0.0) & (ii > 0.0)
    f = yield_function(params, trial, eps_eq_old)
    dlambda = f / jnp.where(exists, denominator, 1.0)
    proximity = jnp.where(exists, g * dlambda / jnp.where(exists, ii, 1.0), jnp.inf)
    shrink = jnp.clip(1.0 - proximity, 0.0, 1.0)
    mean = (trace(trial) - 9.0 * k * m_g * dlambda) / 3.0
    stress = shrink * deviator(trial) + mean * VOIGT_IDENTITY
    eps_eq = eps_eq_old + (1.0 - shrink) * ii / (jnp.sqrt(3.0) * g)
    return proximity, jnp.concatenate([stress, jnp.stack([dlambda, eps_eq])])


def _newton_update(x, inputs, plastic):
    """One Newton step from ``x``: the new iterate and the residual at ``x`` (its max norm)."""
    res = jnp.where(plastic, _residual(x, inputs), 0.0)
    step = _solve(_jacobian(x, inputs, plastic), res)
    return x - step, jnp.max(jnp.abs(res))


def _needs_step(err, iterations):
    return (err > RETURN_TOLERANCE) & (iterations < RETURN_MAX_ITERATIONS)


@jax.custom_batching.custom_vmap
def _newton(inputs, start):
    """Newton on :func:`_residual` from ``start`` at one point: ``(x, err, iterations)``,
    ``err`` being the residual at the iterate of the last step (0 where elastic)."""
    plastic = _is_plastic(inputs)

    def newton_step(carry):
        x, err, k = carry
        x, err = _newton_update(x, inputs, plastic)
        return x, err, k + 1

    first = (start, jnp.where(plastic, jnp.inf, 0.0), jnp.asarray(0, dtype=jnp.int32))
    return jax.lax.while_loop(lambda carry: _needs_step(*carry[1:]), newton_step, first)


@_newton.def_vmap
def _newton_compacted(axis_size, in_batched, inputs, start):
    """:func:`_newton` on a batch, paying only for the points still iterating.

    A vmapped ``while_loop`` steps every lane until the slowest has converged: on the
    mudflow's soil most points are elastic, most plastic ones converge in 4-6 steps and a
    few take 30, so about five lane-steps in six were wasted. Here each sweep gathers the
    points still iterating into the front (``nonzero``) and steps them a block of lanes at
    a time (:func:`_block_size`); every point takes the same steps as alone.
    """
    inputs_batched, start_batched = in_batched
    axes = jax.tree.map(lambda batched: 0 if batched else None, inputs_batched)
    if not start_batched:
        start = jnp.broadcast_to(start, (axis_size, *start.shape))
    plastic = jax.vmap(_is_plastic, in_axes=(axes,))(inputs)
    block_size = _block_size(axis_size)
    n_blocks = -(-axis_size // block_size)
    step_lanes = jax.vmap(_newton_update, in_axes=(0, axes, 0))

    def sweep(carry):
        x, err, k = carry
        going = _needs_step(err, k)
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
    result = jax.lax.while_loop(lambda carry: jnp.any(_needs_step(*carry[1:])), sweep, first)
    return result, (True, True, True)


def _block_size(axis_size: int) -> int:
    """Lanes stepped together: at least ``NEWTON_BLOCK``, and few enough blocks per sweep
    (``NEWTON_MAX_BLOCKS``) that a large batch does not pay a loop trip per 64 points."""
    return min(axis_size, max(NEWTON_BLOCK, -(-axis_size // NEWTON_MAX_BLOCKS)))


@jax.custom_jvp
def _converged_return(inputs, start):
    """Newton on :func:`_residual` from ``start``: ``(x, [err, iterations])``.

    Differentiated by the implicit-function theorem (its ``custom_jvp``): the iterations
    never carry derivatives, and ``dx = -J^-1 (d residual / d inputs) d inputs`` at the
    converged point, whatever the start. Batched, the iterations run compacted
    (:func:`_newton_compacted`).
    """
    x, err, iterations = _newton(inputs, start)
    return x, jnp.stack([err, iterations.astype(err.dtype)])


@_converged_return.defjvp
def _converged_return_jvp(primals, tangents):
    (inputs, start), (d_inputs, _) = primals, tangents
    x, status = _converged_return(inputs, start)  # itself differentiable: higher orders stay exact
    plastic = _is_plastic(inputs)
    _, d_res = jax.jvp(lambda i: _residual(x, i), (inputs,), (d_inputs,))
    d_x = -_solve(_jacobian(x, inputs, plastic), jnp.where(plastic, d_res, 0.0))
    return (x, status), (d_x, jnp.zeros_like(status))


def apex_return(params: PlasolParams, trial: StressVector, eps_eq_old) -> tuple:
    """Return to the apex ``I = 3 C / tan(phi_c)``, ``s = 0``: ``(stress, eps_eq, plastic
    strain increment)``.

    The whole trial deviator is plastic (``de_p = s_tr / 2G``, so ``eps_eq`` grows by
    ``II_tr / (sqrt(3) G)``, in closed form) and the mean stress drops to the apex of the
    hardened cone; the volumetric plastic strain is what that takes, whatever the
    dilatancy (a tension cut-off: at the apex the potential has no gradient, and with the
    contractant flow of the seed's early dilatancy no cone return exists beyond it).
    """
    g, k = params.elastic.shear_modulus, params.elastic.bulk_modulus
    s = deviator(trial)
    eps_eq = eps_eq_old + second_invariant(trial) / (jnp.sqrt(3.0) * g)
    apex = _coefficients(params, eps_eq)[4]
    stress = apex / 3.0 * VOIGT_IDENTITY
    volumetric = (trace(trial) - apex) / (9.0 * k)
    plastic = jnp.stack([s[0] / (2 * g), s[1] / (2 * g), s[2] / (2 * g), s[3] / g]) + volumetric * VOIGT_IDENTITY
    return stress, eps_eq, plastic


def return_map(params: PlasolParams, trial: StressVector, eps_eq_old, elastic_only=False) -> ReturnResult:
    """Backward-Euler closest-point return of ``trial`` onto the hardening surface.

    Unknowns ``x = (sigma, dlambda, eps_eq)``; residuals, each scaled to O(1):

        sigma - trial + D dlambda dg/dsigma(sigma, eps_eq)      (/ stress scale)
        f(sigma, eps_eq)                                         (/ stress scale)
        eps_eq - eps_eq_old - dlambda sqrt(2/3) |dev dg/dsigma|

    Elastic points (``f(trial) <= 0``) take no Newton step and keep the trial stress.
    Trial stresses whose return would pass the apex of the cone (tension beyond the
    cohesion's reach, :func:`_cone_predictor`'s proximity >= 1) go to the apex instead
    (:func:`apex_return`): Newton has no solution there. Next to that region the cone
    return exists but the Lode angle of its nearly vanishing deviator is ill-conditioned;
    where Newton then fails and the predictor puts the returned ``II`` below
    ``APEX_FALLBACK`` of the trial's, the point also goes to the apex.

    ``elastic_only`` (bool) keeps the trial stress without a return, for a caller that
    discards the result (it then costs no Newton step in a batch).

    At the apex the positive part of the volumetric inelastic strain is the opening
    (``opening_strain``; the trial is the one with the old opening closed, see the module
    docstring), a negative part (a compaction, where the trial is compressive but its
    deviator beyond the cone's reach) stays plastic.
    """
    trial = jnp.asarray(trial, dtype=float)
    eps_eq_old = jnp.asarray(eps_eq_old, dtype=float)
    plastic = ~jnp.asarray(elastic_only) & (yield_function(params, trial, eps_eq_old) > 0.0)
    proximity, estimate = _cone_predictor(params, trial, eps_eq_old)
    beyond = plastic & (proximity >= 1.0)
    # Points beyond the apex (or not returned) give Newton an elastic (zero) trial: its
    # branch stays finite.
    newton_trial = jnp.where(beyond | ~plastic, 0.0, trial)
    inputs = (params, newton_trial, eps_eq_old)
    # Near the apex Newton from the trial overshoots into the apex region (where it has no
    # solution) and fails or lands on a spurious root; it starts from the predicted return.
    start = jnp.concatenate([newton_trial, jnp.stack([jnp.zeros_like(eps_eq_old), eps_eq_old])])
    start = jnp.where((proximity > NEAR_APEX) & ~beyond, estimate, start)
    x, status = _converged_return(inputs, start)
    newton_converged = (status[0] <= RETURN_ACCEPTED) & (x[4] >= -1e-14)
    at_apex = beyond | (plastic & ~newton_converged & (proximity >= 1.0 - APEX_FALLBACK))
    smooth = plastic & ~at_apex
    _, direction = _yield_and_flow(params, x[:4], x[5])
    apex_stress, apex_eps_eq, apex_plastic = apex_return(params, trial, eps_eq_old)
    apex_opening = jnp.maximum(trace(apex_plastic), 0.0)
    apex_plastic = apex_plastic - apex_opening / 3.0 * VOIGT_IDENTITY
    zero = jnp.zeros(4)
    return ReturnResult(
        stress=jnp.where(at_apex, apex_stress, jnp.where(smooth, x[:4], trial)),
        eps_eq=jnp.where(at_apex, apex_eps_eq, jnp.where(smooth, x[5], eps_eq_old)),
        dlambda=jnp.where(smooth, x[4], 0.0),
        plastic_strain_increment=jnp.where(at_apex, apex_plastic, jnp.where(smooth, x[4] * direction, zero)),
        opening_strain=jnp.where(at_apex, apex_opening, 0.0),
        plastic=plastic,
        at_apex=at_apex,
        # dlambda >= 0 up to round-off (points a hair outside the surface).
        converged=~smooth | newton_converged,
        iterations=jax.lax.stop_gradient(status[1]).astype(jnp.int32),
    )


def update(
    params: PlasolParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
    elastic_only=False,
) -> tuple[MaterialState, MaterialInfo]:
    """One Plasol step at one material point (see :mod:`jaxlip.materials.state`).

    The elastic trial is the rotated old stress plus ``D strain_increment`` (the Maxwell
    update with ``eta = inf``); the return map takes it with the old opening closed (module
    docstring). ``info.plastic_correction`` is the elastic trial minus the returned stress
    (so a closing gap is part of it). ``elastic_only``: see :func:`return_map`.
    """
    trial, info = viscoelastic_stress(
        params.elastic, jnp.inf, state.stress, strain_increment, dt, rotation
    )
    closed = tension.closed_trial(trial, state.opening_strain, params.elastic.bulk_modulus)
    result = return_map(params, closed, state.eps_eq, elastic_only)
    new_state = advance(
        state,
        result.stress,
        strain_increment,
        plastic_strain=state.plastic_strain + result.plastic_strain_increment,
        eps_eq=result.eps_eq,
        opening_strain=result.opening_strain,
    )
    info = eqx.tree_at(
        lambda i: (i.plastic_correction, i.yielding, i.converged, i.iterations),
        info,
        (trial - result.stress, result.plastic, result.converged, result.iterations),
    )
    return new_state, info
