"""Shared helpers for the benchmark scripts: timing, machine description, JSON output."""

import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time

import jax

from jaxlip.io import atomic_write

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "load_average_at_start": os.getloadavg(),
    }


def median_time(fn, repeats: int) -> float:
    """Median wall time [s] of ``fn()`` (which must block until its result is ready)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def options_suffix(settings: dict) -> str:
    """``_name<value>`` for each scenario option given (sorted): the tail of a result's name."""
    return "".join(f"_{k}{v:g}" if isinstance(v, float) else f"_{k}{v}" for k, v in sorted(settings.items()))


def write(name: str, data: dict) -> pathlib.Path:
    return atomic_write(RESULTS / f"{name}.json", lambda tmp: tmp.write_text(json.dumps(data, indent=2)))


def in_fresh_process(script: str, *arguments: str) -> dict:
    """Run ``python script *arguments`` in a new process and return the JSON object on
    the last line of its output (a worker mode of the benchmark script itself)."""
    done = subprocess.run([sys.executable, script, *arguments], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def cases_in_fresh_processes(script: str, cases: list[str], settings: list[str]) -> list[dict]:
    """``in_fresh_process(script, "--worker", "--cases", case, *settings)`` for each case in
    turn (a script's worker mode measures one case), each result printed as it comes."""
    results = []
    for case in cases:
        results.append(in_fresh_process(script, "--worker", "--cases", case, *settings))
        print(json.dumps(results[-1]), flush=True)
    return results
