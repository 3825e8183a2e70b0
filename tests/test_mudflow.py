"""The seed scenario end to end (issue: mudflow). The default tests run a tiny mesh for a
few steps (files, resume, equilibrium, errors); the ``slow`` ones run the coarse 36 x 24
case to arrest and the studies: ``python -m pytest -m slow tests/test_mudflow.py``."""

import csv
import json
import xml.etree.ElementTree as ET

import equinox as eqx
import h5py
import numpy as np
import pytest

from jaxlip.cli import main
from jaxlip.mudflow import COLUMNS, MudflowParameters, RunError, mudflow, run_mudflow, step_inputs
from jaxlip.mudflow.run import drift
from jaxlip.mudflow.stepping import advance
from tracing import traces

# Plumbing-sized: a light soil (1.6 kN/m^3) loaded in 4 increments of 0.4 kN/m^3 (the
# default ramp's are 0.32), then two flow steps. With the full 16 kN/m^3 in 4 increments
# the second step's Plasol iteration stalls (see docs/limitations.md).
# With Newton (the default) the reactions balance the loads to the nonlinear tolerance, not
# to round-off: the last iterate's residual on the free dofs is the imbalance. Measured
# 2026-12-20 on 36 x 24: at most 1.2e-5 against a tolerance of 1e-5.
EQUILIBRIUM_NEWTON = 10.0
# Its chunk of output_every steps is the one test_mudflow_dynamics.py's runs compile: that
# file imports TINY and this xdist group, which keeps both files in one process, so the
# chunk is compiled once.
TINY = dict(nx=18, ny=12, unit_weight=1.6e3, gravity_steps=4, output_every=2, t_end=0.04, dt_max=0.02)
pytestmark = pytest.mark.xdist_group("mudflow_18x12")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    summary = run_mudflow(MudflowParameters(**TINY), out, progress=False)
    return out, summary


def test_parameters_are_validated_with_their_name_and_unit():
    with pytest.raises(ValueError, match=r"eta = -1 \[Pa s\] must be > 0"):
        MudflowParameters(eta=-1.0)
    with pytest.raises(ValueError, match="so = -5"):
        MudflowParameters(so=-5.0)
    with pytest.raises(ValueError, match="obstacle_x0"):
        MudflowParameters(obstacle_x0=0.5)
    with pytest.raises(ValueError, match="slope"):
        MudflowParameters(slope=95.0)
    with pytest.raises(ValueError, match="stokes_solver = 'gmres' must be one of"):
        MudflowParameters(stokes_solver="gmres")
    with pytest.raises(ValueError, match="stall_window = -1 must be an integer >= 0"):
        MudflowParameters(stall_window=-1)


def test_a_failed_step_is_reported_with_its_cause():
    from jaxlip.mudflow.run import _first_bad_step

    p = MudflowParameters(nonlinear_solver="picard")
    good = dict(step=1, t=-0.48, gravity=0.196, _finite=True, converged=True, iterations=3, residual=1e-6,
                _stokes_converged=True, _material_converged=True, n_failed=0, n_fluid=0, n_rest=0, _n_escaped=0)
    stalled = good | dict(step=2, converged=False, iterations=110, residual=1.8e-3)
    at_limit = stalled | dict(iterations=p.max_iterations)
    index, message = _first_bad_step([good, stalled], None, None, p)
    assert index == 1 and "step 2" in message and "the iteration stalled" in message
    assert "110 iterations, relative residual 1.800e-03" in message
    _, message = _first_bad_step([at_limit], None, None, p)
    assert "the iteration limit (300) was reached" in message and "stalled" not in message
    assert "quasi-static" not in message
    newton = MudflowParameters()  # the default
    _, message = _first_bad_step([stalled | dict(iterations=40)], None, None, newton)
    assert "the iteration limit (40) was reached" in message and "stalled" not in message
    assert _first_bad_step([good], None, None, p) is None
    # Quasi-static past failure: the step has no solution, and the message says so.
    failed = stalled | dict(n_failed=12)
    _, message = _first_bad_step([failed], None, None, MudflowParameters(quasi_static=True))
    assert "past failure a block on the frictionless slope has no equilibrium" in message
    _, message = _first_bad_step([stalled], None, None, MudflowParameters(quasi_static=True))
    assert "no equilibrium" not in message


def test_builder_geometry_and_tracked_points():
    p = MudflowParameters(nx=36, ny=24)
    scenario = mudflow(p)
    swarm = scenario.state.swarm
    material = np.asarray(swarm.material)[np.asarray(swarm.active)]
    # 16 particles per element: soil 1 x 1 m and obstacle 0.25 x 0.5 m at h = 0.1 m.
    assert np.sum(material == 1) == 10 * 10 * 16
    positions = np.asarray(swarm.positions)
    p_slot, q_slot = int(scenario.tracking.point_p), int(scenario.tracking.point_p_prime)
    assert np.linalg.norm(positions[p_slot] - [2.40, 0.50]) < 0.1
    assert np.linalg.norm(positions[q_slot] - [2.40, 0.0]) < 0.1
    # Obstacle base nodes: y = 0 and 2.40 <= x <= 2.65 (x = 2.4, 2.5, 2.6).
    assert int(np.sum(np.asarray(scenario.tracking.obstacle_base))) == 3
    # Full gravity from the end of the ramp on (the schedule's loads).
    full = np.asarray(step_inputs(p, p.gravity_steps - 1, 2, p.t_end).gravity)
    np.testing.assert_allclose(full, 9.8 * np.array([[np.sin(np.radians(27)), -np.cos(np.radians(27))]] * 2))


def test_outputs_written(tiny_run):
    out, summary = tiny_run
    with open(out / "timeseries.csv") as f:
        lines = [line for line in f if not line.startswith("#")]
    rows = list(csv.DictReader(lines))
    assert list(rows[0].keys()) == list(COLUMNS)
    assert len(rows) == summary["steps"] == TINY["gravity_steps"] + 2
    t = np.array([float(r["t"]) for r in rows])
    # t < 0 during the ramp, 0 at its end, t_end at the end.
    assert np.all(t[: TINY["gravity_steps"] - 1] < 0) and t[TINY["gravity_steps"] - 1] == 0.0
    assert t[-1] == pytest.approx(TINY["t_end"], abs=1e-9)
    gravity = np.array([float(r["gravity"]) for r in rows])
    np.testing.assert_allclose(gravity[:4], 9.8 * np.arange(1, 5) / 4)
    # Every Newton iteration (the default solver) solves its linear system with at least one
    # Krylov product.
    assert all(int(r["linear_iterations"]) >= int(r["iterations"]) for r in rows)
    # A solve thrown away for a shorter step took at least one iteration.
    assert all(0 <= int(r["retries"]) <= int(r["rejected_iterations"]) for r in rows)
    parameters = json.loads((out / "parameters.json").read_text())
    assert parameters["cf"] == 10e3 and parameters["nx"] == 18
    assert json.loads((out / "timeseries.json").read_text())["parameters"]["so"] == 1.5e3
    found = json.loads((out / "initiation.json").read_text())
    assert set(found) == {"plastic", "failed", "fluid"}
    for name in ("states.png", "flow.gif", "timeseries.png", "mudflow.xdmf"):
        assert (out / name).stat().st_size > 0
    # The maps (one per chunk) carry what the pictures draw: the particles' velocity and
    # the elements' soil fraction.
    maps = json.loads((out / "checkpoint.json").read_text())["maps"]
    assert len(maps) == 3
    for m in maps:
        assert np.shape(m["velocity"]) == np.shape(m["positions"]) == (len(m["material"]), 2)
        assert len(m["soil_fraction"]) == TINY["nx"] * TINY["ny"]
    np.testing.assert_allclose(np.sum(maps[0]["soil_fraction"]) * (3.6 / 18) * (2.4 / 12), 1.0, rtol=0.02)
    # Every dataset the XDMF names exists with its stated shape; parameters in every HDF5.
    for xdmf in out.glob("mudflow_*.xdmf"):
        for item in ET.parse(xdmf).getroot().iter("DataItem"):
            h5_name, key = item.text.strip().split(":")
            with h5py.File(out / h5_name) as f:
                assert f[key].shape == tuple(int(n) for n in item.get("Dimensions").split())
                assert json.loads(f.attrs["parameters"])["eta"] == 150.0


def test_equilibrium_and_soil_area(tiny_run):
    _, summary = tiny_run
    rows = summary["rows"]
    # Reactions at all constrained nodes balance the body force of the box, to the
    # nonlinear tolerance: Newton's last iterate leaves that residual on the free dofs.
    assert max(r["equilibrium"] for r in rows) < EQUILIBRIUM_NEWTON * MudflowParameters(**TINY).nonlinear_residual
    area = np.array([r["soil_area"] for r in rows])
    assert np.max(np.abs(area / 1.0 - 1.0)) < 0.02


def test_soil_mass_drift_is_found_and_the_closing_summary_reported(tiny_run, capsys, tmp_path):
    import shutil

    from jaxlip.mudflow.summary import warn_soil_mass

    out, summary = tiny_run
    assert summary["soil_mass_drift"]["first_step_beyond"] is None
    # The command's closing lines report it (a finished run resumed: nothing left to step).
    # Its checkpoint is made older: written before the energy columns existed.
    run = tmp_path / "run"
    shutil.copytree(out, run)
    checkpoint = json.loads((run / "checkpoint.json").read_text())
    older = ("soil_kinetic_energy", "soil_potential_energy")
    checkpoint["rows"] = [{k: v for k, v in row.items() if k not in older} for row in checkpoint["rows"]]
    (run / "checkpoint.json").write_text(json.dumps(checkpoint))
    assert main(["run", "mudflow", "--resume", str(run)]) == 0
    closing = json.loads((run / "summary.json").read_text())
    assert closing["ended"] == "t_end" and closing["time_to_rest_s"] is None
    assert closing["final_force_N_per_m"] == summary["rows"][-1]["force_slope"]
    change = 100 * closing["soil_mass_change"]
    captured = capsys.readouterr()
    assert f"soil mass changed by {change:+.2f}%" in captured.out
    assert f"have no {', '.join(older)}" in captured.err
    table = json.loads((run / "timeseries.json").read_text())["rows"]
    assert all(row[k] is None for row in table for k in older)
    assert [row["force_x"] for row in table] == [row["force_x"] for row in summary["rows"]]
    rows = [{"step": k, "t": 0.1 * k, "soil_mass": a} for k, a in enumerate([1.0, 0.995, 1.005, 0.985, 0.95, 1.0])]
    found = drift(rows)
    assert found["first_step_beyond"] == 3 and found["first_change_beyond"] == pytest.approx(-0.015)
    assert found["largest_step"] == 4 and found["largest_change"] == pytest.approx(-0.05)
    warn_soil_mass(found)
    assert "-1.50% at step 3 (t = 0.3 s)" in capsys.readouterr().err


def test_resume_is_bit_identical(tiny_run, tmp_path):
    out, _ = tiny_run
    parameters = MudflowParameters(**TINY)
    assert run_mudflow(parameters, tmp_path, progress=False, figures=False, stop_after_chunks=2) is None
    resumed = run_mudflow(parameters, tmp_path, resume=True, progress=False, figures=False)
    reference = json.loads((out / "timeseries.json").read_text())["rows"]
    assert json.loads((tmp_path / "timeseries.json").read_text())["rows"] == reference
    assert resumed["steps"] == len(reference)
    # The maps of the chunks before the stop come back from the checkpoint as they were.
    maps = [json.loads((run / "checkpoint.json").read_text())["maps"] for run in (tmp_path, out)]
    assert maps[0] == maps[1]
    final = sorted(out.glob("checkpoint_*.h5"))[-1]
    with h5py.File(final) as a, h5py.File(tmp_path / final.name) as b:
        for key in a["state"]:
            np.testing.assert_array_equal(a["state"][key][()], b["state"][key][()])


def test_a_progress_callback_that_stops_the_run_leaves_its_chunk_checkpointed(tiny_run, tmp_path):
    class Budget(Exception):
        pass

    def out_of_time(rows, seconds):
        raise Budget(rows[-1]["step"])

    with pytest.raises(Budget):
        run_mudflow(MudflowParameters(**TINY), tmp_path, progress=out_of_time, figures=False)
    saved = json.loads((tmp_path / "checkpoint.json").read_text())
    assert [r["step"] for r in saved["rows"]] == list(range(1, TINY["output_every"] + 1))
    assert (tmp_path / saved["state"]).exists()


def test_the_run_compiles_its_chunk_once_whatever_the_rest_tally_and_after_a_resume(tiny_run, tmp_path):
    # Every flow step is quiet (rest_speed far above any speed) but the run never rests
    # (rest_duration beyond t_end): each chunk after the first flow chunk starts with a
    # different, non-zero rest tally. Ramp and flow chunks share the program tiny_run
    # compiled in this process, and so does a run resumed from its checkpoint (its state
    # read back from HDF5): none of them traces the chunk again.
    p = MudflowParameters(**(TINY | dict(t_end=0.08, rest_speed=100.0, rest_duration=1.0)))
    with traces() as traced:
        assert run_mudflow(p, tmp_path, progress=False, figures=False, stop_after_chunks=3) is None
        summary = run_mudflow(p, tmp_path, resume=True, progress=False, figures=False)
    assert traced["advance"] == 0, traced
    rows = json.loads((tmp_path / "timeseries.json").read_text())["rows"]
    assert summary["ended"] == "t_end" and rows[-1]["quiet_for"] == pytest.approx(p.t_end)


def _poisoned(build, when=lambda p: True):
    """The scenario builder ``build`` with a NaN in particle 7's stress where ``when(p)``."""

    def poisoned(p):
        import equinox as eqx

        scenario = build(p)
        if not when(p):
            return scenario
        stress = scenario.state.swarm.fields["material_state"].stress
        return eqx.tree_at(
            lambda s: s.state.swarm.fields["material_state"].stress, scenario, stress.at[7, 0].set(np.nan)
        )

    return poisoned


def test_nan_is_reported_with_step_and_particle(tmp_path):
    # A NaN Young's modulus of the obstacle passes no range check... the scenario refuses it:
    with pytest.raises(ValueError, match="obstacle_youngs_modulus"):
        MudflowParameters(obstacle_youngs_modulus=float("nan"))
    # ...so inject one into a particle's stress and let the run find it.
    from jaxlip.mudflow import run as mudflow_run

    original = mudflow_run.mudflow
    mudflow_run.mudflow = _poisoned(original)
    try:
        with pytest.raises(RunError, match=r"NaN or Inf at step 1 .*particle"):
            run_mudflow(MudflowParameters(**TINY), tmp_path, progress=False, figures=False)
    finally:
        mudflow_run.mudflow = original


def _poison_stress(checkpoint, particle=7):
    """A NaN in one particle's stress in a saved state (what a run would have to find)."""
    with h5py.File(checkpoint, "r+") as f:
        name = next(k for k in f["state"] if "material_state" in f["state"][k].attrs["path"]
                    and f["state"][k].attrs["path"].endswith(".stress"))
        stress = f["state"][name][()]
        stress[particle, 0] = np.nan
        f["state"][name][...] = stress


def test_a_stopped_run_writes_its_converged_steps_and_why(tiny_run, tmp_path, capsys):
    out, reference = tiny_run
    parameters = MudflowParameters(**TINY)
    assert run_mudflow(parameters, tmp_path, progress=False, figures=False, stop_after_chunks=1) is None
    saved = json.loads((tmp_path / "checkpoint.json").read_text())
    _poison_stress(tmp_path / saved["state"])
    with pytest.raises(RunError, match=r"NaN or Inf at step 3 .*particle 7") as stopped:
        run_mudflow(parameters, tmp_path, resume=True, progress=False)
    summary = stopped.value.summary
    assert summary["steps"] == 2 and summary["stopped"]["last_good_step"] == 2
    # It says it stopped, not that it reached t_end (it did not).
    assert summary["ended"] == "stopped" and json.loads((tmp_path / "summary.json").read_text())["ended"] == "stopped"
    with open(tmp_path / "timeseries.csv") as f:
        rows = [r for r in csv.DictReader(line for line in f if not line.startswith("#"))]
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert [float(r["force_x"]) for r in rows] == [r["force_x"] for r in reference["rows"][:2]]
    assert json.loads((tmp_path / "stop.json").read_text())["message"] == str(stopped.value)
    assert (tmp_path / "initiation.json").exists() and (tmp_path / "timeseries.png").exists()
    # The command says where the outputs are and how to go on.
    assert main(["run", "mudflow", "--resume", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"outputs up to step 2 written to {tmp_path}" in err and "--resume" in err


def _move_outside(checkpoint, material: int) -> int:
    """Put the first active particle of ``material`` 0.5 m below the box in a saved state."""
    with h5py.File(checkpoint, "r+") as f:
        def field(suffix):
            return next(f["state"][k] for k in f["state"] if f["state"][k].attrs["path"] == ".swarm." + suffix)
        particle = int(np.flatnonzero(field("active")[()] & (field("material")[()] == material))[0])
        positions = field("positions")
        moved = positions[()]
        moved[particle, 1] -= 0.5 + moved[particle, 1]
        positions[...] = moved
    return particle


def test_a_soil_particle_that_leaves_the_box_stops_the_run_naming_it(tmp_path):
    from jaxlip.mudflow.scenario import SOIL

    parameters = MudflowParameters(**TINY)
    assert run_mudflow(parameters, tmp_path, progress=False, figures=False, stop_after_chunks=1) is None
    saved = json.loads((tmp_path / "checkpoint.json").read_text())
    particle = _move_outside(tmp_path / saved["state"], SOIL)
    with pytest.raises(RunError, match=rf"left the box .*; the first is particle {particle} \(material soil\) at .* at step 3 ") as stopped:
        run_mudflow(parameters, tmp_path, resume=True, progress=False, figures=False)
    assert stopped.value.summary["stopped"]["last_good_step"] == 2


def test_the_chunk_holds_no_host_callback():
    # A program with a host callback (eqx.error_if, jax.debug.*) is not kept by JAX's
    # persistent compilation cache: the run would compile its chunk anew every time.
    scenario = mudflow(MudflowParameters(**TINY))
    p = MudflowParameters(**TINY)
    jaxpr = eqx.filter_make_jaxpr(advance)(scenario, scenario.state, step_inputs(p, 0, p.output_every, p.t_end), 0.0)[0]
    assert "callback" not in str(jaxpr)


def test_a_study_goes_on_after_a_run_that_stops(tiny_run, tmp_path, monkeypatch, capsys):
    from jaxlip.mudflow import run as mudflow_run, studies

    monkeypatch.setitem(studies.STUDIES, "yield-stress", {
        "runs": [{"so": 0.1e3}, {"so": 0.2e3}], "name": lambda r: f"so_{r['so'] / 1e3:g}kPa",
    })
    monkeypatch.setattr(mudflow_run, "mudflow", _poisoned(mudflow_run.mudflow, when=lambda p: p.so == 0.1e3))
    table = studies.run_study("yield-stress", MudflowParameters(**TINY), tmp_path, progress=False)
    assert [row["run"] for row in table] == ["so_0.1kPa", "so_0.2kPa"]
    assert "NaN or Inf at step 1" in table[0]["stopped"] and table[0]["steps"] == 0
    assert table[1]["stopped"] == "" and table[1]["steps"] == tiny_run[1]["steps"]
    assert "so_0.1kPa stopped: NaN" in capsys.readouterr().err
    with open(tmp_path / "yield-stress.csv") as f:
        assert [r["stopped"] != "" for r in csv.DictReader(f)] == [True, False]


# ---- slow: the default scenario to rest on 18 x 12 and 36 x 24, and the studies ----------
# (the 18 x 12 run takes 2-7 minutes on the 2-core machine, too long for the default suite)


@pytest.fixture(scope="module")
def run_18x12(tmp_path_factory):
    # Every default but the mesh (model.md revision 2: inertia, open top, incompressible air,
    # no tension in the mud, to rest).
    return run_mudflow(MudflowParameters(nx=18, ny=12, output_every=25), tmp_path_factory.mktemp("r18"), progress=False)


@pytest.mark.slow
def test_the_18x12_run_goes_through_impact_and_balances_its_momentum(run_18x12):
    rows, closing = run_18x12["rows"], run_18x12["closing"]
    assert all(r["converged"] for r in rows)
    assert closing["contact_time_s"] is not None and closing["peak_force_N_per_m"] > closing["final_force_N_per_m"] > 0
    before = [r for r in rows if r["t"] < closing["contact_time_s"] - 0.1]
    assert max(abs(r["force_slope"]) for r in before) < 0.01 * closing["peak_force_N_per_m"]
    # Reactions (wall, obstacle base) balance the weight less the rate of change of momentum.
    assert max(r["equilibrium"] for r in rows) < EQUILIBRIUM_NEWTON * MudflowParameters().nonlinear_residual


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="18 x 12 (2026-12-25, the particles carrying their mass): the rms speed falls to "
                   "1.3 cm/s at 2.5 s and rises again to 6.8 cm/s at t_end while the opened deposit creeps down the slope "
                   "(docs/validation.md; at rest from 1.985 s before, crept on 404ff3f: the outcome flips with small changes, "
                   "docs/limitations.md 'Sensitivity of a whole run to its parameters')")
def test_the_18x12_run_comes_to_rest(run_18x12):
    rows = run_18x12["rows"]
    assert run_18x12["ended"] == "rest" and rows[-1]["t"] < MudflowParameters().t_end


# The particles carry the soil's mass (model.md 6) and population control shares it out
# (tests/test_swarm.py): over a whole run through refills and removals the soil mass holds
# to round-off, far inside the 1%, while its area grows with the openings.
MASS_ROUND_OFF = 1e-9


@pytest.mark.slow
def test_the_18x12_run_holds_the_soil_mass_within_1_percent(run_18x12):
    assert abs(drift(run_18x12["rows"])["largest_change"]) < MASS_ROUND_OFF


COARSE = dict(nx=36, ny=24)


@pytest.fixture(scope="module")
def coarse_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("coarse")
    return run_mudflow(MudflowParameters(**COARSE), out, progress=True)


@pytest.mark.slow
def test_coarse_run_converges_balances_its_momentum_and_comes_to_rest(coarse_run):
    rows = coarse_run["rows"]
    p = MudflowParameters(**COARSE)
    assert all(r["converged"] for r in rows)
    assert max(r["equilibrium"] for r in rows) < EQUILIBRIUM_NEWTON * p.nonlinear_residual
    # States appear in the order SOLID -> FAILED -> FLUID -> REST.
    first = {
        key: next(r["step"] for r in rows if r[f"n_{key}"] > 0 or (key == "failed" and r["n_fluid"] > 0))
        for key in ("failed", "fluid", "rest")
    }
    assert first["failed"] <= first["fluid"] <= first["rest"]
    assert coarse_run["ended"] == "rest" and rows[-1]["t"] < p.t_end


@pytest.mark.slow
def test_coarse_run_holds_the_soil_mass_within_1_percent(coarse_run):
    assert abs(drift(coarse_run["rows"])["largest_change"]) < MASS_ROUND_OFF


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="36 x 24 (2026-12-25): at rest 963 of 2382 soil points are FLUID, their J "
                   "within a few Pa of s_o, switching with REST from step to step (docs/limitations.md)")
def test_coarse_run_has_no_fluid_point_at_rest(coarse_run):
    assert coarse_run["rows"][-1]["n_fluid"] == 0


@pytest.mark.slow
def test_force_before_contact_is_negligible(coarse_run):
    rows = coarse_run["rows"]
    p = MudflowParameters(**COARSE)
    before = [r for r in rows if r["front_x"] < p.obstacle_x0 - 2 * p.length / p.nx]
    final = abs(rows[-1]["force_x"])
    assert final > 0
    assert max(abs(r["force_x"]) for r in before) < 0.01 * final


@pytest.mark.slow
def test_cohesion_study_trend(tmp_path):
    from jaxlip.mudflow import run_study

    cohesion = run_study("cohesion", MudflowParameters(**COARSE), tmp_path / "cohesion", progress=False)
    g = [row["gravity_first_failed"] for row in cohesion]
    assert all(v is not None for v in g) and all(a < b for a, b in zip(g, g[1:])), g


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="36 x 24 (2026-12-25, one continuity weight, GMRES without restarts): the "
                   "s_o = 0.1 kPa run converges at every step but still flows at 0.13 m/s rms at t = 3.75 s: not at rest "
                   "by t_end (docs/limitations.md, 'Mud that runs up the right wall')")
def test_yield_stress_study_trends(tmp_path):
    from jaxlip.mudflow import run_study

    p = MudflowParameters(**COARSE)
    stress = run_study("yield-stress", p, tmp_path / "yield", progress=False)
    assert not any(row["stopped"] for row in stress), [row["stopped"] for row in stress]
    front = [row["final_front_x"] for row in stress]
    rest = [row["time_to_rest"] for row in stress]
    assert all(t is not None for t in rest), rest
    # A higher yield stress never lets the mud go farther or flow longer; ties only where
    # the front reached the right wall.
    wall = p.length - 2 * p.length / p.nx
    assert all(b <= a or (a >= wall and b >= wall) for a, b in zip(front, front[1:])), front
    assert all(b <= a + 1e-9 for a, b in zip(rest, rest[1:])), rest
    assert front[0] > front[-1] and rest[0] > rest[-1]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="36 x 24 (2026-12-22): the run stops at step 126 (t = 1.27 s) after the mud hits the "
                   "right wall: the soil's area has grown 2.5-fold by openings, population control has filled it to 3262 "
                   "particles, over the soil's capacity of 3200 (docs/limitations.md, 'Mud that runs up the right wall')")
def test_viscous_study_has_contact_peak_and_settled_force(tmp_path):
    from jaxlip.mudflow import run_study

    (row,) = run_study("viscous", MudflowParameters(**COARSE), tmp_path / "viscous", progress=False)
    assert row["stopped"] == ""
    assert row["peak_force_x"] > row["final_force_x"] > 0
