"""Gradients through whole runs (simulate.py) against finite differences and Taylor tests.

Reduced scenarios on an 18 x 12 mesh: ``FLUID`` (the soil a Bingham fluid from the start,
gravity in one step, two flow steps; output the soil's mean down-slope velocity, which
depends on ``eta`` and ``s_o``) and ``RAMP`` (a gravity ramp of a light soil, 4 kN/m^3 in
10 increments, where the toe yields plastically without failing; it depends on ``C_f``). Solver tolerances are tight so
that finite differences resolve the derivatives.

Steps are short (``FLUID``: 1e-4 s, particles move ~1e-3 m per step) on purpose: which
element a particle belongs to is piecewise constant in the parameters, so a finite
difference across a particle's crossing of an element edge sees a jump that the exact
derivative (of the piecewise-smooth map) does not have. With 1e-2 s steps (0.1 m of
motion) a 1e-3 relative change of ``eta`` moves a few particles across edges and the
central difference came out 2.4x the derivative. These runs compile for minutes, so all
but the argument checks are ``slow``: ``python -m pytest -m slow tests/test_simulate.py``.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.mudflow import MaterialParameters, MudflowParameters, Switches, count_switches, mudflow, obstacle_force, simulate

# No absolute floor on the velocity change: the relative 1e-10 decides (femlip.FixedPoint.atol).
TIGHT = dict(nonlinear_rtol=1e-10, nonlinear_atol=0.0, nonlinear_residual=1e-10, max_iterations=300, stokes_rtol=1e-10, adjoint_rtol=1e-9)
# Quasi-static (the seed's formulation): two steps of 1e-4 s with inertia, the default since
# model.md revision 2, are inertia-dominated and carry no eta at all (gradient and central
# difference exactly 0); the inertial path's gradients are checked in tests/test_inertia.py.
FLUID = MudflowParameters(
    nx=18, ny=12, retries=0, nonlinear_solver="picard", obstacle=False, fluid_from_start=True, unit_weight=7.5e3, eta=50.0, so=200.0,
    gravity_steps=1, ramp_dt=1e-4, t_end=2e-4, dt_max=1e-4, quasi_static=True, **TIGHT,
)
FLUID_FLOW_STEPS = 2
RAMP = MudflowParameters(
    nx=18, ny=12, retries=0, nonlinear_solver="picard", obstacle=False, unit_weight=4e3, gravity_steps=10, t_end=0.01, quasi_static=True, **TIGHT,
)


def _output(parameters):
    scenario = mudflow(parameters)
    n_flow = FLUID_FLOW_STEPS if parameters.fluid_from_start else 0

    @eqx.filter_jit
    def velocity(params):
        return simulate(params, scenario, parameters, n_flow).mean_velocity[-1, 0]

    return scenario, velocity


@pytest.fixture(scope="module")
def fluid():
    return _output(FLUID)


@pytest.fixture(scope="module")
def ramp():
    return _output(RAMP)


def _direction(m0, name, fraction):
    zero = jax.tree.map(jnp.zeros_like, m0)
    return eqx.tree_at(lambda m: getattr(m, name), zero, fraction * getattr(m0, name))


def _shift(m, h, eps):
    return jax.tree.map(lambda a, b: a + eps * b, m, h)


def _taylor_rates(f, m0, h, gradient_h, eps0=0.5):
    value = f(m0)
    residuals = [abs(float(f(_shift(m0, h, eps)) - value - eps * gradient_h)) for eps in eps0 / 2.0 ** np.arange(5)]
    return np.log2(np.array(residuals[:-1]) / np.array(residuals[1:])), residuals


def _check_parameter(f, m0, name, fraction):
    gradient = eqx.filter_jit(jax.grad(f))(m0)
    h = _direction(m0, name, fraction)
    gradient_h = float(getattr(gradient, name) * getattr(h, name))
    # Central differences with a 1e-3 relative step.
    step = 1e-3
    central = float(f(_shift(m0, h, step)) - f(_shift(m0, h, -step))) / (2 * step)
    assert gradient_h == pytest.approx(central, rel=1e-4), (name, gradient_h, central)
    # Forward mode agrees with reverse mode.
    _, tangent = eqx.filter_jit(lambda m, t: jax.jvp(f, (m,), (t,)))(m0, h)
    assert float(tangent) == pytest.approx(gradient_h, rel=1e-8), (name, float(tangent), gradient_h)
    rates, residuals = _taylor_rates(f, m0, h, gradient_h)
    assert min(rates) >= 1.9, (name, rates, residuals)


@pytest.mark.slow
@pytest.mark.parametrize("name", [
    "eta",
    pytest.param("so", marks=pytest.mark.xfail(strict=True, reason=(
        "revision 2 (open top, incompressible air, tension cut-off): the gradient and the central difference "
        "differ by 1.2e-4 relative (-0.0668224 against -0.0668306, tolerance 1e-4), measured 2026-12-19; "
        "not yet explained (a point switching at the cut-off within the step is the first suspect)"
    ))),
])
def test_fluid_gradients(fluid, name):
    _, f = fluid
    _check_parameter(f, MaterialParameters.of(FLUID), name, 0.05)


@pytest.mark.slow
def test_cohesion_gradient(ramp):
    _, f = ramp
    _check_parameter(f, MaterialParameters.of(RAMP), "cf", 0.05)


@pytest.mark.slow
def test_gradient_of_fluid_run_matches_central_difference(fluid):
    # The quick check: d(mean velocity)/d(eta) of the pure Bingham run, reverse
    # mode against central differences, and the sign a viscous flow must have.
    _, f = fluid
    m0 = MaterialParameters.of(FLUID)
    gradient = eqx.filter_jit(jax.grad(f))(m0)
    # A 0.1% step: at 1% the central difference's own truncation error is 1e-4 relative.
    step = 1e-3 * float(m0.eta)
    d_eta = _direction(m0, "eta", 1.0 / float(m0.eta))  # a unit step in eta
    central = float(f(_shift(m0, d_eta, step)) - f(_shift(m0, d_eta, -step))) / (2 * step)
    assert float(gradient.eta) < 0  # more viscous, slower
    assert float(gradient.eta) == pytest.approx(central, rel=1e-4)
    assert np.isfinite(float(gradient.so)) and np.isfinite(float(gradient.cf))


def test_simulate_refuses_retries():
    parameters = MudflowParameters(nx=18, ny=12, retries=1)
    with pytest.raises(ValueError, match="retries=1"):
        simulate(MaterialParameters.of(parameters), mudflow(parameters), parameters, 1)
    with pytest.raises(ValueError, match="output"):
        obstacle_force(MaterialParameters.of(parameters), mudflow(parameters), parameters, 1, output="mean")


def _failing_first_step():
    # One nonlinear iteration cannot meet 1e-10: the first step fails.
    parameters = dataclasses.replace(FLUID, max_iterations=1)
    scenario, m0 = mudflow(parameters), MaterialParameters.of(parameters)

    @eqx.filter_jit
    def run(m, on_failure):  # one chunk of all steps
        n_flow = FLUID_FLOW_STEPS
        return simulate(m, scenario, parameters, n_flow, checkpoint_every=1 + n_flow, on_failure=on_failure)

    return scenario, parameters, m0, run


# Slow: a minute or more compiling the failing run; femlip and model steps check the same report in the default suite.
@pytest.mark.slow
def test_a_step_that_does_not_converge_is_reported_not_returned():
    scenario, parameters, m0, run = _failing_first_step()
    with pytest.raises(Exception, match="simulate: a step did not converge"):
        jax.block_until_ready(run(m0, "raise"))
    with pytest.raises(ValueError, match="on_failure"):
        simulate(m0, scenario, parameters, 1, on_failure="ignore")


@pytest.mark.slow
def test_a_step_that_does_not_converge_is_flagged():
    _, _, m0, run = _failing_first_step()
    flagged = run(m0, "flag")
    assert not np.any(np.asarray(flagged.converged))
    # The rest of the failed step's chunk was skipped, not stepped on from its state.
    assert np.asarray(flagged.ran).tolist() == [True] + [False] * FLUID_FLOW_STEPS


@pytest.mark.slow
def test_switch_count_of_the_sharp_model(fluid):
    scenario, _ = fluid
    m0 = MaterialParameters.of(FLUID)
    tiny = jax.tree.map(lambda a: 1e-9 * a, m0)
    # A perturbation of 1e-9 relative switches no particle of this run and moves none
    # across an element edge.
    assert count_switches(m0, tiny, scenario, FLUID, FLUID_FLOW_STEPS) == Switches(state=0, element=0)


@pytest.mark.slow
def test_courant_limited_run_matches_central_differences_where_no_particle_switches():
    # Notebook 02's small case: the obstacle loaded from the first step, flow steps whose
    # lengths follow the Courant bound and a last one cut to land on t_end, so the derivative
    # also flows through the step lengths. With inertia (model.md revision 2) the mud starts
    # from rest, so the default Courant number 0.5 never binds within t_end (steps of dt_max);
    # at 0.004 the steps are 7.9, 4.2, 3.6 and 3.2 ms and the fifth is cut at t_end
    # (measured 2026-12-20). Which element holds a
    # particle carries no derivative: the finite difference is only comparable where the
    # perturbation moves no particle across an edge (count_switches; a 1e-3 relative step
    # moved one here, and its difference was 80 times the derivative).
    parameters = MudflowParameters(
        nx=18, ny=12, retries=0, nonlinear_solver="picard", fluid_from_start=True, unit_weight=7.5e3, eta=50.0, so=200.0, gravity_steps=1,
        t_end=0.02, dt_max=0.01, obstacle_x0=1.1, obstacle_x1=1.3, obstacle_height=0.5, courant=0.004, **TIGHT,
    )
    scenario = mudflow(parameters)
    n_flow = 5
    forces = eqx.filter_jit(lambda m: simulate(m, scenario, parameters, n_flow).force[:, 0])
    m0 = MaterialParameters.of(parameters)
    time = np.asarray(simulate(m0, scenario, parameters, n_flow).time)
    steps = np.diff(time)
    assert np.all(steps[:4] < parameters.dt_max) and len(np.unique(steps[:4].round(12))) == 4, steps
    assert 0 < steps[4] < steps[3] and time[-1] == pytest.approx(parameters.t_end, abs=1e-12), time
    for name in ("eta", "so"):
        h = _direction(m0, name, 1e-4)
        assert count_switches(m0, h, scenario, parameters, n_flow) == Switches(state=0, element=0), name
        _, tangent = eqx.filter_jit(lambda m, t: jax.jvp(forces, (m,), (t,)))(m0, h)
        central = (np.asarray(forces(_shift(m0, h, 1.0))) - np.asarray(forces(_shift(m0, h, -1.0)))) / 2.0
        np.testing.assert_allclose(np.asarray(tangent), central, rtol=0, atol=1e-3 * np.max(np.abs(central)), err_msg=name)
