"""The seed mudflow at 72 x 48 (or any size): compile against run time, steps, solves, memory.

    python benchmarks/mudflow.py [--max-wall 3600 --out runs/bench-mudflow] [scenario options]

Every option of ``jaxlip run mudflow`` (``--nx 36 --ny 24 --dt-max 0.005 ...``) sets the
scenario; without any it is the default run. Writes ``benchmarks/results/mudflow.json``
(``mudflow_<option><value>...json`` with scenario options): wall time of the first chunk
(compile + its steps) and of the remaining chunks, steps (ramp and flow), nonlinear
iterations per step, linear iterations (Newton's Krylov products with the Jacobian) per
nonlinear iteration, the retries and the share of nonlinear iterations their rejected
solves took, the Stokes solves of the accepted solves (each nonlinear iteration is one, plus
one at convergence; the rejected ones are counted by the retries' share), the peak
resident memory of the process, and the initiation gravities. A run that stops (a step
that does not converge, ``jaxlip.mudflow.RunError``) or exceeds ``--max-wall`` seconds is
recorded as far as it got, with ``stopped`` saying why (the budget is checked between
chunks of ``output_every`` steps, so a slow chunk overshoots it). The record is rewritten
after every chunk, so a benchmark that is killed leaves what it had measured (``stopped``:
"running (or interrupted) after step k"). ``completed`` is true when the run ended at rest or
at ``t_end`` with every step converged; ``ended`` says which. Target: run <= 120 s after
compile on the 2-core machine (reach for 60 s), compile <= 60 s. The persistent
compilation cache is not used: ``compile_s`` is a cold compilation
(``benchmarks/first_call.py`` measures the warm one).
"""

import argparse
import resource
import statistics
import sys
import time

import jaxlip  # noqa: F401  (float64)
from _common import RESULTS, machine, options_suffix, write
from jaxlip.cli import _add_parameter_options, _given, _parameters
from jaxlip.mudflow import MudflowParameters, ProgressLine, RunError, initiation, rest_time, run_mudflow


class _OutOfTime(Exception):
    pass


class _Recorder:
    """Prints the usual progress line, keeps every row and chunk time, and rewrites the
    record after every chunk (so that an interrupted benchmark still leaves its figures)."""

    def __init__(self, parameters: MudflowParameters, max_wall: float | None, name: str):
        self.parameters, self.max_wall, self.name = parameters, max_wall, name
        self.machine = machine()  # once: its load average is the one at the start
        self.line, self.start = ProgressLine(parameters), time.perf_counter()
        self.rows, self.seconds = [], []

    def __call__(self, rows: list[dict], seconds: float) -> None:
        self.line(rows, seconds)
        self.rows.extend(rows)
        self.seconds.append(seconds)
        elapsed = time.perf_counter() - self.start
        self.record(f"running (or interrupted) after step {rows[-1]['step']}, {elapsed:.0f} s")
        if self.max_wall is not None and elapsed > self.max_wall:
            raise _OutOfTime(f"wall-time budget --max-wall {self.max_wall:g} s spent ({elapsed:.0f} s) at step {rows[-1]['step']}")

    def record(self, stopped: str | None) -> dict:
        parameters, rows = self.parameters, self.rows
        total = time.perf_counter() - self.start
        iterations = [r["iterations"] for r in rows]
        per_iteration_linear = [r["linear_iterations"] / r["iterations"] for r in rows if r["iterations"] > 0]
        first, chunks = self.seconds[0], self.seconds[1:]
        per_chunk = statistics.median(chunks) if chunks else float("nan")
        # Chunks differ tenfold in cost (iterations, retries), so the compile time is the
        # first chunk less its own iterations at the cheapest later chunk's cost per iteration;
        # the iterations of solves thrown away for a shorter step (retries) count as work.
        n = parameters.output_every
        rejected = [r["rejected_iterations"] for r in rows]
        work = [i + j for i, j in zip(iterations, rejected)]
        chunk_iterations = [sum(work[k:k + n]) for k in range(0, len(work), n)]
        per_iteration = min((t / i for t, i in zip(chunks, chunk_iterations[1:]) if i > 0), default=None)
        compile_s = None if per_iteration is None else first - chunk_iterations[0] * per_iteration
        # A ramp increment whose dt is below ramp_dt was retried with a shorter step.
        retried = [r["step"] for r in rows if r["step"] <= parameters.gravity_steps and r["dt"] < 0.999 * parameters.ramp_dt]
        resting = rest_time(rows, parameters)
        result = {
            "machine": self.machine,
            "scenario": parameters.as_dict(),
            "stopped": stopped,
            "completed": stopped is None and bool(rows) and (resting is not None or rows[-1]["t"] >= parameters.t_end - 1e-9),
            "ended": "rest" if resting is not None else ("t_end" if rows[-1]["t"] >= parameters.t_end - 1e-9 else None),
            "run_s": None if compile_s is None else total - compile_s,
            "compile_s": compile_s,
            "n_steps": len(rows),
            "nonlinear_iterations_median": statistics.median(iterations),
            "wall_s_total": total,
            "first_chunk_s_including_compile": first,
            "compile_s_estimate": compile_s,
            "seconds_per_nonlinear_iteration_cheapest_chunk": per_iteration,
            "run_s_after_first_chunk": sum(chunks),
            "run_s_estimate_after_compile": None if compile_s is None else total - compile_s,
            "median_chunk_s": per_chunk,
            "chunk_s": self.seconds,
            "chunk_nonlinear_iterations": chunk_iterations,
            "ramp_steps_retried_with_a_shorter_step": retried,
            "steps_per_chunk": parameters.output_every,
            "steps": len(rows),
            "ramp_steps": sum(r["step"] <= parameters.gravity_steps for r in rows),
            "flow_steps": sum(r["step"] > parameters.gravity_steps for r in rows),
            "t_reached": rows[-1]["t"],
            "gravity_reached": rows[-1]["gravity"],
            "nonlinear_iterations_mean": statistics.mean(iterations),
            "nonlinear_iterations_max": max(iterations),
            "nonlinear_iterations_per_step": iterations,
            "retries_total": sum(r["retries"] for r in rows),
            "rejected_iterations_total": sum(rejected),
            "rejected_iterations_share": sum(rejected) / max(sum(work), 1),
            "rejected_iterations_per_step": rejected,
            "linear_iterations_per_step": [r["linear_iterations"] for r in rows],
            "t_per_step": [r["t"] for r in rows],
            "stokes_solves": sum(i + 1 for i in iterations),
            "linear_iterations_total": sum(r["linear_iterations"] for r in rows),
            "linear_iterations_per_nonlinear_iteration_median": statistics.median(per_iteration_linear) if per_iteration_linear else None,
            "linear_iterations_per_nonlinear_iteration_max": max(per_iteration_linear, default=None),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "final": rows[-1],
            "initiation": initiation(rows),
            "target": "completed, run <= 120 s after compile (reach for 60 s), compile <= 60 s (72 x 48, every default)",
        }
        write(self.name, result)
        return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-wall", type=float, default=None, help="stop after this many seconds [s] and record what ran")
    parser.add_argument("--out", default="runs/bench-mudflow")
    _add_parameter_options(parser.add_argument_group("scenario (as `jaxlip run mudflow`; default: the default run)"))
    args = parser.parse_args(argv)
    given = _given(args)
    parameters = _parameters(given, {})  # a bad value: one line naming the option
    name = "mudflow" + options_suffix(given)
    recorder = _Recorder(parameters, args.max_wall, name)
    stopped = None
    try:
        run_mudflow(parameters, args.out, figures=False, progress=recorder)
    except (RunError, _OutOfTime) as error:
        stopped = f"{type(error).__name__}: {error}"
        print(stopped, file=sys.stderr)
    if not recorder.rows:
        print("no chunk completed: nothing to record", file=sys.stderr)
        return 1
    result = recorder.record(stopped)
    print(f"wrote {RESULTS / name}.json: {result['steps']} steps, {result['stokes_solves']} Stokes solves, total {result['wall_s_total']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
