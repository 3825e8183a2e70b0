"""Where a mudflow step's time goes inside the compiled step: particles, and Newton's parts.

    python benchmarks/mudflow_profile.py [--flow-time 0.25 --repeats 5] [scenario options]

Runs the seed scenario (``jaxlip run mudflow``'s options; default here 36 x 24, every other
default) in chunks until the flow has lasted ``--flow-time`` seconds, then traces
``--repeats`` calls of the next step from that state (the same step each time) with
``jax.profiler`` and attributes each XLA operation to the innermost named scope it came
from (``_profile.py``):

- ``particles`` (``model.PARTICLES_SCOPE``): locate, weights, Courant speed, advection,
  population control;
- ``newton_linearisation``: the residual at the iterate (one law update of every point),
  its linearisation and the preconditioner's set-up, and every Jacobian product of the
  Krylov solve (the linearised function's operations keep the scope it was built in);
- ``newton_linear_solve``: the rest of GMRES: orthogonalisation and the preconditioner
  (multigrid) applications;
- ``newton_line_search``: the trials, a law update each (and a Picard fallback's solve);
- ``physics`` (``model.PHYSICS_SCOPE``) outside those: the first iterate, assembly, the
  step's closing work; ``other``: the rest (the scan, the records, the checks).

Writes ``benchmarks/results/mudflow_profile_<nx>x<ny>[_<option><value>...].json``: per
scope the busy wall time (scopes overlap: a loop's interval holds its body's operations)
and the operations' own thread time [s] (nested operations subtracted), medians over the
traced calls; the shares of the own time; the untraced step time; the step's Newton
iterations and Krylov products.
"""

import argparse
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
from _common import machine, median_time, options_suffix, write
from _profile import scope_of_operations, split_by_scope

from jaxlip.cli import _add_parameter_options, _given, _parameters
from jaxlip.femlip.newton import LINE_SEARCH_SCOPE, LINEAR_SOLVE_SCOPE, LINEARISATION_SCOPE
from jaxlip.model import PARTICLES_SCOPE, PHYSICS_SCOPE
from jaxlip.mudflow import advance, mudflow, step_inputs

SCOPES = (PARTICLES_SCOPE, PHYSICS_SCOPE, LINEARISATION_SCOPE, LINEAR_SOLVE_SCOPE, LINE_SEARCH_SCOPE)
DEFAULTS = {"nx": 36, "ny": 24}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flow-time", type=float, default=0.25, help="flow time [s] of the profiled step (default 0.25)")
    parser.add_argument("--repeats", type=int, default=5)
    _add_parameter_options(parser.add_argument_group("scenario (as `jaxlip run mudflow`; default here 36 x 24)"))
    args = parser.parse_args(argv)
    given = _given(args)
    p = _parameters(DEFAULTS | given, {})
    if p.nonlinear_solver != "newton":
        parser.error("--nonlinear-solver picard has no Newton scopes to profile")
    scenario = mudflow(p)
    chunk = eqx.filter_jit(advance)
    quiet = jnp.asarray(0.0)
    state = scenario.state
    while not (int(state.step) > p.gravity_steps and float(state.time) >= args.flow_time - 1e-9):
        state, _ = chunk(scenario, state, step_inputs(p, int(state.step), p.output_every, args.flow_time), quiet)
        print(f"step {int(state.step)}, t = {float(state.time):.4f} s", flush=True)
    inputs = step_inputs(p, int(state.step), 1, p.t_end)
    scope_of = scope_of_operations(chunk.lower(scenario, state, inputs, quiet).compile().compiled.as_text(), SCOPES)

    def one_step():
        return jax.block_until_ready(chunk(scenario, state, inputs, quiet))

    _, (series, _, _) = one_step()
    untraced = median_time(one_step, args.repeats)
    traced = split_by_scope(one_step, scope_of, SCOPES, args.repeats)
    own_total = sum(scope["thread_s"] for scope in traced["scopes"].values())
    result = {
        "machine": machine(),
        "scenario": p.as_dict(),
        "flow_time": float(state.time),
        "step": int(state.step) + 1,
        "newton_iterations": int(series.iterations[0]),
        "krylov_products": int(series.linear_iterations[0]),
        "converged": bool(series.converged[0]),
        "step_untraced_s": untraced,
        **traced,
        "own_time_share": {name: scope["thread_s"] / own_total for name, scope in traced["scopes"].items()},
    }
    others = {k: v for k, v in given.items() if k not in DEFAULTS}
    path = write(f"mudflow_profile_{p.nx}x{p.ny}" + options_suffix(others), result)
    print(f"wrote {path}: " + ", ".join(f"{k} {v:.2f}" for k, v in result["own_time_share"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
