"""Solid-fluid transition by the second-order work (model.md section 6).

Phases (``MaterialState.phase``, int32):

- ``SOLID = 0``: Plasol.
- ``FAILED = 1``: set once and for good when the normalised second-order work of the
  *previous* step, ``d2W = dsigma : deps / (|dsigma| |deps|)``, drops below
  ``d2w_threshold`` (skipped where either increment is below its ``min_*`` norm). Still Plasol.
- ``FLUID = 2``: a FAILED point whose stress norm ``J`` at the start of the step exceeds
  ``s_o`` (explicit, see :func:`update`); elastic-Bingham in series
  (:func:`jaxlip.materials.bingham.elastic_bingham_update`).
- ``REST = 3``: a fluid point whose trial ``J <= s_o``: elastic. It flows again when
  ``J > s_o`` if ``refluidize`` (default), otherwise it stays elastic for good.

Mud carries no tension (model.md section 6, revision 2): the mean stress of FLUID and REST
points is cut off at ``mud_tensile_strength`` with gap closure (:mod:`.tension`), that of
SOLID and FAILED points at the apex of the Plasol cone (:mod:`.plasol`); both carry the
opening in ``MaterialState.opening_strain``, from one law to the other where a point
fluidises (a solid point's tension above the mud's cut-off then becomes opening).

Option ``apex_fluidises`` (off by default: not in model.md, see ``docs/limitations.md``,
"Quasi-static runs past failure"): a SOLID or FAILED point whose stress at the start of the step sits at the
apex of the yield cone (isotropic tension, no shear strength: the soil has torn open) is
FAILED and follows the fluid law from this step on. Without it such a point never fails (at
the apex its second-order work stays positive) and never fluidises (its ``J = 0`` never
exceeds ``s_o``), and a region of them is a rate-independent mechanism that an inertia-free
step cannot carry.

Smooth option (``smooth_width = w > 0``, for gradients across the switch): the failure
indicator is the running maximum of ``sigmoid((d2w_threshold - d2W) / w)`` and the fluid
weight is ``failure * sigmoid(x / w)`` with ``x = (J - s_o) / (J + s_o)``; the step blends
the solid and fluid ``MaterialInfo`` with that weight (``inverse_bulk_viscosity``, a
compliance, blends linearly) and the stress is ``info.stress_at(rate)``. As ``w -> 0`` the
sigmoids become steps and the model is the sharp one (``w = 0`` runs the sharp code);
``refluidize = False`` and ``apex_fluidises`` only act in the sharp model.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxlip.materials import bingham, plasol
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.plasol import PlasolParams
from jaxlip.materials.state import FAILED, FLUID, REST, SOLID, MaterialInfo, MaterialState
from jaxlip.materials.tensors import StrainVector, StressVector, second_invariant, strain_norm, stress_norm, trace
from jaxlip.materials.validation import check_range


class TransitionParams(eqx.Module):
    """Attributes:
    plasol: solid law (its ``elastic`` constants also serve FLUID / REST).
    bingham: fluid law.
    d2w_threshold: failure when normalised ``d2W`` falls below this [-], in (-1, 1).
    min_stress_increment: skip the test below this stress-increment norm [Pa], >= 0.
    min_strain_increment: skip the test below this strain-increment norm [-], >= 0.
    refluidize: REST points may flow again (bool; traced, so one compilation serves both).
    mud_tensile_strength: cut-off ``t`` of the mean stress ``tr(sigma) / 3`` of FLUID and
        REST points [Pa], >= 0 (:mod:`.tension`).
    apex_fluidises: points at the apex of the cone fail and flow (module docstring; bool,
        traced; default False, the model of model.md).
    smooth_width: sigmoid width [-], >= 0; 0 is the sharp model (static).
    """

    plasol: PlasolParams = PlasolParams()
    bingham: BinghamParams = BinghamParams()
    d2w_threshold: float = 1e-3
    min_stress_increment: float = 1e-6
    min_strain_increment: float = 1e-14
    refluidize: bool = True
    mud_tensile_strength: float = 0.0
    apex_fluidises: bool = False
    smooth_width: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        check_range("d2w_threshold", self.d2w_threshold, -1.0, 1.0)
        check_range("min_stress_increment", self.min_stress_increment, 0.0, low_inclusive=True)
        check_range("min_strain_increment", self.min_strain_increment, 0.0, low_inclusive=True)
        check_range("mud_tensile_strength", self.mud_tensile_strength, 0.0, low_inclusive=True)
        check_range("smooth_width", self.smooth_width, 0.0, low_inclusive=True)


def second_order_work(
    stress_increment: StressVector,
    strain_increment: StrainVector,
    min_stress_increment=0.0,
    min_strain_increment=0.0,
):
    """Normalised ``d2W = dsigma : deps / (|dsigma| |deps|)`` in [-1, 1], and whether it is
    defined (both norms above their minimum). Undefined values are NaN."""
    stress_size = stress_norm(stress_increment)
    strain_size = strain_norm(strain_increment)
    tested = (stress_size > min_stress_increment) & (strain_size > min_strain_increment)
    product = jnp.where(tested, stress_size * strain_size, 1.0)
    return jnp.where(tested, stress_increment @ strain_increment / product, jnp.nan), tested


def _at_apex(state: MaterialState, j_old):
    """Whether the start-of-step stress is the apex's: isotropic tension (``J`` zero to
    round-off, ``I > 0``) reached plastically (``eps_eq > 0``; the unloaded initial state
    has zero stress). With ``C = 0`` the apex is the zero stress and this never holds."""
    mean = trace(state.stress)
    return (mean > 0.0) & (j_old <= 1e-9 * mean) & (state.eps_eq > 0.0)


def _select(condition, if_true, if_false):
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), if_true, if_false)


def update(
    params: TransitionParams,
    state: MaterialState,
    strain_increment: StrainVector,
    dt,
    rotation=0.0,
) -> tuple[MaterialState, MaterialInfo]:
    """One step of the solid-fluid law at one material point (see :mod:`.state`)."""
    d2w, tested = second_order_work(
        state.stress_increment,
        state.strain_increment,
        params.min_stress_increment,
        params.min_strain_increment,
    )
    j_old = second_invariant(state.stress)
    torn = jnp.asarray(params.apex_fluidises) & _at_apex(state, j_old)
    phase = jnp.where(
        (state.phase == SOLID) & ((tested & (d2w < params.d2w_threshold)) | torn), FAILED, state.phase
    )
    allow_flow = (phase != REST) | jnp.asarray(params.refluidize)
    # A FAILED point fluidises on the stress at the START of the step (explicit, like the
    # second-order-work test): the law a point follows is then fixed within the step, so
    # the nonlinear iteration of the step sees a continuous map. Deciding it on the trial
    # stress of each iterate made points flip between Plasol and Bingham from one
    # iteration to the next and the iteration stall. Within the fluid law, flow and rest
    # are decided on the trial stress (the elastic-Bingham return is continuous there).
    use_fluid = (phase == FLUID) | (phase == REST) | ((phase == FAILED) & ((j_old > params.bingham.yield_stress) | torn))
    sharp = params.smooth_width == 0.0
    # The sharp model discards the solid response of a fluid point: no return map for it.
    solid, solid_info = plasol.update(
        params.plasol, state, strain_increment, dt, rotation, elastic_only=use_fluid & sharp
    )
    fluid, fluid_info = bingham.elastic_bingham_update(
        params.plasol.elastic,
        params.bingham,
        state,
        strain_increment,
        dt,
        rotation,
        allow_flow,
        params.mud_tensile_strength,
    )
    phase = jnp.where(use_fluid, jnp.where(fluid_info.yielding, FLUID, REST), phase).astype(jnp.int32)

    if sharp:
        new_state = _select(use_fluid, fluid, solid)
        info = _select(use_fluid, fluid_info, solid_info)
        failure = (phase != SOLID).astype(float)
    else:
        width = params.smooth_width
        failing = jnp.where(tested, jax.nn.sigmoid((params.d2w_threshold - d2w) / width), 0.0)
        failure = jnp.maximum(state.failure, failing)
        j_trial = second_invariant(solid.stress + solid_info.plastic_correction)
        s_o = params.bingham.yield_stress
        margin = (j_trial - s_o) / jnp.where(j_trial + s_o > 0.0, j_trial + s_o, 1.0)
        weight = failure * jax.nn.sigmoid(margin / width)
        blend = lambda a, b: (1.0 - weight) * a + weight * b  # noqa: E731
        info = eqx.tree_at(
            lambda i: (
                i.effective_viscosity,
                i.inverse_bulk_viscosity,
                i.history_stress,
                i.plastic_correction,
            ),
            solid_info,
            (
                blend(solid_info.effective_viscosity, fluid_info.effective_viscosity),
                blend(solid_info.inverse_bulk_viscosity, fluid_info.inverse_bulk_viscosity),
                blend(solid_info.history_stress, fluid_info.history_stress),
                blend(solid_info.plastic_correction, fluid_info.plastic_correction),
            ),
        )
        stress = info.stress_at(strain_increment / dt)
        new_state = eqx.tree_at(
            lambda s: (s.stress, s.stress_increment, s.plastic_strain, s.eps_eq, s.opening_strain),
            solid,
            (
                stress,
                stress - state.stress,
                blend(solid.plastic_strain, state.plastic_strain),
                blend(solid.eps_eq, state.eps_eq),
                blend(solid.opening_strain, fluid.opening_strain),
            ),
        )
    new_state = eqx.tree_at(lambda s: (s.phase, s.failure), new_state, (phase, failure))
    return new_state, info
