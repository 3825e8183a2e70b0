"""Plasol: Van Eekelen elasto-plasticity with hardening and non-associated flow.

model.md section 4. Friction angles and cohesion harden with the equivalent plastic
strain ``eps_eq`` (hyperbolic laws with ``B_p``, ``B_c``); the dilatancy angles follow
Taylor's rule ``phi - psi = const``. The plastic strain increment is ``dlambda dg/dsigma``
with the potential ``g = II + m'(I - 3 C / tan phi_c)``, where ``m'`` uses the dilatancy
angles. The return map is backward Euler, solved by a local Newton iteration on
``(sigma, dlambda, eps_eq)`` with its Jacobian from ``jax.jacfwd``.

Differentiation: the Newton iterations run under ``stop_gradient`` in a ``while_loop``;
one more Newton step from the converged point carries the derivatives. Because the
residual vanishes there, that step's derivative is the implicit-function-theorem one.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxlip.materials import vaneekelen
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.maxwell import viscoelastic_stress
from jaxlip.materials.state import MaterialInfo, MaterialState, advance
from jaxlip.materials.tensors import StrainVector, StressVector, deviator, strain_norm, stress_norm
from jaxlip.materials.validation import check_range

RETURN_TOLERANCE = 1e-12  # on the scaled residual; |f| / stress scale ends well below 1e-10
RETURN_MAX_ITERATIONS = 30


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
        dlambda: plastic multiplier [-], >= 0.
        plastic: the trial stress was outside the surface.
        converged: Newton met ``RETURN_TOLERANCE`` with ``dlambda >= 0`` (True if elastic).
        iterations: Newton iterations used.
    """

    stress: StressVector
    eps_eq: Float[Array, ""]
    dlambda: Float[Array, ""]
    plastic: Bool[Array, ""]
    converged: Bool[Array, ""]
    iterations: Int[Array, ""]


def return_map(params: PlasolParams, trial: StressVector, eps_eq_old) -> ReturnResult:
    """Backward-Euler closest-point return of ``trial`` onto the hardening surface.

    Unknowns ``x = (sigma, dlambda, eps_eq)``; residuals, each scaled to O(1):

        sigma - trial + D dlambda dg/dsigma(sigma, eps_eq)      (/ stress scale)
        f(sigma, eps_eq)                                         (/ stress scale)
        eps_eq - eps_eq_old - dlambda sqrt(2/3) |dev dg/dsigma|
    """
    plastic = yield_function(params, trial, eps_eq_old) > 0.0

    def residual(x, inputs):
        params, trial, eps_eq_old = inputs
        scale = stress_norm(trial) + params.cohesion_f
        scale = jnp.where(scale > 0.0, scale, 1.0)
        stress, dlambda, eps_eq = x[:4], x[4], x[5]
        direction = flow_direction(params, stress, eps_eq)
        return jnp.concatenate(
            [
                (stress - trial + dlambda * params.elastic.stiffness() @ direction) / scale,
                jnp.stack(
                    [
                        yield_function(params, stress, eps_eq) / scale,
                        eps_eq - eps_eq_old - dlambda * equivalent_strain_rate(direction),
                    ]
                ),
            ]
        )

    def jacobian_and_residual(x, inputs):
        value = lambda y: (residual(y, inputs),) * 2  # noqa: E731
        jac, res = jax.jacfwd(value, has_aux=True)(x)
        return jnp.where(plastic, jac, jnp.eye(6)), jnp.where(plastic, res, 0.0)

    # Newton without derivatives (every input frozen): the last step below carries them.
    inputs = (params, trial, eps_eq_old)
    frozen = jax.lax.stop_gradient(inputs)

    def keep_going(carry):
        _, err, k = carry
        return (err > RETURN_TOLERANCE) & (k < RETURN_MAX_ITERATIONS)

    def newton_step(carry):
        # err is the residual at the iterate this step starts from
        x, _, k = carry
        jac, res = jacobian_and_residual(x, frozen)
        return x - jnp.linalg.solve(jac, res), jnp.max(jnp.abs(res)), k + 1

    x0 = jnp.concatenate([frozen[1], jnp.stack([0.0, frozen[2]])])
    start = (x0, jnp.where(plastic, jnp.inf, 0.0), jnp.asarray(0, dtype=jnp.int32))
    x, err, iterations = jax.lax.while_loop(keep_going, newton_step, start)
    jac, res = jacobian_and_residual(jax.lax.stop_gradient(x), inputs)
    x = x - jnp.linalg.solve(jac, res)
    return ReturnResult(
        stress=jnp.where(plastic, x[:4], trial),
        eps_eq=jnp.where(plastic, x[5], eps_eq_old),
        dlambda=jnp.where(plastic, x[4], 0.0),
        plastic=plastic,
        converged=(err <= RETURN_TOLERANCE) & (x[4] >= 0.0),
        iterations=iterations,
    )


def update(
    params: PlasolParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
) -> tuple[MaterialState, MaterialInfo]:
    """One Plasol step at one material point (see :mod:`jaxlip.materials.state`).

    The elastic trial is the rotated old stress plus ``D strain_increment`` (the Maxwell
    update with ``eta = inf``); ``info.plastic_correction`` is trial minus returned stress.
    """
    trial, info = viscoelastic_stress(
        params.elastic, jnp.inf, state.stress, strain_increment, dt, rotation
    )
    result = return_map(params, trial, state.eps_eq)
    plastic_increment = result.dlambda * flow_direction(params, result.stress, result.eps_eq)
    new_state = advance(
        state,
        result.stress,
        strain_increment,
        plastic_strain=state.plastic_strain + plastic_increment,
        eps_eq=result.eps_eq,
    )
    info = eqx.tree_at(
        lambda i: (i.plastic_correction, i.yielding, i.converged, i.iterations),
        info,
        (trial - result.stress, result.plastic, result.converged, result.iterations),
    )
    return new_state, info
