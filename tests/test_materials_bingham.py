"""Bingham laws (model.md section 5, the series form of section 6)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.materials import bingham
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.state import MaterialState
from jaxlip.materials.tensors import second_invariant

SHEAR = jnp.array([0.0, 0.0, 0.0, 2.0])  # engineering shear rate 2/s: e_II = 1/s


def test_effective_viscosity_formula():
    params = bingham.BinghamParams(viscosity=150.0, yield_stress=1.5e3)
    assert bingham.strain_rate_norm(SHEAR) == pytest.approx(1.0)
    for rate in [1e-3, 0.5, 3.0]:
        assert bingham.effective_viscosity(params, rate) == pytest.approx(150.0 + 1.5e3 / (2 * rate))


@pytest.mark.parametrize("regularisation", bingham.REGULARISATIONS)
def test_regularised_stress_converges_to_bingham(regularisation):
    rate = 0.05  # 1/s, e_II
    exact = 1.5e3 + 2 * 150.0 * rate  # J = s_o + 2 eta e_II
    errors = []
    for e_r in [1e-1, 3e-2, 1e-2, 3e-3, 1e-3]:
        params = bingham.BinghamParams(regularisation_rate=e_r, regularisation=regularisation)
        new, _ = bingham.update(params, MaterialState.initial(), SHEAR * rate, 1.0)
        errors.append(abs(second_invariant(new.stress) - exact) / exact)
    assert all(a >= b for a, b in zip(errors, errors[1:])) and errors[0] > 1e-3
    assert errors[-1] < 1e-12
    # below the regularisation rate the stress stays finite
    new, _ = bingham.update(params, MaterialState.initial(), jnp.zeros(4), 1.0)
    assert np.all(np.isfinite(new.stress))


def test_stress_gradients_match_central_differences():
    def shear_stress(yield_stress, viscosity):
        params = bingham.BinghamParams(viscosity=viscosity, yield_stress=yield_stress,
                                       regularisation="papanastasiou", regularisation_rate=0.02)
        new, _ = bingham.update(params, MaterialState.initial(), SHEAR * 0.03, 1.0)
        return new.stress[3]

    s_o, eta, h = 1.5e3, 150.0, 1e-3
    grads = jax.grad(shear_stress, argnums=(0, 1))(s_o, eta)
    fd_s = (shear_stress(s_o + h, eta) - shear_stress(s_o - h, eta)) / (2 * h)
    fd_eta = (shear_stress(s_o, eta + h) - shear_stress(s_o, eta - h)) / (2 * h)
    assert float(grads[0]) == pytest.approx(float(fd_s), rel=1e-7)
    assert float(grads[1]) == pytest.approx(float(fd_eta), rel=1e-7)


def test_elastic_bingham_series_flows_as_bingham_and_rests_below_yield():
    elastic, params = ElasticParams(5e6, 0.29), bingham.BinghamParams()
    dt, rate = 0.01, 0.5  # eta / G = 8e-5 s << dt
    update = jax.jit(bingham.elastic_bingham_update)
    state = MaterialState.initial()
    for _ in range(5):
        state, info = update(elastic, params, state, SHEAR * rate * dt, dt)
    assert bool(info.yielding)
    # the spring takes the volume change, flowing or not
    assert float(info.inverse_bulk_viscosity) == pytest.approx(1.0 / (elastic.bulk_modulus * dt), rel=1e-12)
    bingham_j = params.yield_stress + 2 * params.viscosity * rate
    assert second_invariant(state.stress) == pytest.approx(bingham_j, rel=1e-2)
    np.testing.assert_allclose(info.stress_at(SHEAR * rate), state.stress, rtol=1e-12)
    # reverse the shear a little: the trial J drops below s_o, the point is elastic (REST)
    back = -SHEAR * 1e-4
    rested, info = update(elastic, params, state, back, dt)
    assert not bool(info.yielding)
    np.testing.assert_allclose(
        rested.stress - state.stress, elastic.stiffness() @ back, rtol=1e-10, atol=1e-9
    )


def test_elastic_bingham_is_continuous_across_the_yield_stress():
    """The stress as a function of the increment has no jump where the trial J crosses
    s_o, also in its volumetric part (flow and rest share the spring's bulk response)."""
    elastic, params = ElasticParams(5e6, 0.29), bingham.BinghamParams()
    dt = 0.01
    old = MaterialState.initial(jnp.array([-2e3, -1e3, -1.5e3, 0.0]))
    volumetric = jnp.array([1e-4, 1e-4, 0.0, 0.0])

    def stress(scale):
        state, info = bingham.elastic_bingham_update(elastic, params, old, scale * SHEAR + volumetric, dt)
        return state.stress, bool(info.yielding)

    low, high = 0.0, 1e-2  # shear scales at rest and flowing: bisect the switch
    assert not stress(low)[1] and stress(high)[1]
    for _ in range(60):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if not stress(middle)[1] else (low, middle)
    below, flows_below = stress(low)
    above, flows_above = stress(high)
    assert not flows_below and flows_above
    # the old incompressible flow carried the old pressure: a jump of K tr(de) = 794 Pa
    np.testing.assert_allclose(above, below, atol=1e-6)  # Pa


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="yield_stress"):
        bingham.BinghamParams(yield_stress=-1.0)
    with pytest.raises(ValueError, match="regularisation_rate"):
        bingham.BinghamParams(regularisation_rate=0.0)
    with pytest.raises(ValueError, match="regularisation"):
        bingham.BinghamParams(regularisation="bogus")
