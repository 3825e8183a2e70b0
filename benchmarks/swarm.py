"""Time per model step: particle work versus the Stokes solve (Rayleigh-Taylor physics).

Writes ``benchmarks/results/swarm.json``. For each case, after a few warm-up steps (so the
flow is developed and compilation is paid), the median wall time of

- one whole ``model.step`` (as a scanned chunk of one step),
- the Stokes solve alone (``BuoyantStokes`` on precomputed integration points),

(interleaved, so that both see the same load from other processes; medians of
``--repeats``) and their difference: the particle work of the step (locate, weights,
interpolation, Courant bound, advection, population control). The split of the particle
work by function is ``benchmarks/swarm_particles.py``. Target (issue 3): particle work <= 30% of the solve.

Each case runs in a fresh process (the order of cases in one process changed a case's
figures twofold). Usage: ``python benchmarks/swarm.py [--cases 72x48x4 72x48x6 256x256x4]``.
"""

import argparse
import json
import statistics

import equinox as eqx
import jax
import jax.numpy as jnp
from _common import in_fresh_process, machine, median_time, write

from jaxlip.model import run, run_chunk
from jaxlip.scenarios.rayleigh_taylor import rayleigh_taylor
from jaxlip.swarm import integration_points

DEFAULT_CASES = ["72x48x4", "72x48x6", "256x256x4"]  # nx x ny x per_side


@eqx.filter_jit
def _stokes(model, state, element, local, weights):
    dt = jnp.asarray(model.dt_max, dtype=float)
    out = model.physics(model.mesh, state.swarm, element, local, weights, dt, state.velocity)
    return out.velocity, out.iterations


def benchmark(nx: int, ny: int, per_side: int, warm_steps: int, repeats: int) -> dict:
    model, state = rayleigh_taylor(nx, ny, per_side)
    state, _, _ = run(model, state, warm_steps, warm_steps)
    element, local, weights, _ = eqx.filter_jit(integration_points)(model.mesh, state.swarm)
    _, iterations = jax.block_until_ready(_stokes(model, state, element, local, weights))  # compiles
    jax.block_until_ready(run_chunk(model, state, 1))
    # Interleaved, so that both medians see the same load from other processes.
    step_times, stokes_times = [], []
    for _ in range(repeats):
        step_times.append(median_time(lambda: jax.block_until_ready(run_chunk(model, state, 1)), 1))
        stokes_times.append(median_time(lambda: jax.block_until_ready(_stokes(model, state, element, local, weights)), 1))
    step_s, stokes_s = statistics.median(step_times), statistics.median(stokes_times)
    particles_s = step_s - stokes_s
    return {
        "mesh": f"{nx}x{ny}",
        "particles_per_element": per_side**2,
        "capacity": state.swarm.capacity,
        "step_s": step_s,
        "stokes_s": stokes_s,
        "stokes_outer_iterations": int(iterations),
        "particle_work_s": particles_s,
        "particle_to_stokes": particles_s / stokes_s,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=DEFAULT_CASES, help="nx x ny x per_side, e.g. 72x48x4")
    parser.add_argument("--warm-steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one case, print its JSON
    args = parser.parse_args()
    if args.worker:
        nx, ny, per_side = (int(v) for v in args.cases[0].split("x"))
        print(json.dumps(benchmark(nx, ny, per_side, args.warm_steps, args.repeats)), flush=True)
        return
    # Each case in a fresh process: in one process the 256 x 256 case measured twice the
    # particle work after the 72 x 48 x 36 one (484-535 ms) that it did alone or after
    # 72 x 48 x 16 only (214-219 ms); docs/notes.md.
    results = []
    for case in args.cases:
        settings = ["--warm-steps", str(args.warm_steps), "--repeats", str(args.repeats)]
        results.append(in_fresh_process(__file__, "--worker", "--cases", case, *settings))
        print(json.dumps(results[-1]), flush=True)
    print(write("swarm", {"machine": machine(), "equinox": eqx.__version__, "results": results}))


if __name__ == "__main__":
    main()
