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
import collections
import gzip
import json
import pathlib
import re
import statistics
import tempfile
import time

import equinox as eqx
import jax
from _common import cases_in_fresh_processes, machine, median_time, write
from swarm import DEVELOPED_TIME, _case

from jaxlip.model import PARTICLES_SCOPE, PHYSICS_SCOPE, run, run_chunk
from jaxlip.scenarios.rayleigh_taylor import rayleigh_taylor

SCOPES = (PARTICLES_SCOPE, PHYSICS_SCOPE)
DEFAULT_CASES = ["72x48x4", "72x48x6", "256x256x4"]  # nx x ny x per_side[:capacity_factor]


def _scope_of_operations(model, state) -> dict[str, str]:
    """HLO instruction name -> the scope its ``op_name`` lies in (or ``"other"``)."""
    hlo = run_chunk.lower(model, state, 1).compile().compiled.as_text()
    scope_of = {}
    for line in hlo.splitlines():
        match = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]+)\"", line)
        if match:
            path = match.group(2).split("/")
            scope_of.setdefault(match.group(1), next((s for s in SCOPES if s in path), "other"))
    return scope_of


def _union_length(intervals) -> float:
    total, end = 0.0, -float("inf")
    for start, stop in sorted(intervals):
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def _split_of_one_call(events, scope_of) -> dict:
    """Busy and own thread time [s] per scope of the XLA operations in ``events``."""
    busy, own = collections.defaultdict(list), collections.Counter()
    by_thread = collections.defaultdict(list)
    for event in events:
        by_thread[event["tid"]].append(event)
    for thread_events in by_thread.values():
        thread_events.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack = []
        for event in thread_events:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= event["ts"]:
                stack.pop()
            if stack:  # a while or conditional thunk: its body's time is not its own
                own[scope_of[stack[-1]["name"]]] -= event["dur"]
            own[scope_of[event["name"]]] += event["dur"]
            busy[scope_of[event["name"]]].append((event["ts"], event["ts"] + event["dur"]))
            stack.append(event)
    scopes = (*SCOPES, "other")
    return {s: {"busy_s": 1e-6 * _union_length(busy[s]), "thread_s": 1e-6 * own[s]} for s in scopes}


def _profile(model, state, scope_of: dict[str, str], repeats: int) -> dict:
    jax.block_until_ready(run_chunk(model, state, 1))
    untraced = median_time(lambda: jax.block_until_ready(run_chunk(model, state, 1)), repeats)
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        for _ in range(repeats):
            jax.block_until_ready(run_chunk(model, state, 1))
        jax.profiler.stop_trace()
        trace = next(pathlib.Path(folder).rglob("*.trace.json.gz"))
        events = [e for e in json.load(gzip.open(trace))["traceEvents"] if e.get("ph") == "X" and "dur" in e]
    calls = []  # the outermost event of each call (the trace nests two of that name)
    for start, stop in sorted((e["ts"], e["ts"] + e["dur"]) for e in events if e["name"].startswith("PjitFunction(run_chunk")):
        if not calls or start >= calls[-1][1]:
            calls.append((start, stop))
    operations = [e for e in events if e["name"] in scope_of]
    splits = [_split_of_one_call([e for e in operations if start <= e["ts"] < stop], scope_of) for start, stop in calls]
    median = {
        scope: {key: statistics.median(split[scope][key] for split in splits) for key in ("busy_s", "thread_s")}
        for scope in splits[0]
    }
    particles, physics = median[PARTICLES_SCOPE], median[PHYSICS_SCOPE]
    return {
        "time": float(state.time),
        "step_untraced_s": untraced,
        "traced_calls": len(calls),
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
