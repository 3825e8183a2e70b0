#!/usr/bin/env python
"""Fit the mudflow's soil parameters to an observed force-time curve on the obstacle.

``python calibration/calibrate.py --observed force.csv [scenario options] --out DIR`` fits the
Bingham viscosity ``eta`` [Pa s] and yield stress ``s_o`` [Pa] (and, with ``--fit-cf``, the
final cohesion ``C_f`` [Pa]) so that the simulated along-slope force on the obstacle matches
the observed one at the observed times. ``--synthetic`` makes the observation itself: the
simulated curve at known values plus seeded Gaussian noise, then fits it from a start that
is off by a factor 2 and reports the recovery errors.

The pieces (importable: ``notebooks/03_calibration.ipynb`` and the tests use them):

- :func:`read_observation` / :func:`write_observation`: the CSV format (columns ``t`` [s] and
  ``force_x`` [N/m], ``#`` comment lines; a ``jaxlip run mudflow`` ``timeseries.csv`` is one);
- :func:`to_unconstrained` / :func:`from_unconstrained`: the log transform ``z = log p``,
  clipped to the box :data:`BOUNDS` (the parameters never leave it and stay positive);
- :func:`misfit`: the loss, the squared misfit at the observed times normalised by the
  observation's energy, ``sum w (F_sim(t_i) - F_i)^2 / sum w F_i^2``;
- :class:`Problem`: the scenario built once (``retries=0``) and one compiled function giving
  the loss, its gradient in ``z`` (through the whole run, ``jaxlip.mudflow.gradients``) and the
  simulated series;
- :func:`calibrate`: the optimisation loop (optax Adam with a cosine or exponential decay,
  or L-BFGS with a zoom line search), one printed line per iteration, the history;
- :func:`synthetic_observation`, :func:`identifiability` (first-order standard errors from
  ``jax.jacfwd``), :func:`write_report`, :func:`plot_report`.
"""

import argparse
import csv
import dataclasses
import io
import json
import math
import pathlib
import sys
import time

try:
    import jaxlip  # noqa: F401
except ImportError:  # run from a checkout without installing: the repository root is one up
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    import jaxlip  # noqa: F401

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxlip.mudflow import MaterialParameters, MudflowParameters, mudflow, simulate

NAMES = ("eta", "so", "cf")
UNITS = {"eta": "Pa s", "so": "Pa", "cf": "Pa"}
LABELS = {"eta": "eta", "so": "s_o", "cf": "C_f"}
# Box of each parameter [its unit]: the fit works on z = log(p) clipped to [log lo, log hi].
BOUNDS = {"eta": (1e-2, 1e5), "so": (1e-1, 1e6), "cf": (1e1, 1e7)}
# The small case: pure Bingham flow from the start, the obstacle just in front of the soil
# (the force on it is non-zero from the first step); compiles in 1-3 minutes on a CPU.
SMALL_CASE = dict(
    nx=18, ny=12, retries=0, nonlinear_solver="picard", fluid_from_start=True, unit_weight=7.5e3, eta=50.0, so=200.0,
    gravity_steps=1, t_end=0.03, dt_max=0.01, obstacle_x0=1.1, obstacle_x1=1.3, obstacle_height=0.5,
)
SMALL_FLOW_STEPS = 6  # the small case's Courant step is ~0.0065 s: 5 steps reach t_end = 0.03 s


# --- observation files -------------------------------------------------------------------


@dataclasses.dataclass
class Observation:
    """An observed force-time curve.

    Attributes:
        t: times [s] (0 at the end of the gravity ramp, the start of the flow), increasing.
        force_x: along-slope force on the obstacle [N/m] at ``t``.
        weight: 1 for the points in the loss, 0 for points left out (padding, ``t < t_min``).
        source: where it came from (a path or ``"synthetic"``).
    """

    t: np.ndarray
    force_x: np.ndarray
    weight: np.ndarray
    source: str = ""

    @property
    def used(self) -> np.ndarray:
        return self.weight > 0


def read_observation(path, t_min: float = -math.inf, t_max: float = math.inf) -> Observation:
    """Read a CSV with columns ``t`` [s] and ``force_x`` [N/m] (others are ignored; lines
    starting with ``#`` are comments). Points outside ``[t_min, t_max]`` get weight 0."""
    path = pathlib.Path(path)
    lines = [line for line in path.read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path}: no header and no data (only comments or empty)")
    reader = csv.DictReader(io.StringIO("\n".join(lines)))
    columns = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in ("t", "force_x") if c not in columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; found {columns} (need t [s] and force_x [N/m])")
    t, force = [], []
    for number, row in enumerate(reader, start=2):
        row = {k.strip(): v for k, v in row.items() if k is not None}
        try:
            t.append(float(row["t"]))
            force.append(float(row["force_x"]))
        except (TypeError, ValueError):
            raise ValueError(f"{path}: data row {number - 1}: t={row.get('t')!r}, force_x={row.get('force_x')!r} is not a pair of numbers") from None
    t, force = np.asarray(t, float), np.asarray(force, float)
    if t.size == 0:
        raise ValueError(f"{path}: a header but no data rows")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(force))):
        raise ValueError(f"{path}: non-finite t or force_x (row {int(np.flatnonzero(~(np.isfinite(t) & np.isfinite(force)))[0]) + 1})")
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValueError(f"{path}: t must increase strictly; row {k + 2} has t = {t[k + 1]} after {t[k]}")
    weight = ((t >= t_min) & (t <= t_max)).astype(float)
    if not weight.any():
        raise ValueError(f"{path}: no point with {t_min} <= t <= {t_max} s")
    if not np.any(force[weight > 0] != 0):
        raise ValueError(f"{path}: the observed force is zero at every used point; the normalised misfit needs a non-zero curve")
    return Observation(t, force, weight, str(path))


def write_observation(path, observation: Observation, comments: tuple[str, ...] = ()) -> pathlib.Path:
    """Write the used points of ``observation`` in the format :func:`read_observation` reads."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    used = observation.used
    with open(path, "w", newline="") as f:
        f.write("# jaxlip calibration observation; units: t [s], force_x [N/m] (along the slope, on the obstacle)\n")
        for line in comments:
            f.write(f"# {line}\n")
        writer = csv.writer(f)
        writer.writerow(["t", "force_x"])
        for t, force in zip(observation.t[used], observation.force_x[used]):
            writer.writerow([repr(float(t)), repr(float(force))])
    return path


# --- transform and loss --------------------------------------------------------------------


def to_unconstrained(values: dict, names=NAMES) -> jnp.ndarray:
    """``z = log p`` for the parameters ``names`` (each must lie inside :data:`BOUNDS`)."""
    z = []
    for name in names:
        value = float(values[name])
        lo, hi = BOUNDS[name]
        if not lo <= value <= hi:
            raise ValueError(f"{name} = {value:g} [{UNITS[name]}] lies outside its bounds [{lo:g}, {hi:g}]")
        z.append(math.log(value))
    return jnp.asarray(z, dtype=float)


def log_bounds(names=NAMES) -> tuple[jnp.ndarray, jnp.ndarray]:
    lo = jnp.asarray([math.log(BOUNDS[n][0]) for n in names])
    hi = jnp.asarray([math.log(BOUNDS[n][1]) for n in names])
    return lo, hi


def from_unconstrained(z, names=NAMES) -> dict:
    """The parameters ``p = exp(clip(z, log lo, log hi))`` (positive and inside the box;
    the gradient is that of the clipped map: 0 beyond a bound)."""
    lo, hi = log_bounds(names)
    p = jnp.exp(jnp.clip(z, lo, hi))
    return {name: p[i] for i, name in enumerate(names)}


def project(z, names=NAMES):
    """``z`` clipped into the box (after every Adam update)."""
    lo, hi = log_bounds(names)
    return jnp.clip(z, lo, hi)


def misfit(sim_t, sim_force, t_obs, force_obs, weight):
    """``sum w (F_sim(t_i) - F_i)^2 / sum w F_i^2``, ``F_sim`` linear between the simulated
    steps (``sim_t`` non-decreasing; the last value holds beyond it)."""
    predicted = jnp.interp(t_obs, sim_t, sim_force)
    energy = jnp.sum(weight * force_obs**2)
    return jnp.sum(weight * (predicted - force_obs) ** 2) / jnp.where(energy > 0, energy, 1.0)


# --- the problem -------------------------------------------------------------------------


class Problem:
    """The scenario built once and the compiled loss/gradient/series of the fit.

    ``evaluate(z, observation)`` returns ``(loss, grad_z, series)`` where ``series`` holds
    the simulated ``time``, ``force_x`` and ``ran`` per step. Observations of the same length
    share one compilation (the synthetic study pads its observation to the step count).
    """

    def __init__(self, parameters: MudflowParameters, n_flow_steps: int, names=("eta", "so"), checkpoint_every=None):
        if parameters.retries:
            raise ValueError(f"calibration needs retries=0 (got {parameters.retries}): a retry is a while_loop reverse mode cannot pass")
        unknown = [n for n in names if n not in NAMES]
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; choose from {NAMES}")
        self.parameters = parameters
        self.n_flow_steps = int(n_flow_steps)
        self.names = tuple(names)
        self.total_steps = parameters.gravity_steps + self.n_flow_steps
        self.scenario = mudflow(parameters)
        self.fixed = {n: float(getattr(parameters, n)) for n in NAMES}
        names_, fixed, p, n_flow = self.names, self.fixed, parameters, self.n_flow_steps

        def loss_and_series(z, scenario, t_obs, force_obs, weight):
            values = fixed | from_unconstrained(z, names_)
            params = MaterialParameters(*(jnp.asarray(values[n], float) for n in NAMES))
            result = simulate(params, scenario, p, n_flow, checkpoint_every=checkpoint_every)
            series = {"time": result.time, "force_x": result.force[:, 0], "ran": result.ran}
            return misfit(result.time, result.force[:, 0], t_obs, force_obs, weight), series

        self._loss_and_series = loss_and_series
        self._value_and_grad = eqx.filter_jit(jax.value_and_grad(loss_and_series, has_aux=True))

    def values(self, z) -> dict:
        """All three material values [SI] at ``z`` (the fitted ones from ``z``)."""
        return self.fixed | {k: float(v) for k, v in from_unconstrained(jnp.asarray(z), self.names).items()}

    def z_of(self, values: dict) -> jnp.ndarray:
        return to_unconstrained(self.fixed | values, self.names)

    def evaluate(self, z, observation: Observation):
        (loss, series), grad = self._value_and_grad(
            jnp.asarray(z, float), self.scenario, jnp.asarray(observation.t), jnp.asarray(observation.force_x), jnp.asarray(observation.weight)
        )
        series = {k: np.asarray(v) for k, v in series.items()}
        return float(loss), np.asarray(grad), series

    def check_covers(self, series: dict, observation: Observation) -> None:
        """The simulated run must reach the last used observation time."""
        t_last = float(np.max(observation.t[observation.used]))
        t_sim = float(np.max(series["time"][series["ran"]])) if series["ran"].any() else -math.inf
        if t_sim < t_last - 1e-9:
            raise ValueError(
                f"the simulated run ends at t = {t_sim:.6g} s before the last observed time {t_last:.6g} s: "
                f"raise --flow-steps (now {self.n_flow_steps}) or --t-end (now {self.parameters.t_end:g} s)"
            )
        t_first = float(np.min(observation.t[observation.used]))
        if t_first < float(series["time"][0]) - 1e-9:
            raise ValueError(f"observed time {t_first:.6g} s lies before the first simulated step ({float(series['time'][0]):.6g} s); use --t-min")


def resample(t, values, samples_per_step: int):
    """The piecewise-linear curve through ``(t, values)`` at ``samples_per_step`` evenly spaced
    points in each interval ``[t_j, t_j+1)`` plus the last point: ``samples_per_step * (len(t) - 1) + 1``
    points; ``samples_per_step = 1`` returns ``(t, values)`` themselves."""
    t, values = np.asarray(t, float), np.asarray(values, float)
    if samples_per_step < 1:
        raise ValueError(f"samples_per_step = {samples_per_step} must be >= 1")
    fraction = np.arange(samples_per_step) / samples_per_step
    inner = (t[:-1, None] + fraction * np.diff(t)[:, None]).ravel()
    times = np.append(inner, t[-1])
    return times, np.interp(times, t, values)


def synthetic_observation(problem: Problem, true_values: dict, noise: float = 0.02, seed: int = 0, t_min: float = 0.0,
                          samples_per_step: int = 1):
    """The simulated force at ``true_values`` on the run's own steps with ``t >= t_min``, plus
    Gaussian noise of standard deviation ``noise`` times the clean curve's RMS (seeded).

    With ``samples_per_step = k > 1`` the observation is the clean curve, linear between the
    steps (as the misfit reads the simulation), sampled ``k`` times per step, each sample
    with its own noise: a sensor recording faster than the model steps. Padded (weight 0) to
    ``k * (steps - 1) + 1`` points so that the fit reuses the same compilation."""
    n = problem.total_steps
    length = samples_per_step * (n - 1) + 1
    dummy = Observation(np.zeros(length), np.zeros(length), np.zeros(length), "dummy")
    _, _, series = problem.evaluate(problem.z_of(true_values), dummy)
    used = series["ran"] & (series["time"] >= t_min - 1e-12)
    if used.sum() < 2:
        raise ValueError(f"the synthetic run has {int(used.sum())} step(s) with t >= {t_min} s; raise --flow-steps or --t-end")
    t_used, clean_used = resample(series["time"][used], series["force_x"][used], samples_per_step)
    m = t_used.size
    # Padding: the last used time again (weight 0), keeping t non-decreasing.
    t = np.concatenate([t_used, np.full(length - m, t_used[-1])])
    clean = np.concatenate([clean_used, np.zeros(length - m)])
    weight = (np.arange(length) < m).astype(float)
    rms = float(np.sqrt(np.mean(clean_used**2)))
    rng = np.random.default_rng(seed)
    noisy = np.where(weight > 0, clean + noise * rms * rng.standard_normal(length), 0.0)
    return Observation(t, noisy, weight, "synthetic"), {"clean": clean, "rms": rms}


def identifiability(problem: Problem, values: dict, observation: Observation, noise_std: float) -> dict:
    """How well the observation pins the fitted parameters down, to first order.

    ``J = d F_sim(t_i) / d log p`` at ``values`` (``jax.jacfwd``, one tangent per parameter)
    at the used observation times; with independent Gaussian noise of ``noise_std`` [N/m] the
    least-squares estimate of ``log p`` has the covariance ``noise_std^2 (J^T J)^-1``. Returns
    ``J``, the standard deviation of each ``log p`` (about the relative error of ``p``), their
    correlation and the singular values of ``J``."""
    names, fixed, p, n_flow = problem.names, problem.fixed, problem.parameters, problem.n_flow_steps
    used = observation.used
    t_obs = jnp.asarray(observation.t[used])

    def curve(z, scenario):
        merged = fixed | from_unconstrained(z, names)
        params = MaterialParameters(*(jnp.asarray(merged[n], float) for n in NAMES))
        result = simulate(params, scenario, p, n_flow)
        return jnp.interp(t_obs, result.time, result.force[:, 0])

    jac = np.asarray(eqx.filter_jit(jax.jacfwd(curve))(problem.z_of(values), problem.scenario))
    information = jac.T @ jac
    covariance = noise_std**2 * np.linalg.inv(information)
    std = np.sqrt(np.diag(covariance))
    return {
        "jacobian_dF_dlogp": {n: jac[:, i] for i, n in enumerate(names)},
        "t": np.asarray(t_obs),
        "noise_std": noise_std,
        "std_log_p": {n: float(std[i]) for i, n in enumerate(names)},
        "correlation": (covariance / np.outer(std, std)).tolist(),
        "singular_values": np.linalg.svd(jac, compute_uv=False).tolist(),
    }


# --- the optimisation ----------------------------------------------------------------------


def make_optimizer(name: str = "adam", learning_rate: float = 0.15, iterations: int = 20, schedule: str = "cosine", decay_rate: float = 0.9, b1: float = 0.5,
                   b2: float = 0.999):
    """Adam on ``z = log p`` with a cosine decay (to 5% of ``learning_rate`` at the last
    iteration) or an exponential one (``decay_rate`` per iteration), momentum ``b1`` (0.5
    rather than Adam's usual 0.9: less overshoot in the few tens of iterations a fit can
    afford), second-moment decay ``b2`` (Adam's usual 0.999 remembers the large gradients
    of the first iterations, so late steps shrink to a small fraction of the learning rate;
    0.9 forgets them within ten iterations); or optax's L-BFGS with its zoom line search (``learning_rate`` unused)."""
    if name == "adam":
        if schedule == "cosine":
            rate = optax.cosine_decay_schedule(learning_rate, max(iterations, 1), alpha=0.05)
        elif schedule == "exponential":
            rate = optax.exponential_decay(learning_rate, transition_steps=1, decay_rate=decay_rate)
        else:
            raise ValueError(f"schedule {schedule!r} must be 'cosine' or 'exponential'")
        return optax.adam(rate, b1=b1, b2=b2)
    if name == "lbfgs":
        return optax.lbfgs()
    raise ValueError(f"optimizer {name!r} must be 'adam' or 'lbfgs'")


def _line(k, loss, values, names, grad_norm, seconds):
    parts = " ".join(f"{LABELS[n]} {values[n]:10.4g} {UNITS[n]}" for n in names)
    return f"iter {k:3d} | loss {loss:.6e} | {parts} | |grad_z| {grad_norm:.3e} | {seconds:6.1f} s"


def calibrate(problem: Problem, observation: Observation, start: dict, optimizer: str = "adam", iterations: int = 20,
              learning_rate: float = 0.15, schedule: str = "cosine", decay_rate: float = 0.9, gtol: float = 0.0,
              printer=print, callback=None, b1: float = 0.5, b2: float = 0.999) -> dict:
    """Fit ``problem.names`` from ``start`` (values in SI units). Returns a dict with the
    ``start``, ``result``, ``history`` (one entry per evaluated iterate: loss, values, gradient
    norm in ``z``, seconds), the ``series`` at the start and at the result, and timings."""
    names = problem.names
    z = problem.z_of(start)
    opt = make_optimizer(optimizer, learning_rate, iterations, schedule, decay_rate, b1, b2)
    state = opt.init(z)
    history, series_start, last_series = [], None, None
    wall = time.perf_counter()
    lbfgs_step = None
    if optimizer == "lbfgs":
        obs_arrays = (jnp.asarray(observation.t), jnp.asarray(observation.force_x), jnp.asarray(observation.weight))
        loss_fn = problem._loss_and_series

        @eqx.filter_jit
        def lbfgs_step(z, state, scenario, obs):
            def value(z):
                return loss_fn(z, scenario, *obs)[0]

            loss, grad = optax.value_and_grad_from_state(value)(z, state=state)
            updates, state = opt.update(grad, state, z, value=loss, grad=grad, value_fn=value)
            return optax.apply_updates(z, updates), state

    for k in range(iterations + 1):
        start_k = time.perf_counter()
        loss, grad, series = problem.evaluate(z, observation)
        if k == 0:
            problem.check_covers(series, observation)
            series_start = series
        values = problem.values(z)
        grad_norm = float(np.linalg.norm(grad))
        entry = {"iteration": k, "loss": loss, **{n: values[n] for n in names}, "grad_norm": grad_norm,
                 "grad_z": grad.tolist(), "seconds": time.perf_counter() - start_k}
        if not math.isfinite(loss) or not np.all(np.isfinite(grad)):
            history.append(entry)
            printer(_line(k, loss, values, names, grad_norm, entry["seconds"]) + "  <- non-finite: stopped")
            break
        last_series = series
        if k == iterations or (gtol > 0 and grad_norm < gtol):
            history.append(entry)
            printer(_line(k, loss, values, names, grad_norm, entry["seconds"]))
            if callback is not None:
                callback(entry)
            break
        if optimizer == "adam":
            updates, state = opt.update(jnp.asarray(grad), state, z)
            z = project(optax.apply_updates(z, updates), names)
        else:
            z, state = lbfgs_step(z, state, problem.scenario, obs_arrays)
        entry["seconds"] = time.perf_counter() - start_k
        history.append(entry)
        printer(_line(k, loss, values, names, grad_norm, entry["seconds"]))
        if callback is not None:
            callback(entry)
    best = min(history, key=lambda e: e["loss"] if math.isfinite(e["loss"]) else math.inf)
    seconds = [e["seconds"] for e in history[1:]]
    return {
        "names": list(names),
        "optimizer": {"name": optimizer, "iterations": iterations, "learning_rate": learning_rate, "schedule": schedule,
                      "decay_rate": decay_rate, "b1": b1, "b2": b2, "gtol": gtol, "variable": "z = log(p), clipped to log(BOUNDS)"},
        "start": {n: float(start[n]) for n in names},
        "result": {n: history[-1][n] for n in names},
        "best": {n: best[n] for n in names} | {"loss": best["loss"], "iteration": best["iteration"]},
        "loss_start": history[0]["loss"],
        "loss_final": history[-1]["loss"],
        "history": history,
        "series_start": series_start,
        "series_result": last_series,
        "wall_s": time.perf_counter() - wall,
        "first_evaluation_s_including_compile": history[0]["seconds"],
        "seconds_per_iteration_median": float(np.median(seconds)) if seconds else None,
    }


# --- report --------------------------------------------------------------------------------


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def recovery_errors(result: dict, true_values: dict) -> dict:
    """Relative error ``result / true - 1`` of each fitted parameter."""
    return {n: result[n] / true_values[n] - 1.0 for n in result}


def write_report(out, fit: dict, problem: Problem, observation: Observation, true_values=None, extra=None) -> pathlib.Path:
    """``out/calibration.json``: scenario, bounds, start, result, true values and recovery
    errors (synthetic), history, curves, wall time."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    used = observation.used
    report = {
        "observation": {"source": observation.source, "t": observation.t[used], "force_x": observation.force_x[used], "units": {"t": "s", "force_x": "N/m"}},
        "scenario": problem.parameters.as_dict(),
        "n_flow_steps": problem.n_flow_steps,
        "fit": list(problem.names),
        "units": {n: UNITS[n] for n in NAMES},
        "bounds": {n: list(BOUNDS[n]) for n in problem.names},
        "fixed": {n: v for n, v in problem.fixed.items() if n not in problem.names},
        **{k: v for k, v in fit.items() if k not in ("series_start", "series_result")},
        "curves": {name: {"time": s["time"][s["ran"]], "force_x": s["force_x"][s["ran"]]}
                   for name, s in (("start", fit["series_start"]), ("result", fit["series_result"])) if s is not None},
    }
    if true_values is not None:
        report["true"] = {n: float(true_values[n]) for n in problem.names}
        report["recovery_error"] = recovery_errors(fit["result"], true_values)
    if extra:
        report.update(extra)
    path = out / "calibration.json"
    path.write_text(json.dumps(_plain(report), indent=1))
    return path


def plot_report(out, fit: dict, observation: Observation, true_curve=None) -> pathlib.Path:
    """``out/calibration.png``: loss history (log scale) and observed vs start/fitted force."""
    from jaxlip.plot import save_figure, subplots  # a canvas of its own: the caller's backend stays

    out = pathlib.Path(out)
    figure, (left, right) = subplots(1, 2, figsize=(11, 4))
    iterations = [e["iteration"] for e in fit["history"]]
    left.semilogy(iterations, [e["loss"] for e in fit["history"]], "o-", ms=3)
    left.set_xlabel("iteration")
    left.set_ylabel("normalised misfit")
    left.set_title(f"loss ({fit['optimizer']['name']})")
    left.grid(True, which="both", alpha=0.3)
    used = observation.used
    right.plot(observation.t[used], observation.force_x[used], "ko", ms=4 if used.sum() <= 60 else 1.5, label="observed")
    if true_curve is not None:
        right.plot(true_curve[0], true_curve[1], "k:", lw=1, label="true (noise-free)")
    for key, style, label in (("series_start", "C1--", "start"), ("series_result", "C0-", "fitted")):
        s = fit.get(key)
        if s is not None:
            values = ", ".join(f"{LABELS[n]} {fit[key.split('_')[1]][n]:.4g}" for n in fit["names"])
            right.plot(s["time"][s["ran"]], s["force_x"][s["ran"]], style, label=f"{label}: {values}")
    right.set_xlabel("t [s]")
    right.set_ylabel("force on the obstacle, along the slope [N/m]")
    right.legend(fontsize=8)
    right.grid(True, alpha=0.3)
    return save_figure(figure, out / "calibration.png", dpi=120)


# --- command -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from jaxlip.cli import _add_parameter_options

    parser = argparse.ArgumentParser(
        prog="calibration/calibrate.py",
        description=(
            "Fit eta and s_o (and C_f with --fit-cf) of the jaxlip mudflow to an observed force-time curve "
            "on the obstacle (CSV: t [s], force_x [N/m]), by gradients through the whole run (optax). "
            "The scenario options default to the small case "
            + ", ".join(f"{k}={v}" for k, v in SMALL_CASE.items())
            + "; --eta/--so/--cf are the true values with --synthetic and the default start otherwise."
        ),
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--observed", metavar="CSV", help="observed curve: columns t [s] and force_x [N/m], # comments allowed")
    source.add_argument("--synthetic", action="store_true", help="make the observation: simulated at --eta/--so/--cf plus --noise")
    parser.add_argument("--fit-cf", action="store_true", help="fit C_f too (default: eta and s_o only)")
    parser.add_argument("--start-eta", type=float, default=None, help="start value of eta [Pa s] (synthetic default: 2 x true)")
    parser.add_argument("--start-so", type=float, default=None, help="start value of s_o [Pa] (synthetic default: 0.5 x true)")
    parser.add_argument("--start-cf", type=float, default=None, help="start value of C_f [Pa] (synthetic default: 2 x true)")
    parser.add_argument("--noise", type=float, default=0.02, help="synthetic noise: std / RMS of the clean curve (default 0.02)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic noise seed (default 0)")
    parser.add_argument("--samples-per-step", type=int, default=1,
                        help="synthetic observation sampled this many times per simulated step, linear between steps, noise on each sample (default 1)")
    parser.add_argument("--t-min", type=float, default=0.0, help="observed points before this time [s] are left out (default 0: the numerical gravity ramp has t < 0)")
    parser.add_argument("--t-max", type=float, default=math.inf, help="observed points after this time [s] are left out")
    parser.add_argument("--flow-steps", type=int, default=None, help=f"flow steps simulated (default {SMALL_FLOW_STEPS} for the small case's t_end, else 2 x t_end / dt_max); steps past t_end are skipped")
    parser.add_argument("--checkpoint-every", type=int, default=None, help="steps per reverse-mode checkpoint chunk (default ~sqrt of the steps)")
    parser.add_argument("--optimizer", choices=("adam", "lbfgs"), default="adam", help="Adam (default) or L-BFGS with a zoom line search")
    parser.add_argument("--iterations", type=int, default=20, help="optimiser iterations (default 20)")
    parser.add_argument("--learning-rate", type=float, default=0.15, help="Adam's initial step in log p (default 0.15, ~15%% per step)")
    parser.add_argument("--b1", type=float, default=0.5, help="Adam's momentum (default 0.5)")
    parser.add_argument("--b2", type=float, default=0.999, help="Adam's second-moment decay (default 0.999, optax's)")
    parser.add_argument("--schedule", choices=("cosine", "exponential"), default="cosine", help="Adam's learning-rate decay (default cosine, to 5%%)")
    parser.add_argument("--decay-rate", type=float, default=0.9, help="per-iteration factor of the exponential schedule (default 0.9)")
    parser.add_argument("--gtol", type=float, default=0.0, help="stop when |grad_z| falls below (default 0: run all iterations)")
    parser.add_argument("--out", default="runs/calibration", help="output directory (default runs/calibration)")
    parser.add_argument("--no-plot", action="store_true", help="skip calibration.png")
    parser.add_argument("--identifiability", action="store_true",
                        help="also report the first-order standard errors of log p for the noise (jax.jacfwd at the start, or at the true values with --synthetic; one more compilation)")
    scenario = parser.add_argument_group("scenario (jaxlip run mudflow options; defaults: the small case)")
    _add_parameter_options(scenario)
    for action in scenario._group_actions:
        if action.dest in SMALL_CASE:
            action.help = action.help.rsplit(" (default", 1)[0] + f" (default here {SMALL_CASE[action.dest]})"
    return parser


def scenario_parameters(args) -> MudflowParameters:
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(MudflowParameters) if getattr(args, f.name, None) is not None}
    if given.get("retries", 0):
        raise SystemExit("calibrate: --retries must be 0 (a retried step is a while_loop that reverse mode cannot pass)")
    try:
        return MudflowParameters(**(SMALL_CASE | given | {"retries": 0}))
    except ValueError as error:
        raise SystemExit(f"calibrate: {error}") from None


def default_flow_steps(p: MudflowParameters) -> int:
    small = {k: v for k, v in SMALL_CASE.items()}
    if all(getattr(p, k) == v for k, v in small.items() if k not in ("eta", "so")):
        return SMALL_FLOW_STEPS
    return 2 * math.ceil(p.t_end / p.dt_max - 1e-9)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.samples_per_step < 1 or (args.samples_per_step != 1 and not args.synthetic):
        raise SystemExit(f"calibrate: --samples-per-step = {args.samples_per_step} must be an integer >= 1, and only with --synthetic")
    for flag, value in (("--b1", args.b1), ("--b2", args.b2)):
        if not 0.0 <= value < 1.0:
            raise SystemExit(f"calibrate: {flag} = {value} must be in [0, 1)")
    p = scenario_parameters(args)
    names = ("eta", "so", "cf") if args.fit_cf else ("eta", "so")
    n_flow = args.flow_steps or default_flow_steps(p)
    out = pathlib.Path(args.out)
    wall = time.perf_counter()
    print(f"calibrate: {p.nx} x {p.ny} elements, {p.gravity_steps} ramp + {n_flow} flow steps (t_end {p.t_end:g} s), "
          f"fitting {', '.join(LABELS[n] for n in names)}; jax {jax.__version__} on {jax.default_backend()}", flush=True)
    problem = Problem(p, n_flow, names, checkpoint_every=args.checkpoint_every)
    scenario_values = {n: float(getattr(p, n)) for n in NAMES}
    true_values, true_curve, extra = None, None, {}
    if args.synthetic:
        true_values = scenario_values
        t0 = time.perf_counter()
        observation, info = synthetic_observation(problem, true_values, args.noise, args.seed, args.t_min, args.samples_per_step)
        used = observation.used
        true_curve = (observation.t[used], info["clean"][used])
        write_observation(out / "observed.csv", observation, (
            f"synthetic: eta {true_values['eta']:g} Pa s, s_o {true_values['so']:g} Pa, C_f {true_values['cf']:g} Pa, "
            f"noise {args.noise:g} x RMS {info['rms']:.6g} N/m, seed {args.seed}, {args.samples_per_step} sample(s) per step",))
        extra["synthetic"] = {"noise": args.noise, "seed": args.seed, "samples_per_step": args.samples_per_step, "clean_rms": info["rms"], "clean_force_x": info["clean"][used],
                              "generation_s_including_compile": time.perf_counter() - t0}
        print(f"synthetic observation: {int(used.sum())} points, RMS {info['rms']:.1f} N/m, noise {args.noise:g} (seed {args.seed}), "
              f"{time.perf_counter() - t0:.1f} s (compile included) -> {out / 'observed.csv'}", flush=True)
        default_start = {"eta": 2.0 * true_values["eta"], "so": 0.5 * true_values["so"], "cf": 2.0 * true_values["cf"]}
    else:
        try:
            observation = read_observation(args.observed, args.t_min, args.t_max)
        except (OSError, ValueError) as error:
            print(f"calibrate: {error}", file=sys.stderr)
            return 2
        default_start = scenario_values
    given_start = {"eta": args.start_eta, "so": args.start_so, "cf": args.start_cf}
    start = {n: (given_start[n] if given_start[n] is not None else default_start[n]) for n in names}
    print("start: " + ", ".join(f"{LABELS[n]} {start[n]:g} {UNITS[n]}" for n in names)
          + ("" if true_values is None else "; true: " + ", ".join(f"{LABELS[n]} {true_values[n]:g}" for n in names)), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    progress = out / "history.jsonl"
    progress.write_text("")

    def keep(entry):  # the history survives an interrupted fit
        with open(progress, "a") as f:
            f.write(json.dumps(_plain(entry)) + "\n")

    try:
        fit = calibrate(problem, observation, start, args.optimizer, args.iterations, args.learning_rate, args.schedule,
                        args.decay_rate, args.gtol, printer=lambda s: print(s, flush=True), callback=keep, b1=args.b1, b2=args.b2)
    except ValueError as error:
        print(f"calibrate: {error}", file=sys.stderr)
        return 2
    if args.identifiability:
        t0 = time.perf_counter()
        at = true_values if true_values is not None else fit["result"]
        sigma = args.noise * extra["synthetic"]["clean_rms"] if true_values is not None else math.sqrt(
            fit["loss_final"] * float(np.mean(observation.force_x[observation.used] ** 2)))
        found = identifiability(problem, at, observation, sigma)
        found["seconds_including_compile"] = time.perf_counter() - t0
        extra["identifiability"] = found
        print(f"identifiability (noise {sigma:.3g} N/m): std of log p " + ", ".join(f"{LABELS[n]} {v:.3g}" for n, v in found["std_log_p"].items())
              + f"; correlation {found['correlation'][0][1]:+.4f}; singular values of dF/dlog p {found['singular_values']}", flush=True)
    extra["wall_s_total"] = time.perf_counter() - wall
    extra["machine"] = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}
    report = write_report(out, fit, problem, observation, true_values, extra)
    print("result: " + ", ".join(f"{LABELS[n]} {fit['result'][n]:.6g} {UNITS[n]}" for n in names)
          + f"; loss {fit['loss_start']:.4e} -> {fit['loss_final']:.4e}; {fit['wall_s']:.0f} s "
          f"(first evaluation {fit['first_evaluation_s_including_compile']:.0f} s, compile included unless --synthetic did it, "
          f"then {fit['seconds_per_iteration_median'] or 0:.1f} s per iteration)")
    if true_values is not None:
        errors = recovery_errors(fit["result"], true_values)
        print("recovery errors: " + ", ".join(f"{LABELS[n]} {100 * e:+.2f} %" for n, e in errors.items())
              + ("  (all within 5 %)" if all(abs(e) <= 0.05 for e in errors.values()) else "  (NOT all within 5 %)"))
    if not args.no_plot:
        print(f"wrote {report} and {plot_report(out, fit, observation, true_curve)}")
    else:
        print(f"wrote {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
