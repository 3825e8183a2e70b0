"""The run's table: one row per step, built from the step's records.

A step's quantities are computed once, in its records: the model's ``Series`` (how the
step went) and the mudflow's ``Observation`` (what it did, :mod:`.stepping`). ``TABLE`` says,
in one place, which column each one becomes, in which unit and in which order; the rows
(:func:`rows`), ``COLUMNS``, ``UNITS`` and the written tables (:func:`write_table`) all follow
from it. A new per-step quantity is a field of ``Observation`` (its computation in
``observe``) and a line of ``TABLE``.
"""

import csv
import io as _io
import json
import math
from pathlib import Path

import jax
import numpy as np

from ..io import atomic_write
from .scenario import PHASE_NAMES


def _phase_count(index: int):
    return lambda o, s: o.phase_counts[:, index]


# (column, unit or None, its values over a chunk's steps from the chunk's Observation ``o``
# and Series ``s``, or None for a derived column: the step's number, the front's speed).
# Columns whose name starts with "_" stay in the rows (the checks of the run need them) but
# out of the written tables.
TABLE = (
    ("t", "s", lambda o, s: o.time),
    ("gravity", "m/s^2", lambda o, s: o.gravity),
    ("force_x", "N/m", lambda o, s: o.force[:, 0]),
    ("force_y", "N/m", lambda o, s: o.force[:, 1]),
    # The frame is aligned with the slope: the along-slope force is the x one.
    ("force_slope", "N/m", lambda o, s: o.force[:, 0]),
    ("dx_P", "m", lambda o, s: o.dx_p),
    ("j_Pprime", "Pa", lambda o, s: o.j_p_prime),
    ("front_x", "m", lambda o, s: o.front_x),
    ("front_speed", "m/s", None),
    ("max_speed", "m/s", lambda o, s: o.max_speed),
    *((f"n_{name}", None, _phase_count(index)) for index, name in enumerate(PHASE_NAMES)),
    # Beyond the columns: how each step went.
    ("soil_rms_speed", "m/s", lambda o, s: o.soil_rms_speed),
    ("soil_mass", "kg/m", lambda o, s: o.soil_mass),
    ("soil_kinetic_energy", "J/m", lambda o, s: o.soil_kinetic_energy),
    ("soil_potential_energy", "J/m", lambda o, s: o.soil_potential_energy),
    ("soil_area", "m^2", lambda o, s: o.soil_area),
    ("quiet_for", "s", lambda o, s: o.quiet_for),
    ("step", None, None),
    ("dt", "s", lambda o, s: s.dt),
    ("iterations", None, lambda o, s: s.iterations),
    ("linear_iterations", None, lambda o, s: s.linear_iterations),
    ("retries", None, lambda o, s: s.retries),
    ("rejected_iterations", None, lambda o, s: s.rejected_iterations),
    ("residual", None, lambda o, s: s.residual),
    ("converged", None, lambda o, s: s.converged),
    ("n_plastic", None, lambda o, s: o.n_plastic),
    ("equilibrium", None, lambda o, s: o.equilibrium),
    ("courant", None, lambda o, s: s.courant),
    ("n_active", None, lambda o, s: s.n_active),
    ("n_still_starved", None, lambda o, s: s.n_still_starved),
    ("_stokes_converged", None, lambda o, s: s.linear_converged),
    ("_material_converged", None, lambda o, s: s.material_converged),
    ("_finite", None, lambda o, s: s.finite),
    ("_n_escaped", None, lambda o, s: s.n_escaped),
)
COLUMNS = tuple(name for name, _, _ in TABLE if not name.startswith("_"))
UNITS = {name: unit for name, unit, _ in TABLE if unit is not None}


def rows(series, observation, ran, first_step: int) -> list[dict]:
    """One row per step that ran in a chunk (``advance``'s records of it, after step
    ``first_step``): Python numbers under the names of ``TABLE``, in its order."""
    series, observation, ran = jax.device_get((series, observation, ran))
    steps = np.flatnonzero(ran)
    # front_speed is filled in by front_speed(), over all the rows.
    derived = {"step": first_step + steps + 1, "front_speed": np.full(steps.size, math.nan)}
    columns = {
        name: derived[name] if values is None else np.asarray(values(observation, series))[steps]
        for name, _, values in TABLE
    }
    return [{name: column[index].item() for name, column in columns.items()} for index in range(steps.size)]


def front_speed(rows: list[dict]) -> None:
    """Fill in ``front_speed`` [m/s]: the front's advance over each step (0 in the first row)."""
    for previous, row in zip([None] + rows[:-1], rows):
        if previous is not None and row["dt"] > 0:
            row["front_speed"] = (row["front_x"] - previous["front_x"]) / row["dt"]
        else:
            row["front_speed"] = 0.0


def write_table(out: Path, rows: list[dict], parameters: dict) -> None:
    """``timeseries.csv`` and ``timeseries.json`` of ``rows`` (the columns of ``COLUMNS``)."""
    public = [{k: row[k] for k in COLUMNS} for row in rows]  # private "_" keys stay out

    def write_csv(tmp):
        buffer = _io.StringIO()
        buffer.write("# jaxlip mudflow time series; units: " + json.dumps(UNITS) + "\n")
        buffer.write("# parameters: " + json.dumps(parameters) + "\n")
        writer = csv.DictWriter(buffer, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(public)
        tmp.write_text(buffer.getvalue())

    atomic_write(out / "timeseries.csv", write_csv)
    document = {"units": UNITS, "parameters": parameters, "columns": list(COLUMNS), "rows": public}
    atomic_write(out / "timeseries.json", lambda tmp: tmp.write_text(json.dumps(document, indent=1)))
