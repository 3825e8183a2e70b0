"""The cost of GMRES's own work (Arnoldi, Gram-Schmidt) per product, against its restart.

Run: ``python benchmarks/gmres.py`` (writes ``benchmarks/results/gmres.json``).
``jaxlip.stokes.krylov.gmres`` on a synthetic non-symmetric operator whose product is
nearly free (a diagonal with a few outlying entries and one off-diagonal band), so that
the time per product is GMRES's own: the sizes are the Newton unknowns of the 18 x 12,
72 x 48 and 144 x 96 mudflow meshes, the restarts 60 (Newton's until 2026-12-25) and 300
(its default since, no restart within its 300 products). The products are the same for
both restarts here (no restart is reached); Gram-Schmidt reads only the basis blocks in use,
so a large restart should cost little more per product than a small one.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxlip  # noqa: F401
from jaxlip.stokes.krylov import gmres

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
from _common import machine, median_time, write  # noqa: E402

MESHES = ((18, 12), (72, 48), (144, 96))
RESTARTS = (60, 300)
MAX_STEPS = 300


def unknowns(nx: int, ny: int) -> int:
    """Velocity dofs of the nodes and one pressure per element."""
    return 2 * (nx + 1) * (ny + 1) + nx * ny


def _operator(n: int):
    rng = np.random.default_rng(0)
    diagonal = 1.0 + rng.uniform(0.0, 1.0, n)
    diagonal[:8] = (1e-3, 1e-2, 5e-3, 1e3, 2e3, 1e-4, 3e2, 7e-3)  # outliers, as air pockets give
    diagonal, band = jnp.asarray(diagonal), jnp.asarray(0.3 * rng.normal(size=n))
    return (lambda x: diagonal * x + band * jnp.roll(x, 1)), jnp.asarray(rng.normal(size=n))


def main() -> None:
    rows = []
    for nx, ny in MESHES:
        n = unknowns(nx, ny)
        apply, b = _operator(n)
        for restart in RESTARTS:
            solve = jax.jit(lambda b, rtol, restart=restart: gmres(apply, b, rtol, MAX_STEPS, restart))
            for rtol in (1e-2, 1e-6):
                x, products, converged = jax.block_until_ready(solve(b, rtol))
                seconds = median_time(lambda: jax.block_until_ready(solve(b, rtol)), 7)
                row = dict(mesh=f"{nx}x{ny}", unknowns=n, restart=restart, rtol=rtol, products=int(products),
                           converged=bool(converged), seconds=seconds, ms_per_product=1e3 * seconds / int(products))
                print(row, flush=True)
                rows.append(row)
    write("gmres", {"machine": machine(), "max_steps": MAX_STEPS, "rows": rows})


if __name__ == "__main__":
    main()
