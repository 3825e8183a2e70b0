"""The ``jaxlip`` command.

- ``jaxlip run mudflow [--cf 10e3 --so 1.5e3 --eta 150 --nx 72 --ny 48 --t-end 2 ...]
  [--out DIR] [--resume DIR]``: the seed scenario (``jaxlip.mudflow.run``); every field of
  ``MudflowParameters`` is an option (``--unit-weight 7.5e3``, ``--gravity-steps 1``, ...).
- ``jaxlip study cohesion | yield-stress | viscous [same options] [--out DIR]``: the seed's
  studies (``jaxlip.mudflow.studies``).
- ``jaxlip run solcx``: the SolCx benchmark (viscosity jump 1e6, Zhong 1996) on a sequence
  of meshes, L2 errors and rates; writes ``solcx.json`` and ``solcx.png`` into ``--out``.

Every command keeps its compiled programs in JAX's persistent compilation cache
(``jaxlip.compilation_cache``: ``--compilation-cache DIR``, default
``~/.cache/jaxlip/jax``; ``--no-compilation-cache`` turns it off), so a second run of
the same mesh and static options skips most of its compilation.

A scenario option out of its range (``MudflowParameters`` checks them), an option that
another turns off (``--obstacle-x0`` with ``--no-obstacle``) or contradicts (``--out`` other
than ``--resume``'s DIR, an option a study sets itself) stops the command before any work
with one line naming the option as typed, exit status 2 (as argparse's own errors).
"""

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np


def run_solcx(args) -> int:
    import jax

    from . import __version__
    from .io import atomic_write
    from .mesh import Mesh
    from .plot import stokes_fields_and_convergence
    from .scenarios import solcx
    from .scenarios.analytic_stokes import build_case, l2_errors
    from .stokes import StokesSettings, solve_stokes

    sizes = [n for n in (8, 16, 32, 64, 128, 256) if n <= args.n]
    if not sizes:
        print(f"--n={args.n} must be at least 8", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = []
    print(f"SolCx (eta 1 | 1e6 at x = 0.5), Q1-P0, free slip; jaxlip {__version__}")
    print(f"{'n':>5} {'velocity L2':>12} {'pressure L2':>12} {'outer':>6} {'inner':>6} {'solve s':>8}")
    for n in sizes:
        mesh = Mesh(n, n)
        case = build_case(mesh, solcx.analytic_solution)
        solve = jax.jit(lambda m, f, mesh=mesh, bc=case.bc: solve_stokes(mesh, bc, m, f, settings=StokesSettings()))
        start = time.perf_counter()
        solution = jax.block_until_ready(solve(case.moments, case.force))
        elapsed = time.perf_counter() - start
        solution.raise_if_failed()
        err_u, err_p = l2_errors(mesh, solution.velocity, solution.pressure, solcx.analytic_solution)
        row = {
            "n": n,
            "velocity_l2": err_u,
            "pressure_l2": err_p,
            "outer_iterations": int(solution.outer_iterations),
            "inner_iterations": float(solution.inner_iterations),
            "wall_s_including_compile": elapsed,
        }
        table.append(row)
        print(f"{n:>5} {err_u:>12.4e} {err_p:>12.4e} {row['outer_iterations']:>6} {row['inner_iterations']:>6.1f} {elapsed:>8.2f}")
    if len(sizes) > 1:
        hs = np.log([1.0 / n for n in sizes])
        rate_u = np.polyfit(hs, np.log([r["velocity_l2"] for r in table]), 1)[0]
        rate_p = np.polyfit(hs, np.log([r["pressure_l2"] for r in table]), 1)[0]
        print(f"fitted rates: velocity {rate_u:.2f}, pressure {rate_p:.2f} (published Q1-P0: 2 and ~1)")
    else:
        rate_u = rate_p = None
    summary = {"table": table, "rate_velocity": rate_u, "rate_pressure": rate_p}
    atomic_write(out / "solcx.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    figure = stokes_fields_and_convergence(
        out / "solcx.png", mesh, solution.velocity, solution.pressure, table, "SolCx, Q1-P0 with multigrid Schur CG"
    )
    print(f"wrote {out / 'solcx.json'} and {figure}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse's parser with its errors on one line: the usage of ``run mudflow``, with
    every scenario parameter an option, would bury the message (``--help`` shows it)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _fail(message: str):
    """Stop the command with a one-line message and exit status 2, as argparse does."""
    print(f"jaxlip: {message}", file=sys.stderr)
    raise SystemExit(2)


def _option(name: str) -> str:
    """The option of a ``MudflowParameters`` field: ``phi_0`` -> ``--phi-0``."""
    return "--" + name.replace("_", "-")


def _as_typed(name: str, value) -> str:
    """An option with its value as it would be typed: ``--nx 36``, ``--no-obstacle``."""
    if isinstance(value, bool):
        return _option(name if value else "no_" + name)
    return f"{_option(name)} {value}"


def _add_parameter_options(parser) -> None:
    from .mudflow.parameters import MudflowParameters

    for field in dataclasses.fields(MudflowParameters):
        option = _option(field.name)
        unit = field.metadata.get("unit", "")
        needs = field.metadata.get("needs")
        only = f", only with {_option(needs)}" if needs else ""
        help_text = f"{field.metadata.get('help', '')} [{unit}]{only} (default {field.default})"
        if isinstance(field.default, bool):
            parser.add_argument(option, dest=field.name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif isinstance(field.default, str):
            parser.add_argument(option, dest=field.name, type=str, default=None, help=help_text)
        elif isinstance(field.default, int):
            parser.add_argument(option, dest=field.name, type=int, default=None, help=help_text)
        else:
            parser.add_argument(option, dest=field.name, type=float, default=None, help=help_text)


def _given(args) -> dict:
    """The scenario options on the command line: field name -> value."""
    from .mudflow.parameters import MudflowParameters

    fields = dataclasses.fields(MudflowParameters)
    return {f.name: getattr(args, f.name) for f in fields if getattr(args, f.name) is not None}


def _parameters(given: dict, defaults: dict, where: str = ""):
    """``MudflowParameters`` of ``defaults`` and the ``given`` options, or a one-line error
    naming the option: a value out of its range, or an option that a switch turns off
    (``--obstacle-x0`` with ``--no-obstacle``; ``where`` says what else set the switch)."""
    from .mudflow.parameters import MudflowParameters, ParameterError

    try:
        parameters = MudflowParameters(**(defaults | given))
    except ParameterError as error:
        _fail(error.describe(_option))
    fields = {f.name: f for f in dataclasses.fields(MudflowParameters)}
    for name in given:
        switch = fields[name].metadata.get("needs")
        if switch and not getattr(parameters, switch):
            _fail(f"{_option(name)} has no effect without {_option(switch)}{where}")
    return parameters


def _resumed_parameters(args, given: dict):
    """The parameters of the run in ``--resume DIR`` with the ``given`` options on top,
    which must not change what its checkpoint was built from."""
    from .mudflow.run import saved_parameters
    from .mudflow.scenario import INITIAL_STATE_FIELDS

    if args.out is not None and pathlib.Path(args.out).resolve() != pathlib.Path(args.resume).resolve():
        _fail(f"--out {args.out} contradicts --resume {args.resume}: a run goes on in its own directory "
              "(leave --out out)")
    saved = pathlib.Path(args.resume) / "parameters.json"
    if not saved.exists():
        _fail(f"--resume {args.resume}: no parameters.json there (not a mudflow run directory)")
    defaults = saved_parameters(args.resume)
    for name in INITIAL_STATE_FIELDS:
        if name in given and name in defaults and given[name] != defaults[name]:
            _fail(f"{_as_typed(name, given[name])} contradicts --resume {args.resume}: that run has "
                  f"{_as_typed(name, defaults[name])}, and its checkpoint holds the state built with it")
    return _parameters(given, defaults)


def run_mudflow_command(args) -> int:
    from .mudflow.run import RunError, format_closing, resume_command, run_mudflow

    given = _given(args)
    parameters = _resumed_parameters(args, given) if args.resume else _parameters(given, {})
    out = args.resume or args.out or "runs/mudflow"
    print(f"jaxlip mudflow: {parameters.nx} x {parameters.ny} elements, C_f = {parameters.cf:g} Pa, "
          f"s_o = {parameters.so:g} Pa, eta = {parameters.eta:g} Pa s, t_end = {parameters.t_end:g} s -> {out}")
    try:
        summary = run_mudflow(parameters, out, resume=bool(args.resume))
    except RunError as error:
        written = (
            f"outputs up to step {error.summary['final']['step']} written to {out} (stop.json says why)"
            if error.summary else "no step completed"
        )
        print(f"jaxlip mudflow stopped: {error}\n{written}\nresume with: {resume_command(out)}",
              file=sys.stderr)
        return 1
    print(format_closing(summary["closing"]))
    print(f"initiation: {json.dumps(summary['initiation'])}\nsummary written to {pathlib.Path(out) / 'summary.json'}")
    return 0


def study_command(args) -> int:
    from .mudflow.studies import STUDIES, run_study

    given = _given(args)
    cases = STUDIES[args.study]["runs"]
    fixed = [name for name in given if any(name in case for case in cases)]
    if fixed:
        _fail(f"{_option(fixed[0])} is set by each run of the {args.study} study (leave it out)")
    defaults = {"t_end": 0.5} if args.study == "cohesion" else {}
    # Every run of the study is checked before the first starts.
    for case in cases:
        _parameters(given, defaults | case, where=f" (off in the {args.study} study)")
    table = run_study(args.study, _parameters(given, defaults), args.out)
    for row in table:
        print(json.dumps(row))
    stopped = [row["run"] for row in table if row["stopped"]]
    if stopped:
        print(f"jaxlip study {args.study}: {len(stopped)} of {len(table)} runs stopped before their end "
              f"({', '.join(stopped)}); their rows hold the steps that converged and why they stopped",
              file=sys.stderr)
        return 1
    return 0


def _add_cache_options(parser) -> None:
    from .compilation_cache import ENVIRONMENT_VARIABLE

    parser.add_argument(
        "--compilation-cache", metavar="DIR", default=None,
        help=f"folder of JAX's persistent compilation cache, default ${ENVIRONMENT_VARIABLE} (none: off), "
        "else $XDG_CACHE_HOME/jaxlip/jax or ~/.cache/jaxlip/jax",
    )
    parser.add_argument("--no-compilation-cache", action="store_true",
                        help="compile every program anew (keep nothing on disk)")


def _use_cache(args) -> None:
    from .compilation_cache import enable, wanted

    if args.no_compilation_cache and args.compilation_cache is not None:
        _fail("--compilation-cache and --no-compilation-cache contradict each other (give one)")
    if args.no_compilation_cache or (args.compilation_cache is None and not wanted()):
        return
    try:
        enable(args.compilation_cache)
    except ValueError as error:
        _fail(f"--compilation-cache {args.compilation_cache}: {error}")


def main(argv=None) -> int:
    from .mudflow.scenario import INITIAL_STATE_FIELDS
    from .mudflow.studies import STUDIES

    parser = _Parser(prog="jaxlip", description="Differentiable FEMLIP solver in JAX")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run a named scenario")
    scenarios = run.add_subparsers(dest="scenario", required=True)
    solcx = scenarios.add_parser("solcx", help="SolCx benchmark: errors, rates and a figure")
    solcx.add_argument("--n", type=int, default=64, help="finest mesh (elements per side; 8..256), default 64")
    solcx.add_argument("--out", default="runs/solcx", help="output directory, default runs/solcx")
    _add_cache_options(solcx)
    solcx.set_defaults(handler=run_solcx)
    mud = scenarios.add_parser("mudflow", help="the seed mudflow-obstacle scenario (model.md section 7)")
    _add_parameter_options(mud)
    mud.add_argument("--out", default=None,
                     help="output directory, default runs/mudflow (with --resume: DIR or left out)")
    mud.add_argument(
        "--resume", metavar="DIR", default=None,
        help="continue the run in DIR from its last checkpoint, with its parameters; options given change them, "
        "except those the checkpoint's state was built from ("
        + ", ".join(_option(n) for n in INITIAL_STATE_FIELDS) + ")",
    )
    _add_cache_options(mud)
    mud.set_defaults(handler=run_mudflow_command)
    study = commands.add_parser("study", help="the seed's parameter studies")
    study.add_argument(
        "study", choices=list(STUDIES),
        help="which study; the options a study sets in its runs must be left out ("
        + "; ".join(f"{name}: " + ", ".join(sorted({_option(k) for case in spec["runs"] for k in case}))
                    for name, spec in STUDIES.items()) + ")",
    )
    _add_parameter_options(study)
    study.add_argument("--out", default=None, help="output directory, default runs/study-<name>")
    _add_cache_options(study)
    study.set_defaults(handler=study_command)
    args = parser.parse_args(argv)
    if getattr(args, "study", None) and args.out is None:
        args.out = f"runs/study-{args.study}"
    _use_cache(args)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
