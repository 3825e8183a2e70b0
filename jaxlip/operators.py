"""Element operators of the Q1-P0 Stokes problem, assembled from particle data.

The viscous operator is stored per element as six weighted moments of the viscosity,
``M = sum_p w_p eta_p [1, xi, eta, xi^2, xi eta, eta^2]`` (units Pa s m^2). On a
rectangle the strain-rate matrix is affine in the local coordinates,
``B = B0 + xi Bxi + eta Beta``, so the element matrix is exactly

    K_e = sum_ij H_ij B_i^T D B_j,   H = [[M1, Mxi, Meta], [Mxi, Mxixi, Mxieta], [Meta, Mxieta, Metaeta]]

with ``D`` the deviatoric plane-strain operator (``fem.DEVIATORIC``). Six numbers per
element instead of 64 cut the memory traffic of the fine-level matrix-vector product,
which bounds its speed at large sizes. The divergence operator and pressure mass depend
on geometry only and use exact Gauss quadrature (``fem.divergence_vector``).

Sign conventions: momentum ``K u + G p = f`` and continuity ``G^T u + C p = h`` with
``G = -int div(N) dA`` per element and ``C = -area * c`` (``c >= 0`` the element's mean
compressibility, ``1/(K dt)`` for an elastic bulk or ``1/eta_bulk`` for the air).
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import fem
from .mesh import Mesh, gather_grid, scatter_grid
from .quadrature import monomials

# Index of each entry of the 3x3 moment matrix H in the moment vector.
_H_INDEX = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


def _segment_sum(values, element, mesh: Mesh):
    return jax.ops.segment_sum(values, element, num_segments=mesh.n_elements)


def _nodal_forces(mesh: Mesh, contributions, element) -> Float[Array, "n_nodes 2"]:
    """Sum per-particle element-dof contributions ``(n, 8)`` into nodal forces ``(n_nodes, 2)``."""
    per_element = _segment_sum(contributions.reshape(-1, 8), element, mesh).reshape(mesh.ny, mesh.nx, 4, 2)
    return mesh.from_grid(scatter_grid(per_element))


def viscous_moments(
    mesh: Mesh,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    weights: Float[Array, " n"],
    viscosity: Float[Array, " n"],
) -> Float[Array, "n_elements 6"]:
    """Weighted viscosity moments per element [Pa s m^2] from particles."""
    return _segment_sum((weights * viscosity)[:, None] * monomials(local), element, mesh)


def element_viscosity(mesh: Mesh, moments: Float[Array, "n_elements 6"]) -> Float[Array, " n_elements"]:
    """Area-averaged viscosity per element [Pa s]."""
    return moments[:, 0] / mesh.element_area


def element_matrices(mesh: Mesh, moments: Float[Array, "n_elements 6"]) -> Float[Array, "n_elements 8 8"]:
    """Dense 8x8 viscous element matrices [Pa s] (for multigrid levels and assembly)."""
    b = fem.strain_rate_matrices(mesh.hx, mesh.hy)
    blocks = np.einsum("iks,kl,jlt->ijst", b, fem.DEVIATORIC, b)  # B_i^T D B_j
    h = moments[:, _H_INDEX]  # (n_elements, 3, 3)
    return jnp.einsum("eij,ijst->est", h, blocks)


def apply_viscous(
    mesh: Mesh, moments: Float[Array, "n_elements 6"], u_grid: Float[Array, "ny1 nx1 2"]
) -> Float[Array, "ny1 nx1 2"]:
    """``K u`` from the moments, without forming element matrices (units N/m)."""
    b = jnp.asarray(fem.strain_rate_matrices(mesh.hx, mesh.hy))
    ue = gather_grid(u_grid).reshape(mesh.ny, mesh.nx, 8)
    strain = jnp.einsum("iks,yxs->yxik", b, ue)  # (ny, nx, 3 terms, 3 components)
    h = moments[:, _H_INDEX].reshape(mesh.ny, mesh.nx, 3, 3)
    stress = jnp.einsum("yxij,yxjk,lk->yxil", h, strain, jnp.asarray(fem.DEVIATORIC))
    ye = jnp.einsum("iks,yxik->yxs", b, stress)
    return scatter_grid(ye.reshape(mesh.ny, mesh.nx, 4, 2))


def body_force(
    mesh: Mesh,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    weights: Float[Array, " n"],
    force_density: Float[Array, "n 2"],
) -> Float[Array, "n_nodes 2"]:
    """Nodal forces ``f_a = sum_p w_p N_a(x_p) b_p`` [N/m] of a body force density ``b`` [N/m^3]."""
    n = fem.shape_functions(local)  # (n, 4)
    contributions = weights[:, None, None] * n[:, :, None] * force_density[:, None, :]
    return _nodal_forces(mesh, contributions, element)


def stress_force(
    mesh: Mesh,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    weights: Float[Array, " n"],
    stress: Float[Array, "n 3"],
) -> Float[Array, "n_nodes 2"]:
    """Nodal forces ``-sum_p w_p B^T sigma_p`` [N/m] of a stress field ``[xx, yy, xy]`` [Pa].

    This is the weak form of ``div(sigma)``: it moves known stresses (elastic history,
    plastic corrections) to the right-hand side.
    """
    bmat = fem.strain_rate_matrix(local, mesh.hx, mesh.hy)  # (n, 3, 8)
    contributions = -weights[:, None] * jnp.einsum("nks,nk->ns", bmat, stress)
    return _nodal_forces(mesh, contributions, element)


def lumped_mass(
    mesh: Mesh, element: Int[Array, " n"], local: Float[Array, "n 2"], weights: Float[Array, " n"], density: Float[Array, " n"]
) -> Float[Array, "n_elements 4"]:
    """Row-sum lumped mass per element corner, ``m_ea = sum_p w_p rho_p N_a(x_p)`` [kg/m].

    Lumped (diagonal) rather than consistent: added to the velocity block it keeps the
    block's structure, and with the body-force-like right-hand side ``sum_p w_p rho_p N_a
    u_p`` a uniform particle velocity gives the same nodal velocity.
    """
    return _segment_sum((weights * density)[:, None] * fem.shape_functions(local), element, mesh)


def lumped_mass_matrices(inertia: Float[Array, "n_elements 4"]) -> Float[Array, "n_elements 8 8"]:
    """The diagonal 8x8 element matrices of per-corner coefficients (both components)."""
    return jax.vmap(jnp.diag)(jnp.repeat(inertia, 2, axis=-1))


def apply_lumped_mass(mesh: Mesh, inertia: Float[Array, "n_elements 4"], u_grid: Float[Array, "ny1 nx1 2"]) -> Float[Array, "ny1 nx1 2"]:
    """``M u`` of per-corner lumped coefficients (units of ``inertia`` times those of ``u``)."""
    return scatter_grid(inertia.reshape(mesh.ny, mesh.nx, 4, 1)) * u_grid


def element_compressibility(
    mesh: Mesh, element: Int[Array, " n"], weights: Float[Array, " n"], compressibility: Float[Array, " n"]
) -> Float[Array, " n_elements"]:
    """Area-averaged compressibility ``c`` per element from particles (``1/(K dt)``, ``1/eta_bulk``) [1/(Pa s)]."""
    return _segment_sum(weights * compressibility, element, mesh) / mesh.element_area


def apply_gradient(mesh: Mesh, pressure: Float[Array, " n_elements"]) -> Float[Array, "ny1 nx1 2"]:
    """``G p``: nodal forces of an element pressure field [N/m]."""
    g = jnp.asarray(fem.divergence_vector(mesh.hx, mesh.hy))
    ye = pressure.reshape(mesh.ny, mesh.nx, 1) * g
    return scatter_grid(ye.reshape(mesh.ny, mesh.nx, 4, 2))


def _per_element_divergence(mesh: Mesh, u_grid: Float[Array, "ny1 nx1 2"], transform) -> Float[Array, " n_elements"]:
    g = transform(jnp.asarray(fem.divergence_vector(mesh.hx, mesh.hy)))
    ue = transform(gather_grid(u_grid)).reshape(mesh.ny, mesh.nx, 8)
    return (ue @ g).reshape(mesh.n_elements)


def apply_divergence(mesh: Mesh, u_grid: Float[Array, "ny1 nx1 2"]) -> Float[Array, " n_elements"]:
    """``G^T u = -int_e div(u) dA`` per element [m^2/s]."""
    return _per_element_divergence(mesh, u_grid, lambda a: a)


def divergence_magnitude(mesh: Mesh, u_grid: Float[Array, "ny1 nx1 2"]) -> Float[Array, " n_elements"]:
    """``|G^T| |u|`` per element [m^2/s]: the size of the terms that ``apply_divergence`` sums,
    the scale against which its (possibly cancelling) result is small or not."""
    return _per_element_divergence(mesh, u_grid, jnp.abs)


# Nodal-stencil form of an assembled Q1 operator. On a structured grid each node couples
# to its 3 x 3 neighbourhood, so ``K u`` is nine shifted multiply-adds of 2 x 2 blocks,
# which XLA fuses into one pass (several times faster than gather-einsum-scatter at
# large sizes). ``stencil[dj + 1, di + 1, j, i]`` couples node (i, j) to node (i+di, j+dj).

_CORNER_OFFSETS = ((0, 0), (1, 0), (1, 1), (0, 1))  # (di, dj) of the local nodes


def element_matrices_to_stencil(matrices: Float[Array, "ny nx 8 8"]) -> Float[Array, "3 3 ny1 nx1 2 2"]:
    """Assemble element matrices into the nodal 3 x 3 block stencil (exact, linear)."""
    ny, nx = matrices.shape[:2]
    blocks = matrices.reshape(ny, nx, 4, 2, 4, 2)
    stencil = [[0.0] * 3 for _ in range(3)]
    for a, (ia, ja) in enumerate(_CORNER_OFFSETS):
        for b, (ib, jb) in enumerate(_CORNER_OFFSETS):
            block = jnp.pad(blocks[:, :, a, :, b, :], ((ja, 1 - ja), (ia, 1 - ia), (0, 0), (0, 0)))
            stencil[jb - ja + 1][ib - ia + 1] = stencil[jb - ja + 1][ib - ia + 1] + block
    return jnp.stack([jnp.stack(row) for row in stencil])


def apply_stencil(stencil: Float[Array, "3 3 ny1 nx1 2 2"], u_grid: Float[Array, "ny1 nx1 2"]) -> Float[Array, "ny1 nx1 2"]:
    """``K u`` from the nodal stencil (units of the stencil times those of ``u``)."""
    ny1, nx1 = u_grid.shape[:2]
    padded = jnp.pad(u_grid, ((1, 1), (1, 1), (0, 0)))
    out_x, out_y = 0.0, 0.0
    for dj in range(3):
        for di in range(3):
            shifted = padded[dj : dj + ny1, di : di + nx1]
            s = stencil[dj, di]
            out_x = out_x + s[..., 0, 0] * shifted[..., 0] + s[..., 0, 1] * shifted[..., 1]
            out_y = out_y + s[..., 1, 0] * shifted[..., 0] + s[..., 1, 1] * shifted[..., 1]
    return jnp.stack([out_x, out_y], axis=-1)
