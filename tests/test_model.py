"""Time loop: no retrace between steps, the Courant bound, run bookkeeping."""

import equinox as eqx
import jax
import numpy as np
import pytest

from jaxlip.model import run, step
from jaxlip.scenarios.rayleigh_taylor import first_peak, rayleigh_taylor
from jaxlip.swarm import particles_per_element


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
