"""How a whole seed run answers a small change of one parameter: runs at (1 - r), 1 and (1 + r)
times its value, compared step by step.

    python benchmarks/sensitivity.py [--parameter eta --relative 1e-6 --out runs/sensitivity]
                                     [any option of `jaxlip run mudflow`, e.g. --dt-max 0.005]

Defaults here: ``--nx 18 --ny 12 --t-end 1.0``.

A derivative describes the response as long as the two changes answer equal and opposite.
For each step and column ``q`` of the run's table, with ``d+ = q(1 + r) - q(1)`` and
``d- = q(1 - r) - q(1)``, the asymmetry ``|d+ + d-| / max(|d+|, |d-|)`` is of order ``r``
(the second-order term) where the response is smooth and of order one where it is not; it
is not defined (None) where neither change moves ``q`` beyond round-off (``1e-12 |q|``;
``1e-12`` of the box length for the positions ``front_x`` and ``dx_P``, whose round-off is
that of a coordinate). The spread ``|q(1 + r) - q(1 - r)| / (2 |q(1)|)`` says how far the
runs have moved apart. ``smooth_through_step`` is the last step before the first asymmetry
above ``--asymmetry`` (0.1) in any column. Steps are compared by number (``t`` is a column
too: a retry shifts the later steps of its run).

A run directory under ``--out`` that already holds a run with the same parameters is resumed
(read back if it had finished), so the analysis can be redone without the runs.

Writes ``benchmarks/results/sensitivity_{nx}x{ny}_{parameter}_r{r}[_{settings}].json``:
the machine and settings; per run its closing figures (peak force, ``Dx(P)``, run-out, time
to rest), ``stopped`` where a step did not converge and ``short_flow_steps`` (retried
ones); the central difference of each figure in the parameter's logarithm,
``(F(1 + r) - F(1 - r)) / (2 r)``; per step the asymmetry and spread of each column, the
three runs' Newton iterations and soil state counts; and the spread at the output times
(every 0.25 s), where the three runs' steps end together whatever the retries before.
``docs/limitations.md`` ("Sensitivity of a whole run to its parameters") reads it.
"""

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import jaxlip  # noqa: F401  (float64)
from _common import RESULTS, machine, options_suffix, write
from jaxlip.cli import _add_parameter_options, _given
from jaxlip.mudflow import MudflowParameters, RunError, run_mudflow
from jaxlip.mudflow.run import saved_parameters
from jaxlip.mudflow.scenario import PHASE_NAMES

COLUMNS = ("t", "soil_rms_speed", "max_speed", "front_x", "force_x", "dx_P", "j_Pprime")
FIGURES = ("peak_force_N_per_m", "peak_force_time_s", "final_dx_P_m", "run_out_m", "time_to_rest_s", "contact_time_s")
POSITIONS = ("front_x", "dx_P")
ROUND_OFF = 1e-12
# This script's scenario defaults (a coarse mesh, the first second of flow); every other
# field is the scenario's default unless given.
DEFAULTS = {"nx": 18, "ny": 12, "t_end": 1.0}


def asymmetry(minus: float, base: float, plus: float, floor: float) -> float | None:
    """``|d+ + d-| / max(|d+|, |d-|)`` (module docstring), None where neither change
    exceeds ``floor``."""
    d_plus, d_minus = plus - base, minus - base
    largest = max(abs(d_plus), abs(d_minus))
    if largest <= floor:
        return None
    return abs(d_plus + d_minus) / largest


def _spread(minus: float, base: float, plus: float) -> float | None:
    return abs(plus - minus) / (2 * abs(base)) if base else None


def compare(runs: list[dict], threshold: float, length: float) -> dict:
    """The per-step asymmetries of three runs' rows (order: 1 - r, 1, 1 + r); ``length``
    [m] is the round-off scale of the positions."""
    rows = [run["rows"] for run in runs]
    n = min(len(r) for r in rows)
    steps, first_rough = [], None
    for k in range(n):
        minus, base, plus = (r[k] for r in rows)
        floor = {c: ROUND_OFF * (length if c in POSITIONS else abs(base[c])) for c in COLUMNS}
        values = {c: asymmetry(minus[c], base[c], plus[c], floor[c]) for c in COLUMNS}
        spread = {c: _spread(minus[c], base[c], plus[c]) for c in COLUMNS}
        rough = [c for c, a in values.items() if a is not None and a > threshold]
        if rough and first_rough is None:
            first_rough = {"step": base["step"], "t": base["t"], "columns": rough}
        steps.append({
            "step": base["step"], "t": base["t"], "gravity": base["gravity"],
            "iterations": [minus["iterations"], base["iterations"], plus["iterations"]],
            "states": [[r[f"n_{name}"] for name in PHASE_NAMES] for r in (minus, base, plus)],
            "asymmetry": values,
            "spread": spread,
        })
    return {
        "steps_compared": n,
        "first_rough": first_rough,
        "smooth_through_step": (first_rough["step"] - 1) if first_rough else (rows[1][n - 1]["step"] if n else None),
        "steps": steps,
    }


def at_common_times(runs: list[dict], times: tuple[float, ...]) -> list[dict]:
    """The spread of each column at the flow times of ``times`` that all three runs reached
    as the end of a step (output stops are such times whatever the steps before them)."""
    found = []
    for t in times:
        rows = [next((r for r in run["rows"] if r["step"] > 0 and abs(r["t"] - t) < 1e-9), None) for run in runs]
        if None in rows:
            continue
        minus, base, plus = rows
        found.append({
            "t": t,
            "spread": {c: _spread(minus[c], base[c], plus[c]) for c in COLUMNS if c != "t"},
            "values": {c: [r[c] for r in rows] for c in COLUMNS if c != "t"},
        })
    return found


def short_steps(rows: list[dict], p: MudflowParameters) -> int:
    """Flow steps of at most half of both bounds (``dt_max`` and, from the step's own Courant
    number, the Courant bound): retried ones. The two even steps before an output stop are
    longer than half."""
    def allowed(r):
        return min(p.dt_max, r["dt"] * p.courant / r["courant"]) if r["courant"] > 0 else p.dt_max

    return sum(1 for r in rows if r["step"] > p.gravity_steps and r["dt"] <= 0.5 * allowed(r) * (1 + 1e-9))


def central_differences(runs: list[dict], relative: float) -> dict:
    """``(F(1 + r) - F(1 - r)) / (2 r)`` of each closing figure: its derivative in the
    parameter's logarithm, if the response were smooth."""
    minus, plus = runs[0]["closing"], runs[2]["closing"]
    return {
        f: None if minus.get(f) is None or plus.get(f) is None else (plus[f] - minus[f]) / (2 * relative)
        for f in FIGURES
    }


def one_run(parameters: MudflowParameters, out: Path) -> dict:
    """The run into ``out``, resumed where ``out`` already holds it (a finished run is read
    back, not repeated): its closing figures, ``stopped`` and its rows."""
    if (out / "checkpoint.json").exists():
        saved = saved_parameters(out)
        if saved != {k: v for k, v in parameters.as_dict().items() if k in saved}:
            raise SystemExit(f"{out} holds a run with other parameters: remove it or choose another --out")

    def progress(new_rows, seconds):
        last = new_rows[-1]
        iterations = max(r["iterations"] for r in new_rows)
        print(f"  step {last['step']:4d} t = {last['t']:7.4f} s, iterations <= {iterations}, {seconds:.1f} s",
              flush=True)

    start = time.perf_counter()
    try:
        summary, stopped = run_mudflow(parameters, out, resume=True, figures=False, progress=progress), None
    except RunError as error:
        summary, stopped = error.summary or {"closing": {}, "rows": []}, str(error)
    # Of this invocation only: a run read back or resumed took longer.
    return {"stopped": stopped, "closing": summary["closing"], "wall_s_this_invocation": time.perf_counter() - start,
            "rows": summary["rows"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parameter", default="eta", help="the MudflowParameters field to change (default eta)")
    parser.add_argument("--relative", type=float, default=1e-6, help="relative change r [-] (default 1e-6)")
    parser.add_argument("--asymmetry", type=float, default=0.1, help="asymmetry that counts as rough [-] (default 0.1)")
    parser.add_argument("--out", default="runs/sensitivity")
    # Every scenario field as in `jaxlip run mudflow`, for all three runs; here the defaults
    # are those of DEFAULTS, then the scenario's.
    _add_parameter_options(parser.add_argument_group("scenario (as `jaxlip run mudflow`)"))
    args = parser.parse_args(argv)
    if not 0 < args.relative < 1:
        parser.error(f"--relative {args.relative:g} must lie in (0, 1)")
    given = _given(args)
    base = MudflowParameters(**(DEFAULTS | given))
    settings = {k: v for k, v in given.items() if k not in DEFAULTS}
    value = getattr(base, args.parameter, None)
    if not isinstance(value, float) or not math.isfinite(value) or value == 0:
        parser.error(f"--parameter {args.parameter} must name a finite, non-zero float field of MudflowParameters")
    name = f"sensitivity_{base.nx}x{base.ny}_{args.parameter}_r{args.relative:g}{options_suffix(settings)}"
    record = {"machine": machine(), "parameter": args.parameter, "relative": args.relative, "t_end": base.t_end,
              "settings": settings, "scenario": base.as_dict()}
    runs = []
    for factor in (1 - args.relative, 1.0, 1 + args.relative):
        print(f"{args.parameter} = {value:g} x {factor!r}", flush=True)
        parameters = dataclasses.replace(base, **{args.parameter: value * factor})
        runs.append(one_run(parameters, Path(args.out) / f"{name}_{factor!r}"))
    record |= {
        "runs": [{"factor": f, **{k: v for k, v in r.items() if k != "rows"}, "steps": len(r["rows"]),
                  "short_flow_steps": short_steps(r["rows"], base)}
                 for f, r in zip((1 - args.relative, 1.0, 1 + args.relative), runs)],
        "central_difference_in_log_parameter": central_differences(runs, args.relative),
        **compare(runs, args.asymmetry, base.length),
        "at_output_times": at_common_times(runs, tuple(k * 0.25 for k in range(1, int(base.t_end / 0.25 + 1e-9) + 1))),
    }
    path = write(name, record)
    print(f"wrote {path}: smooth through step {record['smooth_through_step']}, first rough {record['first_rough']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
