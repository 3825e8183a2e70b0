"""The seed scenario's dynamics under model.md revision 2 against closed forms: a block
sliding on the frictionless slope, the open top, the Courant bound and the stop at rest."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.mudflow import AIR, MudflowParameters, advance, mudflow, rest_time, run_mudflow, step_inputs
from test_mudflow import TINY, pytestmark  # noqa: F401  (pytestmark: test_mudflow.py's xdist group)

# A block that cannot fail (C_f = 1 GPa), clear of the wall and 0.8 m short of the obstacle
# (it slides 9 cm in the run): nothing but the 1e-2 Pa s air resists it along the
# frictionless slope.
SLIDE = dict(nx=18, ny=12, soil_x0=0.6, cf=1e9, gravity_steps=1, ramp_dt=1e-3, t_end=0.2, dt_max=0.02, stop_at_rest=False)
# The runs of this file and of test_mudflow.py share one compiled chunk of CHUNK steps (the
# same mesh, materials and solver settings; the rest are values): test_mudflow.py's xdist
# group, imported above, keeps them in one process.
CHUNK = TINY["output_every"]


@pytest.fixture(scope="module")
def slide():
    """The block's run to t_end, in chunks as ``run_mudflow`` steps it (a strongly typed rest
    tally as its own: a weakly typed one would compile the chunk anew)."""
    p = MudflowParameters(**SLIDE)
    scenario = mudflow(p)
    run, state, chunks = eqx.filter_jit(advance), scenario.state, []
    for first in range(0, 1 + round(p.t_end / p.dt_max) + 2, CHUNK):
        state, records = run(scenario, state, step_inputs(p, first, CHUNK, p.t_end), jnp.asarray(0.0, dtype=float))
        chunks.append(records)
    series, observation, ran = jax.tree.map(lambda *a: np.concatenate(a), *chunks)
    return p, series, observation, ran


def test_a_block_on_the_frictionless_slope_accelerates_at_g_sin_slope(slide):
    p, series, observation, ran = slide
    assert bool(np.all(np.asarray(series.converged)[ran]))
    time = np.asarray(observation.time)[ran][1:]  # flow steps (the one ramp step ends at t = 0)
    speed = np.asarray(observation.mean_velocity)[ran][1:, 0]
    assert time[-1] == pytest.approx(p.t_end)
    # The ramp's step of ramp_dt is the first of the motion; the clock starts after it.
    expected = p.gravity * math.sin(math.radians(p.slope)) * (time + p.ramp_dt)
    # The issue asks for 1%; measured 2.9e-4 at worst (2026-12-24; 3.0e-4 without the obstacle,
    # 2026-12-19), so a tenth of that bound.
    np.testing.assert_allclose(speed, expected, rtol=1e-3)
    # No point of the block yields or fails.
    counts = np.asarray(observation.phase_counts)[ran]
    assert np.all(counts[:, 1:] == 0) and np.all(np.asarray(observation.n_plastic)[ran] == 0)


def test_the_step_is_bounded_by_soil_and_obstacle_particles_not_by_the_air():
    scenario = mudflow(MudflowParameters(nx=18, ny=12))
    model, swarm = scenario.model, scenario.state.swarm
    bounding = np.asarray(model.bounding(swarm))
    material = np.asarray(swarm.material)
    active = np.asarray(swarm.active)
    assert not bounding[active & (material == AIR)].any()
    assert bounding[active & (material != AIR)].all() and not bounding[~active].any()
    # The fillers are the air: removed where they leave through the open top or overshoot a wall.
    np.testing.assert_array_equal(np.asarray(model.active_filler(swarm)), active & (material == AIR))
    assert model.open_top and not mudflow(MudflowParameters(nx=18, ny=12, open_top=False)).model.open_top


def test_the_top_is_open_and_the_air_incompressible_by_default():
    scenario = mudflow(MudflowParameters(nx=18, ny=12))
    mesh, bc = scenario.model.mesh, scenario.model.physics.bc
    fixed = np.asarray(bc.fixed).reshape(mesh.n_nodes, 2)
    x, y = np.asarray(mesh.node_coordinates()).T
    interior_top = (y == mesh.ly) & (x > 0) & (x < mesh.lx)
    assert not fixed[interior_top].any()
    closed = mudflow(MudflowParameters(nx=18, ny=12, open_top=False)).model.physics.bc
    assert np.asarray(closed.fixed).reshape(mesh.n_nodes, 2)[interior_top, 1].all()
    air = scenario.model.physics.law_params("air")
    assert float(air.bulk_viscosity) == math.inf
    assert float(mudflow(MudflowParameters(nx=18, ny=12, air_bulk_viscosity=1e-2)).model.physics.law_params("air").bulk_viscosity) == 1e-2


def test_a_soil_that_holds_comes_to_rest_and_the_run_ends_there(tmp_path):
    # Light soil that does not fail in the ramp: after it the soil only rings down, so the
    # run ends once its rms speed has stayed below rest_speed for rest_duration.
    p = MudflowParameters(nx=18, ny=12, unit_weight=1.6e3, gravity_steps=4, output_every=CHUNK, t_end=1.0, dt_max=0.02)
    summary = run_mudflow(p, tmp_path, progress=False, figures=False)
    rows = summary["rows"]
    assert summary["ended"] == "rest" and rows[-1]["t"] < p.t_end
    flow = [r for r in rows if r["t"] > 0]
    quiet = [r for r in flow if r["soil_rms_speed"] < p.rest_speed]
    # It stopped as soon as the quiet time reached rest_duration, not later.
    assert rows[-1]["quiet_for"] >= p.rest_duration - 1e-9
    assert rows[-1]["quiet_for"] - rows[-1]["dt"] < p.rest_duration - 1e-9
    assert len(quiet) >= round(p.rest_duration / p.dt_max)
    assert rest_time(rows, p) == pytest.approx(rows[-1]["t"] - rows[-1]["quiet_for"])
    assert summary["closing"]["time_to_rest_s"] == rest_time(rows, p)
    # Without the stop the same run goes on to t_end.
    longer = run_mudflow(
        dataclasses.replace(p, stop_at_rest=False, t_end=rows[-1]["t"] + 0.1),
        tmp_path / "on", progress=False, figures=False,
    )
    assert longer["ended"] == "t_end" and longer["rows"][-1]["t"] == pytest.approx(rows[-1]["t"] + 0.1)
    np.testing.assert_allclose(
        [r["force_x"] for r in longer["rows"][: len(rows)]], [r["force_x"] for r in rows], rtol=1e-12
    )


def test_a_ramp_increment_cut_short_goes_on_until_it_has_lasted_ramp_dt(tmp_path):
    # A Courant number so small that it binds from the third increment on: each increment
    # is then made of several steps under its gravity, recorded as one row of ramp_dt, and
    # the ramp ends at t = 0 after gravity_steps ramp_dt (model.md 7), whatever the solver did.
    p = MudflowParameters(nx=18, ny=12, gravity_steps=4, output_every=CHUNK, t_end=0.01, courant=0.002)
    rows = run_mudflow(p, tmp_path, progress=False, figures=False)["rows"]
    ramp, flow = rows[: p.gravity_steps], rows[p.gravity_steps :]
    assert [r["step"] for r in ramp] == [1, 2, 3, 4] and all(r["converged"] for r in rows)
    np.testing.assert_allclose([r["dt"] for r in ramp], p.ramp_dt, rtol=1e-12)
    np.testing.assert_allclose([r["t"] for r in ramp], p.ramp_dt * np.arange(-3, 1), atol=1e-12)
    assert max(r["dt"] for r in flow) < 0.5 * p.ramp_dt  # the bound binds


def test_soil_mass_and_rms_speed_are_those_of_the_particles(slide):
    p, _, observation, ran = slide
    assert ran[:3].all()
    # The block's mass: its area times the soil density, to the quadrature's round-off.
    assert np.asarray(observation.soil_mass)[0] == pytest.approx(p.density * p.soil_length * p.soil_height, rel=1e-12)
    # A block sliding almost rigidly: its rms speed is its mean speed to within its ringing.
    rms, mean = np.asarray(observation.soil_rms_speed)[2], np.linalg.norm(np.asarray(observation.mean_velocity)[2])
    assert mean <= rms <= 1.05 * mean


def test_the_sliding_block_keeps_its_mechanical_energy(slide):
    # Frictionless and rigid: the potential energy lost is gravity's work on the block's mean
    # motion, each step moving it by dt times its velocity (backward Euler), and the kinetic
    # energy gained is that work less backward Euler's dissipation sum M |dV|^2 / 2 (a tenth
    # at dt = 0.02 s), less what the block's settling under its suddenly applied weight
    # stores and rings down (its centre drops 0.8 mm: 1.7% of the gain, 2026-12-25).
    p, series, observation, ran = slide
    kinetic = np.asarray(observation.soil_kinetic_energy)[ran]
    potential = np.asarray(observation.soil_potential_energy)[ran]
    gained, lost = kinetic[-1] - kinetic[0], potential[0] - potential[-1]
    mass = np.asarray(observation.soil_mass)[ran][0]
    velocity, dt = np.asarray(observation.mean_velocity)[ran], np.asarray(series.dt)[ran]
    work = mass * np.sum(dt[1:, None] * velocity[1:], axis=0) @ np.asarray(p.gravity_vector())
    dissipation = 0.5 * mass * np.sum(np.diff(velocity, axis=0) ** 2)
    assert gained > 0
    assert lost == pytest.approx(work, rel=1e-3)
    assert 0 < lost - gained - dissipation < 0.03 * gained, (lost, gained, dissipation)


@pytest.mark.slow
def test_initiation_with_inertia_is_the_quasi_static_one_to_a_ramp_increment(tmp_path):
    # The ramp's 0.5 s is about four periods of the block's lowest elastic mode (model.md 7),
    # so inertia changes the gravities of first plastic, failed and fluid point by less than
    # one increment (0.196 m/s^2).
    found = {}
    for quasi_static in (False, True):
        p = MudflowParameters(nx=18, ny=12, quasi_static=quasi_static, t_end=0.1)
        try:
            summary = run_mudflow(p, tmp_path / str(quasi_static), progress=False, figures=False, until_initiated=True)
        except Exception as error:  # quasi-static may stop past failure: its summary holds what it reached
            summary = error.summary
        found[quasi_static] = summary["initiation"]
    increment = 9.8 / 50
    for event in ("plastic", "failed", "fluid"):
        dynamic, static = found[False][event], found[True][event]
        assert dynamic is not None, event
        if static is None:  # the quasi-static ramp stopped before it
            continue
        assert abs(dynamic["gravity"] - static["gravity"]) <= increment + 1e-9, (event, dynamic, static)
    assert found[True]["failed"] is not None


def test_the_solver_options_select_the_solver_objects_with_the_scenario_tolerances():
    from jaxlip.femlip import Anderson, FixedPoint, Newton
    from jaxlip.stokes import BlockMINRES, SchurComplementCG

    settings = mudflow(MudflowParameters(nx=18, ny=12, nonlinear_solver="picard")).model.physics.settings
    assert settings.solver == FixedPoint(
        rtol=1e-5, atol=1e-9, residual_rtol=1e-5, max_iterations=300, acceleration=Anderson(iterations=60),
        stall_window=25,
    )
    assert settings.stokes.solver == BlockMINRES(rtol=1e-9 / 100)  # stokes_rtol / 100
    settings = mudflow(
        MudflowParameters(nx=18, ny=12, nonlinear_residual=1e-7, stokes_solver="schur_cg")  # Newton: the default
    ).model.physics.settings
    assert isinstance(settings.solver, Newton) and settings.solver.rtol == 1e-7
    assert settings.solver.max_iterations == 40
    assert settings.stokes.solver == SchurComplementCG(rtol=1e-9, inner_rtol=1e-9 / 10)
