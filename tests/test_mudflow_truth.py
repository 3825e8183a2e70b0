"""The seed scenario (model.md section 7) against answers known without the code: an
elastic block held by the obstacle on the frictionless slope carries its weight along the
slope into the obstacle's base, and the air (model.md section 2) does not change that.

Slow (``python -m pytest -m slow tests/test_mudflow_truth.py``): the quasi-static step these
runs share compiles for one and a half to two and a half minutes on 2 cores, a program of its
own beside the inertial chunk of the default suite's mudflow tests."""

import math

import equinox as eqx
import numpy as np
import pytest

from jaxlip.mudflow import MudflowParameters, advance, mudflow, step_inputs

pytestmark = pytest.mark.slow

# A 0.4 m square that cannot fail (C_f = 1 GPa) against the obstacle's upstream face, in
# one quasi-static step at full gravity. On 18 x 12 (h = 0.2 m) the block and the obstacle
# (2.4 to 2.6 m, 0.6 m high) end on element boundaries. The scenario requires a gap between
# soil and obstacle; 1 nm assigns the same particles (4 per element side, the nearest 2.5 cm
# inside each face) as a block touching the face.
BLOCK = dict(
    nx=18, ny=12, cf=1e9, soil_length=0.4, soil_height=0.4, soil_x0=2.0 - 1e-9,
    obstacle_x0=2.4, obstacle_x1=2.6, obstacle_height=0.6,
    gravity_steps=1, ramp_dt=1e-3, t_end=1e-3, stop_at_rest=False, quasi_static=True,
    # Newton's last iterate leaves its residual in the balance of forces: solved tightly, the
    # balance below checks the reactions, not the tolerance.
    nonlinear_residual=1e-10,
)

# One compiled step for every run of this file: the air viscosity is a value, not a shape.
_advance = eqx.filter_jit(advance)


def _rest_against_the_obstacle(**changes):
    p = MudflowParameters(**(BLOCK | changes))
    scenario = mudflow(p)
    _, (series, observation, ran) = _advance(scenario, scenario.state, step_inputs(p, 0, 1, p.t_end))
    assert bool(np.asarray(ran)[0]) and bool(np.asarray(series.converged)[0])
    return p, observation


def test_the_obstacle_carries_the_weight_of_a_block_along_the_frictionless_slope():
    p, observation = _rest_against_the_obstacle()
    weight = p.unit_weight * p.soil_length * p.soil_height
    slope = math.radians(p.slope)
    force = np.asarray(observation.force)[0]
    # Nothing else holds the block along the slope: the base is frictionless, the wall is
    # 2 m away and obstacle and air are weightless. Measured 4.1e-5 relative (2026-12-19),
    # the share the 1e-2 Pa s air carries to the walls (a tenth with 1e-3 Pa s).
    assert force[0] == pytest.approx(weight * math.sin(slope), rel=2e-4)
    # Normal to the slope the block's downslope base corner is the obstacle's first fixed
    # base node, so the obstacle takes a share of the normal weight: 54% measured, the rest
    # on the free-slip base. It pushes the block up, and the two together carry all of it.
    assert -weight * math.cos(slope) < force[1] < 0.0
    assert float(np.asarray(observation.equilibrium)[0]) < 1e-10


def test_the_block_at_rest_does_not_depend_on_the_air_viscosity():
    # model.md section 2: the air's viscosity, 1e4 and 1e5 times below the mud's 150 Pa s,
    # is a numerical parameter. The difference in force and displacement (mean velocity of
    # the step times its dt) scales with it: measured 7.0e-5 relative at most (2026-12-19).
    _, thick = _rest_against_the_obstacle(air_viscosity=1e-2)
    _, thin = _rest_against_the_obstacle(air_viscosity=1e-3)
    for name in ("force", "mean_velocity"):
        a, b = np.asarray(getattr(thick, name))[0], np.asarray(getattr(thin, name))[0]
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=0.0, err_msg=name)
