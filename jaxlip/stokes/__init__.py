"""The Q1-P0 Stokes saddle-point solve and its implicit differentiation.

Unknowns: nodal velocity ``u`` and element pressure ``p``. With the sign conventions of
``operators``::

    K u + G p = f          (momentum, free dofs; fixed dofs take prescribed values)
    G^T u + C p = h        (continuity; C = -area * compressibility <= 0)

With the optional inertia of model.md section 8 the velocity block is ``K + M / dt``
(``M`` the particles' lumped mass, ``operators.lumped_mass``), everywhere ``K`` appears:
the solve, its multigrid hierarchy, residuals and reactions.

Modules, each importing only those listed before it:

- ``krylov``: preconditioned CG and restarted GMRES with a relative 2-norm stopping test,
  and the lineax solver ``RelativeGMRES``.
- ``multigrid``: the geometric multigrid V-cycle of the constrained velocity block.
- ``saddle_solvers``: the lineax solvers of the saddle point, ``SchurComplementCG`` and
  ``BlockMINRES``, each with its own tolerances.
- ``settings``: ``StokesSettings`` (which of those solvers, and the shared multigrid and
  failure options) and the result of a solve, ``StokesSolution``.
- ``system``: the saddle point of one set of element data (``SaddlePoint``), its V-cycle
  and pressure scaling (``pressure_scaling``), and ``residual_forces``.
- ``preconditioner``: ``BlockPreconditioner`` (``block_preconditioner``), for GMRES on
  operators near the saddle point.
- ``solve``: ``solve_stokes``.
"""

from .preconditioner import BlockPreconditioner, block_preconditioner
from .saddle_solvers import BlockMINRES, SchurComplementCG
from .settings import StokesSettings, StokesSolution
from .solve import solve_stokes
from .system import SaddlePoint, pressure_scaling, residual_forces

__all__ = [
    "BlockMINRES",
    "BlockPreconditioner",
    "SaddlePoint",
    "SchurComplementCG",
    "StokesSettings",
    "StokesSolution",
    "block_preconditioner",
    "pressure_scaling",
    "residual_forces",
    "solve_stokes",
]
