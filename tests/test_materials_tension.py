"""Tension cut-off with gap closure and the volumetric strain (model.md section 6, rev. 2)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.materials import bingham, maxwell, plasol, tension, transition, viscous
from jaxlip.materials.state import FAILED, FLUID, REST, SOLID, MaterialState
from jaxlip.materials.tensors import VOIGT_IDENTITY, second_invariant, trace

DT = 0.01  # s
ISOTROPIC = VOIGT_IDENTITY / 3.0  # unit volumetric strain, no deviator
K = float(plasol.PlasolParams().elastic.bulk_modulus)  # 3.97 MPa at the defaults


def mean(stress):
    return float(trace(stress)) / 3.0


def fluid_point(phase, shear=3e3, pressure=2e3):
    """A FLUID (J = ``shear`` > s_o = 1.5 kPa) or REST (J = ``shear`` <= s_o) point at the
    mean stress ``-pressure``."""
    stress = jnp.array([-pressure, -pressure, -pressure, shear])
    return eqx.tree_at(
        lambda s: (s.phase, s.failure),
        MaterialState.initial(stress),
        (jnp.asarray(phase, dtype=jnp.int32), jnp.ones(())),
    )


@jax.jit
def path(params, state, increments):
    """The transition law along (n, 4) increments: the states after each step."""

    def step(state, increment):
        state, info = transition.update(params, state, increment, DT)
        return state, (state, info, info.stress_at(increment / DT))

    return jax.lax.scan(step, state, increments)[1]


UPDATE = jax.jit(transition.update)
PLASOL = jax.jit(plasol.update)
STRESS_TANGENT = jax.jit(jax.jacfwd(lambda p, s, d: transition.update(p, s, d, DT)[0].stress, argnums=2))


# A FLUID point sheared at 0.2 / s (J = s_o + 2 eta e_II = 1.53 kPa) keeps flowing; a REST
# point is not sheared.
FLOWING = [(FLUID, 3e3, 2e-3), (REST, 1e3, 0.0)]


@pytest.mark.parametrize("phase, shear, shear_increment", FLOWING)
@pytest.mark.parametrize("strength", [0.0, 400.0])
def test_stretched_mud_opens_at_the_cut_off_and_closes_there_before_it_compresses(
    phase, shear, shear_increment, strength
):
    params = transition.TransitionParams(mud_tensile_strength=strength)
    old = fluid_point(phase, shear)
    shearing = jnp.array([0.0, 0.0, 0.0, shear_increment])
    stretch, n = 2e-3, 40  # total volumetric strain and steps: the elastic part is ~6e-4
    states, infos, split = path(params, old, jnp.tile(stretch / n * ISOTROPIC + shearing, (n, 1)))
    means = np.asarray(jax.vmap(trace)(states.stress)) / 3.0
    assert np.all(np.asarray(states.phase) == phase)
    assert np.all(means <= strength + 1e-9 * K * stretch)
    elastic = (strength - mean(old.stress)) / K
    opened = np.asarray(states.opening_strain)
    assert opened[-1] == pytest.approx(stretch - elastic, rel=1e-9)
    # closed until the cut-off is reached, open (at the cut-off) after
    strain = stretch / n * np.arange(1, n + 1)
    np.testing.assert_allclose(opened, np.maximum(strain - elastic, 0.0), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(means, np.minimum(mean(old.stress) + K * strain, strength), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(split, states.stress, rtol=1e-12, atol=1e-9)

    # compress by the opening plus 3e-4: the gap closes at the cut-off, then the point loads
    stretched = jax.tree.map(lambda a: a[-1], states)
    excess = 3e-4
    squeeze = -(float(stretched.opening_strain) + excess)
    states, infos, split = path(params, stretched, jnp.tile(squeeze / n * ISOTROPIC + shearing, (n, 1)))
    assert np.all(np.asarray(states.phase) == phase)
    means = np.asarray(jax.vmap(trace)(states.stress)) / 3.0
    still_open = np.asarray(states.opening_strain) > 0.0
    assert still_open[: n // 2].all() and not still_open[-1]
    np.testing.assert_allclose(means[still_open], strength, rtol=1e-12, atol=1e-9)
    end_mean = strength - K * excess
    assert means[-1] == pytest.approx(end_mean, rel=1e-9)
    np.testing.assert_allclose(split, states.stress, rtol=1e-12, atol=1e-9)
    # one increment across the whole closure gives the same end state as n small ones
    once, info = UPDATE(params, stretched, squeeze * ISOTROPIC, DT)
    assert mean(once.stress) == pytest.approx(end_mean, rel=1e-9)
    assert float(once.opening_strain) == 0.0
    np.testing.assert_allclose(info.stress_at(squeeze * ISOTROPIC / DT), once.stress, rtol=1e-12, atol=1e-9)
    # and the reverse: from compressed to open in one increment
    back, info = UPDATE(params, once, -squeeze * ISOTROPIC, DT)
    assert mean(back.stress) == pytest.approx(strength, abs=1e-9)
    assert float(back.opening_strain) == pytest.approx(float(stretched.opening_strain), rel=1e-9)
    np.testing.assert_allclose(info.stress_at(-squeeze * ISOTROPIC / DT), back.stress, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("phase, shear", [(FLUID, 3e3), (REST, 1e3)])
def test_mud_tangent_matches_central_differences_open_and_closed(phase, shear):
    params = transition.TransitionParams(mud_tensile_strength=200.0)
    closed = fluid_point(phase, shear)
    opened = UPDATE(params, closed, 2e-3 * ISOTROPIC, DT)[0]
    assert float(opened.opening_strain) > 1e-3
    shear_strain = jnp.array([0.0, 0.0, 0.0, 1e-6])  # keeps a FLUID point flowing, a REST one at rest
    cases = {
        "open, opening": (opened, 1e-4 * ISOTROPIC + shear_strain, 0.0),
        "open, closing": (opened, -5e-4 * ISOTROPIC + shear_strain, 0.0),
        "closed, elastic": (closed, -1e-4 * ISOTROPIC + shear_strain, K),
        "closed by this step": (opened, -2e-3 * ISOTROPIC + shear_strain, K),
    }
    directions = jnp.concatenate([jnp.eye(4), jnp.array([[0.3, -0.2, 0.1, 0.5]])])
    h = 1e-8
    for name, (state, increment, bulk) in cases.items():
        new = UPDATE(params, state, increment, DT)[0]
        assert int(new.phase) == phase, name
        tangent = np.asarray(STRESS_TANGENT(params, state, increment))
        # the bulk response: K where closed, none where open (the mean stays at the cut-off)
        assert float(trace(tangent @ ISOTROPIC)) / 3.0 == pytest.approx(bulk, abs=1e-6 * K), name
        for direction in directions:
            plus = UPDATE(params, state, increment + h * direction, DT)[0].stress
            minus = UPDATE(params, state, increment - h * direction, DT)[0].stress
            np.testing.assert_allclose(
                tangent @ np.asarray(direction), (plus - minus) / (2 * h), rtol=1e-5, atol=1e-5 * K, err_msg=name
            )


def test_plasol_apex_opens_and_closes_before_compression():
    """A SOLID point stretched isotropically reaches the apex ``C / tan(phi_c)`` of the cone
    and opens there (no deviator: no hardening, a fixed apex); compressed, it closes at the
    apex, then loads elastically. The opening is not plastic strain."""
    params = plasol.PlasolParams()
    apex = 2e3 / np.tan(np.deg2rad(8.0))  # C_0 / tan(phi_c0) = 14.2 kPa
    update = PLASOL
    state, stretch, n = MaterialState.initial(), 1e-2, 20
    for _ in range(n):
        state, info = update(params, state, stretch / n * ISOTROPIC, DT)
        assert mean(state.stress) <= apex * (1 + 1e-12)
        np.testing.assert_allclose(info.stress_at(stretch / n * ISOTROPIC / DT), state.stress, rtol=1e-12, atol=1e-9)
    assert mean(state.stress) == pytest.approx(apex, rel=1e-12)
    assert float(state.opening_strain) == pytest.approx(stretch - apex / K, rel=1e-9)
    np.testing.assert_allclose(state.plastic_strain, 0.0, atol=1e-15)
    opened, excess = state, 1e-3
    squeeze = -(float(opened.opening_strain) + excess)
    for _ in range(n):
        state, info = update(params, state, squeeze / n * ISOTROPIC, DT)
        np.testing.assert_allclose(info.stress_at(squeeze / n * ISOTROPIC / DT), state.stress, rtol=1e-12, atol=1e-9)
        if float(state.opening_strain) > 0.0:
            assert mean(state.stress) == pytest.approx(apex, rel=1e-12)
    assert float(state.opening_strain) == 0.0
    assert mean(state.stress) == pytest.approx(apex - K * excess, rel=1e-9)
    once, info = update(params, opened, squeeze * ISOTROPIC, DT)
    np.testing.assert_allclose(once.stress, state.stress, rtol=1e-9)
    np.testing.assert_allclose(info.stress_at(squeeze * ISOTROPIC / DT), once.stress, rtol=1e-12, atol=1e-9)
    # an open point sheared returns to the apex of the hardened cone (its shear strain is
    # plastic): the opening grows by tr(deps) and by the elastic strain the apex's move sets free
    shear = jnp.array([0.0, 0.0, 0.0, 1e-3])
    sheared, info = update(params, opened, shear + 1e-4 * ISOTROPIC, DT)
    assert float(second_invariant(sheared.stress)) < 1e-9 * apex
    assert float(sheared.eps_eq) > 0.0
    freed = (mean(opened.stress) - mean(sheared.stress)) / K
    assert float(sheared.opening_strain) == pytest.approx(float(opened.opening_strain) + 1e-4 + freed, rel=1e-9)
    np.testing.assert_allclose(info.stress_at((shear + 1e-4 * ISOTROPIC) / DT), sheared.stress, rtol=1e-12, atol=1e-9)


def test_cut_off_is_exact_for_any_increment():
    """``tension.cut_off``: the state after one increment is that after the same strain in
    steps, for any order of opening and closing (a nonlinear elastic law in ``eps_v``)."""
    t, k, start = 300.0, K, -1e3
    increments = np.array([4e-4, -1e-4, 3e-4, -8e-4, 2e-4, 5e-4, -9e-4])
    sigma, opening = start, 0.0
    for step in increments:
        sigma, opening = (float(v) for v in tension.cut_off(sigma + k * step + k * opening, t, k))
        y = (start - t) / k + np.sum(increments[: list(increments).index(step) + 1])
        assert sigma == pytest.approx(t + k * min(y, 0.0), rel=1e-12)
        assert opening == pytest.approx(max(y, 0.0), rel=1e-9, abs=1e-18)
    no_cut = tension.cut_off(jnp.asarray(5e3), jnp.inf, k)
    assert float(no_cut[0]) == 5e3 and float(no_cut[1]) == 0.0


def test_bad_tensile_strength_raises():
    with pytest.raises(ValueError, match="mud_tensile_strength"):
        transition.TransitionParams(mud_tensile_strength=-1.0)
