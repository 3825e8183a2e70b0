"""Time per step of the particle work in ``jaxlip.swarm`` (no Stokes solve).

Writes ``benchmarks/results/swarm_particles.json``: for each mesh and particles per element,
the compile time and the mean run time of ``advect`` (RK4), ``control_population`` and
``integration_points`` (locate + weights) after ``--warm-steps`` steps of a cellular flow,
and population control's mean and worst time over those steps (when it adds or removes). Usage: ``python benchmarks/swarm_particles.py [--cases 72x48x4 ...]``.
"""

import argparse
import json
import pathlib
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxlip import swarm as sw
from jaxlip.mesh import Mesh

DEFAULT_CASES = ["72x48x4", "72x48x6", "256x256x4"]  # nx x ny x per_side


def cellular_flow(mesh: Mesh) -> jax.Array:
    """One vortex filling the box, zero normal velocity on the walls [m/s]."""
    x = (mesh.node_coordinates()[:, 0] - mesh.x0) / mesh.lx
    y = (mesh.node_coordinates()[:, 1] - mesh.y0) / mesh.ly
    u = jnp.sin(jnp.pi * x) * jnp.cos(jnp.pi * y)
    v = -jnp.cos(jnp.pi * x) * jnp.sin(jnp.pi * y)
    return jnp.stack([u * mesh.lx, v * mesh.ly], axis=-1)


def compiled(function, argument):
    """``function`` compiled for ``argument``'s shapes, and the compile time [s]."""
    start = time.perf_counter()
    executable = jax.jit(function).lower(argument).compile()
    return executable, time.perf_counter() - start


def run_seconds(executable, argument, repeats: int) -> float:
    """Mean wall time of ``repeats`` runs [s]."""
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(executable(argument))
    return (time.perf_counter() - start) / repeats


def benchmark(nx: int, ny: int, per_side: int, warm_steps: int, repeats: int) -> dict:
    mesh = Mesh(nx, ny, lx=nx / max(nx, ny), ly=ny / max(nx, ny))
    velocity = cellular_flow(mesh)
    dt = 0.5 * min(mesh.hx, mesh.hy) / float(jnp.max(jnp.abs(velocity)))  # Courant 0.5
    control = sw.PopulationControl(per_side)
    positions = sw.regular_layout(mesh, per_side)
    swarm = sw.create_swarm(positions, fields={"stress": jnp.zeros((positions.shape[0], 3))})

    functions = {
        "advect": lambda s: sw.advect(mesh, s, velocity, dt),
        "control_population": lambda s: sw.control_population(mesh, s, control),
        "integration_points": lambda s: sw.integration_points(mesh, s),
    }
    executables, result = {}, {"mesh": f"{nx}x{ny}", "particles_per_element": per_side**2, "capacity": swarm.capacity}
    for name, function in functions.items():
        executables[name], compile_s = compiled(function, swarm)
        result[name] = {"compile_s": compile_s}
    # Population control costs more in the steps where it adds or removes: time them all.
    control_times = []
    for _ in range(warm_steps):
        swarm = executables["advect"](swarm)
        start = time.perf_counter()
        swarm, _ = jax.block_until_ready(executables["control_population"](swarm))
        control_times.append(time.perf_counter() - start)
    result["control_population"]["mean_over_warm_steps_s"] = sum(control_times) / warm_steps
    result["control_population"]["max_over_warm_steps_s"] = max(control_times)
    for name, executable in executables.items():
        result[name]["run_s"] = run_seconds(executable, swarm, repeats)
    result["particle_work_per_step_s"] = (
        result["advect"]["run_s"]
        + result["control_population"]["mean_over_warm_steps_s"]
        + result["integration_points"]["run_s"]
    )
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=DEFAULT_CASES, help="nx x ny x per_side, e.g. 72x48x4")
    parser.add_argument("--warm-steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "results" / "swarm_particles.json")
    args = parser.parse_args()
    results = []
    for case in args.cases:
        nx, ny, per_side = (int(v) for v in case.split("x"))
        results.append(benchmark(nx, ny, per_side, args.warm_steps, args.repeats))
        print(json.dumps(results[-1]))
    report = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "device": str(jax.devices()[0])},
        "versions": {"jax": jax.__version__, "equinox": eqx.__version__, "python": platform.python_version()},
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
