"""The ``jaxlip`` command's option errors: one line naming the option as typed, its value,
unit and allowed range, exit status 2, before any work; and the ranges of
``MudflowParameters`` behind them."""

import json
import math
import pathlib
import subprocess
import sys

import jax
import pytest

from jaxlip.cli import main
from jaxlip.mudflow import MudflowParameters, ParameterError
from jaxlip.mudflow import run as mudflow_run, studies


class Started(Exception):
    """Raised where the command would start its work."""


@pytest.fixture
def no_work(monkeypatch):
    """Runs and studies raise ``Started`` instead of working; returns the calls' arguments."""
    calls = []

    def started(*args, **kwargs):
        calls.append((args, kwargs))
        raise Started

    monkeypatch.setattr(mudflow_run, "run_mudflow", started)
    monkeypatch.setattr(studies, "run_study", started)
    return calls


def _error(argv, capsys) -> str:
    """The one line that ``jaxlip argv`` stops with (exit status 2, nothing on stdout)."""
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    assert stopped.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1, err
    return err.strip()


@pytest.mark.parametrize("option, value, message", [
    ("--phi-0", "90",
     "jaxlip: --phi-0 = 90 [deg] must lie in (0, 38]: the friction angle hardens from --phi-0 up to --phi-f"),
    ("--poisson-ratio", "0.5",
     "jaxlip: --poisson-ratio = 0.5 [-] must lie in (-1, 0.5): 0.5 makes the bulk modulus infinite"),
    ("--so", "inf", "jaxlip: --so = inf [Pa] must be >= 0 and finite"),
    ("--so", "-1", "jaxlip: --so = -1 [Pa] must be >= 0 and finite"),
    ("--mud-tensile-strength", "-1", "jaxlip: --mud-tensile-strength = -1 [Pa] must be >= 0 and finite"),
    ("--rest-speed", "0", "jaxlip: --rest-speed = 0 [m/s] must be > 0 and finite"),
    ("--t-end", "0", "jaxlip: --t-end = 0 [s] must be > 0 and finite"),
    ("--t-end", "-1", "jaxlip: --t-end = -1 [s] must be > 0 and finite"),
    ("--eta", "nan", "jaxlip: --eta = nan [Pa s] must be > 0 and finite"),
    ("--cf", "-3", "jaxlip: --cf = -3 [Pa] must be > 0 and finite"),
    ("--psi-f", "-70", "jaxlip: --psi-f = -70 [deg] must lie in (-60, 38]: the dilatancy angle stays at or below the "
                       "friction angle (--phi-f), and Taylor's rule with --phi-0 keeps its initial value above -90"),
    ("--air-bulk-viscosity", "inf", "jaxlip: --air-bulk-viscosity = inf [Pa s] must be > 0 and finite (None, the "
                                    "default: incompressible air)"),
    ("--nx", "0", "jaxlip: --nx = 0 must be an integer >= 1"),
    ("--nx", "-3", "jaxlip: --nx = -3 must be an integer >= 1"),
    ("--obstacle-x0", "2.7", "jaxlip: --obstacle-x1 = 2.65 [m] must lie in (2.7, 3.6): the obstacle spans "
                             "--obstacle-x0 to --obstacle-x1 in the box (--length)"),
    ("--soil-length", "2.5", "jaxlip: --obstacle-x0 = 2.4 [m] must lie in (2.5, 3.6): the obstacle stands past the "
                             "soil (--soil-x0 + --soil-length) in the box (--length)"),
])
def test_a_bad_value_is_one_line_naming_the_option_before_any_work(option, value, message, no_work, capsys):
    assert _error(["run", "mudflow", option, value], capsys) == message
    study = "cohesion" if option in ("--so", "--eta") else "yield-stress"  # one that leaves the option free
    assert _error(["study", study, option, value], capsys) == message
    assert no_work == []


@pytest.mark.parametrize("value, message", [
    ("2.5", "invalid int value: '2.5'"),
    ("many", "invalid int value: 'many'"),
])
def test_a_value_argparse_cannot_read_is_its_own_one_line_error(value, message, no_work, capsys):
    line = _error(["run", "mudflow", "--nx", value], capsys)
    assert line == f"jaxlip run mudflow: error: argument --nx: {message} (see jaxlip run mudflow --help)"
    assert no_work == []


def _saved_run(directory, **parameters):
    """A run directory as ``run_mudflow`` leaves it (its parameters.json)."""
    directory.mkdir(exist_ok=True)
    (directory / "parameters.json").write_text(json.dumps(MudflowParameters(**parameters).as_dict()))
    return str(directory)


def test_resume_contradicted_by_out_or_by_what_built_its_state(tmp_path, no_work, capsys):
    run = _saved_run(tmp_path / "run", nx=36, ny=24)
    other = str(tmp_path / "other")
    assert _error(["run", "mudflow", "--resume", run, "--out", other], capsys) == (
        f"jaxlip: --out {other} contradicts --resume {run}: a run goes on in its own directory (leave --out out)"
    )
    assert _error(["run", "mudflow", "--resume", run, "--nx", "72"], capsys) == (
        f"jaxlip: --nx 72 contradicts --resume {run}: that run has --nx 36, and its checkpoint holds the state built "
        "with it"
    )
    assert _error(["run", "mudflow", "--resume", run, "--quasi-static"], capsys).startswith(
        f"jaxlip: --quasi-static contradicts --resume {run}: that run has --no-quasi-static"
    )
    assert _error(["run", "mudflow", "--resume", str(tmp_path)], capsys) == (
        f"jaxlip: --resume {tmp_path}: no parameters.json there (not a mudflow run directory)"
    )
    assert no_work == []
    # Its own directory as --out, the values it was built with, and anything else given go on.
    with pytest.raises(Started):
        main(["run", "mudflow", "--resume", run, "--out", run, "--nx", "36", "--t-end", "8"])
    (parameters, out), options = no_work[0]
    assert out == run and options == {"resume": True}
    assert (parameters.nx, parameters.ny, parameters.t_end) == (36, 24, 8.0)


@pytest.mark.parametrize("argv, message", [
    (["run", "mudflow", "--no-obstacle", "--obstacle-x0", "2"],
     "jaxlip: --obstacle-x0 has no effect without --obstacle"),
    (["run", "mudflow", "--no-stop-at-rest", "--rest-speed", "0.1"],
     "jaxlip: --rest-speed has no effect without --stop-at-rest"),
    (["study", "cohesion", "--obstacle-height", "0.3"],
     "jaxlip: --obstacle-height has no effect without --obstacle (off in the cohesion study)"),
    (["study", "yield-stress", "--so", "100"], "jaxlip: --so is set by each run of the yield-stress study (leave it out)"),
    (["study", "viscous", "--fluid-from-start"],
     "jaxlip: --fluid-from-start is set by each run of the viscous study (leave it out)"),
])
def test_contradictory_options_are_one_line(argv, message, no_work, capsys):
    assert _error(argv, capsys) == message
    assert no_work == []


@pytest.mark.parametrize("options", [
    ["--fluid-from-start", "--quasi-static"],  # the seed's formulation from the fluid state
    ["--c0", "20e3"],  # C_0 > C_f: cohesion softening
    ["--rest-duration", "1", "--t-end", "0.5"],  # never at rest for long enough: the run goes to t_end
    ["--phi-0", "38", "--psi-f", "38"],  # no hardening, associated flow: the ends of their ranges
    ["--so", "0", "--mud-tensile-strength", "0", "--smooth-width", "0", "--slope", "0"],
])
def test_options_that_only_look_contradictory_start_the_run(options, no_work):
    with pytest.raises(Started):
        main(["run", "mudflow", *options, "--out", "unused"])
    assert len(no_work) == 1


def test_the_command_exits_with_2_and_one_line_without_a_traceback():
    done = subprocess.run([sys.executable, "-m", "jaxlip.cli", "run", "mudflow", "--phi-0", "90"],
                          capture_output=True, text=True, timeout=120, cwd=pathlib.Path(__file__).parents[1])
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.splitlines() == [
        "jaxlip: --phi-0 = 90 [deg] must lie in (0, 38]: the friction angle hardens from --phi-0 up to --phi-f"
    ]


def test_the_cache_options_are_checked_before_any_work(tmp_path, no_work, capsys):
    assert _error(["run", "mudflow", "--no-compilation-cache", "--compilation-cache", "x"], capsys) == (
        "jaxlip: --compilation-cache and --no-compilation-cache contradict each other (give one)"
    )
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    assert _error(["study", "viscous", "--compilation-cache", str(blocked / "cache")], capsys) == (
        f"jaxlip: --compilation-cache {blocked / 'cache'}: compilation cache: cannot create the folder "
        f"'{blocked / 'cache'}' (Not a directory)"
    )
    assert no_work == []


def test_the_cache_folder_is_the_environment_s_else_the_user_cache_and_none_is_off(tmp_path, monkeypatch):
    from jaxlip.compilation_cache import ENVIRONMENT_VARIABLE, default_directory, wanted

    monkeypatch.setenv(ENVIRONMENT_VARIABLE, str(tmp_path / "mine"))
    assert default_directory() == tmp_path / "mine" and wanted()
    monkeypatch.setenv(ENVIRONMENT_VARIABLE, "none")  # off, as in this test suite
    assert not wanted()
    monkeypatch.delenv(ENVIRONMENT_VARIABLE)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_directory() == tmp_path / "xdg" / "jaxlip" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_directory() == tmp_path / "home" / ".cache" / "jaxlip" / "jax"


_CACHE_HITS = """
import sys
from jaxlip.compilation_cache import record_hits
hits = record_hits()
from jaxlip.cli import main
code = main(sys.argv[1:])
print("HITS", sorted(set(hits)))
sys.exit(code)
"""


_SMALL_PROGRAM_TWICE = """
import sys
import jax, jax.numpy as jnp
from jaxlip import compilation_cache
compilation_cache.enable(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
hits = compilation_cache.record_hits()
def twice_sine(x):
    return 2.0 * jnp.sin(x)
jax.jit(twice_sine)(1.0).block_until_ready()
first = list(hits)
jax.clear_caches()  # the second call compiles again, so it can only load from the folder
jax.jit(twice_sine)(1.0).block_until_ready()
print(first, hits)
"""


def test_record_hits_names_the_programs_loaded_from_the_cache(tmp_path):
    done = subprocess.run([sys.executable, "-c", _SMALL_PROGRAM_TWICE, str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["[]", "['jit_twice_sine']"]


@pytest.mark.slow
def test_a_second_run_loads_its_chunk_from_the_compilation_cache(tmp_path):
    # Measured 2026-12-24 (2-core VM, 18 x 12, 4 ramp increments and 2 flow steps): 173 s
    # cold, 62 s warm, beside a test suite.
    options = ["run", "mudflow", "--nx", "18", "--ny", "12", "--unit-weight", "1.6e3", "--gravity-steps", "4",
               "--output-every", "2", "--t-end", "0.04", "--compilation-cache", str(tmp_path / "cache")]
    hits, series = [], []
    for run in ("cold", "warm"):
        done = subprocess.run([sys.executable, "-c", _CACHE_HITS, *options, "--out", str(tmp_path / run)],
                              capture_output=True, text=True, timeout=1200)
        assert done.returncode == 0, done.stderr[-2000:]
        hits.append(next(line for line in done.stdout.splitlines() if line.startswith("HITS")))
        series.append((tmp_path / run / "timeseries.csv").read_text().splitlines()[2:])
    assert "jit_advance" not in hits[0] and "jit_advance" in hits[1]
    assert series[0] == series[1]  # the loaded program computes the same run, bit for bit


# ---- the ranges of MudflowParameters --------------------------------------------------

def test_the_defaults_are_valid_and_a_bad_value_names_its_field():
    MudflowParameters()
    with pytest.raises(ValueError, match=r"^mudflow: phi_0 = 90 \[deg\] must lie in \(0, 38\]: .* phi_0 up to phi_f$"):
        MudflowParameters(phi_0=90)
    with pytest.raises(ParameterError) as error:
        MudflowParameters(phi_0=90)
    assert (error.value.name, error.value.value, error.value.unit) == ("phi_0", 90, "deg")


INF, NAN = math.inf, math.nan
POSITIVE = ("gravity unit_weight ramp_dt t_end rest_speed rest_duration courant dt_max youngs_modulus "
            "obstacle_youngs_modulus cf c0 b_p b_c eta air_viscosity air_bulk_viscosity").split()
NON_NEGATIVE = "so mud_tensile_strength smooth_width nonlinear_atol".split()
TOLERANCES = "nonlinear_rtol nonlinear_residual stokes_rtol adjoint_rtol".split()


@pytest.mark.parametrize("name, bad, good", [
    *[(name, [0.0, -1.0, INF, NAN], [1e-3]) for name in POSITIVE],
    *[(name, [-1e-3, INF, NAN], [0.0]) for name in NON_NEGATIVE],
    *[(name, [0.0, 1.0, NAN], [1e-12, 0.5]) for name in TOLERANCES],
    *[(name, [-1.0, 0.5, NAN], [-0.99, 0.0, 0.49]) for name in ("poisson_ratio", "obstacle_poisson_ratio")],
    ("length", [0.0, -1.0, INF, NAN], [2.7, 10.0]),
    ("height", [0.0, -1.0, INF, NAN], [1.1, 10.0]),
    ("slope", [-1.0, 90.0, NAN], [0.0, 45.0]),
    ("phi_f", [0.0, 90.0, INF], [8.0, 60.0]),
    ("phi_0", [0.0, 38.1, NAN], [1e-3, 38.0]),
    ("psi_f", [-60.0, 38.1, NAN], [-59.9, -25.0, 38.0]),
    ("lode_exponent", [0.0, 0.1, -INF], [-0.229, -1.0]),
    ("d2w_threshold", [-1.0, 1.0, NAN], [-0.5, 0.0, 0.99]),
    ("soil_length", [0.0, 3.6, NAN], [0.5, 2.3]),
    ("soil_height", [0.0, 2.4], [2.3]),
    ("obstacle_x0", [1.0, 3.6, NAN], [1.05, 2.6]),
    ("obstacle_x1", [2.40, 3.6, NAN], [2.41, 3.5]),
    ("obstacle_height", [0.0, 2.4], [0.05, 2.3]),
    *[(name, [0, -1, 2.5, True], [1, 3]) for name in
      "ny particles_per_side gravity_steps output_every max_iterations accelerated_iterations".split()],
    ("nx", [0, -1, 2.5, True], [3, 144]),  # 3: a node at x = 2.4 m, on the obstacle's base
    *[(name, [-1, 0.5], [0, 3]) for name in ("stall_window", "retries")],
    ("stokes_solver", ["gmres"], ["minres", "schur_cg"]),
])
def test_each_field_has_its_range(name, bad, good):
    for value in bad:
        with pytest.raises(ParameterError) as error:
            MudflowParameters(**{name: value})
        assert error.value.name == name
    for value in good:
        MudflowParameters(**{name: value})


def test_a_value_that_is_no_number_is_a_parameter_error():
    for value in (None, "fast"):
        with pytest.raises(ParameterError, match=r"eta = .* \[Pa s\] must be > 0 and finite"):
            MudflowParameters(eta=value)


def test_the_obstacle_base_holds_a_mesh_node():
    with pytest.raises(ParameterError, match=r"obstacle_x1 = 2.44 \[m\] must lie in \[2.45, 3.6\): .* \(node spacing "
                       r"length / nx = 0.05 m\)"):
        MudflowParameters(obstacle_x0=2.41, obstacle_x1=2.44)
    MudflowParameters(obstacle_x0=2.41, obstacle_x1=2.45)
    MudflowParameters(obstacle_x0=2.45, obstacle_x1=2.46)  # a node at its upstream face


def test_obstacle_geometry_is_free_without_the_obstacle():
    MudflowParameters(obstacle=False, obstacle_x0=0.5, obstacle_x1=0.4, obstacle_height=9.0)


def test_traced_parameters_are_not_checked():
    """Inside a transformation the values are unknown: the checks that need them are skipped,
    also the relations (psi_f's range depends on phi_f)."""
    doubled = jax.jit(lambda phi_f, eta: MudflowParameters(phi_f=phi_f, eta=eta).eta * 2)(38.0, 150.0)
    assert float(doubled) == 300.0
