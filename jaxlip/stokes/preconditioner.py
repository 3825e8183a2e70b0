"""The block upper-triangular preconditioner of the Stokes saddle point, for GMRES on
operators near it (Newton's Jacobian of the nonlinear step)."""

import equinox as eqx
import jax
from jaxtyping import Array, Float

from ..boundary import BoundaryConditions
from ..mesh import Mesh
from .multigrid import Multigrid
from .settings import StokesSettings
from .system import SaddlePoint, blocks


class BlockPreconditioner(eqx.Module):
    """Block upper-triangular approximate inverse of the saddle point, for GMRES.

    ``[[A, G], [0, -S]]^-1`` with one V-cycle for ``A^-1`` and the diagonal pressure
    scaling of the Schur solvers for ``S^-1`` (``S = G^T A^-1 G - C``): where both were
    exact the preconditioned operator would have the single eigenvalue 1, so a Krylov
    method on a non-symmetric operator near the saddle point (Newton's Jacobian of the
    nonlinear step) needs few products. ``transposed`` applies the transpose (lower
    triangular), for adjoint solves; the V-cycle and the scaling are symmetric. Carries
    no derivatives.
    """

    system: SaddlePoint
    multigrid: Multigrid
    pressure_scale: Float[Array, " n_elements"]
    transposed: bool = eqx.field(static=True, default=False)

    def _scale(self, rp):
        return self.system.project(self.pressure_scale * self.system.project(rp))

    def __call__(
        self, r: tuple[Float[Array, "ny1 nx1 2"], Float[Array, " n_elements"]]
    ) -> tuple[Float[Array, "ny1 nx1 2"], Float[Array, " n_elements"]]:
        ru, rp = r
        if self.transposed:
            u = self.multigrid(ru)
            return u, -self._scale(rp - self.system.apply_gt(u))
        p = -self._scale(rp)
        return self.multigrid(ru - self.system.apply_g(p)), p

    def transpose(self) -> "BlockPreconditioner":
        return BlockPreconditioner(self.system, self.multigrid, self.pressure_scale, not self.transposed)


def block_preconditioner(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"] | None = None,
    settings: StokesSettings = StokesSettings(),
    remove_pressure_mean: bool = False,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> BlockPreconditioner:
    """The ``BlockPreconditioner`` of one set of element data (arguments as ``solve_stokes``),
    acting on the free dofs (grid arrays) and element pressures."""
    system, multigrid, pressure_scale = blocks(
        mesh, bc, moments, compressibility, settings, remove_pressure_mean, inertia
    )
    return jax.lax.stop_gradient(BlockPreconditioner(system, multigrid, pressure_scale))
