"""Newtonian fluid without memory: the "air" that fills the box (model.md 2).

    sigma = 2 eta dev(d) + eta_bulk tr(d) I,     i.e.  div u = -p / eta_bulk

The shear viscosity is negligible against the soil's, so the air transmits (almost) no
stress. By default (model.md revision 2) it is incompressible (``eta_bulk = inf``) and the
box's top is open, so the soil changes volume by air leaving there; a finite ``eta_bulk``
makes it compressible, which lets the soil change volume inside a closed box (revision 1).
"""

import equinox as eqx

from jaxlip.materials.state import MaterialInfo, MaterialState, advance, explicit_info
from jaxlip.materials.tensors import StrainVector
from jaxlip.materials.validation import check_range


class ViscousParams(eqx.Module):
    """Attributes:
    viscosity: shear viscosity ``eta`` [Pa s], > 0.
    bulk_viscosity: ``eta_bulk`` [Pa s], > 0 (``p = -eta_bulk div u``); ``inf``: incompressible
        (``div u = 0``, the solve decides the pressure).
    """

    viscosity: float = 1e-2
    bulk_viscosity: float = 1e-2

    def __check_init__(self):
        check_range("viscosity", self.viscosity, 0.0)
        check_range("bulk_viscosity", self.bulk_viscosity, 0.0, high_inclusive=True)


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
