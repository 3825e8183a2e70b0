"""Maxwell viscoelasticity against closed forms (validation.md, viscoelasticity)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.materials import drive, maxwell
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.state import MaterialState

KYR = 1e3 * 365.25 * 24 * 3600.0  # s (Julian year)


def gerya_yuen_params():
    # nu = 0.25 gives G = E / 2.5 = 1e10 Pa
    return maxwell.MaxwellParams(ElasticParams(2.5e10, 0.25), viscosity=1e22)


def test_discrete_build_up_is_exact():
    params, e, dt, steps = gerya_yuen_params(), 1e-14, KYR, 250
    increments = jnp.tile(jnp.array([0.0, 0.0, 0.0, 2.0 * e * dt]), (steps, 1))
    history = drive.strain_path(
        maxwell.update, params, MaterialState.initial(), increments, jnp.zeros(steps), dt
    )
    n = np.arange(1, steps + 1)
    eta, g = 1e22, 1e10
    exact = 2 * eta * e * (1 - (eta / (eta + g * dt)) ** n)
    np.testing.assert_allclose(history.stress[:, 3], exact, rtol=1e-12)


def test_gerya_yuen_continuous_figures():
    # The continuous formula reproduces the printed figures (sanity of units).
    eta, g, e = 1e22, 1e10, 1e-14
    for kyr, mpa in [(10, 54.13), (100, 191.48), (250, 199.93)]:
        tau = 2 * eta * e * (1 - np.exp(-g * kyr * KYR / eta)) / 1e6
        assert abs(tau - mpa) <= 0.005


def test_farrington_simple_shear_with_jaumann_rotation():
    """Homogeneous simple shear at one point: V = 0.05, h = 1, eta = G = 100 to t = 1."""
    eta = g = 100.0
    v, h, dt, steps = 0.05, 1.0, 1e-4, 10_000
    params = maxwell.MaxwellParams(ElasticParams(2.5 * g, 0.25), viscosity=eta)
    history = drive.simple_shear(maxwell.update, params, MaterialState.initial(), v * 1.0 / h, steps, dt)
    c1 = -(v**2) * eta**2 * g / (g**2 * h**2 + v**2 * eta**2)
    c2 = -v * h * eta * g**2 / (g**2 * h**2 + v**2 * eta**2)
    analytic = np.exp(-g / eta) * (c2 * np.cos(v / h) - c1 * np.sin(v / h)) - c2
    assert abs(analytic - 3.1596) < 5e-5
    assert abs(history.stress[-1, 3] - analytic) / analytic < 1e-4
    # without the rotation the stress would be 3.1606: the test resolves the rotation
    assert abs(2 * eta * v / h / 2 * (1 - np.exp(-1.0)) - analytic) / analytic > 2.5e-4


def test_elastic_limit_and_solver_split():
    params = maxwell.MaxwellParams(ElasticParams(1e6, 0.3))  # eta = inf
    state = MaterialState.initial(jnp.array([-1e3, -2e3, -1.5e3, 4e2]))
    increment, dt = jnp.array([1e-4, -3e-4, 0.0, 2e-4]), 0.1
    new, info = jax.jit(maxwell.update)(params, state, increment, dt)
    np.testing.assert_allclose(
        new.stress, state.stress + params.elastic.stiffness() @ increment, rtol=1e-13
    )
    np.testing.assert_allclose(info.effective_viscosity, params.elastic.shear_modulus * dt)
    np.testing.assert_allclose(info.stress_at(increment / dt), new.stress, rtol=1e-13)


def test_rotation_keeps_invariants():
    from jaxlip.materials.tensors import rotate_stress, second_invariant, third_invariant

    stress = jnp.array([-3.0, 1.0, -0.5, 2.0])
    turned = rotate_stress(stress, 0.7)
    np.testing.assert_allclose(second_invariant(turned), second_invariant(stress), rtol=1e-14)
    np.testing.assert_allclose(third_invariant(turned), third_invariant(stress), rtol=1e-13)


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: ElasticParams(-1.0, 0.3), "youngs_modulus"),
        (lambda: ElasticParams(1.0, 0.5), "poisson_ratio"),
        (lambda: maxwell.MaxwellParams(viscosity=-2.0), "viscosity"),
    ],
)
def test_bad_parameters_raise(build, name):
    with pytest.raises(ValueError, match=name):
        build()


def test_validation_is_skipped_under_grad():
    def shear_stress(viscosity):
        params = maxwell.MaxwellParams(ElasticParams(2.5, 0.25), viscosity)
        new, _ = maxwell.update(params, MaterialState.initial(), jnp.array([0, 0, 0, 1e-2]), 1.0)
        return new.stress[3]

    assert np.isfinite(jax.grad(shear_stress)(3.0))


def test_vmap_over_particles():
    params = maxwell.MaxwellParams(ElasticParams(1e6, 0.3), viscosity=1e3)
    states = jax.vmap(lambda s: MaterialState.initial(jnp.array([0.0, 0.0, 0.0, s])))(
        jnp.array([0.0, 1.0, 2.0])
    )
    increments = jnp.tile(jnp.array([0.0, 0.0, 0.0, 1e-3]), (3, 1))
    new, info = jax.jit(jax.vmap(maxwell.update, in_axes=(None, 0, 0, None)))(
        params, states, increments, 0.1
    )
    one, _ = maxwell.update(params, MaterialState.initial(jnp.array([0.0, 0.0, 0.0, 2.0])), increments[0], 0.1)
    np.testing.assert_allclose(new.stress[2], one.stress, rtol=1e-14)


def test_drained_triaxial_control_recovers_youngs_modulus():
    """Elastic point at constant lateral stress: d sigma_axial = E d eps_axial, lateral -nu."""
    params = maxwell.MaxwellParams(ElasticParams(5e6, 0.29))
    start = MaterialState.initial(jnp.array([-1e4, -1e4, -1e4, 0.0]))
    history = jax.jit(drive.drained_triaxial, static_argnums=(0, 4))(
        maxwell.update, params, start, -1e-3, 10
    )
    assert bool(history.converged.all())
    np.testing.assert_allclose(history.stress[:, [0, 2]], -1e4, rtol=1e-10)
    np.testing.assert_allclose(history.stress[-1, 1] + 1e4, 5e6 * -1e-3, rtol=1e-10)
    np.testing.assert_allclose(history.strain[-1, 0], 0.29e-3, rtol=1e-10)
