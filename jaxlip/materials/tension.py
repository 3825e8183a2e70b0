"""Tension cut-off with gap closure: a no-tension material (model.md section 6).

A point's mean stress ``sigma_m = tr(sigma) / 3`` (tension positive) stays at or below a
cut-off ``t``. Beyond it the point opens: an opening strain ``eps_o >= 0`` (a volumetric
strain, the voids between the grains) grows at ``sigma_m = t``, and a later compression
first closes it, still at ``sigma_m = t``, before the point is compressed elastically.

With the bulk modulus ``K``, write ``y = (sigma_m - t) / K + eps_o``: where the point is
closed (``eps_o = 0``, ``sigma_m <= t``) ``y`` is its elastic volumetric strain below the
cut-off, where it is open (``sigma_m = t``) it is the opening. Both the elastic strain and
the opening grow by the volumetric strain ``tr(deps)``, so over a step (any size)

    y_new = y_old + tr(deps)
    sigma_m = t + K min(y_new, 0),     eps_o = max(y_new, 0)

or, with the elastic trial mean ``sigma_m,trial = sigma_m,old + K tr(deps)`` and the
"closed" trial ``sigma_m,closed = sigma_m,trial + K eps_o,old`` (the gap closed elastically):

    sigma_m = min(sigma_m,closed, t),     eps_o = max(sigma_m,closed - t, 0) / K

(:func:`cut_off`). This is the relation ``sigma_m = min(t, sigma_m,elastic(eps_v - eps_o))``
of a no-tension material with gap closure, exact whatever the increment: an increment that
closes the gap and compresses further gives the same state as the same strain in many
steps. It is continuous and piecewise linear in ``tr(deps)``: the tangent bulk modulus is
``K`` where closed and 0 where open (jump at ``y_new = 0``).
"""

import jax.numpy as jnp

from jaxlip.materials.tensors import VOIGT_IDENTITY, StressVector


def closed_trial(trial: StressVector, opening, bulk_modulus) -> StressVector:
    """``trial + K eps_o I`` [Pa]: the elastic trial with the old opening ``eps_o`` [-]
    closed elastically (what a compression has to overcome before it loads the point)."""
    return trial + bulk_modulus * opening * VOIGT_IDENTITY


def cut_off(closed_mean, strength, bulk_modulus) -> tuple:
    """``(sigma_m, eps_o)``: the mean stress [Pa] and opening [-] at the end of the step from
    the closed trial mean ``sigma_m,closed`` [Pa] (module docstring), for the cut-off
    ``strength = t`` [Pa] and the bulk modulus ``K`` [Pa]. ``t = inf``: no cut-off."""
    return jnp.minimum(closed_mean, strength), jnp.maximum(closed_mean - strength, 0.0) / bulk_modulus
