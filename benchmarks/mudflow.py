"""The seed mudflow at 72 x 48 (or any size): compile against run time, steps, solves, memory.

    python benchmarks/mudflow.py [--nx 72 --ny 48 --t-end 2.0 --out runs/bench-mudflow]

Writes ``benchmarks/results/mudflow.json``: wall time of the first chunk (compile + its
steps) and of the remaining chunks, steps (ramp and flow), nonlinear iterations per step,
Stokes solves (each nonlinear iteration is one, plus one at convergence), and the peak
resident memory of the process. Issue target: run <= 60 s after compile on the 2-core
machine.
"""

import argparse
import resource
import statistics
import sys
import time

import jaxlip  # noqa: F401  (float64)
from _common import machine, write
from jaxlip.runs import run_mudflow
from jaxlip.scenarios.mudflow import MudflowParameters


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=72)
    parser.add_argument("--ny", type=int, default=48)
    parser.add_argument("--t-end", type=float, default=2.0, help="flow time [s] (default 2.0, the scenario's)")
    parser.add_argument("--gravity-steps", type=int, default=50)
    parser.add_argument("--out", default="runs/bench-mudflow")
    args = parser.parse_args(argv)
    parameters = MudflowParameters(nx=args.nx, ny=args.ny, t_end=args.t_end, gravity_steps=args.gravity_steps)
    start = time.perf_counter()
    summary = run_mudflow(parameters, args.out, figures=False)
    total = time.perf_counter() - start
    rows = summary["rows"]
    iterations = [r["iterations"] for r in rows]
    chunks = summary["timings"]["chunks_s"]
    first = summary["timings"]["compile_and_first_chunk_s"]
    per_chunk = statistics.median(chunks) if chunks else float("nan")
    result = {
        "machine": machine(),
        "scenario": parameters.as_dict(),
        "wall_s_total": total,
        "first_chunk_s_including_compile": first,
        "compile_s_estimate": first - per_chunk if chunks else None,
        "run_s_after_first_chunk": sum(chunks),
        "run_s_estimate_after_compile": total - (first - per_chunk) if chunks else None,
        "median_chunk_s": per_chunk,
        "steps_per_chunk": parameters.output_every,
        "steps": len(rows),
        "ramp_steps": sum(r["step"] <= parameters.gravity_steps for r in rows),
        "flow_steps": summary["flow_steps"],
        "nonlinear_iterations_mean": statistics.mean(iterations),
        "nonlinear_iterations_max": max(iterations),
        "stokes_solves": sum(i + 1 for i in iterations),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "final": summary["final"],
        "initiation": summary["initiation"],
        "target": "run <= 60 s after compile (72 x 48, t_end 2 s)",
    }
    path = write("mudflow" if (args.nx, args.ny, args.t_end) == (72, 48, 2.0) else f"mudflow_{args.nx}x{args.ny}_t{args.t_end:g}", result)
    print(f"wrote {path}: {result['steps']} steps, {result['stokes_solves']} Stokes solves, total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
