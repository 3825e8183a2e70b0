"""Time loop: no retrace between steps, the Courant bound, retries, schedules, run bookkeeping."""

import dataclasses
import functools as ft
import re
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.mesh import Mesh
from jaxlip.model import PARTICLES_SCOPE, PHYSICS_SCOPE, Schedule, advance, run, step, v_rms
from jaxlip.physics import BuoyantStokes, Physics
from jaxlip.quadrature import gauss_points
from jaxlip.scenarios.rayleigh_taylor import first_peak, rayleigh_taylor
from jaxlip.swarm import integration_points, interpolate, particles_per_element


@pytest.fixture(scope="module")
def small():
    # Large dt_max so that the Courant bound, not the cap, sets the step.
    return rayleigh_taylor(8, 8, per_side=3, courant=0.25, dt_max=50.0)


def test_step_does_not_retrace(small):
    model, state = small
    stepper = eqx.filter_jit(eqx.debug.assert_max_traces(step, max_traces=1))
    for _ in range(3):
        state, series = stepper(model, state)
    assert int(state.step) == 3
    assert bool(series.converged)


def test_a_compiled_step_labels_its_particle_work_and_its_physics(small):
    # benchmarks/swarm_profile.py splits a step's profile by these labels (HLO op_name).
    model, state = small
    hlo = eqx.filter_jit(step).lower(model, state).compile().compiled.as_text()
    names = set(re.findall(r'op_name="([^"]+)"', hlo))
    labelled = {scope: sum(scope in name.split("/") for name in names) for scope in (PARTICLES_SCOPE, PHYSICS_SCOPE)}
    assert min(labelled.values()) > 0, labelled


def test_v_rms_is_the_exact_integral_of_the_q1_field():
    mesh = Mesh(7, 5, 1.3, 0.8, 0.1, -0.2)
    # u = (x, 0) is in Q1: int x^2 dA / area over [0.1, 1.4] x [-0.2, 0.6] is (1.4^3 - 0.1^3) / (3 * 1.3).
    linear = jnp.stack([mesh.node_coordinates()[:, 0], jnp.zeros(mesh.n_nodes)], axis=-1)
    np.testing.assert_allclose(float(v_rms(mesh, linear)), np.sqrt((1.4**3 - 0.1**3) / 3.9), rtol=1e-14)
    # A random Q1 field against 2 x 2 Gauss quadrature (exact for its square).
    field = jax.random.normal(jax.random.PRNGKey(0), (mesh.n_nodes, 2))
    element, local, weights = gauss_points(mesh)
    at_points = interpolate(mesh, field, element, local)
    gauss = np.sqrt(float(jnp.sum(weights * jnp.sum(at_points**2, axis=-1))) / (mesh.lx * mesh.ly))
    np.testing.assert_allclose(float(v_rms(mesh, field)), gauss, rtol=1e-13)


class _FailsAboveStep(Physics):
    """The Rayleigh-Taylor physics, reported unconverged for steps longer than ``dt_ok``."""

    inner: BuoyantStokes
    dt_ok: float

    def __call__(self, mesh, swarm, element, local, weights, dt, velocity):
        out = self.inner(mesh, swarm, element, local, weights, dt, velocity)
        return eqx.tree_at(lambda o: o.converged, out, out.converged & (dt <= self.dt_ok))


@pytest.mark.parametrize("retries", [1, 2])
def test_a_failed_step_is_retried_at_half_the_step(small, retries):
    model, state = small
    # The Courant bound out of the way: the step starts at dt_max, converges from dt_max / 4.
    failing = dataclasses.replace(model, physics=_FailsAboveStep(model.physics, 0.3 * model.dt_max), courant=1e6,
                                  retries=retries)
    _, series = eqx.filter_jit(step)(failing, state)
    assert float(series.dt) == pytest.approx(model.dt_max / 2**retries, rel=1e-12)
    assert bool(series.converged) == (retries == 2)
    # The solves thrown away are counted with their iterations (work beyond the step's own).
    element, local, weights, _ = integration_points(model.mesh, state.swarm)
    rejected = [
        model.physics(model.mesh, state.swarm, element, local, weights, jnp.asarray(model.dt_max / 2**k), state.velocity)
        for k in range(retries)
    ]
    assert int(series.retries) == retries
    assert int(series.rejected_iterations) == sum(int(out.iterations) for out in rejected) > 0


_TRACES = []  # one entry per trace of _Traced's solve


class _Traced(_FailsAboveStep):
    """``_FailsAboveStep`` that counts its traces; instantaneous, so it solves with ``dt`` the cap."""

    depends_on_dt: ClassVar[bool] = False

    def __call__(self, mesh, swarm, element, local, weights, dt, velocity):
        _TRACES.append(dt)
        return super().__call__(mesh, swarm, element, local, weights, dt, velocity)


def test_a_schedule_caps_stops_restarts_the_clock_and_stops_after_a_failure(small):
    model, state = small
    # Steps whose cap is above 60 are reported unconverged.
    model = dataclasses.replace(model, physics=_Traced(model.physics, jnp.asarray(60.0)))
    inf = np.inf
    schedule = Schedule(
        dt_max=jnp.array([50.0, 50.0, 50.0, 100.0, 50.0]),
        t_stop=jnp.array([inf, 1.0, 1.0, inf, inf]),
        restart_clock=jnp.array([True, False, False, False, False]),
    )
    chunk = eqx.filter_jit(ft.partial(advance, stop_on_failure=True))
    _TRACES.clear()
    final, (series, observed, ran) = chunk(model, state, schedule)
    # Step 0 runs, its clock restarts at 0; step 1 is cut to end at t_stop = 1 (the Courant
    # bound allows more), so step 2 is skipped; step 3 fails and step 4 is skipped after it.
    np.testing.assert_array_equal(np.asarray(ran), [True, True, False, True, False])
    assert observed is None
    assert float(series.dt[1]) == 1.0 and float(series.time[1]) == 1.0
    np.testing.assert_array_equal(np.asarray(series.converged), [True, True, False, False, False])
    assert float(series.dt[2]) == 0.0 and float(series.v_rms[2]) == 0.0  # a skipped step records zeros
    assert int(final.step) == 3 and float(final.time) == 1.0 + float(series.dt[3])
    # The step is traced once for the chunk program (the skipped branch shares that trace),
    # and a further chunk of the same types runs the same program.
    assert len(_TRACES) == 1
    chunk(model, final, schedule)
    assert len(_TRACES) == 1


def test_the_last_two_steps_before_a_stop_are_even_not_a_sliver_at_the_end(small):
    model, state = small
    # The Courant bound out of the way: each step is bounded by its cap of 1 s, and the stop
    # is 2.5 s away: a full step, then two of 0.75 s, not 1, 1 and a sliver of 0.5.
    model = dataclasses.replace(model, courant=1e6)
    schedule = Schedule(dt_max=jnp.ones(4), t_stop=jnp.full(4, 2.5) + state.time)
    _, (series, _, ran) = eqx.filter_jit(advance)(model, state, schedule)
    np.testing.assert_array_equal(np.asarray(ran), [True, True, True, False])
    np.testing.assert_allclose(np.asarray(series.dt[:3]), [1.0, 0.75, 0.75], rtol=1e-12)
    np.testing.assert_allclose(float(series.time[2]), float(state.time) + 2.5, rtol=1e-12)


def test_the_body_force_weighs_the_particles_masses_not_their_integration_weights():
    """model.md 6: a point carries its mass. Particles of random masses on random positions,
    resting on a fixed base: the base carries the sum of the masses times g, and the loads
    report that mass, whatever the quadrature's weights."""
    from jaxlip.boundary import BoundaryConditions
    from jaxlip.materials import maxwell
    from jaxlip.materials.elasticity import ElasticParams
    from jaxlip.materials.maxwell import MaxwellParams
    from jaxlip.materials.state import MaterialState
    from jaxlip.physics import MATERIAL_STATE, FemlipPhysics
    from jaxlip.swarm import PARTICLE_MASS, create_swarm

    mesh = Mesh(4, 4)
    key_position, key_mass = jax.random.split(jax.random.PRNGKey(0))
    positions = jax.random.uniform(key_position, (200, 2), minval=0.01, maxval=0.99)
    mass = jax.random.uniform(key_mass, (200,), minval=0.5, maxval=2.0)
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(200))
    swarm = create_swarm(positions, fields={MATERIAL_STATE: states, PARTICLE_MASS: mass}, capacity_factor=1.2)
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "bottom")
    params = MaxwellParams(elastic=ElasticParams(youngs_modulus=1e6, poisson_ratio=0.3))
    physics = FemlipPhysics(bc, (maxwell.update,), (params,), jnp.array([0.0, -9.8]))
    element, local, weights, _ = integration_points(mesh, swarm)
    out = physics(mesh, swarm, element, local, weights, jnp.asarray(1.0), jnp.zeros((mesh.n_nodes, 2)))
    total = float(jnp.sum(mass))
    assert bool(out.converged)
    assert float(jnp.sum(weights)) == pytest.approx(1.0, rel=1e-12)  # the weights fill the box
    assert float(out.loads.material_mass[0]) == pytest.approx(total, rel=1e-14)
    np.testing.assert_allclose(np.asarray(out.loads.body_force), [0.0, -9.8 * total], rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jnp.sum(out.reactions, axis=0)), [0.0, 9.8 * total], rtol=1e-8, atol=1e-8 * total)


def test_a_law_is_reached_by_its_material_name():
    from jaxlip.boundary import BoundaryConditions
    from jaxlip.materials import viscous
    from jaxlip.materials.viscous import ViscousParams
    from jaxlip.physics import FemlipPhysics

    mesh = Mesh(2, 2)
    params = (ViscousParams(viscosity=jnp.asarray(1.0)), ViscousParams(viscosity=jnp.asarray(2.0)))
    physics = FemlipPhysics(BoundaryConditions.none(mesh), (viscous.update,) * 2, params, jnp.zeros(2),
                            names=("soil", "air"))
    assert physics.material_id("air") == 1 and physics.law_params("air") is params[1]
    thicker = physics.with_law_params("soil", ViscousParams(viscosity=jnp.asarray(5.0)))
    assert float(thicker.law_params("soil").viscosity) == 5.0 and float(thicker.law_params("air").viscosity) == 2.0
    with pytest.raises(ValueError, match="no material is called 'mud'; the materials are 'soil', 'air'"):
        physics.law_params("mud")
    with pytest.raises(ValueError, match="none"):
        FemlipPhysics(physics.bc, physics.laws, params, jnp.zeros(2)).law_params("soil")
    with pytest.raises(ValueError, match="each of the 2 laws once"):
        FemlipPhysics(physics.bc, physics.laws, params, jnp.zeros(2), names=("soil", "soil"))


def test_run_series_and_courant_bound(small):
    model, state = small
    final, series, outputs = run(model, state, 6, 3, on_output=lambda s: int(s.step))
    assert outputs == [3, 6]
    assert series.time.shape == (6,)
    np.testing.assert_allclose(series.time, np.cumsum(series.dt), rtol=1e-12)
    assert float(final.time) == series.time[-1]
    assert np.all(series.dt <= model.dt_max)
    # Stokes flow is instantaneous: dt is set on the velocity it moves the particles with.
    bounded = series.dt < model.dt_max
    assert bounded.sum() >= 3
    np.testing.assert_allclose(series.courant[bounded], model.courant, rtol=1e-9)
    assert np.all(series.courant <= model.courant * (1 + 1e-9))
    assert np.all(series.converged)
    counts = np.asarray(particles_per_element(model.mesh, final.swarm))
    assert counts.min() >= model.control.n_min and counts.max() <= model.control.n_max


def test_run_rejects_ragged_chunks(small):
    model, state = small
    with pytest.raises(ValueError, match="multiple"):
        run(model, state, 5, 3)


def test_first_peak_parabola():
    t = np.linspace(0.0, 10.0, 41)
    v = 1.0 - (t - 4.3) ** 2
    t_peak, v_peak = first_peak(t, v)
    assert t_peak == pytest.approx(4.3) and v_peak == pytest.approx(1.0)


@pytest.mark.slow
def test_van_keken_case_1a():
    """First v_rms peak within 3% of 0.003091 at t = 208.99 (van Keken et al. 1997).

    Measured (64 x 64, 16 particles per element, Courant 0.5, RK2, 2 CPU cores): peak
    0.003137 at t = 212.7 (+1.5%, +1.8%), 200 steps, about 60 s. (Before quadrature's
    batched LAPACK calls were replaced by an unrolled Cholesky, 20-step chunks at this size
    deadlocked in XLA's CPU thread pool in 3 of 3 runs.)
    """
    import time as clock

    from jaxlip.scenarios.rayleigh_taylor import PEAK_TIME, PEAK_V_RMS

    start = clock.perf_counter()
    model, state = rayleigh_taylor(64, 64)
    chunks = []
    while float(state.time) < 1.2 * PEAK_TIME:
        state, series, _ = run(model, state, 20, 20)
        chunks.append(series)
    series = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *chunks)
    t_peak, v_peak = first_peak(series.time, series.v_rms)
    print(
        f"\nvan Keken 1a 64x64: peak v_rms {v_peak:.6f} at t = {t_peak:.2f} "
        f"({series.time.size} steps, {clock.perf_counter() - start:.0f} s)"
    )
    assert np.all(series.converged) and series.n_still_starved.max() == 0
    assert v_peak == pytest.approx(PEAK_V_RMS, rel=0.03)
    assert t_peak == pytest.approx(PEAK_TIME, rel=0.03)


def _farrington_shear(n_steps_per_unit_time):
    """Farrington et al. 2014 (validation.md): Maxwell eta = G = 100 in a unit box periodic
    in x, base fixed, top moving at V = 0.05 until t = 1 and then held; 16 x 16 elements,
    20 random particles per element, the full loop (FEMLIP step, advection, population)."""
    from jaxlip.boundary import BoundaryConditions
    from jaxlip.materials import maxwell
    from jaxlip.materials.elasticity import ElasticParams
    from jaxlip.materials.maxwell import MaxwellParams
    from jaxlip.materials.state import MaterialState
    from jaxlip.model import Model, State, run
    from jaxlip.physics import MATERIAL_STATE, FemlipPhysics
    from jaxlip.swarm import PARTICLE_MASS, PopulationControl, create_swarm

    mesh = Mesh(16, 16)
    shear_modulus, viscosity, speed, poisson = 100.0, 100.0, 0.05, 0.25
    key = jax.random.PRNGKey(3)
    local = jax.random.uniform(key, (mesh.n_elements, 20, 2), minval=-1.0, maxval=1.0)
    half = jnp.array([mesh.hx, mesh.hy]) / 2
    positions = (mesh.element_centres()[:, None, :] + local * half).reshape(-1, 2)
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(positions.shape[0]))
    fields = {MATERIAL_STATE: states, PARTICLE_MASS: jnp.zeros(positions.shape[0])}  # weightless, quasi-static
    swarm = create_swarm(positions, fields=fields, capacity_factor=1.5)
    params = MaxwellParams(
        elastic=ElasticParams(youngs_modulus=2 * shear_modulus * (1 + poisson), poisson_ratio=poisson),
        viscosity=viscosity,
    )

    def model(top_speed):
        bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom").no_slip(
            mesh, "top", velocity=(top_speed, 0.0)
        )
        physics = FemlipPhysics(bc, (maxwell.update,), (params,), jnp.zeros(2))
        return Model(mesh, physics, PopulationControl(per_side=4), courant=0.5, dt_max=1.0 / n_steps_per_unit_time,
                     periodic=(True, False))

    zero = jnp.zeros((mesh.n_nodes, 2))
    state = State(swarm, zero, jnp.zeros(mesh.n_elements), jnp.zeros(()), jnp.zeros((), jnp.int32), jnp.zeros(()), zero)

    def shear_stress(state):
        active = np.asarray(state.swarm.active)
        return float(np.mean(np.asarray(state.swarm.fields[MATERIAL_STATE].stress)[active, 3]))

    n = n_steps_per_unit_time
    record = lambda s: (float(s.time), shear_stress(s))  # noqa: E731
    state, loading, at_one = run(model(speed), state, n, n // 5, on_output=record)
    state, holding, after = run(model(0.0), state, n, n // 5, on_output=record)
    return loading, holding, at_one + after, (shear_modulus, viscosity, speed)


def test_farrington_viscoelastic_simple_shear():
    loading, holding, samples, (shear_modulus, viscosity, speed) = _farrington_shear(50)
    assert np.all(loading.converged) and np.all(holding.converged)
    t, sigma = np.array(samples).T
    assert t[4] == pytest.approx(1.0, abs=1e-12)
    # validation.md: sigma_xy(1) = 3.1596. Measured 2026-12-19: 3.14108 (-0.59%); the test
    # allows 3x that, 1.8%.
    print(f"sigma_xy(1) = {sigma[4]:.6f} ({sigma[4] / 3.1596 - 1:+.3%})")
    assert sigma[4] == pytest.approx(3.1596, rel=0.018)
    # After t = 1 it decays as exp(-G (t - 1) / eta); backward Euler at dt = 0.02 decays at
    # ln(1 + G dt / eta) / dt = 0.990131. Measured 2026-12-19: 0.990129, -1.0% from G / eta
    # (allowed 3%) and -2.0e-6 from backward Euler's rate (allowed 1e-5).
    rate = -np.polyfit(t[4:] - 1.0, np.log(sigma[4:]), 1)[0]
    dt = 1.0 / 50
    backward_euler = np.log(1.0 + shear_modulus / viscosity * dt) / dt
    print(f"decay rate {rate:.6f}: {rate * viscosity / shear_modulus - 1:+.3%} from G / eta, "
          f"{rate / backward_euler - 1:+.2e} from backward Euler")
    assert rate == pytest.approx(shear_modulus / viscosity, rel=0.03)
    assert rate == pytest.approx(backward_euler, rel=1e-5)
