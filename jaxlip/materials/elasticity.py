"""Isotropic linear elasticity: the parameters every solid law shares."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxlip.materials.validation import check_range


class ElasticParams(eqx.Module):
    """Isotropic elastic constants.

    Attributes:
        youngs_modulus: ``E`` [Pa], > 0.
        poisson_ratio: ``nu`` [-], in (-1, 0.5).
    """

    youngs_modulus: float = 5e6
    poisson_ratio: float = 0.29

    def __check_init__(self):
        check_range("youngs_modulus", self.youngs_modulus, 0.0)
        check_range("poisson_ratio", self.poisson_ratio, -1.0, 0.5)

    @property
    def shear_modulus(self) -> Float[Array, ""]:
        """``G = E / (2 (1 + nu))`` [Pa]."""
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def bulk_modulus(self) -> Float[Array, ""]:
        """``K = E / (3 (1 - 2 nu))`` [Pa]."""
        return self.youngs_modulus / (3.0 * (1.0 - 2.0 * self.poisson_ratio))

    def stiffness(self) -> Float[Array, "4 4"]:
        """Stiffness ``D`` with ``dsigma = D @ deps`` (stress and engineering strain vectors).

        It is the 3-D isotropic stiffness restricted to ``[xx, yy, zz, xy]``: under plane
        strain the zz strain increment is zero and ``D`` gives the out-of-plane stress.
        """
        g = self.shear_modulus
        lame = self.bulk_modulus - 2.0 * g / 3.0
        normal = lame * jnp.ones((3, 3)) + 2.0 * g * jnp.eye(3)
        return jnp.zeros((4, 4)).at[:3, :3].set(normal).at[3, 3].set(g)
