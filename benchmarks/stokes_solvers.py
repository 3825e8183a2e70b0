"""Schur-complement CG against block-preconditioned MINRES, on SolCx and on the mudflow's system.

Run: ``python benchmarks/stokes_solvers.py`` (writes ``benchmarks/results/stokes_solvers.json``).
Both solvers run in the same process on the same data: SolCx (jump 1e6, free slip) and
``scenarios.block_in_air`` (the seed's soil square as an elastic block in air, the first
step of the mudflow), each at the tolerances the library uses (Schur CG: outer 1e-9,
inner 1e-10; MINRES 1e-11, as the mudflow sets them from ``stokes_rtol`` = 1e-9). The
accuracy column is the velocity's relative 2-norm difference from a Schur-CG solve at
1e-12 / 1e-13. ``v_cycles`` counts multigrid V-cycles (Schur CG: one per inner step of
each of its ``outer + 1`` velocity solves; MINRES: one per iteration plus one).
"""

import functools
import sys
import time

import jax
import jax.numpy as jnp

import jaxlip  # noqa: F401
from jaxlip.mesh import Mesh
from jaxlip.scenarios import solcx
from jaxlip.scenarios.analytic_stokes import build_case
from jaxlip.scenarios.block_in_air import block_in_air, default_soil_viscosity
from jaxlip.stokes import BlockMINRES, SchurComplementCG, StokesSettings, solve_stokes

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
from _common import machine, median_time, write  # noqa: E402

SOLVERS = {
    "schur_cg": StokesSettings(solver=SchurComplementCG(rtol=1e-9, inner_rtol=1e-10)),
    "minres": StokesSettings(solver=BlockMINRES(rtol=1e-11)),
}
REFERENCE = StokesSettings(solver=SchurComplementCG(rtol=1e-12, inner_rtol=1e-13))


def _problems():
    for nx, ny in ((72, 48), (256, 256)):
        mesh = Mesh(nx, ny)
        case = build_case(mesh, functools.partial(solcx.analytic_solution, eta_B=1e6))
        yield f"solcx {nx}x{ny}", mesh, case.bc, (case.moments, case.force, None)
    for nx, ny in ((36, 24), (72, 48), (144, 96)):
        mesh = Mesh(nx, ny, 3.6, 2.4)
        bc, solve_inputs = block_in_air(mesh)
        yield f"block_in_air {nx}x{ny}", mesh, bc, solve_inputs(default_soil_viscosity())


def _v_cycles(method: str, solution) -> float:
    outer, inner = int(solution.outer_iterations), float(solution.inner_iterations)
    return outer + 1 if method == "minres" else (outer + 1) * inner


def main():
    start = time.perf_counter()
    rows = []
    for name, mesh, bc, (moments, force, compressibility) in _problems():
        def solver(settings):
            return jax.jit(lambda m, f, c: solve_stokes(mesh, bc, m, f, compressibility=c, settings=settings))

        reference = solver(REFERENCE)(moments, force, compressibility)
        row = {"problem": name, "n_dofs": 2 * mesh.n_nodes + mesh.n_elements}
        for method, settings in SOLVERS.items():
            solve = solver(settings)
            solution = jax.block_until_ready(solve(moments, force, compressibility))
            solution.raise_if_failed()
            difference = jnp.linalg.norm(solution.velocity - reference.velocity) / jnp.linalg.norm(reference.velocity)
            row[method] = {
                "iterations": int(solution.outer_iterations),
                "v_cycles": round(_v_cycles(method, solution), 1),
                "solve_s": median_time(lambda: jax.block_until_ready(solve(moments, force, compressibility)), 5),
                "velocity_difference": float(difference),
                "momentum_residual": float(solution.momentum_residual),
                "continuity_residual": float(solution.continuity_residual),
            }
        row["schur_cg_over_minres_time"] = row["schur_cg"]["solve_s"] / row["minres"]["solve_s"]
        print(row, flush=True)
        rows.append(row)
    path = write(
        "stokes_solvers",
        {"machine": machine(), "rows": rows, "total_benchmark_s": time.perf_counter() - start},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
