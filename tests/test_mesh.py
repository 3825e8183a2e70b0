import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.mesh import Mesh, gather_grid, scatter_grid


def test_numbering_and_boundaries():
    mesh = Mesh(4, 3, lx=2.0, ly=1.5, x0=-1.0, y0=0.5)
    xy = np.asarray(mesh.node_coordinates())
    assert xy.shape == (20, 2)
    np.testing.assert_allclose(xy[mesh.node_index(4, 3)], [1.0, 2.0])
    corners = np.asarray(mesh.element_nodes())[mesh.nx + 1]  # element (1, 1)
    np.testing.assert_allclose(xy[corners], [[-0.5, 1.0], [0.0, 1.0], [0.0, 1.5], [-0.5, 1.5]])
    np.testing.assert_allclose(xy[mesh.boundary_nodes("left"), 0], -1.0)
    np.testing.assert_allclose(xy[mesh.boundary_nodes("top"), 1], 2.0)
    assert len(mesh.boundary_nodes("bottom")) == mesh.nx + 1
    with pytest.raises(ValueError, match="boundary name"):
        mesh.boundary_nodes("front")
    base = mesh.nodes_in_box(-0.5, 0.0, 0.5, 0.5)  # an obstacle base: nodes on y = 0.5, -0.5 <= x <= 0
    np.testing.assert_allclose(xy[base], [[-0.5, 0.5], [0.0, 0.5]])


def test_locate_round_trip_and_outside_flag():
    mesh = Mesh(6, 4, lx=3.0, ly=2.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform([0, 0], [3, 2], size=(200, 2))
    pts = np.vstack([pts, [[3.0, 2.0], [0.0, 0.0], [3.5, 1.0]]])
    element, local, inside = mesh.locate(jnp.asarray(pts))
    assert bool(jnp.all(inside[:-1])) and not bool(inside[-1])
    assert float(jnp.max(jnp.abs(local[:-1]))) <= 1.0 + 1e-12
    np.testing.assert_allclose(mesh.to_physical(element[:-1], local[:-1]), pts[:-1], atol=1e-14)
    with pytest.raises(Exception, match="outside the box"):
        mesh.locate_or_raise(jnp.asarray(pts))


def test_invalid_mesh_parameters_named():
    with pytest.raises(ValueError, match="nx=0"):
        Mesh(0, 3)
    with pytest.raises(ValueError, match="ly=-1"):
        Mesh(2, 3, ly=-1.0)


def test_scatter_is_transpose_of_gather():
    rng = np.random.default_rng(2)
    grid = jnp.asarray(rng.normal(size=(4, 6, 2)))
    elem = jnp.asarray(rng.normal(size=(3, 5, 4, 2)))
    lhs = jnp.vdot(gather_grid(grid), elem)
    rhs = jnp.vdot(grid, scatter_grid(elem))
    assert abs(float(lhs - rhs)) < 1e-12 * float(jnp.abs(lhs))
