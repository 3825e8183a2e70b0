"""Compressible Newtonian fluid without memory: the "air" that fills the box (model.md 2).

    sigma = 2 eta dev(d) + eta_bulk tr(d) I,     i.e.  div u = -p / eta_bulk

Both viscosities are negligible against the soil's, so the air transmits (almost) no
stress; its compressibility lets the soil change volume inside a closed box.
"""

import equinox as eqx

from jaxlip.materials.state import MaterialInfo, MaterialState, advance, explicit_info
from jaxlip.materials.tensors import StrainVector
from jaxlip.materials.validation import check_range


class ViscousParams(eqx.Module):
    """Attributes:
    viscosity: shear viscosity ``eta`` [Pa s], > 0.
    bulk_viscosity: ``eta_bulk`` [Pa s], > 0 (``p = -eta_bulk div u``).
    """

    viscosity: float = 1e-2
    bulk_viscosity: float = 1e-2

    def __check_init__(self):
        check_range("viscosity", self.viscosity, 0.0)
        check_range("bulk_viscosity", self.bulk_viscosity, 0.0)


def update(
    params: ViscousParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
) -> tuple[MaterialState, MaterialInfo]:
    """One step of the memoryless compressible fluid at one point (rotation unused)."""
    info = explicit_info(
        effective_viscosity=params.viscosity,
        inverse_bulk_viscosity=1.0 / params.bulk_viscosity,
        history_stress=0.0 * state.stress,
    )
    return advance(state, info.stress_at(strain_increment / dt), strain_increment), info
