"""How a mudflow run ended: the closing summary and its figures of merit.

From the rows of a run (one per step, :mod:`.table`): the initiation (first plastic, failed
and fluid particle), the contact with the obstacle and the time to rest, the soil's mass and
area drift, the closing figures (``summary.json``) and the events the state maps show;
:func:`finish` writes them, with the tables, the XDMF series and the figures.
"""

import json
import math
import sys
from pathlib import Path

from ..io import atomic_write, write_series
from .parameters import MudflowParameters
from .table import COLUMNS, front_speed, write_table

# Relative change of the soil mass beyond which a run warns (the conservation target).
SOIL_MASS_TOLERANCE = 0.01


def drift(rows: list[dict], column: str = "soil_mass", tolerance: float = SOIL_MASS_TOLERANCE) -> dict | None:
    """The largest relative change of ``column`` from the first row (and its step), and the
    first step at which it exceeds ``tolerance`` (None-valued if it never does)."""
    if not rows:
        return None
    reference = rows[0][column]
    change = [r[column] / reference - 1.0 for r in rows]
    worst = max(range(len(rows)), key=lambda k: abs(change[k]))
    beyond = next((k for k, c in enumerate(change) if abs(c) > tolerance), None)
    return {
        "largest_change": change[worst],
        "largest_step": rows[worst]["step"],
        "first_step_beyond": None if beyond is None else rows[beyond]["step"],
        "first_t_beyond": None if beyond is None else rows[beyond]["t"],
        "first_change_beyond": None if beyond is None else change[beyond],
    }


def warn_soil_mass(change: dict) -> None:
    print(
        f"warning: the soil mass (the sum of its particles' masses) changed by "
        f"{100 * change['first_change_beyond']:+.2f}% at step {change['first_step_beyond']} "
        f"(t = {change['first_t_beyond']:.4g} s), beyond {100 * SOIL_MASS_TOLERANCE:g}%: the particles carry the "
        f"soil's mass, so population control or an escape lost or made some (docs/limitations.md, 'Where the soil mass goes').",
        file=sys.stderr,
        flush=True,
    )


def initiation(rows: list[dict]) -> dict:
    """Gravity [m/s^2] and time [s] of the first plastic, failed and fluid soil particle
    (None where it never happened)."""
    tests = {
        "plastic": lambda r: r["n_plastic"] > 0,
        "failed": lambda r: r["n_failed"] + r["n_fluid"] + r["n_rest"] > 0,
        "fluid": lambda r: r["n_fluid"] > 0,
    }
    found = {}
    for name, test in tests.items():
        first = next((r for r in rows if test(r)), None)
        found[name] = None if first is None else {"gravity": first["gravity"], "t": first["t"], "step": first["step"]}
    return found


def map_events(rows: list[dict], maps: list[dict], p: MudflowParameters) -> dict[str, dict]:
    """The state maps of the figure, in time order: initiation, flow (half-way to contact or
    to the end), impact (the peak force on the obstacle), and rest or end."""
    if not maps:
        return {}

    def nearest(t):
        return min(maps, key=lambda m: abs(m["t"] - t))

    first_fluid = initiation(rows)["fluid"]
    t_init = 0.0 if first_fluid is None else max(first_fluid["t"], maps[0]["t"])
    contact = contact_time(rows, p)
    resting = rest_time(rows, p)
    end = rows[-1]["t"] if resting is None else resting
    events = {"initiation": nearest(t_init), "flow": nearest(0.5 * (t_init + (end if contact is None else contact)))}
    if contact is not None:
        peak = max((r for r in rows if r["t"] >= contact), key=lambda r: r["force_slope"])
        events["impact"] = nearest(peak["t"])
    events["rest" if resting is not None else "end"] = nearest(rows[-1]["t"])
    return dict(sorted(events.items(), key=lambda item: item[1]["t"]))


def contact_time(rows: list[dict], p: MudflowParameters) -> float | None:
    """First time [s] the obstacle carries a force along the slope (None: never, or no obstacle).

    A force above 1% of the soil block's weight along the slope counts as contact: smaller
    ones are the air's drag and the solver's tolerance.
    """
    if not p.obstacle:
        return None
    weight = p.unit_weight * p.soil_length * p.soil_height * math.sin(math.radians(p.slope))
    return next((r["t"] for r in rows if r["t"] > 0 and r["force_slope"] > 0.01 * weight), None)


def rest_time(rows: list[dict], p: MudflowParameters) -> float | None:
    """Time [s] at which the soil came to rest (model.md 7: its rms speed stayed below
    ``rest_speed`` for ``rest_duration`` since then), or None if it did not before the end."""
    last = rows[-1] if rows else None
    if last is None or last["t"] <= 0 or last["quiet_for"] < p.rest_duration - 1e-9:
        return None
    return last["t"] - last["quiet_for"]


def format_closing(closing: dict) -> str:
    """The closing figures as a few lines of text."""

    def value(key, unit, fmt="{:.4g}"):
        number = closing[key]
        return "not reached" if number is None else fmt.format(number) + f" {unit}"

    return "\n".join([
        f"ended: {ENDINGS[closing['ended']]} "
        f"(t = {closing['final_t_s']:.4g} s, {closing['steps']} steps, {closing['wall_s']:.0f} s wall)",
        f"contact with the obstacle: {value('contact_time_s', 's')}; time to rest: {value('time_to_rest_s', 's')}",
        f"force on the obstacle along the slope: peak {value('peak_force_N_per_m', 'N/m', '{:.1f}')} "
        f"at t = {closing['peak_force_time_s']:.4g} s, final {value('final_force_N_per_m', 'N/m', '{:.1f}')}",
        f"Dx(P) {value('final_dx_P_m', 'm')}, J(P') {value('final_j_Pprime_Pa', 'Pa', '{:.1f}')}, "
        f"run-out {value('run_out_m', 'm')}",
        f"soil mass changed by {100 * closing['soil_mass_change']:+.2f}%, its area by "
        f"{100 * closing['soil_area_change']:+.2f}%; the velocity transfer's numerical viscosity reached "
        f"{closing['pic_viscosity_ratio_max']:.2g} of eta / rho",
    ])


# Numerical viscosity of the PIC transfer, in units of h^2 / dt (tests/test_inertia.py).
PIC_VISCOSITY = 0.02


def pic_viscosity_ratio(dt: float, p: MudflowParameters) -> float:
    """The PIC transfer's numerical viscosity ``0.02 h^2 / dt`` over the mud's kinematic
    viscosity ``eta / rho`` at a step ``dt`` [s] (model.md 1 asks for FLIP, ``--flip-fraction``,
    where it exceeds 0.1); the FLIP share ``f`` scales it by ``1 - f``."""
    h = min(p.length / p.nx, p.height / p.ny)
    return (1.0 - p.flip_fraction) * PIC_VISCOSITY * h**2 / dt / (p.eta / p.density)


# How a run ended (the summary's ``ended``), as the closing lines say it.
ENDINGS = {
    "rest": "at rest",
    "t_end": "t_end reached, not at rest",
    "stopped": "stopped before t_end (stop.json says why)",
    "initiated": "after the first fluid point (until_initiated)",
}


def closing_figures(rows: list[dict], p: MudflowParameters, ended: str | None = None) -> dict:
    """The figures a user looks at first (model.md 7), SI units; None where not reached.
    ``ended`` (a key of ``ENDINGS``) is the caller's for a run that stopped or ended early;
    by default "rest" or "t_end", from the rows."""
    flow = [r for r in rows if r["t"] > 0] or rows[-1:]
    peak = max(flow, key=lambda r: r["force_slope"])
    last = rows[-1]
    resting = rest_time(rows, p)
    if ended is None:
        ended = "rest" if resting is not None else "t_end"
    if ended not in ENDINGS:
        raise ValueError(f"ended={ended!r} must be one of {sorted(ENDINGS)}")
    return {
        "ended": ended,
        "contact_time_s": contact_time(rows, p),
        "peak_force_N_per_m": peak["force_slope"],
        "peak_force_time_s": peak["t"],
        "final_force_N_per_m": last["force_slope"],
        "final_dx_P_m": last["dx_P"],
        "final_j_Pprime_Pa": last["j_Pprime"],
        "run_out_m": max(r["front_x"] for r in rows) - (p.soil_x0 + p.soil_length),
        "time_to_rest_s": resting,
        "final_t_s": last["t"],
        "soil_mass_change": last["soil_mass"] / rows[0]["soil_mass"] - 1.0,
        "pic_viscosity_ratio_max": pic_viscosity_ratio(min(r["dt"] for r in flow), p),
        "soil_area_change": last["soil_area"] / rows[0]["soil_area"] - 1.0,
    }


def finish(out: Path, p: MudflowParameters, parameters_dict: dict, rows: list[dict], maps: list[dict],
           snapshots: list[str], map_times, figures: bool, wall_s: float, ended: str | None = None) -> dict:
    """Write the tables, ``initiation.json``, ``summary.json``, the XDMF series and the
    figures of ``rows``; return the run's summary (``ended``: see :func:`closing_figures`;
    ``stopped`` is None, a stopped run's caller fills it)."""
    front_speed(rows)
    write_table(out, rows, parameters_dict)
    found = initiation(rows)
    atomic_write(out / "initiation.json", lambda tmp: tmp.write_text(json.dumps(found, indent=1)))
    if snapshots:
        write_series(out / "mudflow.xdmf", [out / Path(name).with_suffix(".xdmf") for name in snapshots])
    events = map_events(rows, maps, p)
    if figures:
        from .figures import mudflow_animation, mudflow_states, mudflow_timeseries

        if events:  # none before the first chunk's end (a run stopped in it)
            mudflow_states(out / "states.png", events, p)
            mudflow_animation(out / "flow.gif", maps, p)
        mudflow_timeseries(out / "timeseries.png", rows, p)
    flow = [r for r in rows if r["step"] > p.gravity_steps]
    closing = closing_figures(rows, p, ended) | {"wall_s": wall_s, "steps": len(rows)}
    atomic_write(out / "summary.json", lambda tmp: tmp.write_text(json.dumps(closing, indent=1)))
    summary = {
        "out": str(out),
        "ended": closing["ended"],
        "closing": closing,
        "steps": len(rows),
        "flow_steps": len(flow),
        "final": {k: rows[-1][k] for k in COLUMNS},
        "initiation": found,
        "soil_mass_drift": drift(rows),
        "soil_area_drift": drift(rows, "soil_area", math.inf),
        "maps": {f"{m['t']:.6g}": m for m in maps if any(abs(m["t"] - t) < 1e-9 for t in map_times)},
        "rows": rows,
        "events": {name: m["t"] for name, m in events.items()},
        "stopped": None,
    }
    return summary
