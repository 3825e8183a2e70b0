"""The seed scenario (model.md section 7): a soil square that fails under its own weight on
a slope, flows as a Bingham mud and stops against an elastic obstacle.

- ``parameters``: ``MudflowParameters``, every number of the scenario with its range;
- ``scenario``: ``mudflow(parameters)`` builds the model and its initial state;
- ``stepping``: ``advance``, the model's time loop with the mudflow's schedule (the
  gravity ramp, then the flow), records and rest test;
- ``run``: ``run_mudflow(parameters, out)``, a run that writes a directory (progress,
  checkpoints, resume, tables, figures);
- ``table``: the run's rows, one per step, from the steps' records (``COLUMNS``, ``UNITS``);
- ``summary``: how a run ended (closing figures, initiation, contact and rest times, drift);
- ``gradients``: ``simulate`` and ``obstacle_force``, outputs differentiable in ``eta``,
  ``s_o`` and ``C_f``;
- ``studies``: the seed's parameter studies;
- ``figures``: the run's and the studies' figures (imports matplotlib, so it is not
  imported here).
"""

from .gradients import (
    MaterialParameters,
    Result,
    Switches,
    count_switches,
    default_checkpoint_every,
    obstacle_force,
    simulate,
)
from .parameters import MudflowParameters, ParameterError
from .run import ProgressLine, RunError, run_mudflow
from .scenario import AIR, INITIAL_STATE_FIELDS, MATERIAL_NAMES, OBSTACLE, PHASE_NAMES, SOIL, Mudflow, mudflow
from .stepping import Observation, RestCriterion, SoilObserver, advance, observe, step_inputs
from .studies import STUDIES, run_study
from .summary import initiation, rest_time
from .table import COLUMNS

__all__ = [
    "AIR",
    "COLUMNS",
    "INITIAL_STATE_FIELDS",
    "MATERIAL_NAMES",
    "OBSTACLE",
    "PHASE_NAMES",
    "SOIL",
    "STUDIES",
    "MaterialParameters",
    "Mudflow",
    "MudflowParameters",
    "Observation",
    "ParameterError",
    "ProgressLine",
    "RestCriterion",
    "Result",
    "RunError",
    "SoilObserver",
    "Switches",
    "advance",
    "count_switches",
    "default_checkpoint_every",
    "initiation",
    "mudflow",
    "obstacle_force",
    "observe",
    "rest_time",
    "run_mudflow",
    "run_study",
    "simulate",
    "step_inputs",
]
