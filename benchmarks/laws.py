"""Speed of the constitutive laws and of the nonlinear FEMLIP step (issue 4 benchmark).

Writes ``benchmarks/results/laws.json``: material updates per second for each law
(1e5 particles, jit, after compile) and the nonlinear iterations, residual and wall time
(one jitted step after compile) of the secant Picard iteration, plain
(``FixedPoint(acceleration=None)``) and with Anderson acceleration, on

- the inclined Bingham layer (validation.md, s_o = 500 Pa, e_r = 1e-2 1/s) at 72 x 48
  elements, with the velocity error against the closed form;
- a 16 x 16 lid-driven Bingham cavity (unit square, s_o = 2, eta = 1, e_r = 1e-2, lid
  speed 1), with the velocity difference from the plain secant iteration's.

Run: ``python benchmarks/laws.py`` (minutes on a laptop; the secant layer solve dominates);
``--updates-only`` re-measures the material update rates alone and keeps the rest of the file.
"""

import json
import pathlib
import platform
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxlip
from jaxlip import fem, operators, quadrature
from jaxlip.boundary import BoundaryConditions
from jaxlip.femlip import Anderson, FemlipSettings, FixedPoint, Materials, femlip_step
from jaxlip.materials import bingham, maxwell, plasol, transition
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.maxwell import MaxwellParams
from jaxlip.materials.plasol import PlasolParams
from jaxlip.materials.state import MaterialState
from jaxlip.materials.transition import TransitionParams
from jaxlip.mesh import Mesh

N_PARTICLES = 100_000
RESULTS = pathlib.Path(__file__).parent / "results" / "laws.json"


def _timed(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))  # compile
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) / repeats


def law_rates() -> dict:
    """Updates per second of each law on a loading strain increment at 1e5 points."""
    key = jax.random.PRNGKey(0)
    # Compression with shear: Plasol yields on a good share of points.
    increment = jnp.array([-2e-3, -4e-3, 0.0, 3e-3]) * (1.0 + jax.random.uniform(key, (N_PARTICLES, 1)))
    stress = jnp.tile(jnp.array([-20e3, -30e3, -20e3, 0.0]), (N_PARTICLES, 1))
    states = jax.vmap(MaterialState.initial)(stress)
    rotation = jnp.zeros(N_PARTICLES)
    laws = {
        "maxwell": (maxwell.update, MaxwellParams(viscosity=1e8)),
        "bingham": (bingham.update, BinghamParams()),
        "plasol": (plasol.update, PlasolParams()),
        "transition": (transition.update, TransitionParams()),
    }
    rates = {}
    for name, (law, params) in laws.items():
        update = jax.jit(lambda s, d, r, law=law, params=params: Materials((law,), (params,)).update(s, d, 0.01, r))
        rates[name] = N_PARTICLES / _timed(update, states, increment, rotation)
        print(f"{name}: {rates[name]:.3e} updates/s")
    return rates


# The cases' names (keys of the results file) and the accelerations they stand for.
ACCELERATION_BY_NAME = {"secant": None, "secant+anderson": Anderson()}
CASES = tuple(ACCELERATION_BY_NAME)


def _settings(case: str, max_iterations: int) -> FemlipSettings:
    """The step of a case by its name in ``CASES`` (and in the results file)."""
    return FemlipSettings(
        solver=FixedPoint(max_iterations=max_iterations, acceleration=ACCELERATION_BY_NAME[case]),
        remove_pressure_mean=True,
        on_failure="flag",
    )


def _particles(mesh):
    sub = (np.arange(3) + 0.5) / 3 * 2 - 1
    cell = np.stack(np.meshgrid(sub, sub), axis=-1).reshape(-1, 2)
    element = jnp.repeat(jnp.arange(mesh.n_elements), cell.shape[0])
    local = jnp.tile(jnp.asarray(cell), (mesh.n_elements, 1))
    weights, _ = quadrature.particle_weights(mesh, element, local)
    return element, local, weights


def _diagnostics(diagnostics, seconds) -> dict:
    return {
        "iterations": int(diagnostics.iterations),
        "converged": bool(diagnostics.converged),
        "residual": float(diagnostics.residual),
        "velocity_change": float(diagnostics.velocity_change),
        "anderson_restarts": int(diagnostics.restarts),
        "wall_time_s": seconds,
    }


def layer_step(case: str) -> dict:
    """The inclined Bingham layer at 72 x 48 from rest, one step."""
    depth, gamma, theta, mu, s_o, rate = 0.5, 7.5e3, np.deg2rad(27.0), 50.0, 500.0, 1e-2
    mesh = Mesh(72, 48, lx=72 * depth / 48, ly=depth)
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom").free_slip(mesh, "top")
    element, local, weights = _particles(mesh)
    n = element.shape[0]
    body = operators.body_force(mesh, element, local, weights, jnp.tile(gamma * jnp.array([np.sin(theta), -np.cos(theta)]), (n, 1)))
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n))
    materials = Materials((bingham.update,), (BinghamParams(viscosity=mu, yield_stress=s_o, regularisation_rate=rate),))
    settings = _settings(case, max_iterations=500)
    step = eqx.filter_jit(lambda m: femlip_step(mesh, bc, element, local, weights, m, states, body, 1.0, settings))
    seconds = _timed(step, materials, repeats=1)
    _, solution, diagnostics = step(materials)
    z = np.asarray(mesh.to_physical(element, local)[:, 1])
    gs = gamma * np.sin(theta)
    z0 = depth - s_o / gs
    zc = np.minimum(z, z0)
    exact = gs / mu * (z0 * zc - zc**2 / 2)
    shape = fem.shape_functions(local)
    numerical = np.asarray(jnp.einsum("na,na->n", shape, solution.velocity[mesh.element_nodes()[element], 0]))
    w = np.asarray(weights)
    error = float(np.sqrt(np.sum(w * (numerical - exact) ** 2) / np.sum(w * exact**2)))
    result = {**_diagnostics(diagnostics, seconds), "relative_l2_velocity_error": error}
    print("layer", case, result)
    return result


def cavity_steps() -> dict:
    """The 16 x 16 lid-driven Bingham cavity from rest, one step per case."""
    mesh = Mesh(16, 16, lx=1.0, ly=1.0)
    bc = (
        BoundaryConditions.none(mesh)
        .no_slip(mesh, "left", "right", "bottom")
        .no_slip(mesh, "top", velocity=(1.0, 0.0))
    )
    element, local, weights = _particles(mesh)
    n = element.shape[0]
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n))
    body = jnp.zeros((mesh.n_nodes, 2))
    materials = Materials((bingham.update,), (BinghamParams(viscosity=1.0, yield_stress=2.0, regularisation_rate=1e-2),))
    results, reference = {}, None
    for case in CASES:
        settings = _settings(case, max_iterations=300)
        step = eqx.filter_jit(lambda m, s=settings: femlip_step(mesh, bc, element, local, weights, m, states, body, 1.0, s))
        seconds = _timed(step, materials, repeats=1)
        _, solution, diagnostics = step(materials)
        if reference is None:  # the plain secant iteration comes first
            reference = solution.velocity
        difference = float(jnp.linalg.norm(solution.velocity - reference) / jnp.linalg.norm(reference))
        results[case] = {**_diagnostics(diagnostics, seconds), "relative_velocity_difference_from_secant": difference}
        print("cavity", case, results[case])
    return results


def main():
    if "--updates-only" in sys.argv[1:]:
        figures = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
        figures["material_updates_per_second"] = law_rates()
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(figures, indent=2))
        print(f"updated the material update rates in {RESULTS}")
        return
    figures = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "devices": str(jax.devices())},
        "versions": {"jaxlip": jaxlip.__version__, "jax": jax.__version__, "python": platform.python_version()},
        "material_updates_per_second": law_rates(),
        "inclined_layer_72x48": {case: layer_step(case) for case in CASES},
        "lid_driven_cavity_16x16": cavity_steps(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(figures, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
