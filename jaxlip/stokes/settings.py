"""The records of a Stokes solve: its settings (``StokesSettings``) and its result
(``StokesSolution``)."""

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int

from .saddle_solvers import BlockMINRES, SchurComplementCG


class StokesSolution(eqx.Module):
    """Velocity [m/s] ``(n_nodes, 2)``, pressure [Pa] ``(n_elements,)`` and solver diagnostics.

    ``inner_iterations`` is the mean number of velocity CG steps per inner solve (1 for
    ``BlockMINRES``, whose ``outer_iterations`` are its iterations, one V-cycle each).
    ``momentum_residual`` and ``continuity_residual`` are true relative residuals of the
    full system recomputed from ``(u, p)``; ``converged`` says whether both Krylov levels
    met their tolerance and the residuals are finite.
    """

    velocity: Float[Array, "n_nodes 2"]
    pressure: Float[Array, " n_elements"]
    outer_iterations: Int[Array, ""]
    inner_iterations: Float[Array, ""]
    momentum_residual: Float[Array, ""]
    continuity_residual: Float[Array, ""]
    converged: Bool[Array, ""]

    def raise_if_failed(self) -> "StokesSolution":
        """Eager check with the figures in the message (outside ``jit``)."""
        if not bool(self.converged):
            raise RuntimeError(
                "Stokes solve did not converge: "
                f"outer iterations {int(self.outer_iterations)}, mean inner iterations "
                f"{float(self.inner_iterations):.1f}, relative momentum residual "
                f"{float(self.momentum_residual):.3e}, continuity residual "
                f"{float(self.continuity_residual):.3e}"
            )
        return self


class StokesSettings(eqx.Module):
    """How to solve the saddle point: the solver, with its own tolerances, and what the
    solvers share (the multigrid V-cycle, what a failure does).

    Attributes:
        solver: ``SchurComplementCG(...)`` (default; outer CG on the pressure with inner
            velocity solves) or ``BlockMINRES(...)`` (MINRES on the whole system, one
            V-cycle per iteration); the instance is the lineax solver ``solve_stokes`` runs.
        on_failure: ``"raise"`` (``eqx.error_if``, also under jit) or ``"flag"`` (static):
            ``StokesSolution.converged`` is then False, also where an element has no
            viscosity, and the program holds no host callback.
        mg_sweeps: damped-Jacobi sweeps before and after each coarse correction of the
            V-cycle (static).
        mg_damping: their damping factor [-] (static).
    """

    solver: SchurComplementCG | BlockMINRES = SchurComplementCG()
    on_failure: str = eqx.field(static=True, default="raise")  # "raise" or "flag"
    # Two damped-Jacobi sweeps at 0.8 did the least work per solve on SolCx 72x48 and
    # 128x128 among (2, 3) sweeps x (0.6, 0.8) damping (docs/stokes.md).
    mg_sweeps: int = eqx.field(static=True, default=2)
    mg_damping: float = eqx.field(static=True, default=0.8)

    def __check_init__(self):
        if not isinstance(self.solver, (SchurComplementCG, BlockMINRES)):
            raise ValueError(
                f"StokesSettings: solver={self.solver!r} must be a jaxlip.stokes.SchurComplementCG or BlockMINRES"
            )
        if self.on_failure not in ("raise", "flag"):
            raise ValueError(f"StokesSettings: on_failure={self.on_failure!r} must be 'raise' or 'flag'")
