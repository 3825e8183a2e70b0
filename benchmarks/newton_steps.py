"""Newton's method on real mudflow steps: iterations, line search and linear work per setting.

From the last checkpoint of a mudflow run directory (``jaxlip run mudflow ... --out DIR``),
each of the next ``--steps`` steps is solved once per Newton setting below, on the same state
and with the step the run would try first (the Courant bound, no retry); then the state
advances by one ordinary step of the run's own settings. Per step and setting it records
whether Newton converged, its iterations, rejected line-search trials, Picard fallbacks,
GMRES products, GMRES solves that missed their forcing term, the residual history and the
wall time (the first call of a setting includes its compilation).

Settings (``femlip.Newton``, the rest as the run's):

- ``default``: the run's own (Eisenstat-Walker forcing, ``forcing_max`` 0.9);
- ``tight_forcing``: ``forcing_initial`` 1e-3, ``forcing_max`` 1e-2.

Run: ``python benchmarks/newton_steps.py DIR [--steps 3] [--settings default,tight_forcing]``;
writes ``benchmarks/results/newton_steps_<mesh>.json``.
"""

import argparse
import dataclasses
import json
import pathlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, write

from jaxlip.femlip import femlip_step
from jaxlip.model import first_dt, step
from jaxlip.swarm import integration_points
from jaxlip.mudflow import MudflowParameters
from jaxlip.mudflow.run import checkpoint_state, saved_parameters
from jaxlip.mudflow.scenario import mudflow


def _tight_forcing(physics):
    newton = dataclasses.replace(physics.settings.solver, forcing_initial=1e-3, forcing_max=1e-2)
    return dataclasses.replace(physics, settings=dataclasses.replace(physics.settings, solver=newton))


SETTINGS = {"default": lambda physics: physics, "tight_forcing": _tight_forcing}


def _as_arrays(tree):
    """Python floats as arrays, so that settings differing in a float share one compilation."""
    return jax.tree.map(lambda x: jnp.asarray(x) if isinstance(x, float) else x, tree)


@eqx.filter_jit
def _newton_step(mesh, physics, swarm, velocity, dt):
    element, local, weights, _ = integration_points(mesh, swarm)
    materials, old, body_force, inertia = physics.step_problem(mesh, swarm, element, local, weights, dt)
    _, _, diagnostics = femlip_step(
        mesh, physics.bc, element, local, weights, materials, old, body_force, dt, physics.settings, velocity,
        inertia,
    )
    return diagnostics


def _scenario(run: pathlib.Path):
    parameters = MudflowParameters(**saved_parameters(run))
    scenario = mudflow(parameters)
    return parameters, scenario.model, checkpoint_state(run, scenario)[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=pathlib.Path, help="a mudflow run directory with a checkpoint")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    chosen = args.settings.split(",")
    parameters, model, state = _scenario(args.run)
    if type(model.physics.settings.solver).__name__ != "Newton":
        raise SystemExit(f"{args.run}: the run's nonlinear solver is not Newton")
    advance = eqx.filter_jit(step)
    rows = []
    for _ in range(args.steps):
        dt = jnp.asarray(first_dt(model, state))
        row = {"step": int(state.step) + 1, "t_start": float(state.time), "dt": float(dt), "settings": {}}
        for name in chosen:
            physics = _as_arrays(SETTINGS[name](model.physics))
            start = time.perf_counter()
            diagnostics = jax.block_until_ready(_newton_step(model.mesh, physics, state.swarm, state.velocity, dt))
            stats = diagnostics.newton
            history = np.asarray(stats.history)
            row["settings"][name] = {
                "converged": bool(diagnostics.converged),
                "iterations": int(diagnostics.iterations),
                "residual": float(diagnostics.residual),
                "backtracks": int(stats.backtracks),
                "picard_steps": int(stats.picard_steps),
                "gmres_products": int(stats.linear_products),
                "gmres_misses": int(stats.linear_failures),
                "wall_s": time.perf_counter() - start,
                "history": [float(x) for x in history[np.isfinite(history)]],
            }
            print(row["step"], name, {k: v for k, v in row["settings"][name].items() if k != "history"}, flush=True)
        rows.append(row)
        state, _ = advance(model, state)
    totals = {
        name: {
            "converged_steps": sum(r["settings"][name]["converged"] for r in rows),
            "iterations": sum(r["settings"][name]["iterations"] for r in rows),
            "gmres_products": sum(r["settings"][name]["gmres_products"] for r in rows),
        }
        for name in chosen
    }
    path = write(
        f"newton_steps_{parameters.nx}x{parameters.ny}",
        {
            "machine": machine(),
            "date": time.strftime("%Y-%m-%d"),
            "run": str(args.run),
            "mesh": [parameters.nx, parameters.ny],
            "rtol": float(model.physics.settings.solver.rtol),
            "max_iterations": model.physics.settings.solver.max_iterations,
            "steps": rows,
            "totals": totals,
        },
    )
    print(json.dumps(totals), "->", path)


if __name__ == "__main__":
    main()
