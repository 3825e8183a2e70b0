"""Time per model step: particle work versus the Stokes solve (Rayleigh-Taylor physics).

Writes ``benchmarks/results/swarm.json``. A step's time is split into

- one whole ``model.step`` (as a scanned chunk of one step),
- the Stokes solve alone (``BuoyantStokes`` on the step's integration points),

and their difference: the particle work of the step (locate, weights, interpolation,
Courant bound, advection, population control). The split of the particle work by function
is ``benchmarks/swarm_particles.py``. Target (issue 3): particle work <= 30% of the solve.

The solve's cost changes over a run while the particle work hardly does: the buoyancy
solve takes ~6 outer iterations in the first steps and ~90 near the first v_rms peak at
72 x 48 x 16 (as the particles lose their regular layout, more elements fall back to
linear or equal weights; docs/performance.md). So each case is measured three ways:

- ``start``: after ``--warm-steps`` steps (the cheapest solves of the run): medians of
  ``--repeats`` interleaved step / solve timings, so that both see the same load;
- ``run``: every step from t = 0 to ``DEVELOPED_TIME`` (or until ``--max-run-minutes``
  have passed) timed once as a step and once as its solve alone; the ratio of the totals
  is the particle share of that run;
- ``developed``: as ``start``, at the end of ``run`` (near the first v_rms peak, t = 208.99,
  where the run got there).

A case ``NXxNYxPER_SIDE`` runs the scenario's default particle capacity
(``rayleigh_taylor(capacity_factor=1.25)``); ``NXxNYxPER_SIDE:FACTOR`` another one. Every slot,
active or not, is located, weighed and moved, so the default cases are run again with the
earlier factor 2.0 as the baseline of the same run. ``run`` records the largest active count
and the most elements left starved (a capacity too small would show there).

Each case runs in a fresh process (the order of cases in one process changed a case's
figures twofold). Usage: ``python benchmarks/swarm.py [--cases 72x48x4 72x48x6:2.0 ...]``.
"""

import argparse
import json
import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp
from _common import cases_in_fresh_processes, machine, write

from jaxlip.model import run, run_chunk
from jaxlip.scenarios.rayleigh_taylor import rayleigh_taylor
from jaxlip.swarm import integration_points

DEFAULT_CASES = ["72x48x4", "72x48x6", "256x256x4", "72x48x4:2.0", "72x48x6:2.0"]  # nx x ny x per_side[:capacity]
DEVELOPED_TIME = 200.0  # [-] near the first v_rms peak of van Keken case 1a (t = 208.99)


@eqx.filter_jit
def _stokes(model, state, element, local, weights):
    dt = jnp.asarray(model.dt_max, dtype=float)
    out = model.physics(model.mesh, state.swarm, element, local, weights, dt, state.velocity)
    return out.velocity, out.iterations


_integration_points = eqx.filter_jit(integration_points)


def _timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def _split(model, state, repeats: int) -> dict:
    """Medians of interleaved timings of one step and of its Stokes solve at ``state``."""
    points = _integration_points(model.mesh, state.swarm)[:3]
    _, iterations = jax.block_until_ready(_stokes(model, state, *points))  # compiles
    jax.block_until_ready(run_chunk(model, state, 1))
    step_times, stokes_times = [], []
    for _ in range(repeats):
        step_times.append(_timed(lambda: run_chunk(model, state, 1))[1])
        stokes_times.append(_timed(lambda: _stokes(model, state, *points))[1])
    step_s, stokes_s = statistics.median(step_times), statistics.median(stokes_times)
    return {
        "time": float(state.time),
        "step_s": step_s,
        "stokes_s": stokes_s,
        "stokes_outer_iterations": int(iterations),
        "particle_work_s": step_s - stokes_s,
        "particle_to_stokes": (step_s - stokes_s) / stokes_s,
    }


def _timed_run(model, state, t_end: float, max_wall_s: float):
    """Every step up to ``t_end`` (or ``max_wall_s`` of wall time), each timed once as a
    step and once as its solve alone."""
    steps, step_s, stokes_s, iterations, n_active, starved = 0, 0.0, 0.0, [], [], []
    began = time.perf_counter()
    while float(state.time) < t_end and time.perf_counter() - began < max_wall_s:
        points = _integration_points(model.mesh, state.swarm)[:3]
        (_, outer), solve = _timed(lambda: _stokes(model, state, *points))
        (state, series), whole = _timed(lambda: run_chunk(model, state, 1))
        steps, step_s, stokes_s = steps + 1, step_s + whole, stokes_s + solve
        iterations.append(int(outer))
        n_active.append(int(series.n_active[0]))
        starved.append(int(series.n_still_starved[0]))
    summary = {
        "time_reached": float(state.time),
        "steps": steps,
        "step_s": step_s,
        "stokes_s": stokes_s,
        "particle_work_s": step_s - stokes_s,
        "particle_to_stokes": (step_s - stokes_s) / stokes_s,
        "stokes_outer_iterations_min_median_max": [min(iterations), statistics.median(iterations), max(iterations)],
        "max_active": max(n_active),
        "max_still_starved": max(starved),
    }
    return state, summary


def _case(text: str) -> tuple[int, int, int, dict]:
    """``"72x48x6"`` or ``"72x48x6:2.0"`` -> nx, ny, per_side and the scenario's keywords."""
    size, _, factor = text.partition(":")
    nx, ny, per_side = (int(v) for v in size.split("x"))
    return nx, ny, per_side, ({"capacity_factor": float(factor)} if factor else {})


def benchmark(case: str, warm_steps: int, repeats: int, max_run_s: float) -> dict:
    nx, ny, per_side, keywords = _case(case)
    model, state = rayleigh_taylor(nx, ny, per_side, **keywords)
    result = {
        "case": case,
        "mesh": f"{nx}x{ny}",
        "particles_per_element": per_side**2,
        "initial_active": int(state.swarm.n_active),
        "capacity": state.swarm.capacity,
    }
    started, _, _ = run(model, state, warm_steps, warm_steps)
    result["start"] = _split(model, started, repeats)
    developed, result["run"] = _timed_run(model, state, DEVELOPED_TIME, max_run_s)
    result["developed"] = _split(model, developed, repeats)
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=DEFAULT_CASES, help="nx x ny x per_side[:capacity_factor], e.g. 72x48x4:2.0")
    parser.add_argument("--warm-steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--max-run-minutes", type=float, default=30.0, help="wall-time cap of each case's run")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one case, print its JSON
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(benchmark(args.cases[0], args.warm_steps, args.repeats, 60.0 * args.max_run_minutes)), flush=True)
        return
    # Each case in a fresh process: in one process the 256 x 256 case measured twice the
    # particle work after the 72 x 48 x 36 one (484-535 ms) that it did alone or after
    # 72 x 48 x 16 only (214-219 ms); docs/performance.md.
    settings = ["--warm-steps", str(args.warm_steps), "--repeats", str(args.repeats), "--max-run-minutes", str(args.max_run_minutes)]
    results = cases_in_fresh_processes(__file__, args.cases, settings)
    print(write("swarm", {"machine": machine(), "equinox": eqx.__version__, "results": results}))


if __name__ == "__main__":
    main()
