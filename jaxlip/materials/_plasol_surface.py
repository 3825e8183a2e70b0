"""Plasol's parameters and its hardening Van Eekelen surface (model.md section 4).

Friction angles and cohesion harden with the equivalent plastic strain ``eps_eq``
(hyperbolic laws with ``B_p``, ``B_c``); the dilatancy angles follow Taylor's rule
``phi - psi = const``. The plastic strain increment is ``dlambda dg/dsigma`` with the
potential ``g = II + m'(I - 3 C / tan phi_c)``, where ``m'`` uses the dilatancy angles.

:func:`yield_function` and :func:`flow_direction` evaluate the surface through
:mod:`.vaneekelen` (the direction by autodiff); the return map evaluates the same values in
closed form with the fewest transcendentals (:func:`_coefficients`, :func:`_surface_and_flow`,
:func:`_yield_and_flow`). The names are importable from :mod:`.plasol`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxlip.materials import vaneekelen
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    StressVector,
    deviator,
    invariants_and_gradients,
    strain_norm,
    trace,
)
from jaxlip.materials.validation import check_range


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


def _materialise(tree, one):
    """``tree / one`` with ``one == 1.0`` known only at run time: the values are unchanged, but
    XLA counts a division as expensive and so stores the results instead of re-evaluating
    the whole expression tree inside every consumer (on CPU ``optimization_barrier`` is
    removed before fusion; without this the Newton step of the return map is several times
    slower, docs/performance.md)."""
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
