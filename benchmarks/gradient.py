"""Cost of gradients through a whole run: forward vs value_and_grad, and memory vs steps.

    python benchmarks/gradient.py [--steps 1] [--default-mesh] [--memory-steps 4]

Writes ``benchmarks/results/gradient.json``:
- forward wall time, ``value_and_grad`` wall time (w.r.t. eta, s_o, C_f) and their ratio
  (issue target <= 3), after compilation, for the reduced scenario, and with
  ``--default-mesh`` for the same physics and steps on the default 72 x 48 mesh (the
  default scenario's whole run is hours on a 2-core machine, and stops before its end);
- memory of one ``value_and_grad`` for N, 2N and 4N flow steps (``--memory-steps N``) of
  the reduced case, each in its own process: XLA's buffer assignment of the compiled
  program (``temp_size_in_bytes``: the scan's stored residuals and work buffers, which is
  what grows with the steps) and the process's peak resident memory (``VmHWM``, which is
  dominated by the compiler). The scan is checkpointed in chunks of about sqrt(steps).

The output is the soil's mean down-slope velocity at the last step (the reduced case has no
obstacle contact within its few steps, so the force on the obstacle would be zero).
"""

import argparse
import json
import resource
import sys
import time

import equinox as eqx
import jax

import jaxlip  # noqa: F401  (float64)
from _common import in_fresh_process, machine, median_time, write
from jaxlip.mudflow import MaterialParameters, MudflowParameters, default_checkpoint_every, mudflow, simulate

REDUCED = dict(
    nx=18, ny=12, retries=0, nonlinear_solver="picard", obstacle=False, fluid_from_start=True, unit_weight=7.5e3, eta=50.0, so=200.0,
    gravity_steps=1, dt_max=0.01,
)


def _case(n_flow: int, mesh: tuple[int, int] = (18, 12)):
    """The reduced case with ``n_flow`` flow steps of 0.01 s on an ``nx x ny`` mesh."""
    parameters = MudflowParameters(**(REDUCED | {"nx": mesh[0], "ny": mesh[1]}), t_end=0.01 * n_flow + 1e-9)
    scenario = mudflow(parameters)

    def output(params):
        return simulate(params, scenario, parameters, n_flow).mean_velocity[-1, 0]

    return parameters, output


def timings(n_flow: int, repeats: int, mesh: tuple[int, int] = (18, 12)) -> dict:
    parameters, output = _case(n_flow, mesh)
    m0 = MaterialParameters.of(parameters)
    forward = eqx.filter_jit(output)
    both = eqx.filter_jit(jax.value_and_grad(output))
    start = time.perf_counter()
    jax.block_until_ready(forward(m0))
    forward_first = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(both(m0))
    both_first = time.perf_counter() - start
    t_forward = median_time(lambda: jax.block_until_ready(forward(m0)), repeats)
    t_both = median_time(lambda: jax.block_until_ready(both(m0)), repeats)
    value, gradient = both(m0)
    return {
        "mesh": [parameters.nx, parameters.ny],
        "flow_steps": n_flow,
        "ramp_steps": parameters.gravity_steps,
        "forward_s": t_forward,
        "value_and_grad_s": t_both,
        "ratio": t_both / t_forward,
        "forward_first_call_s": forward_first,
        "value_and_grad_first_call_s": both_first,
        "value": float(value),
        "gradient": {k: float(getattr(gradient, k)) for k in ("eta", "so", "cf")},
    }


def _peak_rss_mib() -> float:
    """This process's peak resident memory [MiB]: ``VmHWM``, which starts afresh at exec
    (Linux carries ``ru_maxrss`` over an exec, so a worker would report its parent's)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_worker(n_flow: int) -> None:
    parameters, output = _case(n_flow)
    m0 = MaterialParameters.of(parameters)
    compiled = jax.jit(jax.value_and_grad(output)).lower(m0).compile()
    stats = compiled.memory_analysis()
    jax.block_until_ready(compiled(m0))
    print(
        json.dumps(
            {
                "flow_steps": n_flow,
                "checkpoint_every": default_checkpoint_every(parameters.gravity_steps + n_flow),
                "xla_temp_mib": stats.temp_size_in_bytes / 2**20,
                "xla_argument_output_mib": (stats.argument_size_in_bytes + stats.output_size_in_bytes) / 2**20,
                "peak_rss_mib": _peak_rss_mib(),
            }
        )
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1, help="flow steps of the timed cases")
    parser.add_argument("--memory-steps", type=int, default=4, help="N of the memory measurement (N, 2N, 4N flow steps)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--default-mesh", action="store_true", help="also time the reduced physics on the default 72 x 48 mesh")
    parser.add_argument("--memory-worker", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_worker is not None:
        memory_worker(args.memory_worker)
        return 0
    result = {"machine": machine(), "target": "value_and_grad / forward <= 3; memory sub-linear in steps"}
    result["reduced"] = timings(args.steps, args.repeats)
    print(json.dumps(result["reduced"]), flush=True)
    if args.default_mesh:
        result["default_mesh"] = timings(args.steps, args.repeats, mesh=(72, 48))
        print(json.dumps(result["default_mesh"]), flush=True)
    memory = []
    for n in (args.memory_steps, 2 * args.memory_steps, 4 * args.memory_steps):
        memory.append(in_fresh_process(__file__, "--memory-worker", str(n)))
        print(memory[-1], flush=True)
    result["memory"] = memory
    path = write("gradient", result)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
