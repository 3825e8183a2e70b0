"""Van Eekelen surface and the Plasol return map (validation.md, plasticity)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.materials import _plasol_return, drive, plasol, vaneekelen
from jaxlip.materials.state import MaterialState
from jaxlip.materials.tensors import (
    deviatoric_stress_measure,
    lode_sine,
    mean_pressure,
    second_invariant,
    stress_norm,
    trace,
)

N = -0.229
UPDATE = jax.jit(plasol.update)
PHI = np.deg2rad(30.0)


def test_reference_coefficients_at_30_degrees():
    a, b = vaneekelen.friction_coefficients(PHI, PHI, N)
    assert abs(vaneekelen.compression_radius(PHI) - 0.230940) < 1e-6
    assert abs(vaneekelen.extension_radius(PHI) - 0.164957) < 1e-6
    assert abs(b - (-0.625905)) < 1e-6
    assert abs(a - 0.184379) < 1e-6


def mohr_coulomb_stresses(phi, confining=1e5):
    kp = (1 + np.sin(phi)) / (1 - np.sin(phi))
    compression = jnp.array([-confining, -confining * kp, -confining, 0.0])  # axial yy major
    extension = jnp.array([-confining * kp, -confining, -confining * kp, 0.0])
    return compression, extension


@pytest.mark.parametrize("degrees", [10.0, 30.0, 45.0])
def test_zero_cohesion_surface_touches_mohr_coulomb_on_both_meridians(degrees):
    phi = np.deg2rad(degrees)
    compression, extension = mohr_coulomb_stresses(phi)
    assert lode_sine(compression) == pytest.approx(1.0, abs=1e-12)
    assert lode_sine(extension) == pytest.approx(-1.0, abs=1e-12)
    for stress in (compression, extension):
        f = vaneekelen.yield_function(stress, phi, phi, 0.0, N)
        assert abs(f) / stress_norm(stress) < 1e-12
    q, p = deviatoric_stress_measure(compression), mean_pressure(compression)
    assert q / p == pytest.approx(6 * np.sin(phi) / (3 - np.sin(phi)), rel=1e-12)


def test_hardening_curves_follow_the_formulas():
    params = plasol.PlasolParams()
    for eps in [0.0, params.b_p, 0.05]:
        phi_c, phi_e = plasol.friction_angles(params, eps)
        expected = params.phi_c0 + (params.phi_cf - params.phi_c0) * eps / (params.b_p + eps)
        assert np.rad2deg(phi_c) == pytest.approx(expected, rel=1e-14)
        assert np.rad2deg(phi_e) == pytest.approx(expected, rel=1e-14)
        psi_c, _ = plasol.dilatancy_angles(params, eps)
        assert np.rad2deg(phi_c - psi_c) == pytest.approx(params.phi_cf - params.psi_cf, rel=1e-12)
        c = params.cohesion_0 + (params.cohesion_f - params.cohesion_0) * eps / (params.b_c + eps)
        assert plasol.cohesion(params, eps) == pytest.approx(c, rel=1e-14)
    phi_half, _ = plasol.friction_angles(params, params.b_p)
    assert np.rad2deg(phi_half) == pytest.approx(0.5 * (params.phi_c0 + params.phi_cf))


def test_zero_dilatancy_gives_isochoric_flow():
    """A confined point (p = 50 kPa) sheared through yield on the cone (not the apex), with
    no hardening so that psi is the same all along the step: the plastic volumetric strain
    is zero to round-off for psi = 0, negative (contractant) for psi < 0 and positive
    (dilatant) for psi > 0. Measured 2026-12-19: |tr eps_p| / |eps_p| <= 9e-16 at psi = 0 (allowed 1e-14),
    tr eps_p = -9.0e-3 / +6.7e-3 at psi = -10 / +10 deg (simple shear), -5.6e-4 / +4.4e-4
    (mixed increment)."""
    a, b = vaneekelen.dilatancy_coefficients(0.0, 0.0, N)
    assert a == 0.0 and np.isfinite(b)
    a_neg, _ = vaneekelen.dilatancy_coefficients(np.deg2rad(-10.0), np.deg2rad(-10.0), N)
    assert a_neg < 0.0  # contractant
    confined = MaterialState.initial(jnp.array([-5e4, -5e4, -5e4, 0.0]))
    for increment in (jnp.array([0.0, 0.0, 0.0, 5e-2]), jnp.array([4e-3, -2e-2, 2e-3, 8e-3])):
        for psi in (-10.0, 0.0, 10.0):
            params = plasol.PlasolParams(
                phi_c0=20.0, phi_cf=20.0, phi_e0=20.0, phi_ef=20.0, psi_cf=psi, psi_ef=psi,
                cohesion_0=2e3, cohesion_f=2e3,
            )
            new, info = UPDATE(params, confined, increment, 1.0)
            trial = confined.stress + params.elastic.stiffness() @ increment
            assert bool(info.yielding) and bool(info.converged)
            assert not bool(jax.jit(plasol.return_map)(params, trial, 0.0).at_apex)
            assert float(new.opening_strain) == 0.0
            volumetric = float(trace(new.plastic_strain))
            size = float(jnp.linalg.norm(new.plastic_strain))
            print(f"psi = {psi:+.0f} deg: tr eps_p = {volumetric:.3e}, |eps_p| = {size:.3e}")
            assert size > 5e-4  # well past yield
            if psi == 0.0:
                assert abs(volumetric) <= 1e-14 * size
            elif psi < 0.0:
                assert volumetric < -0.05 * size
            else:
                assert volumetric > 0.05 * size


SOFT = plasol.PlasolParams(
    phi_c0=20.0, phi_cf=30.0, phi_e0=20.0, phi_ef=30.0, psi_cf=0.0, psi_ef=0.0,
    cohesion_0=2e3, cohesion_f=10e3,
)
CONFINED = MaterialState.initial(jnp.array([-5e4, -5e4, -5e4, 0.0]))


def plastic_step():
    increment = jnp.array([4e-3, -2e-2, 2e-3, 8e-3])
    new, info = UPDATE(SOFT, CONFINED, increment, 1.0)
    return increment, new, info


def test_return_lands_on_the_surface():
    increment, new, info = plastic_step()
    assert bool(info.yielding) and bool(info.converged) and int(info.iterations) > 0
    f = plasol.yield_function(SOFT, new.stress, new.eps_eq)
    assert abs(f) / stress_norm(new.stress) <= 1e-10
    np.testing.assert_allclose(info.stress_at(increment / 1.0), new.stress, rtol=1e-12)


def test_flow_is_along_the_potential_gradient_not_the_yield_gradient():
    increment, new, info = plastic_step()
    assert bool(info.yielding)
    plastic_increment = new.plastic_strain - CONFINED.plastic_strain
    direction = plasol.flow_direction(SOFT, new.stress, new.eps_eq)
    dlambda = (new.eps_eq - CONFINED.eps_eq) / plasol.equivalent_strain_rate(direction)
    np.testing.assert_allclose(plastic_increment, dlambda * direction, rtol=1e-10)
    # backward Euler: trial - returned = D deps_p
    np.testing.assert_allclose(
        info.plastic_correction, SOFT.elastic.stiffness() @ plastic_increment, rtol=1e-9
    )
    normal = jax.grad(plasol.yield_function, argnums=1)(SOFT, new.stress, new.eps_eq)
    cosine = normal @ direction / (jnp.linalg.norm(normal) * jnp.linalg.norm(direction))
    assert cosine < 0.99  # psi = 0 < phi: non-associated


# A tensile trial near the seed soil's apex (C ~ 2.7 kPa, phi ~ 12.6 deg at eps_eq = 0.0018,
# contractant flow): seen at the wall's top corner in the mudflow ramp.
APEX_EPS = 0.0018
APEX_TRIAL = jnp.array([8687.0, 7851.0, 8701.0, -4050.0])


@pytest.mark.parametrize("scale", [1.1, 1.5, 3.0])
def test_tension_beyond_the_apex_returns_to_the_apex(scale):
    params = plasol.PlasolParams()
    trial = scale * APEX_TRIAL
    result = jax.jit(plasol.return_map)(params, trial, APEX_EPS)
    assert bool(result.plastic) and bool(result.at_apex) and bool(result.converged)
    assert float(second_invariant(result.stress)) < 1e-9 * float(stress_norm(trial))
    scale_pa = float(stress_norm(trial)) + params.cohesion_f
    assert abs(float(plasol.yield_function(params, result.stress, result.eps_eq))) < 1e-10 * scale_pa
    # elastic consistency: the returned stress is the trial minus D times the inelastic
    # strain, plastic and opening (the positive volumetric part; a compaction stays plastic)
    opening = float(result.opening_strain)
    inelastic = result.plastic_strain_increment + opening / 3.0 * jnp.array([1.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(trial - params.elastic.stiffness() @ inelastic, result.stress, atol=1e-8)
    volumetric = (float(trace(trial)) - float(trace(result.stress))) / (3.0 * float(params.elastic.bulk_modulus))
    assert opening == pytest.approx(max(volumetric, 0.0), rel=1e-12, abs=1e-300)
    assert float(trace(result.plastic_strain_increment)) == pytest.approx(min(volumetric, 0.0), rel=1e-9, abs=1e-18)
    # the whole trial deviator became plastic strain: eps_eq grows by II / (sqrt(3) G)
    growth = float(second_invariant(trial)) / (np.sqrt(3.0) * float(params.elastic.shear_modulus))
    assert float(result.eps_eq) - APEX_EPS == pytest.approx(growth, rel=1e-12)


def test_return_is_continuous_into_the_apex():
    """Along a ray of trials the cone return's deviator shrinks to the apex, every return
    converges, and the switch to the apex return leaves no jump larger than a few steps
    of the ray. Newton starts near the apex from the Drucker-Prager estimate; next to the
    apex, where it fails (scale 1.01 of this ray), one continuation solve along the ray
    finishes the return."""
    params = plasol.PlasolParams()
    scales = np.linspace(0.6, 1.1, 51)
    results = jax.jit(jax.vmap(lambda s: plasol.return_map(params, s * APEX_TRIAL, APEX_EPS)))(scales)
    apex = np.asarray(results.at_apex)
    iterations = np.asarray(results.iterations)
    assert np.all(np.asarray(results.converged))
    # the cone return reaches the apex at scale 1.0242 (test below)
    np.testing.assert_array_equal(apex, scales > 1.0242)
    assert int(iterations[scales < 1.0].max()) <= 12
    assert int(iterations[~apex].max()) <= _plasol_return.RETURN_MAX_ITERATIONS + _plasol_return.CONTINUATION_MAX_ITERATIONS
    deviator_size = np.asarray(jax.vmap(second_invariant)(results.stress))
    assert np.all(np.diff(deviator_size[~apex]) < 0)
    jumps = np.asarray(jax.vmap(stress_norm)(jnp.diff(results.stress, axis=0)))
    assert jumps.max() < 0.05 * float(stress_norm(APEX_TRIAL))


def test_the_switch_to_the_apex_return_is_continuous():
    """At the point of the ray where the return switches to the apex (bisected to round-off)
    the returned stress has no jump: the cone return has shrunk its deviator to zero there
    (Newton fails next to it, and the continuation along the ray carries the return to
    within round-off of the apex)."""
    params = plasol.PlasolParams()
    at = jax.jit(lambda s: plasol.return_map(params, s * APEX_TRIAL, APEX_EPS))
    below, above = 0.9, 1.1
    assert not bool(at(below).at_apex) and bool(at(above).at_apex)
    for _ in range(50):
        middle = 0.5 * (below + above)
        below, above = (below, middle) if bool(at(middle).at_apex) else (middle, above)
    jump = float(stress_norm(at(above).stress - at(below).stress))
    assert jump < 1e-6 * float(stress_norm(APEX_TRIAL))


def test_batched_newton_steps_only_the_points_still_iterating(monkeypatch):
    """Under vmap the return map's Newton iterations run compacted: each point takes the
    steps it takes alone, and a batch pays for the points still iterating only (here one
    plastic point among 40 elastic ones, stepped in blocks of 4 lanes)."""
    params = plasol.PlasolParams()
    elastic = jnp.tile(jnp.array([-1e3, -1e3, -1e3, 0.0]), (40, 1)) * jnp.linspace(1.0, 2.0, 40)[:, None]
    trials = jnp.concatenate([elastic[:17], 0.8 * APEX_TRIAL[None], elastic[17:]])
    lane_steps = []
    original = _plasol_return._newton_update

    def counted(x, inputs, plastic):
        jax.debug.callback(lambda lane: lane_steps.append(lane), x[0])  # once per lane under vmap
        return original(x, inputs, plastic)

    monkeypatch.setattr(_plasol_return, "NEWTON_BLOCK", 4)
    monkeypatch.setattr(_plasol_return, "NEWTON_MAX_BLOCKS", 16)
    monkeypatch.setattr(_plasol_return, "_newton_update", counted)
    batched = jax.jit(jax.vmap(lambda t: plasol.return_map(params, t, APEX_EPS)))(trials)
    jax.effects_barrier()
    stepped = list(lane_steps)
    one_by_one = jax.jit(lambda ts: jax.lax.map(lambda t: plasol.return_map(params, t, APEX_EPS), ts))(trials)
    iterations = np.asarray(batched.iterations)
    np.testing.assert_array_equal(iterations, np.asarray(one_by_one.iterations))
    np.testing.assert_allclose(np.asarray(batched.stress), np.asarray(one_by_one.stress), rtol=1e-12, atol=1e-9)
    assert bool(batched.plastic[17]) and not np.asarray(batched.plastic)[np.arange(41) != 17].any()
    assert iterations[17] >= 3
    # One block of 4 lanes per step (the point and 3 fill lanes); lock-step would be 41 lanes.
    assert len(stepped) == 4 * iterations[17]


def test_apex_return_is_differentiable():
    params = plasol.PlasolParams()
    trial = 1.5 * APEX_TRIAL

    @jax.jit  # op-by-op dispatch of the return map is slow
    def mean_stress(t):
        return mean_pressure(plasol.return_map(params, t, APEX_EPS).stress)

    gradient = jax.jit(jax.grad(mean_stress))(trial)
    direction = jnp.array([0.3, -0.2, 0.1, 0.5])
    h = 1.0  # Pa
    fd = (mean_stress(trial + h * direction) - mean_stress(trial - h * direction)) / (2 * h)
    assert np.all(np.isfinite(np.asarray(gradient)))
    assert float(gradient @ direction) == pytest.approx(float(fd), rel=1e-6)


def test_continued_return_is_differentiable():
    """Next to the apex (scale 1.01 of the ray, where Newton from the predictor fails and the
    continuation finishes the return) the derivative of the returned stress in the trial
    and in the final cohesion matches central differences."""
    trial = 1.01 * APEX_TRIAL

    @jax.jit
    def returned(t, c_f):
        result = plasol.return_map(plasol.PlasolParams(cohesion_f=c_f), t, APEX_EPS)
        return result.stress, result.iterations

    _, iterations = returned(trial, 10e3)
    assert int(iterations) > _plasol_return.RETURN_MAX_ITERATIONS  # the continuation ran
    direction = jnp.array([0.3, -0.2, 0.1, 0.5])
    along_trial = jax.jit(jax.jacfwd(lambda t: returned(t, 10e3)[0]))(trial) @ direction
    in_cohesion = jax.jit(jax.jacfwd(lambda c: returned(trial, c)[0]))(10e3)
    h_trial, h_cohesion = 1e-2, 1e-2  # Pa: the returns stay on the cone
    fd_trial = (returned(trial + h_trial * direction, 10e3)[0] - returned(trial - h_trial * direction, 10e3)[0]) / (2 * h_trial)
    fd_cohesion = (returned(trial, 10e3 + h_cohesion)[0] - returned(trial, 10e3 - h_cohesion)[0]) / (2 * h_cohesion)
    np.testing.assert_allclose(along_trial, fd_trial, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(in_cohesion, fd_cohesion, rtol=1e-5, atol=1e-9)


def test_no_nan_at_zero_stress():
    """At zero stress and a zero increment the point stays at zero, and the tangent is the
    elastic one (no yield: f = 0 is on the surface at C = 0, inside it at C > 0), with
    no NaN from the invariants' square roots."""
    zero = MaterialState.initial()
    assert second_invariant(jnp.zeros(4)) == 0.0
    assert np.all(np.isfinite(jax.grad(lambda s: second_invariant(s) + lode_sine(s))(jnp.zeros(4))))

    def response(increment, c):
        params = plasol.PlasolParams(cohesion_0=c, cohesion_f=c)
        new, _ = plasol.update(params, zero, increment, 1.0)
        return jnp.sum(new.stress) + new.eps_eq, new

    gradient = jax.jit(jax.grad(response, argnums=(0, 1), has_aux=True))
    elastic = plasol.PlasolParams().elastic
    # d sum(sigma) / d eps: the column sums of D, 3K for the normal strains, G for the shear
    tangent = np.array([3.0, 3.0, 3.0, 0.0]) * float(elastic.bulk_modulus) + np.array([0, 0, 0, 1.0]) * float(
        elastic.shear_modulus
    )
    # with C = 0 the zero-stress point sits on the apex
    for c in (10e3, 0.0):
        (d_increment, d_cohesion), new = gradient(jnp.zeros(4), c)
        np.testing.assert_array_equal(np.asarray(new.stress), 0.0)
        assert float(new.eps_eq) == 0.0 and float(new.opening_strain) == 0.0
        np.testing.assert_allclose(np.asarray(d_increment), tangent, rtol=1e-12)
        assert float(d_cohesion) == 0.0


@pytest.mark.slow  # a separate 10 s compilation of the batched return map
def test_vmap_over_particles():
    """The batched update gives what each particle gets alone, to round-off: two elastic
    points (p = 10, 100 kPa) and one sheared through yield (p = 50 kPa)."""
    pressures = jnp.array([1e4, 5e4, 1e5])
    states = jax.vmap(lambda p: MaterialState.initial(jnp.array([-p, -p, -p, 0.0])))(pressures)
    increments = jnp.array([[0.0, -5e-3, 0.0, 0.0], [4e-3, -2e-2, 2e-3, 8e-3], [0.0, -1e-4, 0.0, 1e-4]])
    new, info = jax.jit(jax.vmap(plasol.update, in_axes=(None, 0, 0, None)))(
        SOFT, states, increments, 1.0
    )
    assert new.stress.shape == (3, 4) and bool(jnp.all(info.converged))
    # The two compiled programs may round differently: flags and iteration counts must be
    # equal, values equal to the last bit or two (measured 2026-12-19: at most 1 ulp, 1.6e-16).
    yielding = []
    for k in range(3):
        one, one_info = UPDATE(SOFT, jax.tree.map(lambda x: x[k], states), increments[k], 1.0)
        pairs = zip(jax.tree.leaves(jax.tree.map(lambda x: x[k], (new, info))), jax.tree.leaves((one, one_info)))
        for batched, alone in pairs:
            batched, alone = np.asarray(batched), np.asarray(alone)
            if np.issubdtype(alone.dtype, np.floating):
                np.testing.assert_allclose(batched, alone, rtol=5e-16, atol=0.0)
            else:
                np.testing.assert_array_equal(batched, alone)
        yielding.append(bool(one_info.yielding))
    assert yielding == [False, True, False], yielding


@pytest.mark.slow  # about 20 s of compilation on a 2-core machine
def test_taylor_remainder_in_final_cohesion():
    """q at the end of a short undrained plastic path, as a function of C_f."""

    def end_q(c_f):
        params = plasol.PlasolParams(
            phi_c0=20.0, phi_cf=30.0, phi_e0=20.0, phi_ef=30.0, psi_cf=-5.0, psi_ef=-5.0,
            cohesion_0=2e3, cohesion_f=c_f,
        )
        history = drive.isochoric_triaxial(plasol.update, params, CONFINED, -0.02, 20)
        return history.q[-1], history.eps_eq > 0.0

    # one compiled function gives value, plastic flags and forward derivative
    with_tangent = jax.jit(lambda c: jax.jvp(end_q, (c,), (1.0,)))
    value = lambda c: with_tangent(c)[0]  # noqa: E731
    c0, h = 10e3, 1.0
    (j0, _), (dj, _) = with_tangent(c0)
    assert dj != 0.0
    epsilons = 200.0 * 0.5 ** np.arange(5)
    remainders = []
    for eps in epsilons:
        assert np.array_equal(value(c0 + eps * h)[1], value(c0)[1])  # no switch
        remainders.append(abs(value(c0 + eps * h)[0] - j0 - eps * dj * h))
    rates = np.log2(np.array(remainders[:-1]) / np.array(remainders[1:]))
    print('Taylor R1', remainders, 'rates', rates)
    assert rates.min() >= 1.9, (remainders, rates)


@pytest.mark.parametrize(
    "field, value",
    [("phi_c0", 0.0), ("phi_ef", 95.0), ("psi_cf", -95.0), ("cohesion_f", -1.0), ("b_p", 0.0),
     ("lode_exponent", 0.2)],
)
def test_bad_parameters_raise(field, value):
    with pytest.raises(ValueError, match=field):
        plasol.PlasolParams(**{field: value})


def test_taylor_rule_range_is_checked():
    with pytest.raises(ValueError, match="psi_c0"):
        plasol.PlasolParams(phi_c0=5.0, phi_cf=80.0, psi_cf=-20.0)
