"""The seed mudflow at 72 x 48 (or any size): compile against run time, steps, solves, memory.

    python benchmarks/mudflow.py [--nx 72 --ny 48 --t-end 2.0 --max-wall 3600 --out runs/bench-mudflow]

Writes ``benchmarks/results/mudflow.json``: wall time of the first chunk (compile + its
steps) and of the remaining chunks, steps (ramp and flow), nonlinear iterations per step,
Stokes solves (each nonlinear iteration is one, plus one at convergence), the peak
resident memory of the process, and the initiation gravities. A run that stops (a step
that does not converge, ``jaxlip.runs.RunError``) or exceeds ``--max-wall`` seconds is
recorded as far as it got, with ``stopped`` saying why (the budget is checked between
chunks of ``output_every`` steps, so a slow chunk overshoots it). Issue target: run <= 60 s
after compile on the 2-core machine.
"""

import argparse
import resource
import statistics
import sys
import time

import jaxlip  # noqa: F401  (float64)
from _common import machine, write
from jaxlip.runs import ProgressLine, RunError, initiation, run_mudflow
from jaxlip.scenarios.mudflow import MudflowParameters


class _OutOfTime(Exception):
    pass


class _Recorder:
    """Prints the usual progress line and keeps every row and chunk time."""

    def __init__(self, parameters: MudflowParameters, max_wall: float | None):
        self.line, self.max_wall, self.start = ProgressLine(parameters), max_wall, time.perf_counter()
        self.rows, self.seconds = [], []

    def __call__(self, rows: list[dict], seconds: float) -> None:
        self.line(rows, seconds)
        self.rows.extend(rows)
        self.seconds.append(seconds)
        elapsed = time.perf_counter() - self.start
        if self.max_wall is not None and elapsed > self.max_wall:
            raise _OutOfTime(f"wall-time budget --max-wall {self.max_wall:g} s spent ({elapsed:.0f} s) at step {rows[-1]['step']}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=72)
    parser.add_argument("--ny", type=int, default=48)
    parser.add_argument("--t-end", type=float, default=2.0, help="flow time [s] (default 2.0, the scenario's)")
    parser.add_argument("--gravity-steps", type=int, default=50)
    parser.add_argument("--max-wall", type=float, default=None, help="stop after this many seconds [s] and record what ran")
    parser.add_argument("--out", default="runs/bench-mudflow")
    args = parser.parse_args(argv)
    parameters = MudflowParameters(nx=args.nx, ny=args.ny, t_end=args.t_end, gravity_steps=args.gravity_steps)
    recorder = _Recorder(parameters, args.max_wall)
    start = time.perf_counter()
    stopped = None
    try:
        run_mudflow(parameters, args.out, figures=False, progress=recorder)
    except (RunError, _OutOfTime) as error:
        stopped = f"{type(error).__name__}: {error}"
        print(stopped, file=sys.stderr)
    total = time.perf_counter() - start
    rows = recorder.rows
    if not rows:
        print("no chunk completed: nothing to record", file=sys.stderr)
        return 1
    iterations = [r["iterations"] for r in rows]
    first, chunks = recorder.seconds[0], recorder.seconds[1:]
    per_chunk = statistics.median(chunks) if chunks else float("nan")
    result = {
        "machine": machine(),
        "scenario": parameters.as_dict(),
        "stopped": stopped,
        "wall_s_total": total,
        "first_chunk_s_including_compile": first,
        "compile_s_estimate": first - per_chunk if chunks else None,
        "run_s_after_first_chunk": sum(chunks),
        "run_s_estimate_after_compile": total - (first - per_chunk) if chunks else None,
        "median_chunk_s": per_chunk,
        "steps_per_chunk": parameters.output_every,
        "steps": len(rows),
        "ramp_steps": sum(r["step"] <= parameters.gravity_steps for r in rows),
        "flow_steps": sum(r["step"] > parameters.gravity_steps for r in rows),
        "t_reached": rows[-1]["t"],
        "nonlinear_iterations_mean": statistics.mean(iterations),
        "nonlinear_iterations_max": max(iterations),
        "stokes_solves": sum(i + 1 for i in iterations),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "final": rows[-1],
        "initiation": initiation(rows),
        "target": "run <= 60 s after compile (72 x 48, t_end 2 s)",
    }
    path = write("mudflow" if (args.nx, args.ny, args.t_end) == (72, 48, 2.0) else f"mudflow_{args.nx}x{args.ny}_t{args.t_end:g}", result)
    print(f"wrote {path}: {result['steps']} steps, {result['stokes_solves']} Stokes solves, total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
