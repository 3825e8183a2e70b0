"""The ``jaxlip`` command.

``jaxlip run solcx`` solves the SolCx benchmark (viscosity jump 1e6, Zhong 1996) on a
sequence of meshes, prints the L2 errors against the analytic solution with the fitted
convergence rates, and writes ``solcx.json`` and ``solcx.png`` into ``--out``.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def run_solcx(args) -> int:
    import jax

    from . import __version__
    from .io import atomic_write
    from .mesh import Mesh
    from .plot import stokes_fields_and_convergence
    from .scenarios import solcx
    from .scenarios.analytic_stokes import build_case, l2_errors
    from .stokes import StokesSettings, solve_stokes

    sizes = [n for n in (8, 16, 32, 64, 128, 256) if n <= args.n]
    if not sizes:
        print(f"--n={args.n} must be at least 8", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = []
    print(f"SolCx (eta 1 | 1e6 at x = 0.5), Q1-P0, free slip; jaxlip {__version__}")
    print(f"{'n':>5} {'velocity L2':>12} {'pressure L2':>12} {'outer':>6} {'inner':>6} {'solve s':>8}")
    for n in sizes:
        mesh = Mesh(n, n)
        case = build_case(mesh, solcx.analytic_solution)
        solve = jax.jit(lambda m, f, mesh=mesh, bc=case.bc: solve_stokes(mesh, bc, m, f, settings=StokesSettings()))
        start = time.perf_counter()
        solution = jax.block_until_ready(solve(case.moments, case.force))
        elapsed = time.perf_counter() - start
        solution.raise_if_failed()
        err_u, err_p = l2_errors(mesh, solution.velocity, solution.pressure, solcx.analytic_solution)
        row = {
            "n": n,
            "velocity_l2": err_u,
            "pressure_l2": err_p,
            "outer_iterations": int(solution.outer_iterations),
            "inner_iterations": float(solution.inner_iterations),
            "wall_s_including_compile": elapsed,
        }
        table.append(row)
        print(f"{n:>5} {err_u:>12.4e} {err_p:>12.4e} {row['outer_iterations']:>6} {row['inner_iterations']:>6.1f} {elapsed:>8.2f}")
    if len(sizes) > 1:
        hs = np.log([1.0 / n for n in sizes])
        rate_u = np.polyfit(hs, np.log([r["velocity_l2"] for r in table]), 1)[0]
        rate_p = np.polyfit(hs, np.log([r["pressure_l2"] for r in table]), 1)[0]
        print(f"fitted rates: velocity {rate_u:.2f}, pressure {rate_p:.2f} (published Q1-P0: 2 and ~1)")
    else:
        rate_u = rate_p = None
    summary = {"table": table, "rate_velocity": rate_u, "rate_pressure": rate_p}
    atomic_write(out / "solcx.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2)))
    figure = stokes_fields_and_convergence(
        out / "solcx.png", mesh, solution.velocity, solution.pressure, table, "SolCx, Q1-P0 with multigrid Schur CG"
    )
    print(f"wrote {out / 'solcx.json'} and {figure}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="jaxlip", description="Differentiable FEMLIP solver in JAX")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run a named scenario")
    scenarios = run.add_subparsers(dest="scenario", required=True)
    solcx = scenarios.add_parser("solcx", help="SolCx benchmark: errors, rates and a figure")
    solcx.add_argument("--n", type=int, default=64, help="finest mesh (elements per side; 8..256), default 64")
    solcx.add_argument("--out", default="runs/solcx", help="output directory, default runs/solcx")
    solcx.set_defaults(handler=run_solcx)
    args = parser.parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
