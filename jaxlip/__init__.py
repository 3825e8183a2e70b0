"""jaxlip: a differentiable FEMLIP solver in JAX.

Importing the package switches JAX to float64: the solvers, tolerances and gradient
tests assume double precision, so users never have to set ``jax_enable_x64`` themselves.
On Linux with glibc it also lets the C allocator keep freed memory (``jaxlip._allocator``:
compiled programs otherwise page-fault their temporaries in afresh on every call;
``JAXLIP_MALLOC_TOP_PAD=0`` turns this off).

The names below are the public API; the modules hold the rest. ``jaxlip.mudflow`` is the
seed scenario (parameters, runs, gradients, studies), ``jaxlip.scenarios`` the generic
cases (analytic Stokes benchmarks, Rayleigh-Taylor). Figures (``jaxlip.plot``,
``jaxlip.mudflow.figures``) import matplotlib and are left out here.
"""

import jax

from . import _allocator

jax.config.update("jax_enable_x64", True)
_allocator.keep_freed_memory(_allocator.top_pad_from_environment())

# Before the imports below: jaxlip.mudflow.run records it in every run's parameters.
__version__ = "0.1.0"

# After the float64 switch, so that arrays made at import time are float64.
from . import materials, mudflow  # noqa: E402
from .boundary import BoundaryConditions  # noqa: E402
from .femlip import Anderson, FemlipSettings, FixedPoint, Newton, Secant, femlip_step  # noqa: E402
from .io import resume, save_checkpoint, write_series, write_snapshot  # noqa: E402
from .materials.bingham import BinghamParams  # noqa: E402
from .materials.elasticity import ElasticParams  # noqa: E402
from .materials.maxwell import MaxwellParams  # noqa: E402
from .materials.plasol import PlasolParams  # noqa: E402
from .materials.state import MaterialState  # noqa: E402
from .materials.transition import TransitionParams  # noqa: E402
from .materials.viscous import ViscousParams  # noqa: E402
from .mesh import Mesh  # noqa: E402
from .model import Model, Schedule, State, advance, initial_state, run  # noqa: E402
from .physics import FemlipPhysics  # noqa: E402
from .mudflow import MaterialParameters, MudflowParameters, obstacle_force, run_mudflow, simulate  # noqa: E402
from .stokes import BlockMINRES, SchurComplementCG, StokesSettings, solve_stokes  # noqa: E402
from .swarm import PopulationControl, Swarm, assign_material, create_swarm, rectangle, regular_layout  # noqa: E402

__all__ = [
    "Anderson",
    "BinghamParams",
    "BlockMINRES",
    "BoundaryConditions",
    "ElasticParams",
    "FemlipPhysics",
    "FemlipSettings",
    "FixedPoint",
    "MaterialParameters",
    "MaterialState",
    "MaxwellParams",
    "Mesh",
    "Model",
    "MudflowParameters",
    "Newton",
    "PlasolParams",
    "PopulationControl",
    "Schedule",
    "SchurComplementCG",
    "Secant",
    "State",
    "StokesSettings",
    "Swarm",
    "TransitionParams",
    "ViscousParams",
    "__version__",
    "advance",
    "assign_material",
    "create_swarm",
    "femlip_step",
    "initial_state",
    "materials",
    "mudflow",
    "obstacle_force",
    "rectangle",
    "regular_layout",
    "resume",
    "run",
    "run_mudflow",
    "save_checkpoint",
    "simulate",
    "solve_stokes",
    "write_series",
    "write_snapshot",
]
