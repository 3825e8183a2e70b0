"""A mudflow run that writes a directory: progress, checkpoints, resume, tables, figures.

``run_mudflow(parameters, out)`` advances :mod:`jaxlip.mudflow.scenario` in compiled
chunks of ``output_every`` steps and, between chunks, checks the steps (NaN, a particle that
left the box, non-converged solve after its retries), prints one progress line, writes a
checkpoint and, at chosen times, an HDF5 + XDMF snapshot. At the end it writes (all atomically):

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
below ``rest_speed`` for ``rest_duration``) or at ``t_end``; the summary's ``ended`` says which
("stopped" for a run that stopped, "initiated" for one run ``until_initiated``),
and its closing figures (contact, peak and final force, ``Dx(P)``, ``J(P')``, run-out, time to
rest, wall time) are printed and written to ``summary.json``.

A run whose soil mass (the sum of its particles' masses) drifts by more than
``SOIL_MASS_TOLERANCE`` says so once on stderr; the summary's ``soil_mass_drift`` and
``soil_area_drift`` record where and by how much (the area is reported, not checked:
openings of the mud add volume, model.md 6).

A run stopped at any point resumes from its last checkpoint (``resume=True``) and then
runs the very same compiled chunks, so it ends with the same figures as an uninterrupted one.

The rows come from the steps' records through :mod:`.table` (``COLUMNS``, ``UNITS``); the
closing summary, the events and the figures of merit are :mod:`.summary`'s (``drift``,
``initiation``, ``contact_time``, ``rest_time``, ``closing_figures``, ``format_closing``, also
importable from here).
"""

import dataclasses
import json
import sys
import time as _time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..io import atomic_write, material_fractions, resume as resume_state, save_checkpoint, write_snapshot
from ..model import State
from ..physics import MATERIAL_STATE
from ..swarm import box_text, escape_report, interpolate
from .parameters import MudflowParameters
from .scenario import AIR, MATERIAL_NAMES, PHASE_NAMES, SOIL, Mudflow, mudflow
from .stepping import advance, step_inputs
from .summary import (
    PIC_VISCOSITY,
    SOIL_MASS_TOLERANCE,
    closing_figures,
    contact_time,
    drift,
    finish,
    format_closing,
    initiation,
    pic_viscosity_ratio,
    rest_time,
    warn_soil_mass,
)
from .table import COLUMNS, UNITS, rows as chunk_rows

# The run's own names and, importable from here as well, its tables' and summary's.
__all__ = [
    "COLUMNS",
    "MAX_STEPS",
    "PIC_VISCOSITY",
    "SOIL_MASS_TOLERANCE",
    "UNITS",
    "ProgressLine",
    "RunError",
    "checkpoint_state",
    "closing_figures",
    "contact_time",
    "drift",
    "format_closing",
    "initiation",
    "pic_viscosity_ratio",
    "rest_time",
    "resume_command",
    "run_mudflow",
    "saved_parameters",
]

MAX_STEPS = 20000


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


def _first_bad_step(rows: list[dict], scenario: Mudflow, state, p: MudflowParameters) -> tuple[int, str] | None:
    """Index in ``rows`` (a chunk's) of the first bad step and what went wrong, or None
    (``state``: the state after the chunk, which is that of its failed step)."""
    for index, row in enumerate(rows):
        where = f"step {row['step']} (t = {row['t']:.6g} s, gravity {row['gravity']:.4g} m/s^2)"
        if not row["_finite"]:
            return index, f"NaN or Inf at {where}: {_first_nonfinite(state)}"
        if row["_n_escaped"]:
            return index, _escaped_particle(scenario, state, row)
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


def _escaped_particle(scenario, state, row: dict) -> str:
    """Which particle of ``state`` (the state after the failed step ``row``) left the box."""
    swarm = state.swarm
    where = f"at step {row['step']} (t = {row['t']:.6g} s, dt = {row['dt']:.3g} s, Courant number {row['courant']:.3g})"
    advice = "try a smaller --courant or --dt-max"
    report = escape_report(
        scenario.model.mesh, swarm, name=lambda i: f" (material {MATERIAL_NAMES[int(swarm.material[i])]})"
    )
    if report is None:  # population control moved it: the count is all there is
        report = f"{row['_n_escaped']} particle(s) left the box {box_text(scenario.model.mesh)}"
    return f"{report} {where}; {advice}"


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


def saved_parameters(out: Path | str) -> dict:
    """The scenario parameters, by name, that the run in ``out`` was started with (its
    ``parameters.json``; entries that are not parameters left out)."""
    saved = json.loads((Path(out) / "parameters.json").read_text())
    return {f.name: saved[f.name] for f in dataclasses.fields(MudflowParameters) if f.name in saved}


def checkpoint_state(out: Path | str, scenario: Mudflow) -> tuple[State, dict]:
    """The state of the run in ``out`` at its last checkpoint (``scenario``: the run's own,
    whose state gives the shapes) and the checkpoint's record (``checkpoint.json``)."""
    saved = json.loads((Path(out) / "checkpoint.json").read_text())
    return resume_state(Path(out) / saved["state"], scenario.state), saved


@dataclasses.dataclass
class _Done:
    """What a run has done so far, all that its checkpoint holds: the state after the last
    chunk, the rows of its steps, the snapshots written, the stop times reached and the
    particle maps (``_map``) after every chunk."""

    state: State
    rows: list[dict] = dataclasses.field(default_factory=list)
    snapshots: list[str] = dataclasses.field(default_factory=list)
    done_stops: list[float] = dataclasses.field(default_factory=list)
    maps: list[dict] = dataclasses.field(default_factory=list)

    @classmethod
    def resumed(cls, out: Path, scenario: Mudflow) -> "_Done":
        """The run in ``out`` at its last checkpoint."""
        state, saved = checkpoint_state(out, scenario)
        maps = [{**m, **{k: np.asarray(v) for k, v in m.items() if k != "t"}} for m in saved["maps"]]
        print(f"resumed {out} at step {int(state.step)} (t = {float(state.time):.4g} s)", file=sys.stderr)
        rows = saved["rows"]
        # A checkpoint written by an older jaxlip lacks the columns added since: its steps
        # get none there (null in JSON, empty in CSV) rather than a made-up value.
        missing = [name for name in COLUMNS if rows and name not in rows[0]]
        if missing:
            for row in rows:
                row.update(dict.fromkeys(missing, None))
            print(
                f"{out}: the checkpoint's steps 1-{rows[-1]['step']} have no {', '.join(missing)} "
                "(written by an older jaxlip): those columns are empty there",
                file=sys.stderr,
            )
        return cls(state, rows, saved["snapshots"], saved["done_stops"], maps)

    def save(self, out: Path) -> None:
        """The checkpoint: the state's HDF5 and ``checkpoint.json`` (older states removed)."""
        saved_state = f"checkpoint_{int(self.state.step):06d}.h5"
        save_checkpoint(out / saved_state, self.state)
        serial_maps = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in m.items()} for m in self.maps]
        document = {
            "state": saved_state, "rows": self.rows, "snapshots": self.snapshots, "done_stops": self.done_stops,
            "maps": serial_maps,
        }
        atomic_write(out / "checkpoint.json", lambda tmp: tmp.write_text(json.dumps(document)))
        for old in out.glob("checkpoint_*.h5"):
            if old.name != saved_state:
                old.unlink()


def _run_chunk(chunk, scenario: Mudflow, done: _Done, p: MudflowParameters, t_stop: float):
    """The next ``output_every`` steps after ``done.state`` (stopping at ``t_stop``): the
    state after them, their rows and the wall time [s] they took."""
    n_done = int(done.state.step)
    inputs = step_inputs(p, n_done, p.output_every, t_stop)
    start = _time.perf_counter()
    # An array, not a float: filter_jit keys its cache on Python scalars, so a
    # float would compile the chunk anew for every value of the rest tally.
    quiet_for = jnp.asarray(done.rows[-1]["quiet_for"] if done.rows else 0.0, dtype=float)
    state, (series, observation, ran) = chunk(scenario, done.state, inputs, quiet_for)
    jax.block_until_ready(state)
    # Steps are counted by the state; skipped steps did not count.
    return state, chunk_rows(series, observation, ran, n_done), _time.perf_counter() - start


def _accept(done: _Done, new_rows: list[dict], scenario: Mudflow, p: MudflowParameters, n_done: int) -> None:
    """Add the rows of the chunk after step ``n_done`` to the run (``done.state``: the state
    after the chunk); stop it (``RunError``) at its first bad step, keeping the converged
    steps before it (in the outputs, not the checkpoint); warn once when the soil mass first
    drifts beyond ``SOIL_MASS_TOLERANCE``."""
    bad = _first_bad_step(new_rows, scenario, done.state, p)
    if bad is not None:
        index, message = bad
        done.rows.extend(new_rows[:index])
        raise RunError(message)
    done.rows.extend(new_rows)
    mass = drift(done.rows)
    if mass["first_step_beyond"] is not None and mass["first_step_beyond"] > n_done:  # first crossed now
        warn_soil_mass(mass)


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
    resumed = resume and (out / "checkpoint.json").exists()
    done = _Done.resumed(out, scenario) if resumed else _Done(scenario.state)
    if callable(progress):
        report = progress
    else:
        report = ProgressLine(p) if progress else (lambda rows, seconds: None)

    def snapshot():
        path = write_snapshot(out, "mudflow", scenario.model, done.state, attributes={"parameters": json.dumps(parameters_dict)})
        done.snapshots.append(path.name)

    def close(ended: str | None = None) -> dict:
        wall_s = _time.perf_counter() - started
        return finish(out, p, parameters_dict, done.rows, done.maps, done.snapshots, map_times, figures, wall_s, ended)

    chunks_run, ended = 0, None  # ended: by the rows ("rest" or "t_end") unless said here
    try:
        while True:
            if stop_after_chunks is not None and chunks_run >= stop_after_chunks:
                return None
            chunks_run += 1
            n_done = int(done.state.step)
            ramp_done = n_done >= p.gravity_steps
            if ramp_done and (float(done.state.time) >= p.t_end - 1e-9 or rest_time(done.rows, p) is not None):
                break
            if n_done >= MAX_STEPS:
                raise RunError(f"{MAX_STEPS} steps without reaching t_end = {p.t_end} s (t = {float(done.state.time):.4g} s)")
            pending = [t for t in stops if t not in done.done_stops]
            done.state, new_rows, seconds = _run_chunk(chunk, scenario, done, p, pending[0] if pending else p.t_end)
            if not new_rows and rest_time(done.rows, p) is not None:
                break  # at rest at the end of the previous chunk
            if not new_rows:
                raise RunError(f"no step ran in the chunk after step {n_done} (t = {float(done.state.time):.6g} s)")
            _accept(done, new_rows, scenario, p, n_done)
            t_now, steps_now = float(done.state.time), int(done.state.step)
            if n_done < p.gravity_steps <= steps_now:  # the end of the ramp
                snapshot()
            for t in pending:
                if t_now >= t - 1e-9 and steps_now > p.gravity_steps:
                    done.done_stops.append(t)
                    if t in snapshot_times:
                        snapshot()
            done.maps.append(_map(done.state, t_now, scenario.model))
            done.save(out)
            # After the checkpoint, so that a progress callback that stops the run (a wall-time
            # budget) leaves this chunk resumable.
            report(new_rows, seconds)
            if until_initiated and any(r["n_fluid"] > 0 for r in done.rows):
                ended = "initiated"
                break
    except RunError as error:
        # The outputs of the steps that did converge, so that a stopped run is still a run.
        _stopped(error, out, done, close)
        raise
    (out / "stop.json").unlink(missing_ok=True)  # from an earlier, stopped attempt of this run
    return close(ended)


def _stopped(error: RunError, out: Path, done: _Done, close: Callable[[str], dict]) -> None:
    """A stopped run's outputs (``close``) for the steps that did converge, and its
    ``stop.json``: the message, the last good step, how to resume."""
    error.summary = close("stopped") if done.rows else None
    record = {
        "message": str(error),
        "last_good_step": done.rows[-1]["step"] if done.rows else 0,
        "resume": resume_command(out),
    }
    atomic_write(out / "stop.json", lambda tmp: tmp.write_text(json.dumps(record, indent=1)))
    if error.summary is not None:
        error.summary["stopped"] = record
