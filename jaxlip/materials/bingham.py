"""Bingham viscoplastic fluid (model.md sections 5 and 6).

Stress norm: ``J = II = sqrt(s : s / 2)`` of the deviator ``s``; strain-rate norm:
``e_II = sqrt(e : e / 2)`` of the deviatoric rate ``e``. Above the yield stress
``s_o`` the fluid flows with ``J = s_o + 2 eta e_II``, i.e. the effective viscosity

    eta_B = eta + s_o / (2 e_II)

which :func:`effective_viscosity` keeps finite as ``e_II -> 0`` with a regularisation rate
``e_r`` (tightening as ``e_r -> 0``):

- ``"floor"``: ``e_II`` replaced by ``max(e_II, e_r)``;
- ``"papanastasiou"``: ``s_o (1 - exp(-e_II / e_r)) / (2 e_II)`` (exponent ``m = 1/e_r``).

:func:`update` is the pure viscous law (no volumetric viscous strain: incompressible).
:func:`elastic_bingham_update` is the elastic-Bingham body in series used for the FLUID and
REST states; it needs no regularisation.
"""

import equinox as eqx
import jax.numpy as jnp

from jaxlip.materials import tension
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.maxwell import viscoelastic_stress
from jaxlip.materials.state import MaterialInfo, MaterialState, advance, explicit_info
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    deviator,
    mean_pressure,
    rotate_stress,
    second_invariant,
    strain_norm,
    trace,
)
from jaxlip.materials.validation import check_range

REGULARISATIONS = ("floor", "papanastasiou")


class BinghamParams(eqx.Module):
    """Attributes:
    viscosity: plastic viscosity ``eta`` [Pa s], > 0.
    yield_stress: ``s_o`` [Pa] in the norm ``J = II``, >= 0.
    regularisation_rate: ``e_r`` [1/s], > 0.
    regularisation: ``"floor"`` or ``"papanastasiou"`` (static).
    """

    viscosity: float = 150.0
    yield_stress: float = 1.5e3
    regularisation_rate: float = 1e-6
    regularisation: str = eqx.field(static=True, default="floor")

    def __check_init__(self):
        check_range("viscosity", self.viscosity, 0.0)
        check_range("yield_stress", self.yield_stress, 0.0, low_inclusive=True)
        check_range("regularisation_rate", self.regularisation_rate, 0.0)
        if self.regularisation not in REGULARISATIONS:
            raise ValueError(
                f"regularisation = {self.regularisation!r} is not one of {REGULARISATIONS}"
            )


def strain_rate_norm(strain_rate: StrainVector):
    """``e_II = sqrt(e : e / 2)`` of the deviatoric part of ``strain_rate`` [1/s]."""
    return strain_norm(deviator(strain_rate)) / jnp.sqrt(2.0)


def effective_viscosity(params: BinghamParams, rate_norm):
    """Regularised ``eta_B(e_II)`` [Pa s]; ``rate_norm`` is ``e_II`` [1/s]."""
    if params.regularisation == "floor":
        return params.viscosity + params.yield_stress / (
            2.0 * jnp.maximum(rate_norm, params.regularisation_rate)
        )
    x = rate_norm / params.regularisation_rate
    small = x < 1e-8  # (1 - exp(-x)) / x -> 1 - x/2, without 0/0
    fraction = jnp.where(small, 1.0 - 0.5 * x, -jnp.expm1(-x) / jnp.where(small, 1.0, x))
    return params.viscosity + params.yield_stress * fraction / (2.0 * params.regularisation_rate)


def update(
    params: BinghamParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
) -> tuple[MaterialState, MaterialInfo]:
    """Pure viscous Bingham step: ``tau = 2 eta_B(e_II) e`` (no memory).

    The point is incompressible (``inverse_bulk_viscosity = 0``): the old pressure is
    carried, the solve decides the new one.
    """
    rate = strain_increment / dt
    eta = effective_viscosity(params, strain_rate_norm(rate))
    info = explicit_info(
        effective_viscosity=eta,
        inverse_bulk_viscosity=0.0,
        history_stress=-mean_pressure(state.stress) * VOIGT_IDENTITY,
        yielding=strain_rate_norm(rate) > params.regularisation_rate,
    )
    return advance(state, info.stress_at(rate), strain_increment), info


def elastic_bingham_update(
    elastic: ElasticParams,
    params: BinghamParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
    allow_flow=True,
    tensile_strength=0.0,
) -> tuple[MaterialState, MaterialInfo]:
    """Elastic spring (``G``) in series with a Bingham dashpot: FLUID / REST (model.md 6).

    Elastic trial ``tau_tr = tau_old_rotated + 2 G de``. If ``J_tr <= s_o`` (or flow is not
    allowed) the point is at REST and elastic. Otherwise its deviator flows: backward Euler
    of ``e = tau_rate / (2G) + (J - s_o)/(2 eta) s/J`` returns radially to

        J = (eta J_tr + G dt s_o) / (eta + G dt)

    i.e. the stress relaxes to the Bingham stress with relaxation time ``eta / G``. The
    volume change is elastic (bulk modulus ``K``) in both states: the Bingham dashpot has
    no volumetric strain (model.md section 5), so in the series body the spring takes it
    all. This keeps the response continuous where a point switches between flow and rest
    (an incompressible flowing point beside a compressible resting one made the nonlinear
    iteration of the mudflow ramp jump between the two).

    The mud carries no tension: the spring's mean stress is cut off at ``tensile_strength``
    ``t`` [Pa] with gap closure (:func:`jaxlip.materials.tension.cut_off`, on the trial with
    the old ``opening_strain`` closed), which sets the new ``opening_strain``. For the solver
    the bulk stays elastic (``inverse_bulk_viscosity = 1 / (K dt)``, the old mean stress in
    ``history_stress``) and the cut-off is the isotropic ``plastic_correction``
    ``(sigma_m,trial - sigma_m) I``: removed tension where the point opens, added compression
    (negative) where a gap closes. ``t = inf`` disables the cut-off.
    """
    trial, elastic_info = viscoelastic_stress(elastic, jnp.inf, state.stress, strain_increment, dt, rotation)
    j_trial = second_invariant(trial)
    flowing = jnp.asarray(allow_flow) & (j_trial > params.yield_stress)
    g_dt = elastic.shear_modulus * dt
    j_flow = (params.viscosity * j_trial + g_dt * params.yield_stress) / (params.viscosity + g_dt)
    shrink = jnp.where(flowing, j_flow / jnp.where(flowing, j_trial, 1.0), 1.0)
    rotated = rotate_stress(state.stress, rotation)
    k = elastic.bulk_modulus
    trial_mean = trace(trial) / 3.0
    closed_mean = trace(tension.closed_trial(trial, state.opening_strain, k)) / 3.0
    mean, opening = tension.cut_off(closed_mean, tensile_strength, k)
    info = explicit_info(
        effective_viscosity=shrink * g_dt,
        inverse_bulk_viscosity=elastic_info.inverse_bulk_viscosity,
        history_stress=shrink * deviator(rotated) - mean_pressure(rotated) * VOIGT_IDENTITY,
        yielding=flowing,
    )
    info = eqx.tree_at(lambda i: i.plastic_correction, info, (trial_mean - mean) * VOIGT_IDENTITY)
    new_state = advance(state, info.stress_at(strain_increment / dt), strain_increment, opening_strain=opening)
    return new_state, info
