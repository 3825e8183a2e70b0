"""The optional inertia term ``rho (u - u_old) / dt`` (model.md section 8) against closed forms.

A layer of Newtonian fluid (Bingham with ``s_o = 0``) on an incline, periodic along the
slope, 4 x 32 elements and 3 x 3 particles each, started from rest. Particles are not
advected: the flow is uniform along x, so where they sit along it does not matter.

- On a free-slip base nothing resists the along-slope weight: the layer accelerates as a
  rigid body, ``u = g sin(theta) t``, which backward Euler and the PIC transfer reproduce
  exactly at any step.
- On a no-slip base the speed of the free surface follows the series solution of the
  start-up (diffusion of momentum, ``nu = mu / rho``) towards the steady profile of
  validation.md's "Layer on an incline", within the errors of backward Euler and of the
  PIC transfer (``physics.FemlipPhysics``).

In both, at every step the reactions balance the weight less the rate of change of
momentum to 1e-8 of the weight (``PhysicsOutput.loads.body_force`` carries the d'Alembert force).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import quadrature
from jaxlip.boundary import BoundaryConditions
from jaxlip.femlip import FemlipSettings, FixedPoint
from jaxlip.materials import bingham
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.state import MaterialState
from jaxlip.mesh import Mesh
from jaxlip.physics import MATERIAL_STATE, PARTICLE_VELOCITY, FemlipPhysics, particle_masses
from jaxlip.swarm import PARTICLE_MASS, create_swarm, regular_layout

GRAVITY, THETA, MU, DEPTH = 9.8, np.deg2rad(27.0), 50.0, 0.5
RHO = 7.5e3 / GRAVITY  # validation.md's layer: unit weight 7.5 kN/m^3
N_ALONG, N_ACROSS = 4, 32
SETTINGS = FemlipSettings(
    solver=FixedPoint(rtol=1e-10, residual_rtol=1e-10), remove_pressure_mean=True, on_failure="flag"
)


def _layer(base: str):
    mesh = Mesh(N_ALONG, N_ACROSS, lx=N_ALONG * DEPTH / N_ACROSS, ly=DEPTH)
    bc = BoundaryConditions.none(mesh, periodic_x=True)
    bc = (bc.no_slip(mesh, "bottom") if base == "no_slip" else bc.free_slip(mesh, "bottom")).free_slip(mesh, "top")
    positions = regular_layout(mesh, 3)
    n = positions.shape[0]
    fields = {
        MATERIAL_STATE: jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n)),
        PARTICLE_VELOCITY: jnp.zeros((n, 2)),
        PARTICLE_MASS: jnp.zeros(n),
    }
    swarm = create_swarm(positions, fields=fields, capacity_factor=1.0)
    swarm = eqx.tree_at(lambda s: s.fields[PARTICLE_MASS], swarm, particle_masses(mesh, swarm, jnp.array([RHO])))
    return mesh, bc, swarm


def _run(base: str, dt: float, n_steps: int, viscosity=MU, flip=0.0):
    """Surface speed [m/s] and global balance (reactions + body force - rate of change of
    momentum, over the weight) after each step, and the final particle velocities."""
    mesh, bc, swarm = _layer(base)
    element, local, _ = mesh.locate(swarm.positions)
    weights, _ = quadrature.particle_weights(mesh, element, local)

    def step(carry, _):
        swarm, velocity = carry
        physics = FemlipPhysics(
            bc=bc,
            laws=(bingham.update,),
            params=(BinghamParams(viscosity=viscosity, yield_stress=0.0),),
            gravity=GRAVITY * jnp.array([np.sin(THETA), -np.cos(THETA)]),
            settings=SETTINGS,
            inertia=True,
            flip=flip,
        )
        out = physics(mesh, swarm, element, local, weights, jnp.asarray(dt), velocity)
        top = jnp.max(jnp.where(mesh.node_coordinates()[:, 1] > DEPTH - 1e-9, out.velocity[:, 0], -jnp.inf))
        weight = RHO * GRAVITY * mesh.lx * mesh.ly
        balance = jnp.linalg.norm(jnp.sum(out.reactions, axis=0) + out.loads.body_force) / weight
        return (out.swarm, out.velocity), (top, out.converged, balance)

    (swarm, _), (top, converged, balance) = jax.lax.scan(step, (swarm, jnp.zeros((mesh.n_nodes, 2))), None, length=n_steps)
    return top, converged & (balance < 1e-8), swarm.fields[PARTICLE_VELOCITY]


def _startup_surface_speed(t, dt=None):
    """Series solution at the free surface: ``u_s(H) - sum_n A_n exp(-nu k_n^2 t)``; with
    ``dt``, each mode decays as backward Euler's steps of ``dt`` make it."""
    f, nu = RHO * GRAVITY * np.sin(THETA), MU / RHO
    y = np.linspace(0.0, DEPTH, 4001)
    steady = f / MU * (DEPTH * y - y**2 / 2)
    speed = steady[-1]
    for n in range(1, 60):
        k = (2 * n - 1) * np.pi / (2 * DEPTH)
        amplitude = 2 / DEPTH * np.trapezoid(steady * np.sin(k * y), y)
        decay = np.exp(-nu * k**2 * t) if dt is None else (1 + nu * k**2 * dt) ** -round(t / dt)
        speed -= amplitude * np.sin(k * DEPTH) * decay
    return speed


def test_free_slip_layer_accelerates_as_a_rigid_body():
    dt, n = 0.01, 5
    top, converged, particle_velocity = eqx.filter_jit(_run)("free_slip", dt, n)
    assert bool(jnp.all(converged))
    exact = GRAVITY * np.sin(THETA) * dt * np.arange(1, n + 1)
    np.testing.assert_allclose(np.asarray(top), exact, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(particle_velocity[:, 0]), exact[-1], rtol=1e-8)
    np.testing.assert_allclose(np.asarray(particle_velocity[:, 1]), 0.0, atol=1e-8 * exact[-1])


@pytest.fixture(scope="module")
def startup():
    return eqx.filter_jit(_run)


@pytest.mark.slow
def test_start_up_of_a_layer_follows_the_series_solution(startup):
    # nu = mu / rho = 0.065 m^2/s: the slowest mode decays at nu (pi / 2H)^2 = 0.64 /s,
    # so at 0.6 s the surface is at 2.56 m/s, 30% of the steady 8.5 m/s. Measured: -0.85%
    # (30 steps) and -0.95% (60 steps). Two errors of opposite trend add up: backward
    # Euler's (first order, shrinks with the step) and the PIC transfer's, which smooths
    # the velocity at every step (against the series with backward Euler's own decay
    # factors the difference is -0.18, -0.35, -0.70, -1.43% for 15, 30, 60, 120 steps).
    t_end = 0.6
    exact = _startup_surface_speed(t_end)
    for n in (30, 60):
        top, converged, _ = startup("no_slip", t_end / n, n)
        assert bool(jnp.all(converged))
        assert abs(float(top[-1]) - exact) < 0.012 * exact, (n, float(top[-1]), exact)
        assert np.all(np.diff(np.asarray(top)) > 0)  # it only speeds up towards the steady state


@pytest.mark.slow
def test_start_up_speed_gradient_matches_central_differences(startup):
    def speed(viscosity):
        return startup("no_slip", 0.02, 5, viscosity)[0][-1]

    gradient = float(jax.grad(speed)(jnp.asarray(MU)))
    h = 1e-3 * MU
    central = (float(speed(jnp.asarray(MU + h))) - float(speed(jnp.asarray(MU - h)))) / (2 * h)
    assert gradient < 0  # a more viscous layer starts slower
    assert gradient == pytest.approx(central, rel=1e-5)


@pytest.mark.slow
def test_the_flip_update_removes_the_smoothing_of_the_pic_transfer(startup):
    # Against the series with backward Euler's own decay the PIC transfer's error grows with
    # the number of steps (it smooths at every step); the FLIP update's does not.
    t_end = 0.6
    errors = {}
    for flip in (0.0, 1.0):
        for n in (30, 120):
            top, converged, _ = startup("no_slip", t_end / n, n, MU, flip)
            assert bool(jnp.all(converged))
            exact = _startup_surface_speed(t_end, t_end / n)
            errors[flip, n] = float(top[-1]) / exact - 1.0
    assert abs(errors[0.0, 120]) > 2 * abs(errors[0.0, 30])  # PIC: grows with the steps
    assert abs(errors[1.0, 120]) < 0.25 * abs(errors[0.0, 120]), errors
    assert abs(errors[1.0, 120]) < 1.5 * abs(errors[1.0, 30]) + 1e-3, errors
