"""Boundary conditions: periodicity, prescribed velocities and reaction forces (exact 1-D flows)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import operators, quadrature
from jaxlip.boundary import BoundaryConditions, reaction_forces
from jaxlip.mesh import Mesh
from jaxlip.stokes import StokesSettings, residual_forces, solve_stokes

SETTINGS = StokesSettings(rtol=1e-12, inner_rtol=1e-13)


def _uniform(mesh, viscosity, force_density):
    element, local, weights = quadrature.gauss_points(mesh)
    n = element.shape[0]
    moments = operators.viscous_moments(mesh, element, local, weights, jnp.full(n, viscosity))
    force = operators.body_force(mesh, element, local, weights, jnp.tile(jnp.asarray(force_density), (n, 1)))
    return moments, force


def test_periodic_poiseuille_is_nodally_exact():
    # Q1 reproduces 1-D Poiseuille flow exactly at the nodes (u = f y (H - y) / (2 eta)).
    mesh = Mesh(4, 16, lx=0.5, ly=2.0)
    eta, f = 3.0, 1.5
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom", "top")
    moments, force = _uniform(mesh, eta, [f, 0.0])
    s = solve_stokes(mesh, bc, moments, force, settings=SETTINGS)
    y = np.asarray(mesh.node_coordinates())[:, 1]
    exact = f * y * (mesh.ly - y) / (2 * eta)
    np.testing.assert_allclose(s.velocity[:, 0], exact, atol=1e-10 * exact.max())
    np.testing.assert_allclose(s.velocity[:, 1], 0.0, atol=1e-10 * exact.max())
    # A^{-1} f is already divergence-free here: the pressure CG must stop at once rather than
    # iterate on rounding noise (it did, and diverged, on some CPUs).
    assert int(s.outer_iterations) <= 1
    assert float(s.momentum_residual) < 1e-12 and float(s.continuity_residual) < 1e-12


def test_couette_prescribed_velocity_and_reactions():
    mesh = Mesh(4, 8, lx=1.0, ly=0.5)
    eta, speed = 2.0, 0.3
    bc = (
        BoundaryConditions.none(mesh, periodic_x=True)
        .no_slip(mesh, "bottom")
        .no_slip(mesh, "top", velocity=(speed, 0.0))
    )
    moments, force = _uniform(mesh, eta, [0.0, 0.0])
    s = solve_stokes(mesh, bc, moments, force, settings=SETTINGS)
    y = np.asarray(mesh.node_coordinates())[:, 1]
    np.testing.assert_allclose(s.velocity[:, 0], speed * y / mesh.ly, atol=1e-11)
    # Residuals relative to the stresses (the wall's reactions), not to the free rows of K u,
    # which cancel in a linear shear profile.
    assert float(s.momentum_residual) < 1e-12 and float(s.continuity_residual) < 1e-12
    reactions = reaction_forces(mesh, bc, residual_forces(mesh, bc, moments, force, s))
    shear = eta * speed / mesh.ly  # Pa; the plate drags the fluid forward
    top = mesh.boundary_nodes("top")[:-1]  # the periodic slave column is folded into the master
    bottom = mesh.boundary_nodes("bottom")[:-1]
    np.testing.assert_allclose(float(jnp.sum(reactions[top, 0])), shear * mesh.lx, rtol=1e-10)
    np.testing.assert_allclose(float(jnp.sum(reactions[bottom, 0])), -shear * mesh.lx, rtol=1e-10)
    interior = np.setdiff1d(np.arange(mesh.n_nodes), np.concatenate([mesh.boundary_nodes("top"), mesh.boundary_nodes("bottom")]))
    assert float(jnp.max(jnp.abs(reactions[interior]))) < 1e-10 * shear


def test_reactions_balance_body_force_in_a_closed_box():
    mesh = Mesh(8, 8)
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "left", "right", "bottom", "top")
    moments, force = _uniform(mesh, 1.0, [0.3, -1.0])
    s = solve_stokes(mesh, bc, moments, force, settings=SETTINGS)
    reactions = residual_forces(mesh, bc, moments, force, s)
    total_body = jnp.sum(force, axis=0)  # N/m
    np.testing.assert_allclose(jnp.sum(reactions, axis=0), -total_body, rtol=1e-10)


def test_wall_condition_on_periodic_direction_is_refused():
    mesh = Mesh(4, 4)
    with pytest.raises(ValueError, match="periodic"):
        BoundaryConditions.none(mesh, periodic_x=True).free_slip(mesh, "left")
    with pytest.raises(ValueError, match="components"):
        BoundaryConditions.none(mesh).fix([0], components=2)
    with pytest.raises(ValueError, match="node indices"):
        BoundaryConditions.none(mesh).fix([mesh.n_nodes])
