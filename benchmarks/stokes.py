"""Stokes solver benchmark on SolCx: iterations, timings, and scipy spsolve on the same system.

Run: ``python benchmarks/stokes.py`` (writes ``benchmarks/results/stokes.json``).
The scipy baseline assembles the identical discretisation (same element matrices,
divergence operator and free-slip constraints; the pressure's constant pinned at one
element, then the mean removed) and solves it with ``scipy.sparse.linalg.spsolve``.
"""

import functools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import jaxlip  # noqa: F401
from jaxlip import fem, operators
from jaxlip.mesh import Mesh
from jaxlip.scenarios import solcx
from jaxlip.scenarios.analytic_stokes import build_case
from jaxlip.stokes import solve_stokes

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
from _common import machine, median_time, write  # noqa: E402

SIZES = [(32, 32), (64, 64), (72, 48), (128, 128), (256, 256)]
CONTRASTS = [1.0, 1e2, 1e4, 1e6, 1e8]


def scipy_saddle_point(mesh, case):
    """Assemble [[K, G], [G^T, 0]] on the free dofs with scipy.sparse; returns a solve function."""
    k_e = np.asarray(operators.element_matrices(mesh, case.moments))
    nodes = np.asarray(mesh.element_nodes())
    dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=-1).reshape(mesh.n_elements, 8)
    rows = np.repeat(dofs, 8, axis=1).ravel()
    cols = np.tile(dofs, (1, 8)).ravel()
    n_u = 2 * mesh.n_nodes
    k = sp.csr_matrix((k_e.ravel(), (rows, cols)), shape=(n_u, n_u))
    g_e = fem.divergence_vector(mesh.hx, mesh.hy)
    g = sp.csr_matrix(
        (np.tile(g_e, mesh.n_elements), (dofs.ravel(), np.repeat(np.arange(mesh.n_elements), 8))),
        shape=(n_u, mesh.n_elements),
    )
    free = np.flatnonzero(~np.asarray(case.bc.fixed).ravel())
    keep_p = np.arange(1, mesh.n_elements)  # pin p[0]: removes the constant null space
    kf, gf = k[free][:, free], g[free][:, keep_p]
    system = sp.bmat([[kf, gf], [gf.T, None]], format="csc")
    rhs = np.concatenate([np.asarray(case.force).ravel()[free], np.zeros(keep_p.size)])

    def solve():
        x = spla.spsolve(system, rhs)
        u = np.zeros(n_u)
        u[free] = x[: free.size]
        p = np.concatenate([[0.0], x[free.size :]])
        return u.reshape(-1, 2), p - p.mean()

    return solve


def run_size(nx, ny, contrast=1e6, with_scipy=True, repeats=3):
    mesh = Mesh(nx, ny)
    case = build_case(mesh, functools.partial(solcx.analytic_solution, eta_B=contrast))
    solve = jax.jit(lambda m, f: solve_stokes(mesh, case.bc, m, f))
    start = time.perf_counter()
    solution = jax.block_until_ready(solve(case.moments, case.force))
    compile_s = time.perf_counter() - start
    solution.raise_if_failed()
    solve_s = median_time(lambda: jax.block_until_ready(solve(case.moments, case.force)), repeats)
    row = {
        "mesh": f"{nx}x{ny}",
        "viscosity_contrast": contrast,
        "n_dofs": 2 * mesh.n_nodes + mesh.n_elements,
        "outer_iterations": int(solution.outer_iterations),
        "inner_iterations": round(float(solution.inner_iterations), 2),
        "solve_s": solve_s,
        "compile_s": compile_s - solve_s,
        "momentum_residual": float(solution.momentum_residual),
        "continuity_residual": float(solution.continuity_residual),
    }
    if with_scipy:
        scipy_solve = scipy_saddle_point(mesh, case)
        u_ref, p_ref = scipy_solve()
        row["scipy_spsolve_s"] = median_time(scipy_solve, repeats)
        u = np.asarray(solution.velocity)
        row["rel_diff_vs_scipy"] = float(np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref))
        row["rel_diff_pressure_vs_scipy"] = float(
            np.linalg.norm(np.asarray(solution.pressure) - p_ref) / np.linalg.norm(p_ref)
        )
        row["speedup_vs_spsolve"] = row["scipy_spsolve_s"] / solve_s
    print(row, flush=True)
    return row


def main():
    start = time.perf_counter()
    sizes = [run_size(nx, ny) for nx, ny in SIZES]
    contrasts = [run_size(64, 64, contrast=c, with_scipy=False) for c in CONTRASTS]
    by_mesh = {r["mesh"]: r for r in sizes}
    summary = {
        "solve_72x48_s": by_mesh["72x48"]["solve_s"],
        "speedup_256_vs_spsolve": by_mesh["256x256"]["speedup_vs_spsolve"],
        "outer_iteration_growth_32_to_256": by_mesh["256x256"]["outer_iterations"] / by_mesh["32x32"]["outer_iterations"] - 1,
        "inner_iteration_growth_32_to_256": by_mesh["256x256"]["inner_iterations"] / by_mesh["32x32"]["inner_iterations"] - 1,
        "outer_iteration_growth_contrast_1_to_1e8": contrasts[-1]["outer_iterations"] / contrasts[0]["outer_iterations"] - 1,
        "max_compile_s": max(r["compile_s"] for r in sizes + contrasts),
    }
    path = write(
        "stokes",
        {
            "machine": machine(),
            "problem": "SolCx, free slip, Gauss-point data, rtol 1e-8 outer / 1e-9 inner",
            "sizes": sizes,
            "contrast_64x64": contrasts,
            "summary": summary,
            "total_benchmark_s": time.perf_counter() - start,
        },
    )
    print(summary)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
