"""Boundary conditions: periodicity, prescribed velocities and reaction forces (exact 1-D flows)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import operators, quadrature
from jaxlip.boundary import BoundaryConditions, reaction_forces
from jaxlip.mesh import Mesh
from jaxlip.stokes import SchurComplementCG, StokesSettings, residual_forces, solve_stokes

SETTINGS = StokesSettings(solver=SchurComplementCG(rtol=1e-12, inner_rtol=1e-13))


def _uniform(mesh, bc, viscosity, force_density, **options):
    """A uniform fluid's viscous moments and body force on ``mesh``, and its Stokes solution;
    one compiled program instead of many small eager ones."""

    @jax.jit
    def build_and_solve(viscosity, force_density):
        element, local, weights = quadrature.gauss_points(mesh)
        n = element.shape[0]
        moments = operators.viscous_moments(mesh, element, local, weights, jnp.full(n, viscosity))
        force = operators.body_force(mesh, element, local, weights, jnp.tile(force_density, (n, 1)))
        return moments, force, solve_stokes(mesh, bc, moments, force, settings=SETTINGS, **options)

    return build_and_solve(jnp.asarray(viscosity, float), jnp.asarray(force_density, float))


def test_periodic_poiseuille_is_nodally_exact():
    # Q1 reproduces 1-D Poiseuille flow exactly at the nodes (u = f y (H - y) / (2 eta)).
    mesh = Mesh(4, 16, lx=0.5, ly=2.0)
    eta, f = 3.0, 1.5
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom", "top")
    _, _, s = _uniform(mesh, bc, eta, [f, 0.0])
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
    moments, force, s = _uniform(mesh, bc, eta, [0.0, 0.0])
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


RHO_G, ETA, COLUMN = 1.6e4, 1e3, Mesh(6, 10, lx=0.6, ly=1.5)  # N/m^3, Pa s, 0.6 m x 1.5 m


def _column_at_rest():
    """A viscous column in a box with free-slip sides and base and an open top, under gravity."""
    mesh = COLUMN
    bc = BoundaryConditions.none(mesh).free_slip(mesh, "left", "right", "bottom")
    moments, force, s = _uniform(mesh, bc, ETA, [0.0, -RHO_G], remove_pressure_mean=False)
    return mesh, bc, moments, force, s


def _hydrostatic_errors(mesh, bc, moments, force, s):
    """Errors of the state at rest relative to rho g H (velocity: to rho g H^2 / eta), element
    pressure against rho g (H - y), and the nodal reactions against the hydrostatic loads."""
    height, scale = mesh.ly, RHO_G * mesh.ly
    residual = residual_forces(mesh, bc, moments, force, s)
    reactions = np.asarray(reaction_forces(mesh, bc, residual))
    xy = np.asarray(mesh.node_coordinates())
    # Base: the column's weight rho g H over each node's share of the width (half at the corners).
    share_x = np.where(np.isin(xy[:, 0], [0.0, mesh.lx]), mesh.hx / 2, mesh.hx)
    bottom = mesh.boundary_nodes("bottom")
    base = np.abs(reactions[bottom, 1] - scale * share_x[bottom]).max() / (scale * mesh.hx)
    # Walls: int p N dy with the P0 pressure, rho g (H - y_c) hy / 2 from each element beside
    # the node; the walls push inwards, together rho g H^2 / 2 (exact: p is linear in y).
    wall_load = np.zeros(mesh.n_nodes)
    for side in (-0.5, 0.5):
        centre = xy[:, 1] + side * mesh.hy
        inside = (centre > 0.0) & (centre < height)
        wall_load += np.where(inside, RHO_G * (height - centre) * mesh.hy / 2, 0.0)
    left, right = mesh.boundary_nodes("left"), mesh.boundary_nodes("right")
    walls = max(
        np.abs(reactions[left, 0] - wall_load[left]).max(), np.abs(reactions[right, 0] + wall_load[right]).max()
    ) / (scale * mesh.hy)
    totals = max(
        abs(reactions[bottom, 1].sum() / (scale * mesh.lx) - 1.0),
        abs(reactions[left, 0].sum() / (RHO_G * height**2 / 2) - 1.0),
        abs(reactions[right, 0].sum() / (RHO_G * height**2 / 2) + 1.0),
    )
    # Balance at the free dofs; no shear on the walls above the base (free slip).
    free = np.abs(np.asarray(residual)[~np.asarray(bc.fixed)]).max() / (scale * mesh.hx)
    wall_shear = np.abs(reactions[np.setdiff1d(np.concatenate([left, right]), bottom), 1]).max() / (scale * mesh.hx)
    centre_y = np.asarray(mesh.element_centres())[:, 1]
    pressure = np.abs(np.asarray(s.pressure) - RHO_G * (height - centre_y)).max() / scale
    velocity = np.abs(np.asarray(s.velocity)).max() / (scale * height / ETA)
    return dict(velocity=velocity, pressure=pressure, base=base, walls=walls, totals=totals,
                free=free, wall_shear=wall_shear)


def test_column_at_rest_is_hydrostatic_and_the_supports_carry_its_weight():
    """Fluid at rest under gravity: p = rho g (H - y) (exact at P0 element centres), the base
    nodes carry rho g H each over their share of the width, the side walls the hydrostatic
    pressure over their share of the height, rho g H^2 / 2 per wall (measured 2026-12-19:
    all within 3e-15; the test allows 1e-12)."""
    errors = _hydrostatic_errors(*_column_at_rest())
    print("hydrostatic column errors", errors)
    for name, error in errors.items():
        assert error < 1e-12, (name, error)


def test_wall_condition_on_periodic_direction_is_refused():
    mesh = Mesh(4, 4)
    with pytest.raises(ValueError, match="periodic"):
        BoundaryConditions.none(mesh, periodic_x=True).free_slip(mesh, "left")
    with pytest.raises(ValueError, match="components"):
        BoundaryConditions.none(mesh).fix([0], components=2)
    with pytest.raises(ValueError, match="node indices"):
        BoundaryConditions.none(mesh).fix([mesh.n_nodes])
