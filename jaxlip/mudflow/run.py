"""A mudflow run that writes a directory: progress, checkpoints, resume, tables, figures.

``run_mudflow(parameters, out)`` advances :mod:`jaxlip.mudflow.scenario` in compiled
chunks of ``output_every`` steps and, between chunks, checks the steps (NaN, non-converged
solve after its retries), prints one progress line, writes a checkpoint and, at chosen
times, an HDF5 + XDMF snapshot. At the end it writes (all atomically):

- ``timeseries.csv`` and ``timeseries.json``: one row per step (columns in ``COLUMNS``);
- ``initiation.json``: gravity (and time) of the first plastic, failed and fluid particle;
- ``parameters.json``: every scenario parameter (also in the JSON series and every HDF5);
- ``mudflow_<step>.h5/.xdmf`` snapshots and ``mudflow.xdmf`` (the time series for ParaView);
- ``states.png`` (state maps at initiation, flow, impact (peak force), rest: elements coloured
  by state, the free surface, the obstacle, soil velocity arrows), ``flow.gif`` (the same
  map after every chunk, at most 150 frames) and ``timeseries.png`` (force, ``Dx(P)``,
  ``J(P')`` against time).

A run that stops (``RunError``: a NaN, an escaped particle, a step that does not converge
after its retries) first writes the same outputs for the steps that did converge, and
``stop.json`` (the message, the last good step, how to resume); the error carries that
run's summary (``RunError.summary``). A resumed run that finishes removes ``stop.json``.

The run ends when the soil is at rest (model.md 7: its mass-weighted rms speed has stayed
below ``rest_speed`` for ``rest_duration``) or at ``t_end``; the summary's ``ended`` says which,
and its closing figures (contact, peak and final force, ``Dx(P)``, ``J(P')``, run-out, time to
rest, wall time) are printed and written to ``summary.json``.

A run whose soil mass (weight x density of its particles) drifts by more than
``SOIL_MASS_TOLERANCE`` says so once on stderr; the summary's ``soil_mass_drift`` and
``soil_area_drift`` record where and by how much (the area is reported, not checked:
openings of the mud add volume, model.md 6).

A run stopped at any point resumes from its last checkpoint (``resume=True``) and then
runs the very same compiled chunks, so it ends with the same figures as an uninterrupted one.
"""

import csv
import dataclasses
import io as _io
import json
import math
import sys
import time as _time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..io import atomic_write, material_fractions, resume as resume_state, save_checkpoint, write_series, write_snapshot
from ..physics import MATERIAL_STATE
from ..swarm import escaped_particles, interpolate
from .parameters import MudflowParameters
from .scenario import AIR, MATERIAL_NAMES, PHASE_NAMES, SOIL, mudflow
from .stepping import advance, step_inputs

COLUMNS = (
    "t", "gravity", "force_x", "force_y", "force_slope", "dx_P", "j_Pprime", "front_x", "front_speed",
    "max_speed", "n_solid", "n_failed", "n_fluid", "n_rest",
    # Beyond the columns: how each step went.
    "soil_rms_speed", "soil_mass", "soil_area", "quiet_for",
    "step", "dt", "iterations", "residual", "converged", "n_plastic", "equilibrium", "courant",
    "n_active", "n_still_starved",
)
UNITS = {
    "t": "s", "gravity": "m/s^2", "force_x": "N/m", "force_y": "N/m", "force_slope": "N/m", "dx_P": "m",
    "j_Pprime": "Pa", "front_x": "m", "front_speed": "m/s", "max_speed": "m/s", "soil_rms_speed": "m/s",
    "soil_mass": "kg/m", "soil_area": "m^2", "quiet_for": "s", "dt": "s",
}
MAX_STEPS = 20000
# Relative change of the soil mass beyond which a run warns (the conservation target).
SOIL_MASS_TOLERANCE = 0.01


def resume_command(out: Path | str) -> str:
    """The command that continues the run in ``out`` from its last checkpoint."""
    return f"jaxlip run mudflow --resume {out}"


class RunError(RuntimeError):
    """A run stopped on a NaN, an escaped particle or a solve that failed after its retries.

    ``summary`` is the summary ``run_mudflow`` returns, for the steps before the stop (whose
    outputs it has written, with ``stop.json``), or None if no step had completed; the run
    sets it when it catches the error.
    """

    summary: dict | None = None


def _rows(series, observation, ran, first_step: int) -> list[dict]:
    series, observation, ran = jax.device_get((series, observation, ran))
    rows = []
    for k in np.flatnonzero(ran):
        counts = observation.phase_counts[k]
        rows.append({
            "t": float(observation.time[k]),
            "gravity": float(observation.gravity[k]),
            "force_x": float(observation.force[k, 0]),
            "force_y": float(observation.force[k, 1]),
            # The frame is aligned with the slope: the along-slope force is the x one.
            "force_slope": float(observation.force[k, 0]),
            "dx_P": float(observation.dx_p[k]),
            "j_Pprime": float(observation.j_p_prime[k]),
            "front_x": float(observation.front_x[k]),
            "front_speed": math.nan,  # filled in by _front_speed
            "max_speed": float(observation.max_speed[k]),
            **{f"n_{name}": int(counts[i]) for i, name in enumerate(PHASE_NAMES)},
            "step": first_step + int(k) + 1,
            "dt": float(series.dt[k]),
            "iterations": int(series.iterations[k]),
            "residual": float(series.residual[k]),
            "converged": bool(series.converged[k]),
            "_stokes_converged": bool(series.linear_converged[k]),
            "_material_converged": bool(series.material_converged[k]),
            "n_plastic": int(observation.n_plastic[k]),
            "soil_rms_speed": float(observation.soil_rms_speed[k]),
            "soil_mass": float(observation.soil_mass[k]),
            "soil_area": float(observation.soil_area[k]),
            "quiet_for": float(observation.quiet_for[k]),
            "equilibrium": float(observation.equilibrium[k]),
            "courant": float(series.courant[k]),
            "n_active": int(series.n_active[k]),
            "n_still_starved": int(series.n_still_starved[k]),
            "_finite": bool(series.finite[k]),
        })
    return rows


def _front_speed(rows: list[dict]) -> None:
    for previous, row in zip([None] + rows[:-1], rows):
        if previous is not None and row["dt"] > 0:
            row["front_speed"] = (row["front_x"] - previous["front_x"]) / row["dt"]
        else:
            row["front_speed"] = 0.0


def _first_bad_step(rows: list[dict], state, p: MudflowParameters) -> tuple[int, str] | None:
    """Index in ``rows`` (a chunk's) of the first bad step and what went wrong, or None."""
    for index, row in enumerate(rows):
        where = f"step {row['step']} (t = {row['t']:.6g} s, gravity {row['gravity']:.4g} m/s^2)"
        if not row["_finite"]:
            return index, f"NaN or Inf at {where}: {_first_nonfinite(state)}"
        if not row["converged"]:
            causes = [
                text
                for failed, text in (
                    (row["iterations"] >= p.iteration_limit, f"the iteration limit ({p.iteration_limit}) was reached"),
                    # The fixed-point loop ends early unconverged only by the stall test (NaNs are caught above).
                    (row["iterations"] < p.iteration_limit and p.nonlinear_solver == "picard"
                     and row["_stokes_converged"] and row["_material_converged"],
                     f"the iteration stalled (no progress over {p.stall_window} iterations that could reach the "
                     f"tolerances within {p.max_iterations}: --stall-window)"),
                    (not row["_stokes_converged"], "a Stokes solve missed its tolerance"),
                    (not row["_material_converged"], "a particle's local return map did not converge (or the soil outgrew its capacity)"),
                )
                if failed
            ] or ["the nonlinear tolerances were not met"]
            failed = row["n_failed"] + row["n_fluid"] + row["n_rest"] > 0
            hint = (
                " The step is quasi-static (--quasi-static) and the soil has failed: past failure a block "
                "on the frictionless slope has no equilibrium, so the quasi-static step has no solution "
                "(model.md sections 1 and 9); run without --quasi-static (inertia)."
                if p.quasi_static and failed else ""
            )
            return index, (
                f"the nonlinear step did not converge at {where} after {p.retries} retries with half the "
                f"time step: {'; '.join(causes)}; {row['iterations']} iterations, relative residual "
                f"{row['residual']:.3e} (tolerance {p.nonlinear_residual:g}); try a smaller --dt-max or "
                f"--ramp-dt, or more --max-iterations.{hint}"
            )
    return None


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


def _warn_soil_mass(change: dict) -> None:
    print(
        f"warning: the soil mass (its particles' weight x density) changed by "
        f"{100 * change['first_change_beyond']:+.2f}% at step {change['first_step_beyond']} "
        f"(t = {change['first_t_beyond']:.4g} s), beyond {100 * SOIL_MASS_TOLERANCE:g}%: the particles' "
        f"integration weights no longer cover the soil's volume (docs/limitations.md, 'Where the soil mass goes').",
        file=sys.stderr,
        flush=True,
    )


def _escaped_particle(scenario, state, p: MudflowParameters, n_done: int, t_stop: float) -> str | None:
    """Replay a failed chunk step by step with the escape check off and name the first
    particle that left the box (None if none did: the failure was something else)."""
    replay = eqx.tree_at(lambda s: s.model, scenario, dataclasses.replace(scenario.model, check_escapes=False))
    one_step = eqx.filter_jit(advance)
    for k in range(n_done, n_done + p.output_every):
        before = state
        state, (series, _, ran) = one_step(replay, state, step_inputs(p, k, 1, t_stop))
        escaped = np.flatnonzero(np.asarray(escaped_particles(scenario.model.mesh, state.swarm)))
        if escaped.size:
            i = int(escaped[0])
            start, end = np.asarray(before.swarm.positions[i]), np.asarray(state.swarm.positions[i])
            dt = float(series.dt[0])
            return (
                f"particle {i} (material {MATERIAL_NAMES[int(state.swarm.material[i])]}) left the box at step "
                f"{k + 1} (t = {float(state.time):.6g} s, dt = {dt:.3g} s): from ({start[0]:.4g}, {start[1]:.4g}) "
                f"to ({end[0]:.4g}, {end[1]:.4g}) m, {np.linalg.norm(end - start) / dt:.3g} m/s "
                f"({escaped.size} particles out); try a smaller --courant or --dt-max"
            )
        if not bool(ran[0]):
            break
    return None


def _first_nonfinite(state) -> str:
    swarm = state.swarm
    stress = np.asarray(swarm.fields[MATERIAL_STATE].stress)
    bad = np.flatnonzero(np.asarray(swarm.active) & ~np.all(np.isfinite(stress), axis=1))
    if bad.size:
        k = int(bad[0])
        x, y = np.asarray(swarm.positions[k])
        return f"{bad.size} particle(s) with a non-finite stress, the first is particle {k} (material {int(swarm.material[k])}) at ({x:.4g}, {y:.4g}) m"
    velocity = np.asarray(state.velocity)
    nodes = np.flatnonzero(~np.all(np.isfinite(velocity), axis=1))
    if nodes.size:
        return f"non-finite velocity at {nodes.size} node(s), the first is node {int(nodes[0])}"
    pressure = np.asarray(state.pressure)
    elements = np.flatnonzero(~np.isfinite(pressure))
    return f"non-finite pressure in {elements.size} element(s), the first is element {int(elements[0]) if elements.size else -1}"


def _map(state, t: float, model) -> dict:
    """A light copy of the non-air particles for the state maps and the animation.

    ``t`` [s]; per particle ``positions`` [m], ``material``, ``phase`` and ``velocity`` [m/s]
    (the nodal velocity interpolated at the particle, so that quasi-static runs have it too);
    per element ``soil_fraction`` (the soil's share of the element's particle weight, as in
    the snapshots), from which the figures draw the free surface.
    """
    mesh = model.mesh
    element, local, _ = mesh.locate(state.swarm.positions)
    velocity = np.asarray(interpolate(mesh, state.velocity, element, local))
    soil_fraction = material_fractions(model, state, len(MATERIAL_NAMES))[SOIL]
    swarm = jax.device_get(state.swarm)
    keep = swarm.active & (swarm.material != AIR)
    # Rounded (0.1 mm/s, 1e-4) because the maps are only drawn and the checkpoint's JSON
    # holds every one of them.
    return {
        "t": t,
        "positions": swarm.positions[keep],
        "material": swarm.material[keep],
        "phase": swarm.fields[MATERIAL_STATE].phase[keep],
        "velocity": np.round(velocity[keep], 4),
        "soil_fraction": np.round(soil_fraction, 4),
    }


def _write_table(out: Path, rows: list[dict], parameters: dict) -> None:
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


def _events(rows: list[dict], maps: list[dict], p: MudflowParameters) -> dict[str, dict]:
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
        f"ended: {'at rest' if closing['ended'] == 'rest' else 't_end reached, not at rest'} "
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


def closing_figures(rows: list[dict], p: MudflowParameters) -> dict:
    """The figures a user looks at first (model.md 7), SI units; None where not reached."""
    flow = [r for r in rows if r["t"] > 0] or rows[-1:]
    peak = max(flow, key=lambda r: r["force_slope"])
    last = rows[-1]
    resting = rest_time(rows, p)
    return {
        "ended": "rest" if resting is not None else "t_end",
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


class ProgressLine:
    """One line per chunk: phase, gravity or time, step, iterations, residual, states."""

    def __init__(self, p: MudflowParameters, stream=sys.stdout):
        self.p, self.stream, self.start = p, stream, _time.perf_counter()

    def __call__(self, rows: list[dict], seconds: float) -> None:
        last = rows[-1]
        if last["step"] <= self.p.gravity_steps:
            phase = f"ramp {last['step']:>3d}/{self.p.gravity_steps} g = {last['gravity']:5.2f} m/s^2"
            fraction = last["step"] / self.p.gravity_steps
        else:
            phase = f"flow t = {last['t']:6.3f} / {self.p.t_end:g} s"
            fraction = max(last["t"], 0.0) / self.p.t_end
        bar = "#" * int(20 * min(fraction, 1.0))
        states = " ".join(f"{name} {last[f'n_{name}']}" for name in PHASE_NAMES)
        iterations = max(r["iterations"] for r in rows)
        print(
            f"[{bar:<20}] {phase} | step {last['step']:>5d} | iters <= {iterations:>3d} | "
            f"residual {max(r['residual'] for r in rows):.1e} | {states} | front {last['front_x']:.3f} m | "
            f"F_x {last['force_x']:9.1f} N/m | rms {last['soil_rms_speed']:.3f} m/s | {seconds:6.1f} s",
            file=self.stream,
            flush=True,
        )


def run_mudflow(
    parameters: MudflowParameters,
    out: str | Path,
    resume: bool = False,
    snapshot_times: tuple[float, ...] | None = None,
    map_times: tuple[float, ...] = (),
    figures: bool = True,
    progress: bool | Callable[[list[dict], float], None] = True,
    stop_after_chunks: int | None = None,
    until_initiated: bool = False,
) -> dict | None:
    """Run the scenario into ``out`` (see the module docstring) and return a summary.

    Args:
        parameters: the scenario (``MudflowParameters``).
        out: output directory (created).
        resume: continue from ``out/checkpoint.json`` if it exists.
        snapshot_times: flow times [s] at which the flow stops for a snapshot (default:
            every 0.25 s and ``t_end``); the end of the ramp always gets one.
        map_times: extra flow times [s] whose particle maps go into the summary
            (``summary["maps"]``, for studies such as the configurations at 1.1 s).
        figures: write the PNG figures.
        progress: print one line per chunk (``ProgressLine``), or a callable given each
            chunk's new rows and its wall time [s] instead (e.g. to record timings).
        stop_after_chunks: return None after this many chunks, as an interrupted run
            would stop (its checkpoint is written; for tests and time-limited jobs).
        until_initiated: end the run (outputs written) after the chunk in which the first
            particle fluidised: all an initiation study needs.
    """
    p = parameters
    started = _time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if snapshot_times is None:
        snapshot_times = tuple(np.round(np.arange(0.25, p.t_end, 0.25), 12)) + (p.t_end,)
    stops = sorted({float(t) for t in (*snapshot_times, *map_times, p.t_end) if 0 < t <= p.t_end})
    scenario = mudflow(p)
    parameters_dict = p.as_dict() | {"jaxlip": __version__}
    atomic_write(out / "parameters.json", lambda tmp: tmp.write_text(json.dumps(parameters_dict, indent=1)))
    chunk = eqx.filter_jit(advance)
    state, rows, maps, snapshots, done_stops = scenario.state, [], [], [], []
    checkpoint = out / "checkpoint.json"
    if resume and checkpoint.exists():
        saved = json.loads(checkpoint.read_text())
        state = resume_state(out / saved["state"], scenario.state)
        rows, snapshots, done_stops = saved["rows"], saved["snapshots"], saved["done_stops"]
        maps = [{**m, **{k: np.asarray(v) for k, v in m.items() if k != "t"}} for m in saved["maps"]]
        print(f"resumed {out} at step {int(state.step)} (t = {float(state.time):.4g} s)", file=sys.stderr)
    if callable(progress):
        report = progress
    else:
        report = ProgressLine(p) if progress else (lambda rows, seconds: None)

    def snapshot(tag):
        path = write_snapshot(out, "mudflow", scenario.model, state, attributes={"parameters": json.dumps(parameters_dict)})
        snapshots.append(path.name)

    chunks_run = 0
    stop = out / "stop.json"
    try:
        while True:
            if stop_after_chunks is not None and chunks_run >= stop_after_chunks:
                return None
            chunks_run += 1
            n_done = int(state.step)
            ramp_done = n_done >= p.gravity_steps
            if ramp_done and (float(state.time) >= p.t_end - 1e-9 or rest_time(rows, p) is not None):
                break
            if n_done >= MAX_STEPS:
                raise RunError(f"{MAX_STEPS} steps without reaching t_end = {p.t_end} s (t = {float(state.time):.4g} s)")
            pending = [t for t in stops if t not in done_stops]
            t_stop = pending[0] if pending else p.t_end
            inputs = step_inputs(p, n_done, p.output_every, t_stop)
            start = _time.perf_counter()
            try:
                # An array, not a float: filter_jit keys its cache on Python scalars, so a
                # float would compile the chunk anew for every value of the rest tally.
                quiet_for = jnp.asarray(rows[-1]["quiet_for"] if rows else 0.0, dtype=float)
                state, (series, observation, ran) = chunk(scenario, state, inputs, quiet_for)
                jax.block_until_ready(state)
            except Exception as error:  # eqx.error_if inside the chunk (an escaped particle)
                where = _escaped_particle(scenario, state, p, n_done, t_stop)
                raise RunError(where or f"a step in {n_done + 1}..{n_done + p.output_every} failed: {error}") from error
            seconds = _time.perf_counter() - start
            # Steps are counted by the state; skipped steps did not count.
            new_rows = _rows(series, observation, ran, n_done)
            if not new_rows and rest_time(rows, p) is not None:
                break  # at rest at the end of the previous chunk
            if not new_rows:
                raise RunError(f"no step ran in the chunk after step {n_done} (t = {float(state.time):.6g} s)")
            bad = _first_bad_step(new_rows, state, p)
            if bad is not None:
                index, message = bad
                rows.extend(new_rows[:index])  # converged steps before it: in the outputs, not the checkpoint
                raise RunError(message)
            rows.extend(new_rows)
            mass = drift(rows)
            if mass["first_step_beyond"] is not None and mass["first_step_beyond"] > n_done:  # first crossed now
                _warn_soil_mass(mass)
            t_now = float(state.time)
            reached_ramp_end = n_done < p.gravity_steps <= int(state.step)
            if reached_ramp_end:
                snapshot("ramp")
            for t in pending:
                if t_now >= t - 1e-9 and int(state.step) > p.gravity_steps:
                    done_stops.append(t)
                    if t in snapshot_times:
                        snapshot(f"t={t}")
            maps.append(_map(state, t_now, scenario.model))
            saved_state = f"checkpoint_{int(state.step):06d}.h5"
            save_checkpoint(out / saved_state, state)
            serial_maps = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in m.items()} for m in maps]
            document = {"state": saved_state, "rows": rows, "snapshots": snapshots, "done_stops": done_stops, "maps": serial_maps}
            atomic_write(checkpoint, lambda tmp: tmp.write_text(json.dumps(document)))
            for old in out.glob("checkpoint_*.h5"):
                if old.name != saved_state:
                    old.unlink()
            # After the checkpoint, so that a progress callback that stops the run (a wall-time
            # budget) leaves this chunk resumable.
            report(new_rows, seconds)
            if until_initiated and any(r["n_fluid"] > 0 for r in rows):
                break
    except RunError as error:
        # The outputs of the steps that did converge, so that a stopped run is still a run.
        wall_s = _time.perf_counter() - started
        error.summary = _finish(out, p, parameters_dict, rows, maps, snapshots, map_times, figures, wall_s) if rows else None
        record = {
            "message": str(error),
            "last_good_step": rows[-1]["step"] if rows else 0,
            "resume": resume_command(out),
        }
        atomic_write(stop, lambda tmp: tmp.write_text(json.dumps(record, indent=1)))
        if error.summary is not None:
            error.summary["stopped"] = record
        raise
    stop.unlink(missing_ok=True)  # from an earlier, stopped attempt of this run
    return _finish(out, p, parameters_dict, rows, maps, snapshots, map_times, figures, _time.perf_counter() - started)


def _finish(out: Path, p: MudflowParameters, parameters_dict: dict, rows: list[dict], maps: list[dict],
            snapshots: list[str], map_times, figures: bool, wall_s: float) -> dict:
    """Write the tables, ``initiation.json``, ``summary.json``, the XDMF series and the
    figures of ``rows``; return the run's summary (``stopped`` is None; a stopped run's
    caller fills it)."""
    _front_speed(rows)
    _write_table(out, rows, parameters_dict)
    found = initiation(rows)
    atomic_write(out / "initiation.json", lambda tmp: tmp.write_text(json.dumps(found, indent=1)))
    if snapshots:
        write_series(out / "mudflow.xdmf", [out / Path(name).with_suffix(".xdmf") for name in snapshots])
    events = _events(rows, maps, p)
    if figures:
        from .figures import mudflow_animation, mudflow_states, mudflow_timeseries

        if events:  # none before the first chunk's end (a run stopped in it)
            mudflow_states(out / "states.png", events, p)
            mudflow_animation(out / "flow.gif", maps, p)
        mudflow_timeseries(out / "timeseries.png", rows, p)
    flow = [r for r in rows if r["step"] > p.gravity_steps]
    closing = closing_figures(rows, p) | {"wall_s": wall_s, "steps": len(rows)}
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
