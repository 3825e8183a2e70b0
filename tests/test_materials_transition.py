"""Second-order work and the SOLID -> FAILED -> FLUID <-> REST machine (model.md 6)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.materials import drive, plasol, transition
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.state import FAILED, FLUID, REST, SOLID, MaterialState

# Loose, contractant soil: friction hardens 10 -> 30 deg, dilatancy -25 -> -5 deg (Taylor).
# Undrained, plastic compaction must be balanced by elastic swelling, so p falls and q
# peaks on the way up the hardening surfaces, before the final (limit) surface.
LOOSE = plasol.PlasolParams(
    phi_c0=10.0, phi_cf=30.0, phi_e0=10.0, phi_ef=30.0, psi_cf=-5.0, psi_ef=-5.0,
    cohesion_0=0.0, cohesion_f=0.0,
)
CONSOLIDATED = MaterialState.initial(jnp.array([-1e5, -1e5, -1e5, 0.0]))
AXIAL, STEPS = -0.05, 200


def first(mask):
    return int(np.argmax(np.asarray(mask)))


def test_second_order_work_vanishes_at_the_undrained_peak_inside_the_limit_surface():
    history = jax.jit(drive.isochoric_triaxial, static_argnums=(0, 4))(
        plasol.update, LOOSE, CONSOLIDATED, AXIAL, STEPS
    )
    assert bool(history.converged.all())
    q, d2w = np.asarray(history.q), np.asarray(history.d2w)
    peak = int(np.argmax(q))
    assert 0 < peak < STEPS - 1
    assert first(np.diff(q) < 0) + 1 == peak + 1 == first(d2w < 0)
    final = plasol.PlasolParams(
        phi_c0=30.0, phi_cf=30.0, phi_e0=30.0, phi_ef=30.0, psi_cf=-5.0, psi_ef=-5.0,
        cohesion_0=0.0, cohesion_f=0.0,
    )
    f_limit = plasol.yield_function(final, history.stress[peak], 0.0)
    print(f"peak q = {q[peak]:.1f} Pa at increment {peak}, f_limit = {f_limit:.1f} Pa")
    assert f_limit < 0.0


def test_state_machine_fails_one_step_after_the_sign_change_then_fluidises():
    params = transition.TransitionParams(plasol=LOOSE, bingham=BinghamParams())
    history = jax.jit(drive.isochoric_triaxial, static_argnums=(0, 4))(
        transition.update, params, CONSOLIDATED, AXIAL, STEPS
    )
    phase, d2w = np.asarray(history.phase), np.asarray(history.d2w)
    failed_at = first(phase != SOLID)
    # a failed point whose J already exceeds s_o fluidises in the same step
    assert phase[failed_at] in (FAILED, FLUID)
    # explicit test: increments of the previous step decide the flag of this one
    assert failed_at == first(d2w < params.d2w_threshold) + 1
    assert np.all(phase[failed_at + 1 :] != SOLID)
    assert FLUID in phase  # q ~ 60 kPa >> s_o = 1.5 kPa


def test_rest_and_refluidize():
    # a flowing point just above s_o = 1.5 kPa in the J = II norm
    flowing = eqx.tree_at(
        lambda s: (s.phase, s.failure),
        MaterialState.initial(jnp.array([-1e4, -1e4, -1e4, 1.6e3])),
        (jnp.asarray(FLUID, dtype=jnp.int32), jnp.ones(())),
    )
    update = jax.jit(transition.update)
    shear = jnp.array([0.0, 0.0, 0.0, 1e-4])
    for refluidize in (True, False):
        params = transition.TransitionParams(refluidize=refluidize)
        state, _ = update(params, flowing, -shear, 0.01)  # unload: J_trial < s_o
        assert int(state.phase) == REST
        state, info = update(params, state, 3.0 * shear, 0.01)  # reload above s_o
        assert int(state.phase) == (FLUID if refluidize else REST)
        assert bool(info.yielding) == refluidize


def test_apex_points_fluidise_only_with_the_option():
    """A SOLID point torn open (its stress at the apex of the cone, its second-order work
    positive, so the d2W test never fails it) fails and flows with ``apex_fluidises``;
    without it, it stays on Plasol. Points off the apex are not affected."""
    plasol_params = plasol.PlasolParams()
    apex_stress, apex_eps_eq, _ = plasol.apex_return(plasol_params, jnp.array([5e4, 5e4, 5e4, 0.0]), 0.1)
    assert float(apex_stress[3]) == 0.0 and float(apex_stress[0]) > 0.0
    torn = eqx.tree_at(
        lambda s: (s.stress, s.eps_eq, s.stress_increment, s.strain_increment),
        MaterialState.initial(),
        (apex_stress, apex_eps_eq, jnp.array([1.0, 1.0, 1.0, 0.0]), jnp.array([1e-3, 1e-3, 1e-3, 0.0])),
    )
    on_cone = eqx.tree_at(lambda s: s.stress, torn, jnp.array([-2e4, -2e4, -2e4, 8e3]))
    shear = jnp.array([0.0, 0.0, 0.0, 2e-2])  # engineering shear over dt: trial J >> s_o
    update = jax.jit(transition.update)
    for option in (False, True):
        params = transition.TransitionParams(plasol=plasol_params, apex_fluidises=option)
        state, info = update(params, torn, shear, 0.01)
        if option:
            assert int(state.phase) == FLUID and bool(info.yielding)
            # Bingham: J = s_o + 2 eta e_II, e_II = 1 / s here; the relaxation time eta / G is far below dt
            j = float(jnp.sqrt(state.stress[3] ** 2 + (state.stress[0] - state.stress[1]) ** 2 / 4))
            assert j == pytest.approx(1.5e3 + 2 * 150.0 * 1.0, rel=1e-2)
        else:
            assert int(state.phase) == SOLID
        assert int(update(params, MaterialState.initial(), shear, 0.01)[0].phase) == SOLID
        assert int(update(params, on_cone, 0.0 * shear, 0.01)[0].phase) == SOLID


def test_second_order_work_is_skipped_for_tiny_increments():
    d2w, tested = transition.second_order_work(jnp.zeros(4), jnp.ones(4), 1e-6, 1e-14)
    assert not bool(tested) and np.isnan(d2w)
    d2w, tested = transition.second_order_work(jnp.array([1.0, 0, 0, 0]), jnp.array([-1.0, 0, 0, 0]))
    assert bool(tested) and d2w == pytest.approx(-1.0)


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="d2w_threshold"):
        transition.TransitionParams(d2w_threshold=2.0)
    with pytest.raises(ValueError, match="smooth_width"):
        transition.TransitionParams(smooth_width=-1.0)


@pytest.mark.slow
def test_smooth_model_tends_to_the_sharp_one_and_has_gradients():
    def end(width, yield_stress):
        params = transition.TransitionParams(
            plasol=LOOSE, bingham=BinghamParams(yield_stress=yield_stress), smooth_width=width
        )
        history = drive.isochoric_triaxial(transition.update, params, CONSOLIDATED, AXIAL, 120)
        return history.q

    sharp = jax.jit(lambda s: end(0.0, s))(1.5e3)
    narrow = jax.jit(lambda s: end(1e-9, s))(1.5e3)
    np.testing.assert_allclose(narrow, sharp, rtol=1e-9, atol=1e-6)
    smooth_end = jax.jit(lambda s: end(0.05, s)[-1])
    gradient = float(jax.jit(jax.grad(lambda s: end(0.05, s)[-1]))(1.5e3))
    # Central differences converge to it at second order. Measured 2026-12-19: 1.7439982 Pa/Pa,
    # relative differences -1.1e-7, -2.8e-8, -6.9e-9, -1.7e-9 at h = 8, 4, 2, 1 Pa.
    differences = []
    for h in (8.0, 4.0, 2.0, 1.0):  # Pa
        central = float((smooth_end(1.5e3 + h) - smooth_end(1.5e3 - h)) / (2 * h))
        differences.append(abs(gradient / central - 1))
        print(f"d q_end / d s_o = {gradient!r}, central difference (h = {h} Pa) {central!r}, "
              f"relative {gradient / central - 1:+.2e}")
    assert abs(gradient) > 1.0
    assert differences[-1] < 5e-9, differences
    assert np.all(np.array(differences[:-1]) / np.array(differences[1:]) > 3.0), differences


# Drained soil that peaks: friction hardens fast (20 -> 30 deg over b_p = 0.002) while the
# cohesion softens slowly (30 kPa -> 0 over b_c = 0.02), so sigma_1 rises past first yield,
# peaks and falls (validation.md: "d2W = dsigma_1 deps_1, zero at the peak of sigma_1").
PEAKING = plasol.PlasolParams(
    phi_c0=20.0, phi_cf=30.0, phi_e0=20.0, phi_ef=30.0, psi_cf=0.0, psi_ef=0.0,
    cohesion_0=3e4, cohesion_f=0.0, b_p=0.002, b_c=0.02,
)
DRAINED_AXIAL, DRAINED_STEPS = -0.1, 200


def test_second_order_work_vanishes_at_the_drained_peak_of_sigma_1():
    # Drained triaxial compression at constant lateral stress (the driver's mixed control).
    history = jax.jit(drive.drained_triaxial, static_argnums=(0, 4))(
        plasol.update, PEAKING, CONSOLIDATED, DRAINED_AXIAL, DRAINED_STEPS
    )
    stress, d2w, converged = history.stress, history.d2w, history.converged
    assert bool(converged.all())
    stress, d2w = np.asarray(stress), np.asarray(d2w)
    np.testing.assert_allclose(stress[:, 0], -1e5, rtol=1e-10)  # drained: lateral stress held
    sigma_1 = stress[:, 1]  # most compressive: its peak is its minimum
    peak = int(np.argmin(sigma_1))
    assert 10 < peak < DRAINED_STEPS - 10
    print(f"sigma_1 peaks at {sigma_1[peak]:.1f} Pa at increment {peak}; d2W around it {d2w[peak - 1 : peak + 3]}")
    # a hardening-softening peak well past first yield (75), not the elastic limit
    assert first(np.asarray(history.eps_eq) > 0) < peak - 10
    # first drop of |sigma_1| and first negative d2W both at increment peak + 1
    assert first(np.diff(sigma_1) > 0) + 1 == peak + 1 == first(d2w < 0)
