import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import operators, quadrature
from jaxlip.boundary import BoundaryConditions
from jaxlip.mesh import Mesh
from jaxlip.stokes.multigrid import build_multigrid, galerkin_coarsen, prolong


def _assembled(mesh, matrices):
    """Global matrix from element matrices (dense, small meshes only)."""
    n = 2 * mesh.n_nodes
    stencil = operators.element_matrices_to_stencil(matrices)
    basis = jnp.eye(n).reshape(n, mesh.ny + 1, mesh.nx + 1, 2)
    return jax.vmap(lambda e: operators.apply_stencil(stencil, e).ravel())(basis).T


def test_element_galerkin_equals_global_ptkp():
    fine = Mesh(4, 6)
    rng = np.random.default_rng(0)
    element, local, weights = quadrature.gauss_points(fine)
    viscosity = jnp.asarray(10.0 ** rng.uniform(-3, 3, element.shape))

    @jax.jit  # one program instead of many small eager ones
    def both(viscosity):
        matrices = operators.element_matrices(fine, operators.viscous_moments(fine, element, local, weights, viscosity))
        matrices = matrices.reshape(fine.ny, fine.nx, 8, 8)
        coarse = fine.coarsen()
        n_coarse = 2 * coarse.n_nodes
        basis = jnp.eye(n_coarse).reshape(n_coarse, coarse.ny + 1, coarse.nx + 1, 2)
        p = jax.vmap(lambda e: prolong(e).ravel())(basis).T  # (fine dofs, coarse dofs)
        return p.T @ _assembled(fine, matrices) @ p, _assembled(coarse, galerkin_coarsen(matrices))

    expected, got = both(viscosity)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12 * float(jnp.abs(expected).max()))


def _hierarchy(mesh, **options):
    """The multigrid of a unit-viscosity free-slip box, traced only: its levels' meshes
    are static, and a refused hierarchy raises while tracing."""

    def build():
        element, local, weights = quadrature.gauss_points(mesh)
        moments = operators.viscous_moments(mesh, element, local, weights, jnp.ones(element.shape))
        bc = BoundaryConditions.none(mesh).free_slip(mesh, "left", "right", "bottom", "top")
        return build_multigrid(mesh, bc, operators.element_matrices(mesh, moments), **options)

    return eqx.filter_eval_shape(build)


def test_hierarchy_depth_for_non_power_of_two_counts():
    mg = _hierarchy(Mesh(72, 48, lx=3.6, ly=2.4))
    assert [(lv.mesh.nx, lv.mesh.ny) for lv in mg.levels] == [(72, 48), (36, 24), (18, 12), (9, 6)]


def test_vcycle_is_symmetric_and_reduces_error():
    mesh = Mesh(16, 16)
    element, local, weights = quadrature.gauss_points(mesh)
    rng = np.random.default_rng(1)
    viscosity = jnp.asarray(np.where(np.asarray(mesh.to_physical(element, local))[:, 0] < 0.5, 1.0, 1e4))
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "bottom").free_slip(mesh, "left", "right")
    free = bc.free_mask(mesh)
    a = jnp.asarray(rng.normal(size=free.shape)) * free
    b = jnp.asarray(rng.normal(size=free.shape)) * free

    @jax.jit  # one program instead of many small eager ones
    def check(viscosity, a, b):
        matrices = operators.element_matrices(mesh, operators.viscous_moments(mesh, element, local, weights, viscosity))
        mg = build_multigrid(mesh, bc, matrices)
        # Error propagation of one cycle on the fine operator: I - M A must contract strongly.
        e = a
        for _ in range(3):
            e = e - mg(mg.levels[0].apply(e))
        return jnp.vdot(mg(a), b), jnp.vdot(a, mg(b)), jnp.linalg.norm(e)

    lhs, rhs, error = (float(x) for x in check(viscosity, a, b))
    assert abs(lhs - rhs) < 1e-10 * abs(lhs)
    assert error < 0.05 * float(jnp.linalg.norm(a))


def test_too_coarse_hierarchy_is_refused():
    with pytest.raises(ValueError, match="max_coarse_dofs"):
        _hierarchy(Mesh(81, 81), max_coarse_dofs=5000)
