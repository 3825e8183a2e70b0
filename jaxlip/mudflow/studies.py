"""The seed's parameter studies (model.md section 7), each a set of mudflow runs.

Every run writes its own directory (``<out>/<name>``, the format of ``jaxlip run mudflow``);
a run that stops (``RunError``) keeps the outputs of its converged steps, its row says why
in ``stopped`` (empty for a run that finished), and the study goes on with the next run.
The study writes ``<out>/<study>.csv`` (one row per run), ``<out>/<study>.json`` (the same
with run times) and ``<out>/<study>.png``.

- ``cohesion``: ``C_f`` in 5, 10, 15, 20 kPa, no obstacle; gravity of the first plastic,
  failed and fluid particle (each run ends once a particle has fluidised).
- ``yield-stress``: ``s_o`` in 0.1, 0.5, 1.0, 1.5, 2.0 kPa with the obstacle; ``Dx(P)`` and
  ``J(P')`` over time and the configurations at t = 1.1 s.
- ``viscous``: unit weight 7.5 kN/m^3, ``eta = 50 Pa s``, ``s_o = 0``, gravity in one step,
  the soil fluid from the start; force on the obstacle over time.
"""

import csv
import dataclasses
import io as _io
import json
import sys
import time
from pathlib import Path

from ..io import atomic_write
from .parameters import MudflowParameters
from .run import RunError, run_mudflow

STUDIES = {
    "cohesion": {
        "runs": [{"cf": cf, "obstacle": False} for cf in (5e3, 10e3, 15e3, 20e3)],
        "name": lambda r: f"cf_{r['cf'] / 1e3:g}kPa",
        "until_initiated": True,
    },
    "yield-stress": {
        "runs": [{"so": so} for so in (0.1e3, 0.5e3, 1.0e3, 1.5e3, 2.0e3)],
        "name": lambda r: f"so_{r['so'] / 1e3:g}kPa",
    },
    "viscous": {
        "runs": [{"unit_weight": 7.5e3, "eta": 50.0, "so": 0.0, "gravity_steps": 1, "fluid_from_start": True}],
        "name": lambda r: "viscous",
    },
}
CONFIGURATION_TIME = 1.1  # [s] configurations of the yield-stress study


def _gravity(found, key):
    return None if found[key] is None else found[key]["gravity"]


def _case_row(name: str, overrides: dict, seconds: float, steps: int, stopped: str) -> dict:
    return {"run": name, **overrides, "wall_s": round(seconds, 1), "steps": steps, "stopped": stopped}


def _row(study: str, overrides: dict, summary: dict, seconds: float) -> dict:
    final, found = summary["final"], summary["initiation"]
    stopped = "" if summary["stopped"] is None else summary["stopped"]["message"]
    row = _case_row(Path(summary["out"]).name, overrides, seconds, summary["steps"], stopped)
    if study == "cohesion":
        row |= {f"gravity_first_{k}": _gravity(found, k) for k in ("plastic", "failed", "fluid")}
    else:
        rows = summary["rows"]
        row |= {
            "final_front_x": final["front_x"],
            "final_dx_P": final["dx_P"],
            "max_dx_P": max(r["dx_P"] for r in rows),
            "max_j_Pprime": max(r["j_Pprime"] for r in rows),
            "final_force_x": final["force_x"],
            "peak_force_x": max(r["force_x"] for r in rows),
            "final_max_speed": final["max_speed"],
            "ended": summary["ended"],
            "time_to_rest": summary["closing"]["time_to_rest_s"],
            "soil_mass_largest_change": summary["soil_mass_drift"]["largest_change"],
            "soil_area_largest_change": summary["soil_area_drift"]["largest_change"],
        }
    return row


def run_study(study: str, base: MudflowParameters, out: str | Path, progress=True) -> list[dict]:
    """Run every case of ``study`` (a key of ``STUDIES``) on top of ``base``; returns the
    table (one row per case; ``row["stopped"]`` is the stop message of a run that did not
    finish, empty otherwise)."""
    if study not in STUDIES:
        raise ValueError(f"study = {study!r} is not one of {sorted(STUDIES)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table, summaries = [], []
    for overrides in STUDIES[study]["runs"]:
        name = STUDIES[study]["name"](overrides)
        parameters = dataclasses.replace(base, **overrides)
        print(f"== {study}: {name}", flush=True)
        start = time.perf_counter()
        map_times = (CONFIGURATION_TIME,) if study == "yield-stress" and CONFIGURATION_TIME <= parameters.t_end else ()
        try:
            summary = run_mudflow(
                parameters,
                out / name,
                map_times=map_times,
                progress=progress,
                until_initiated=STUDIES[study].get("until_initiated", False),
            )
        except RunError as error:
            print(f"== {study}: {name} stopped: {error}", file=sys.stderr, flush=True)
            if error.summary is None:  # not one step converged: nothing to tabulate
                table.append(_case_row(name, overrides, time.perf_counter() - start, 0, str(error)))
                continue
            summary = error.summary
        table.append(_row(study, overrides, summary, time.perf_counter() - start))
        summaries.append((name, parameters, summary))
    _write(out, study, table)
    from .figures import study_figure

    study_figure(out / f"{study}.png", study, summaries)
    return table


def _write(out: Path, study: str, table: list[dict]) -> None:
    columns = list(dict.fromkeys(k for row in table for k in row))

    def write_csv(tmp):
        buffer = _io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=columns)
        writer.writeheader()
        writer.writerows(table)
        tmp.write_text(buffer.getvalue())

    atomic_write(out / f"{study}.csv", write_csv)
    atomic_write(out / f"{study}.json", lambda tmp: tmp.write_text(json.dumps(table, indent=1)))
