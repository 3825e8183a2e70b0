"""The Van Eekelen (1980) surface: a Lode-angle-dependent, rounded Mohr-Coulomb cone.

    F(sigma) = II + m (I - 3 C / tan(phi_c)),    m = a (1 + b sin(3 beta))^n

(model.md section 4; invariants in :mod:`jaxlip.materials.tensors`). ``a`` and ``b``
make ``m = r_c`` on the compression meridian (``sin(3 beta) = +1`` with tension positive)
and ``m = r_e`` on the extension meridian (``-1``). Angles here are in radians; the
functions are mesh- and hardening-free, :mod:`jaxlip.materials.plasol` supplies them.
"""

import jax.numpy as jnp

from jaxlip.materials.tensors import StressVector, lode_sine, second_invariant, trace


def compression_radius(angle):
    """``r_c = 2 sin(angle) / (sqrt(3) (3 - sin(angle)))``."""
    s = jnp.sin(angle)
    return 2.0 * s / (jnp.sqrt(3.0) * (3.0 - s))


def extension_radius(angle):
    """``r_e = 2 sin(angle) / (sqrt(3) (3 + sin(angle)))``."""
    s = jnp.sin(angle)
    return 2.0 * s / (jnp.sqrt(3.0) * (3.0 + s))


def lode_coefficients(r_c, radius_ratio, n):
    """``(a, b)`` of ``m = a (1 + b sin 3beta)^n`` from ``r_c`` and ``r_c / r_e``."""
    k = radius_ratio ** (1.0 / n)
    b = (k - 1.0) / (k + 1.0)
    return r_c / (1.0 + b) ** n, b


def friction_coefficients(phi_c, phi_e, n):
    """``(a, b)`` of the yield surface for friction angles ``phi_c``, ``phi_e`` [rad]."""
    r_c = compression_radius(phi_c)
    return lode_coefficients(r_c, r_c / extension_radius(phi_e), n)


def dilatancy_coefficients(psi_c, psi_e, n):
    """``(a', b')`` of the plastic potential for dilatancy angles ``psi_c``, ``psi_e`` [rad].

    ``r_c / r_e`` is taken as ``(3 + sin psi_e) / (3 - sin psi_c)``: exact for
    ``psi_c = psi_e`` and finite at ``psi = 0``, where ``a' = 0`` (isochoric flow).
    """
    ratio = (3.0 + jnp.sin(psi_e)) / (3.0 - jnp.sin(psi_c))
    return lode_coefficients(compression_radius(psi_c), ratio, n)


def lode_factor(stress: StressVector, a, b, n):
    """``m = a (1 + b sin(3 beta))^n``."""
    return a * (1.0 + b * lode_sine(stress)) ** n


def cone(stress: StressVector, a, b, n, apex):
    """``II + m (I - apex)`` [Pa]; ``apex = 3 C / tan(phi_c)`` is the apex's ``I`` [Pa]."""
    return second_invariant(stress) + lode_factor(stress, a, b, n) * (trace(stress) - apex)


def yield_function(stress: StressVector, phi_c, phi_e, cohesion, n):
    """Van Eekelen yield function ``f`` [Pa] (elastic where ``f < 0``).

    Args:
        stress: (4,) stress [Pa].
        phi_c, phi_e: friction angles on the compression / extension meridian [rad].
        cohesion: ``C`` [Pa].
        n: Lode exponent (-0.229 keeps the surface convex).
    """
    a, b = friction_coefficients(phi_c, phi_e, n)
    return cone(stress, a, b, n, 3.0 * cohesion / jnp.tan(phi_c))
