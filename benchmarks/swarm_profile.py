"""Where a Rayleigh-Taylor step's time goes inside the compiled step: particles against physics.

Writes ``benchmarks/results/swarm_profile.json``. ``benchmarks/swarm.py`` splits a step by
difference (the step minus its solve compiled on its own), which also books the step's
other work (v_rms, the finite checks, the scan and its copies) and the noise of two
separate measurements as particle work. Here the one program that runs, ``model.run_chunk``
of one step, is traced with ``jax.profiler`` and each of its operations is attributed,
through the ``op_name`` of the optimised HLO, to the named scope it came from:
``model.PARTICLES_SCOPE`` (locate, weights, interpolation, Courant speed, advection,
population control), ``model.PHYSICS_SCOPE`` (assembly and the Stokes solve) or neither
(``other``). Per scope and step:

- ``busy_s``: wall time during which at least one of its operations ran, on any thread;
- ``thread_s``: its operations' own time (nested ones subtracted), summed over threads.

Medians over ``--repeats`` traced steps, at the start (after ``--warm-steps``) and at
t = ``DEVELOPED_TIME`` or as far as ``--max-run-minutes`` of untimed steps get. The trace
slows short operations down, so the untraced step time is given beside it. Each case runs
in a fresh process. Usage: ``python benchmarks/swarm_profile.py [--cases 72x48x4 ...]``.
"""

import argparse
import json
import time

import equinox as eqx
import jax
from _common import cases_in_fresh_processes, machine, median_time, write
from _profile import scope_of_operations, split_by_scope
from swarm import DEVELOPED_TIME, _case

from jaxlip.model import PARTICLES_SCOPE, PHYSICS_SCOPE, run, run_chunk
from jaxlip.scenarios.rayleigh_taylor import rayleigh_taylor

SCOPES = (PARTICLES_SCOPE, PHYSICS_SCOPE)
DEFAULT_CASES = ["72x48x4", "72x48x6", "256x256x4"]  # nx x ny x per_side[:capacity_factor]


def _scope_of_operations(model, state) -> dict[str, str]:
    """HLO instruction name -> the scope its ``op_name`` lies in (or ``"other"``)."""
    return scope_of_operations(run_chunk.lower(model, state, 1).compile().compiled.as_text(), SCOPES)


def _profile(model, state, scope_of: dict[str, str], repeats: int) -> dict:
    jax.block_until_ready(run_chunk(model, state, 1))
    untraced = median_time(lambda: jax.block_until_ready(run_chunk(model, state, 1)), repeats)
    traced = split_by_scope(lambda: jax.block_until_ready(run_chunk(model, state, 1)), scope_of, SCOPES, repeats)
    median = traced["scopes"]
    particles, physics = median[PARTICLES_SCOPE], median[PHYSICS_SCOPE]
    return {
        "time": float(state.time),
        "step_untraced_s": untraced,
        "traced_calls": traced["traced_calls"],
        "scopes": median,
        "particles_to_physics_busy": particles["busy_s"] / physics["busy_s"],
        "particles_to_physics_thread": particles["thread_s"] / physics["thread_s"],
    }


def benchmark(case: str, warm_steps: int, repeats: int, max_run_s: float) -> dict:
    nx, ny, per_side, keywords = _case(case)
    model, state = rayleigh_taylor(nx, ny, per_side, **keywords)
    result = {"case": case, "capacity": state.swarm.capacity, "initial_active": int(state.swarm.n_active)}
    state, _, _ = run(model, state, warm_steps, warm_steps)
    scope_of = _scope_of_operations(model, state)  # the same program at every state of the run
    result["start"] = _profile(model, state, scope_of, repeats)
    began = time.perf_counter()
    while float(state.time) < DEVELOPED_TIME and time.perf_counter() - began < max_run_s:
        state, _ = run_chunk(model, state, 1)
    result["developed"] = _profile(model, state, scope_of, repeats)
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=DEFAULT_CASES, help="nx x ny x per_side[:capacity_factor]")
    parser.add_argument("--warm-steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    # 8 minutes take the 256 x 256 case to t ~ 180 on the 2-core VM, the 72 x 48 ones to t = 200.
    parser.add_argument("--max-run-minutes", type=float, default=8.0, help="wall-time cap of the untimed run")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(benchmark(args.cases[0], args.warm_steps, args.repeats, 60.0 * args.max_run_minutes)), flush=True)
        return
    settings = ["--warm-steps", str(args.warm_steps), "--repeats", str(args.repeats), "--max-run-minutes", str(args.max_run_minutes)]
    results = cases_in_fresh_processes(__file__, args.cases, settings)
    print(write("swarm_profile", {"machine": machine(), "equinox": eqx.__version__, "results": results}))


if __name__ == "__main__":
    main()
