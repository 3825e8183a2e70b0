"""Plasol: Van Eekelen elasto-plasticity with hardening and non-associated flow.

model.md section 4. The parameters, the hardening of the friction angles and the cohesion
with ``eps_eq``, the yield function and the plastic potential are in
:mod:`._plasol_surface` (``PlasolParams``, ``friction_angles``, ``dilatancy_angles``,
``cohesion``, ``yield_function``, ``flow_direction``, ``equivalent_strain_rate``, all
importable from here). The return map is backward Euler, solved by a local Newton iteration
on ``(sigma, dlambda, eps_eq)`` (:mod:`._plasol_return`: the residual, its Jacobian built
block by block, the compacted batched iteration, the implicit derivative). Trial stresses in
tension beyond the reach of the cone return to its apex (:func:`apex_return`, closed form).

Tension cut-off with gap closure (model.md section 6): the apex is Plasol's cut-off. The
positive volumetric strain of an apex return is an opening (``MaterialState.opening_strain``,
the voids of the torn soil), not a plastic dilation: a later compression closes it at the
apex before it loads the point. :func:`update` does that by returning the trial with the
old opening closed (``trial + K eps_o I``, :func:`jaxlip.materials.tension.closed_trial`):
where that trial still lies beyond the apex the point stays open (the opening is what the
apex return removes), otherwise the gap has closed and the point is elastic or on the cone.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxlip.materials import tension
from jaxlip.materials._plasol_return import _converged_return, accepted
from jaxlip.materials._plasol_surface import (
    PlasolParams,
    _coefficients,
    _power,
    _yield_and_flow,
    cohesion,
    dilatancy_angles,
    equivalent_strain_rate,
    flow_direction,
    friction_angles,
    yield_function,
)
from jaxlip.materials.maxwell import viscoelastic_stress
from jaxlip.materials.state import MaterialInfo, MaterialState, advance
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    StressVector,
    deviator,
    invariants_and_gradients,
    second_invariant,
    trace,
)

# The law's own names and, importable from here as well, its surface's.
__all__ = [
    "PlasolParams",
    "ReturnResult",
    "apex_return",
    "cohesion",
    "dilatancy_angles",
    "equivalent_strain_rate",
    "flow_direction",
    "friction_angles",
    "return_map",
    "update",
    "yield_function",
]

# A failed cone return whose predicted deviator is below this fraction of the trial's
# goes to the apex (return_map).
APEX_FALLBACK = 0.25
# Newton starts from the predicted return where it removes more than this fraction of
# the trial's deviator (return_map).
NEAR_APEX = 0.5
# Trials go straight to the apex where the predicted return passes it by more than this
# fraction of the trial's deviator (return_map): the predictor holds the hardening, so the
# cone return can reach a little further (on the seed's soil measured 2e-5 further).
APEX_MARGIN = 1e-3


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
    cohesion's reach, :func:`_cone_predictor`'s proximity >= ``1 + APEX_MARGIN``) go to the
    apex instead (:func:`apex_return`): Newton has no solution there. Next to that region
    the cone return exists but the Lode angle of its nearly vanishing deviator is
    ill-conditioned; where Newton fails, the return is continued along the ray of trials
    (:mod:`._plasol_return`), which ends where the cone return reaches the apex. A point it
    does not carry to the trial goes to the apex where the predictor puts the returned
    ``II`` below ``APEX_FALLBACK`` of the trial's, and is flagged not converged otherwise.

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
    beyond = plastic & (proximity >= 1.0 + APEX_MARGIN)
    # Points beyond the apex (or not returned) give Newton an elastic (zero) trial: its
    # branch stays finite.
    newton_trial = jnp.where(beyond | ~plastic, 0.0, trial)
    inputs = (params, newton_trial, eps_eq_old)
    # Near the apex Newton from the trial overshoots into the apex region (where it has no
    # solution) and fails or lands on a spurious root; it starts from the predicted return.
    start = jnp.concatenate([newton_trial, jnp.stack([jnp.zeros_like(eps_eq_old), eps_eq_old])])
    start = jnp.where((proximity > NEAR_APEX) & ~beyond, estimate, start)
    x, status = _converged_return(inputs, start)
    newton_converged = accepted(x, status[0])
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
