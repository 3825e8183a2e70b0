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


def _gerya_yuen_build_up(dt_kyr, kyrs=(10, 100, 250)):
    """Shear stress [MPa] of the Maxwell law under e_xy = 1e-14 1/s at ``kyrs``, steps of ``dt_kyr``."""
    params, e, dt = gerya_yuen_params(), 1e-14, dt_kyr * KYR
    steps = int(round(max(kyrs) / dt_kyr))
    increments = jnp.tile(jnp.array([0.0, 0.0, 0.0, 2.0 * e * dt]), (steps, 1))
    history = jax.jit(drive.strain_path, static_argnums=0)(
        maxwell.update, params, MaterialState.initial(), increments, jnp.zeros(steps), dt
    )
    at = [int(round(k / dt_kyr)) - 1 for k in kyrs]
    return np.asarray(history.stress[at, 3]) / 1e6


def test_gerya_yuen_figures_in_the_small_step_limit():
    """The law's build-up converges at first order (backward Euler) to the continuous
    tau = 2 eta e (1 - exp(-G t / eta)), and at dt = 1 yr reproduces the printed
    54.13 / 191.48 / 199.93 MPa at 10 / 100 / 250 kyr to their last digit.
    Measured 2026-12-19: 54.1255 / 191.4784 / 199.9251 MPa at dt = 1 yr (errors to the
    continuous formula 7.3e-4, 4.2e-4, 9.3e-6 MPa; allowed 2e-3); order 1.000 over
    dt = 100, 10, 1 yr."""
    eta, g, e = 1e22, 1e10, 1e-14
    kyrs = np.array([10.0, 100.0, 250.0])
    continuous = 2 * eta * e * (1 - np.exp(-g * kyrs * KYR / eta)) / 1e6
    steps_kyr = (0.1, 0.01, 0.001)
    errors = [np.abs(_gerya_yuen_build_up(dt) - continuous) for dt in steps_kyr]
    finest = _gerya_yuen_build_up(steps_kyr[-1])
    print("Gerya & Yuen", finest, "errors", errors)
    orders = np.log10(errors[0][:2] / errors[-1][:2]) / 2  # two decades of dt
    assert np.all(np.abs(orders - 1.0) < 0.02), orders
    assert np.all(errors[-1] < 2e-3), errors[-1]
    # within half a unit of the last printed digit (measured at most 4.5e-3)
    np.testing.assert_allclose(finest, [54.13, 191.48, 199.93], rtol=0, atol=0.005)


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

    # A traced viscosity skips the range check; the gradient must still be the right one:
    # d tau / d eta = 2 d eta_eff / d eta * gamma / 2 / dt with eta_eff = eta G dt / (eta + G dt),
    # G = 1 Pa, dt = 1 s, gamma = 1e-2: (G dt)^2 / (eta + G dt)^2 * 1e-2 = 6.25e-4.
    gradient = float(jax.grad(shear_stress)(3.0))
    h = 1e-4
    central = float((shear_stress(3.0 + h) - shear_stress(3.0 - h)) / (2 * h))
    print("d tau / d eta", gradient, central)
    assert gradient == pytest.approx(central, rel=1e-8)
    assert gradient == pytest.approx(1e-2 / 16.0, rel=1e-12)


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
