"""Cost of gradients through a whole run: forward vs value_and_grad, and memory vs steps.

    python benchmarks/gradient.py [--default] [--steps 2]

Writes ``benchmarks/results/gradient.json``:
- forward wall time, ``value_and_grad`` wall time (w.r.t. eta, s_o, C_f) and their ratio
  (issue target <= 3), after compilation, for the reduced scenario (and the default one
  with ``--default``: hours on a 2-core machine);
- peak resident memory of one ``value_and_grad`` for N, 2N and 4N flow steps, each in its
  own process (``ru_maxrss``), to show the growth with the number of steps (the scan is
  checkpointed in chunks of about sqrt(steps)).

The output is the soil's mean down-slope velocity at the last step (the reduced case has no
obstacle contact within its few steps, so the force on the obstacle would be zero).
"""

import argparse
import json
import resource
import subprocess
import sys
import time

import equinox as eqx
import jax

import jaxlip  # noqa: F401  (float64)
from _common import machine, median_time, write
from jaxlip.scenarios.mudflow import MudflowParameters, mudflow
from jaxlip.simulate import MaterialParameters, simulate

REDUCED = dict(
    nx=18, ny=12, retries=0, obstacle=False, fluid_from_start=True, unit_weight=7.5e3, eta=50.0, so=200.0,
    gravity_steps=1, dt_max=0.01,
)


def _case(n_flow: int, default: bool):
    if default:
        parameters = MudflowParameters(retries=0)
    else:
        parameters = MudflowParameters(**REDUCED, t_end=0.01 * n_flow + 1e-9)
    scenario = mudflow(parameters)

    def output(params):
        return simulate(params, scenario, parameters, n_flow).mean_velocity[-1, 0]

    return parameters, output


def timings(n_flow: int, default: bool, repeats: int) -> dict:
    parameters, output = _case(n_flow, default)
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


def memory_worker(n_flow: int) -> None:
    _, output = _case(n_flow, False)
    m0 = MaterialParameters.of(MudflowParameters(**REDUCED))
    jax.block_until_ready(eqx.filter_jit(jax.value_and_grad(output))(m0))
    print(json.dumps({"flow_steps": n_flow, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2, help="flow steps N of the reduced case (memory: N, 2N, 4N)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--default", action="store_true", help="also time the default 72 x 48 scenario")
    parser.add_argument("--memory-worker", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_worker is not None:
        memory_worker(args.memory_worker)
        return 0
    result = {"machine": machine(), "target": "value_and_grad / forward <= 3; memory sub-linear in steps"}
    result["reduced"] = timings(args.steps, False, args.repeats)
    print(json.dumps(result["reduced"]), flush=True)
    if args.default:
        result["default"] = timings(int(2.0 / 0.02), True, 1)
    memory = []
    for n in (args.steps, 2 * args.steps, 4 * args.steps):
        done = subprocess.run([sys.executable, __file__, "--memory-worker", str(n)], capture_output=True, text=True, check=True)
        memory.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(memory[-1], flush=True)
    result["memory"] = memory
    path = write("gradient", result)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
