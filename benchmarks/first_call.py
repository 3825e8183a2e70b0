"""First-call latency of the seed run: JAX's persistent compilation cache off, cold, warm.

    python benchmarks/first_call.py [--nx 72 --ny 48 --chunks 2]

Each case is a fresh process that imports jaxlip, builds the default scenario (every other
default) and runs its first ``--chunks`` chunks (``run_mudflow(..., stop_after_chunks=...)``,
no figures), as ``jaxlip run mudflow`` would: ``off`` without the cache, ``cold`` with an
empty cache folder, ``warm`` with the folder the cold case filled. Recorded per case: the
process's wall time, the import, and each chunk's wall time (the first one traces and
compiles, or loads, the chunk program; the later ones only run it), the nonlinear
iterations per chunk, and the cache hits by program with the compilation time JAX says
they saved. Writes ``benchmarks/results/first_call[_NXxNY].json``.
"""

import argparse
import json
import sys
import tempfile
import time

STARTED = time.perf_counter()


def child(mode: str, cache: str, out: str, nx: int, ny: int, chunks: int) -> None:
    import jax

    from jaxlip.compilation_cache import record_hits

    hits, saved = record_hits(), []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, seconds, **_: saved.append(seconds) if name == "/jax/compilation_cache/compile_time_saved_sec" else None
    )
    import jaxlip
    from jaxlip import compilation_cache
    from jaxlip.mudflow import MudflowParameters, run_mudflow

    imported = time.perf_counter() - STARTED
    if mode != "off":
        compilation_cache.enable(cache)
    seconds, iterations = [], []

    def progress(rows, chunk_seconds):
        seconds.append(chunk_seconds)
        iterations.append(sum(r["iterations"] for r in rows))

    run_mudflow(MudflowParameters(nx=nx, ny=ny), out, figures=False, progress=progress, stop_after_chunks=chunks)
    print(json.dumps({
        "mode": mode,
        "process_s": time.perf_counter() - STARTED,
        "import_s": imported,
        "chunk_s": seconds,
        "chunk_nonlinear_iterations": iterations,
        "cache_hits": sorted(set(hits)),
        "compile_time_saved_s": sum(saved),
        "jaxlip": jaxlip.__version__,
    }))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nx", type=int, default=72)
    parser.add_argument("--ny", type=int, default=48)
    parser.add_argument("--chunks", type=int, default=2, help="chunks run per case (default 2: the first compiles)")
    parser.add_argument("--child", nargs=3, metavar=("MODE", "CACHE", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(*args.child, args.nx, args.ny, args.chunks)
        return 0
    from _common import in_fresh_process, machine, write

    size = ["--nx", str(args.nx), "--ny", str(args.ny), "--chunks", str(args.chunks)]
    cases = {}
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as runs:
        for mode in ("off", "cold", "warm"):
            start = time.perf_counter()
            cases[mode] = in_fresh_process(__file__, *size, "--child", mode, cache, f"{runs}/{mode}")
            cases[mode]["wall_s"] = time.perf_counter() - start
            print(f"{mode}: process {cases[mode]['wall_s']:.1f} s, chunks {[round(s, 1) for s in cases[mode]['chunk_s']]} s, "
                  f"hits {cases[mode]['cache_hits']}", flush=True)
    result = {
        "machine": machine(),
        "mesh": [args.nx, args.ny],
        "chunks": args.chunks,
        "cases": cases,
        "warm_over_off_process": cases["warm"]["wall_s"] / cases["off"]["wall_s"],
        "warm_over_off_first_chunk": cases["warm"]["chunk_s"][0] / cases["off"]["chunk_s"][0],
    }
    default = (args.nx, args.ny) == (72, 48)
    path = write("first_call" if default else f"first_call_{args.nx}x{args.ny}", result)
    print(f"wrote {path}: warm / off = {result['warm_over_off_process']:.2f} (process), "
          f"{result['warm_over_off_first_chunk']:.2f} (first chunk)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
