"""The mudflow's kind of Stokes system, without its history: an elastic block in air.

The first elastic step of model.md section 7's soil square (1 x 1 m in a 3.6 x 2.4 m box,
no-slip left wall, free slip elsewhere, gravity tilted by the 27 degree slope, no
obstacle), written directly as one Stokes solve: the soil has the Maxwell viscosity
``G dt`` and compressibility ``1 / (K dt)`` of a ``dt = 0.01 s`` step, the air 0.01 Pa s
and ``1 / eta_bulk = 100 / (Pa s)``. It is what makes the Schur-complement CG slow in the
mudflow (tens of outer iterations against SolCx's four, growing with the mesh; see
docs/stokes.md), so it is the test and benchmark problem for the choice of solver.
"""

import jax
import jax.numpy as jnp
import numpy as np

from .. import operators, quadrature
from ..boundary import BoundaryConditions
from ..materials.elasticity import ElasticParams
from ..mesh import Mesh


def block_in_air(mesh: Mesh, dt: float = 0.01):
    """``(bc, solve_inputs)`` on ``mesh`` (the seed's box is ``Mesh(nx, ny, 3.6, 2.4)``).

    ``solve_inputs(eta)`` gives ``(moments, force, compressibility)`` of ``solve_stokes``
    for a soil viscosity ``eta`` [Pa s] (differentiable; the seed's is
    ``default_soil_viscosity(dt)``). The soil is the square ``x, y < 1 m`` (element-aligned
    where 1 m is a multiple of the element size), its unit weight 16 kN/m^3; ``dt`` [s].
    """
    if not (mesh.x0 == 0.0 and mesh.y0 == 0.0 and mesh.lx > 1.0 and mesh.ly > 1.0):
        raise ValueError(f"block_in_air: the 1 x 1 m soil needs a box from (0, 0) larger than it, got {mesh}")
    element, local, weights = quadrature.gauss_points(mesh)
    xy = mesh.to_physical(element, local)
    soil = (xy[:, 0] < 1.0) & (xy[:, 1] < 1.0)
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "left").free_slip(mesh, "bottom", "right", "top")
    slope = np.deg2rad(27.0)
    rho_g = 16e3 * jnp.array([np.sin(slope), -np.cos(slope)])
    bulk = float(ElasticParams(youngs_modulus=5e6, poisson_ratio=0.29).bulk_modulus)
    per_point_c = jnp.where(soil, 1.0 / (bulk * dt), 1.0 / 1e-2)
    compressibility = jax.ops.segment_sum(weights * per_point_c, element, mesh.n_elements) / mesh.element_area

    def solve_inputs(soil_viscosity):
        eta = jnp.where(soil, soil_viscosity, 1e-2)
        moments = operators.viscous_moments(mesh, element, local, weights, eta)
        force = operators.body_force(mesh, element, local, weights, jnp.where(soil[:, None], rho_g, 0.0))
        return moments, force, compressibility

    return bc, solve_inputs


def default_soil_viscosity(dt: float = 0.01) -> float:
    """The seed soil's Maxwell viscosity ``G dt`` [Pa s] (E = 5 MPa, nu = 0.29)."""
    return float(ElasticParams(youngs_modulus=5e6, poisson_ratio=0.29).shear_modulus) * dt
