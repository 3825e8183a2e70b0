"""One nonlinear FEMLIP step on a fixed particle set: Stokes solve <-> material update.

Data flow of one iteration (design.md), for a nodal velocity ``u``:

    u -> velocity gradient at the particles -> strain increment ``D dt`` and spin ``W dt``
      -> law update (every particle, from the OLD state of the step) -> MaterialInfo
      -> element data (viscosity moments, compressibility, forces) -> Stokes solve -> u'

The step is the fixed point ``u = T(u)`` of this map (Picard iterations).

The solver is an object with its own tolerances: ``FemlipSettings(solver=FixedPoint(...))``
(default, with ``Anderson`` acceleration) or Newton's method,
``FemlipSettings(solver=Newton(...))`` (opt-in; ``newton``), which solves the same
discrete step, ``R(u, p) = 0`` for the Stokes residual with the element data at ``u`` (the
fixed point of the map above), by exact Jacobians through the laws, GMRES preconditioned
by the Stokes solve's blocks, and a line search with a Picard fallback.

Modules, each importing only those listed before it:

- ``settings``: the laws per particle (``Materials``), ``FemlipSettings``, the solvers
  ``FixedPoint`` (with ``Anderson``) and ``Newton``, the linearisation ``Secant``; the
  diagnostics ``StepDiagnostics`` and ``NewtonStats``.
- ``assembly``: the step's data (``Problem``), the law response to a velocity and its
  secant linearisation, the element data of the Stokes solve (``System``),
  that solve and the nonlinear momentum residual.
- ``fixed_point``: the Picard and Anderson iterations of ``T``, their stall test and the
  implicit gradient of the converged velocity (``FIXED_POINT``).
- ``newton``: Newton's method for the same step.
- ``step``: ``femlip_step``, which runs either and returns the new states, the Stokes
  solution and ``StepDiagnostics``.
"""

from .assembly import velocity_gradient
from .fixed_point import FIXED_POINT
from .settings import (
    Anderson,
    FemlipSettings,
    FixedPoint,
    Materials,
    Newton,
    NewtonStats,
    Secant,
    StepDiagnostics,
)
from .step import femlip_step

__all__ = [
    "FIXED_POINT",
    "Anderson",
    "FemlipSettings",
    "FixedPoint",
    "Materials",
    "Newton",
    "NewtonStats",
    "Secant",
    "StepDiagnostics",
    "femlip_step",
    "velocity_gradient",
]
