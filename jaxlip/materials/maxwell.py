"""Maxwell viscoelasticity with a Jaumann-rotated stress history (model.md section 3).

Deviatoric response ``d = tau_jaumann_rate / (2 G) + tau / (2 eta)``, integrated by
backward Euler over an elastic time step ``dt_e`` (default: the step ``dt``):

    eta_eff = eta G dt_e / (eta + G dt_e)
    tau_new = 2 eta_eff d + (eta_eff / (G dt_e)) tau_old_rotated

The bulk part is elastic, ``p_new = p_old - K dt_e div u``. ``eta = inf`` is the purely
elastic solid (``eta_eff = G dt_e``).
"""

import equinox as eqx
import jax.numpy as jnp

from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.state import MaterialInfo, MaterialState, advance, explicit_info
from jaxlip.materials.tensors import (
    VOIGT_IDENTITY,
    StrainVector,
    StressVector,
    deviator,
    mean_pressure,
    rotate_stress,
)
from jaxlip.materials.validation import check_range


class MaxwellParams(eqx.Module):
    """Attributes:
    elastic: ``E`` [Pa], ``nu`` [-].
    viscosity: shear viscosity ``eta`` [Pa s], in (0, inf]; ``inf`` is elastic.
    """

    elastic: ElasticParams = ElasticParams()
    viscosity: float = jnp.inf

    def __check_init__(self):
        check_range("viscosity", self.viscosity, 0.0, jnp.inf, high_inclusive=True)


def viscoelastic_stress(
    elastic: ElasticParams,
    viscosity,
    old_stress: StressVector,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
    dt_elastic=None,
) -> tuple[StressVector, MaterialInfo]:
    """Backward-Euler Maxwell stress after one step, and its split for the solver.

    Args:
        elastic: elastic constants.
        viscosity: ``eta`` [Pa s]; ``inf`` gives the elastic trial stress of the solid laws.
        old_stress: stress at the start of the step [Pa].
        strain_increment: (4,) strain increment of the step [-].
        dt: step [s].
        rotation: spin angle over the step [rad].
        dt_elastic: elastic time step ``dt_e`` [s]; ``None`` means ``dt``.
    """
    dt_e = dt if dt_elastic is None else dt_elastic
    g_dt = elastic.shear_modulus * dt_e
    # Written with G dt_e / eta so that eta = inf is exact (no inf / inf).
    memory = 1.0 / (1.0 + g_dt / viscosity)  # eta_eff / (G dt_e)
    rotated = rotate_stress(old_stress, rotation)
    info = explicit_info(
        effective_viscosity=memory * g_dt,
        inverse_bulk_viscosity=1.0 / (elastic.bulk_modulus * dt_e),
        history_stress=memory * deviator(rotated) - mean_pressure(rotated) * VOIGT_IDENTITY,
    )
    return info.stress_at(strain_increment / dt), info


def update(
    params: MaxwellParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
    dt_elastic=None,
) -> tuple[MaterialState, MaterialInfo]:
    """One Maxwell step at one material point (see :mod:`jaxlip.materials.state`)."""
    stress, info = viscoelastic_stress(
        params.elastic, params.viscosity, state.stress, strain_increment, dt, rotation, dt_elastic
    )
    return advance(state, stress, strain_increment), info
