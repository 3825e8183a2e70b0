"""What a material point carries between steps, and what a law tells the solver.

Every law has the signature

    update(params, state, strain_increment, dt, rotation=0.0) -> (MaterialState, MaterialInfo)

for ONE material point (``jax.vmap`` it over particles):

- ``strain_increment``: (4,) engineering strain increment over the step ``[xx, yy, zz, 2xy]``
  (``tensors.strain_increment_and_rotation`` builds it from a velocity gradient);
- ``dt``: the step [s];
- ``rotation``: in-plane spin angle ``W_xy dt`` [rad] by which the old stress is rotated
  (Jaumann); 0 for paths without spin.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxlip.materials.tensors import VOIGT_IDENTITY, StrainVector, StressVector, deviator, trace

# Phase flags of model.md section 6 (the particle "state").
SOLID, FAILED, FLUID, REST = 0, 1, 2, 3


class MaterialState(eqx.Module):
    """History of one material point.

    Attributes:
        stress: total Cauchy stress ``[xx, yy, zz, xy]`` [Pa], tension positive.
        plastic_strain: accumulated plastic strain ``[xx, yy, zz, 2xy]`` [-].
        eps_eq: equivalent plastic strain ``integral sqrt(2/3 de_p : de_p)`` [-].
        phase: SOLID = 0, FAILED = 1, FLUID = 2, REST = 3 (int32).
        failure: failure indicator in [0, 1]; 0 or 1 in the sharp transition model, the
            running maximum of the sigmoid in the smooth one.
        stress_increment: total stress increment of the last step [Pa].
        strain_increment: total strain increment of the last step [-]. The pair feeds the
            explicit second-order-work test of the next step.
        opening_strain: ``eps_o >= 0`` [-], the volumetric strain of the voids opened at the
            tension cut-off (:mod:`.tension`): FLUID / REST at ``mud_tensile_strength``,
            SOLID / FAILED at the apex of the Plasol cone. Not part of ``plastic_strain``.
    """

    stress: StressVector
    plastic_strain: StrainVector
    eps_eq: Float[Array, ""]
    phase: Int[Array, ""]
    failure: Float[Array, ""]
    stress_increment: StressVector
    strain_increment: StrainVector
    opening_strain: Float[Array, ""]

    @classmethod
    def initial(cls, stress=None) -> "MaterialState":
        """A virgin SOLID point at ``stress`` (default zero) [Pa]."""
        zeros = jnp.zeros(4)
        return cls(
            stress=zeros if stress is None else jnp.asarray(stress, dtype=float),
            plastic_strain=zeros,
            eps_eq=jnp.zeros(()),
            phase=jnp.asarray(SOLID, dtype=jnp.int32),
            failure=jnp.zeros(()),
            stress_increment=zeros,
            strain_increment=zeros,
            opening_strain=jnp.zeros(()),
        )


def advance(old: MaterialState, stress: StressVector, strain_increment: StrainVector, **changes):
    """``old`` moved to ``stress`` after ``strain_increment``, with the step increments recorded.

    ``changes`` sets any other field (``plastic_strain``, ``eps_eq``, ``phase``, ``failure``,
    ``opening_strain``).
    """
    strain_increment = jnp.asarray(strain_increment, dtype=float)
    fields = dict(
        stress=stress,
        stress_increment=stress - old.stress,
        strain_increment=strain_increment,
    )
    fields.update(changes)
    return eqx.tree_at(
        lambda s: [getattr(s, name) for name in fields], old, list(fields.values())
    )


class MaterialInfo(eqx.Module):
    """What the FEM solve needs from a law at one point, after its update.

    The new stress splits, for the strain rate ``d = strain_increment / dt`` of the step, as

        stress = 2 effective_viscosity dev(d) + tr(d) / inverse_bulk_viscosity * 1
                 + history_stress - plastic_correction

    (see :meth:`stress_at`). The solver puts the first two terms in its matrices and the
    last two on the right-hand side as forces ``-div(history)`` and ``+div(correction)``.

    Attributes:
        effective_viscosity: ``eta_eff`` [Pa s] (secant for nonlinear laws).
        inverse_bulk_viscosity: ``1 / (K dt_e)`` [1/(Pa s)], the continuity block
            ``-area / (K dt)``; 0 for an incompressible point, whose pressure the solve
            decides (the law then carries the old pressure unchanged).
        history_stress: the part of the stress not proportional to ``d`` [Pa].
        plastic_correction: trial minus returned stress [Pa]: Plasol's return, and the
            isotropic part that the tension cut-off removes or (closing a gap) adds in
            FLUID / REST (:mod:`.tension`); 0 otherwise.
        yielding: a plastic return (Plasol) or viscous flow (Bingham) happened.
        converged: the local solve met its tolerance (always True for explicit laws).
        iterations: local Newton iterations used (0 for explicit laws).
    """

    effective_viscosity: Float[Array, ""]
    inverse_bulk_viscosity: Float[Array, ""]
    history_stress: StressVector
    plastic_correction: StressVector
    yielding: Bool[Array, ""]
    converged: Bool[Array, ""]
    iterations: Int[Array, ""]

    def stress_at(self, strain_rate: StrainVector) -> StressVector:
        """The stress the split above gives for ``strain_rate`` [1/s] (engineering shear)."""
        rate = deviator(strain_rate) * jnp.array([1.0, 1.0, 1.0, 0.5])
        compressible = self.inverse_bulk_viscosity > 0.0
        bulk = jnp.where(
            compressible,
            trace(strain_rate) / jnp.where(compressible, self.inverse_bulk_viscosity, 1.0),
            0.0,
        )
        return (
            2.0 * self.effective_viscosity * rate
            + bulk * VOIGT_IDENTITY
            + self.history_stress
            - self.plastic_correction
        )


def explicit_info(effective_viscosity, inverse_bulk_viscosity, history_stress, yielding=False):
    """``MaterialInfo`` of a law without a local solve or plastic correction."""
    return MaterialInfo(
        effective_viscosity=jnp.asarray(effective_viscosity, dtype=float),
        inverse_bulk_viscosity=jnp.asarray(inverse_bulk_viscosity, dtype=float),
        history_stress=history_stress,
        plastic_correction=jnp.zeros(4),
        yielding=jnp.asarray(yielding),
        converged=jnp.asarray(True),
        iterations=jnp.asarray(0, dtype=jnp.int32),
    )
