"""Boundary-value problems solved through the FEMLIP step against closed-form limit loads.

Rigid smooth strip footing on a weightless cohesive layer (Prandtl 1920): pressed into the
layer at a prescribed speed, the mean footing pressure rises and levels off at the limit
pressure ``q_lim = (2 + pi) k``, ``k`` the yield stress in pure shear (the same for a
smooth and a rough footing on a weightless layer). Half the problem is solved: the axis of
symmetry is the left wall (free slip), the footing the first ``B/2`` of the top, where only
the vertical velocity is prescribed (smooth: no shear traction), the rest of the top is
traction free, the bottom (depth ``B``) is fixed and the right wall (``2 B`` from the axis)
slides. The Prandtl mechanism (depth ``B / sqrt(2)``, surface extent ``1.5 B`` from the
axis) fits inside. The pressure is the vertical reaction of the footing's prescribed dofs
(``StepDiagnostics.reactions``) over ``B/2``.

Plasol with ``phi -> 0`` and ``psi = 0`` (no hardening) is von Mises: the Lode factor
tends to a constant (``r_c / r_e -> 1``, ``b -> 0``) and ``F = II + m I - 3 m C / tan(phi)``
with ``3 m C / tan(phi) -> 2 C / sqrt(3)``: matched to Tresca on the compression meridian,
so ``k = 2 C / sqrt(3)`` in plane strain (at collapse the elastic rates vanish, the
isochoric plastic flow has ``d_zz = 0`` and the deviator is pure shear, ``II = k``), not
``C``. With ``phi = 1e-3 deg`` the friction left changes ``k`` by ``r_c |I| < 1.2e-4 C``.

The elastic-Bingham body of the FLUID state (model.md section 6) yields at ``II = s_o``, so
``k = s_o``: pushed slowly (``eta v / (B/2) = 1e-4 s_o``) its footing pressure levels off
at ``(2 + pi) s_o``.

A Bingham deposit slumped to rest on a flat bed against the thin-layer profile of Coussot
et al. (1996) closes the file (slow).
"""

import functools
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip.boundary import BoundaryConditions
from jaxlip.femlip import FemlipSettings, FixedPoint, Materials, femlip_step
from jaxlip.materials import bingham, plasol
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.plasol import PlasolParams
from jaxlip.mesh import Mesh
from particles import regular_particles, virgin_states

HALF_WIDTH = 1.0  # B / 2 [m]
COHESION = 1e4  # C [Pa]
ELASTIC = ElasticParams(youngs_modulus=1e7, poisson_ratio=0.45)  # E / C = 1000
FRICTION = 1e-3  # phi [deg]: Plasol needs phi > 0
SPEED = 1.0  # footing speed [m/s]; the law is rate independent, dt sets the increment
# Cumulative settlements over B/2 [-]: the first still below collapse (0.77 q_lim
# measured), the last two on the plateau.
SETTLEMENTS = (0.004, 0.016, 0.04, 0.08)
PER_SIDE = 2  # 3 x 3 particles per element moved the coarse plateau by +0.4%

PRANDTL = (2.0 + math.pi) * 2.0 * COHESION / math.sqrt(3.0)  # q_lim of the soil [Pa]
YIELD_STRESS = COHESION  # s_o of the mud [Pa]

SOIL = PlasolParams(
    elastic=ELASTIC,
    phi_c0=FRICTION, phi_cf=FRICTION, phi_e0=FRICTION, phi_ef=FRICTION,
    psi_cf=0.0, psi_ef=0.0,
    cohesion_0=COHESION, cohesion_f=COHESION,
)


MUD = (ELASTIC, BinghamParams(viscosity=1.0, yield_stress=YIELD_STRESS))  # eta [Pa s]


def _mud(params, state, strain_increment, dt, rotation=0.0):
    """The FLUID state's law with tension allowed: the test is of the shear yield alone."""
    elastic, fluid = params
    return bingham.elastic_bingham_update(
        elastic, fluid, state, strain_increment, dt, rotation, tensile_strength=jnp.inf
    )


LAWS = {"soil": (plasol.update, SOIL), "mud": (_mud, MUD)}


@functools.lru_cache(maxsize=None)
def footing_pressures(per_half_width: int, law: str = "soil") -> np.ndarray:
    """Mean footing pressure [Pa] after each of ``SETTLEMENTS``, with ``per_half_width``
    elements under the half footing (mesh ``4 n x 2 n``, ``h = B / (2 n)``) and the
    material ``LAWS[law]``."""
    n = per_half_width
    mesh = Mesh(4 * n, 2 * n, lx=4 * HALF_WIDTH, ly=2 * HALF_WIDTH)
    footing = mesh.nodes_in_box(0.0, HALF_WIDTH, mesh.ly, mesh.ly)
    bc = (
        BoundaryConditions.none(mesh)
        .free_slip(mesh, "left", "right")
        .no_slip(mesh, "bottom")
        .fix(footing, 1, -SPEED)
    )
    element, local, weights = regular_particles(mesh, PER_SIDE)
    update, params = LAWS[law]
    materials = Materials((update,), (params,))
    body = jnp.zeros((mesh.n_nodes, 2))  # weightless
    settings = FemlipSettings(solver=FixedPoint(max_iterations=400), on_failure="flag")

    @eqx.filter_jit
    def step(states, dt):
        return femlip_step(mesh, bc, element, local, weights, materials, states, body, dt, settings)

    states = virgin_states(element.shape[0])
    pressures = []
    for increment in np.diff((0.0,) + SETTLEMENTS):
        states, _, diagnostics = step(states, jnp.asarray(increment * HALF_WIDTH / SPEED))
        assert bool(diagnostics.converged), (n, increment, int(diagnostics.iterations))
        # The reaction is the force of the footing on the soil: downwards.
        pressures.append(-float(jnp.sum(diagnostics.reactions[footing, 1])) / HALF_WIDTH)
    return np.asarray(pressures)


# Slow: one to two minutes of compilation; the Bingham footing below checks Prandtl's pressure in the default suite.
@pytest.mark.slow
def test_strip_footing_on_a_cohesive_layer_levels_off_at_the_prandtl_pressure():
    """16 x 8 elements (4 under the half footing, ``h = B/8``), 2 x 2 particles each.

    Measured (2026-12-19): ``q / q_lim`` = 0.773, 1.0698, 1.0732, 1.0734 at the four
    settlements; the plateau moves by 2e-4 ``q_lim`` over the last two. The excess, 7.3%,
    is the discretisation's (first order in ``h``: 3.8% at ``h = B/16``, slow test below),
    as expected of the footing's edge node, whose load spreads half an element beyond ``B/2``.
    Tolerance 9%: the measured error with a quarter of it as margin. A Tresca reading of
    the cohesion (``k = C``) would give 1.24; doubling the cohesion inside the law gave
    0.92, 1.98, 2.14, 2.15, and the law without its return map 0.93, 3.7, 9.3, 18.5.
    46 s on a loaded 2-core machine, most of it compilation.
    """
    q = footing_pressures(4) / PRANDTL
    assert q[0] < 0.9, q  # still contained plastic flow
    assert np.all(np.diff(q) > -1e-6), q  # displacement control: no softening in the law
    assert abs(q[-1] - q[-2]) < 1e-3, q  # collapse: the pressure no longer rises
    assert abs(q[-1] - 1.0) < 0.09, q


def test_strip_footing_on_bingham_mud_levels_off_at_prandtl_with_the_yield_stress():
    """16 x 8 elements, 2 x 2 particles each, as the soil above.

    Measured (2026-12-19): ``q / ((2 + pi) s_o)`` = 0.828, 1.0711, 1.0735, 1.0737: the soil's
    plateau to 3e-4, as it should be with ``k = s_o`` here and ``2 C / sqrt(3)`` there.
    Tolerance 9% as for the soil. A yield stress taken as ``sqrt(3) k`` (von Mises in
    ``q``) would give 0.62; doubling ``s_o`` inside the law gave 1.06, 2.04, 2.14, 2.15.
    19 s after the soil's test (30 s alone), on a loaded 2-core machine.
    """
    q = footing_pressures(4, "mud") / ((2.0 + math.pi) * YIELD_STRESS)
    assert q[0] < 0.9, q
    assert np.all(np.diff(q) > -1e-6), q
    assert abs(q[-1] - q[-2]) < 1e-3, q
    assert abs(q[-1] - 1.0) < 0.09, q


@pytest.mark.slow
def test_strip_footing_pressure_converges_to_prandtl_under_mesh_refinement():
    """``h = B/8`` (16 x 8) and ``h = B/16`` (32 x 16), 2 x 2 particles per element.

    Measured (2026-12-19): plateau ``q / q_lim - 1`` = +0.0734 and +0.0376 (ratio 1.95:
    first order), the first-order extrapolation ``2 q_fine - q_coarse`` 1.0017 ``q_lim``.
    Tolerances: ratio in [1.5, 2.5], extrapolation within 0.5%, fine error below 4.5%.
    2 min of CPU, 5.5 min wall on a loaded 2-core machine: the fine steps take up to 210
    Picard iterations on the plateau.
    """
    coarse, fine = footing_pressures(4)[-1] / PRANDTL, footing_pressures(8)[-1] / PRANDTL
    assert abs(fine - 1.0) < 0.045, (coarse, fine)
    assert 1.5 < (coarse - 1.0) / (fine - 1.0) < 2.5, (coarse, fine)
    assert abs(2.0 * fine - coarse - 1.0) < 5e-3, (coarse, fine)


# Arrested deposit (validation.md, Coussot et al. 1996): a 0.8 m x 0.6 m column of mud
# (FLUID from the start, s_o = 500 Pa, eta = 150 Pa s, rho g = 16 kN/m^3) against the left
# wall slumps over a flat no-slip bed, with inertia, until the scenario's rest test stops it.
# The bed is no slip, not the scenario's frictionless slope: the thin-layer balance behind
# the front, rho g h dh/dx = -tau_c at the bed, needs the bed to carry the shear.
DEPOSIT = dict(
    nx=36, ny=12, length=3.6, height=1.2, particles_per_side=3, slope=0.0, obstacle=False,
    soil_length=0.8, soil_height=0.6, so=500.0, fluid_from_start=True, t_end=6.0,
    gravity_steps=5, ramp_dt=0.01, dt_max=0.02, nonlinear_solver="newton",
)
DEPOSIT_BIN = 0.1  # width of the columns the surface height is read in [m], one element
DEPOSIT_LAYERS = 2  # elements the profile spans at least where it is compared


def _deposit_at_rest(**changes):
    """Soil particle positions [m] once the deposit is at rest, and the scenario's parameters."""
    from jaxlip.mudflow import SOIL, MudflowParameters, advance, mudflow, step_inputs

    p = MudflowParameters(**(DEPOSIT | changes))
    scenario = mudflow(p)
    mesh = scenario.model.mesh
    bed = BoundaryConditions.none(mesh).no_slip(mesh, "left", "bottom").free_slip(mesh, "right")
    scenario = eqx.tree_at(lambda s: s.model.physics.bc, scenario, bed)
    run = eqx.filter_jit(advance)
    state, quiet, first, chunk = scenario.state, 0.0, 0, 25
    while True:
        # The rest tally as a float64 array: a Python float would compile the chunk anew.
        tally = jnp.asarray(quiet, dtype=float)
        state, (series, observation, ran) = run(scenario, state, step_inputs(p, first, chunk, p.t_end), tally)
        ran = np.asarray(ran)
        done = int(ran.sum())
        assert bool(np.all(np.asarray(series.converged)[:done])), first
        first += chunk
        if done:
            quiet = float(np.asarray(observation.quiet_for)[done - 1])
        if done < chunk:
            break
    assert quiet >= p.rest_duration - 1e-9, "the deposit did not come to rest by t_end"
    swarm = state.swarm
    soil = np.asarray(swarm.active & (swarm.material == SOIL))
    return np.asarray(swarm.positions)[soil], p


@pytest.mark.slow
def test_bingham_deposit_at_rest_follows_the_coussot_thin_layer_profile():
    """``h = sqrt(2 s_o d / (rho g))`` at distance ``d`` behind the front (``tau_c = s_o``:
    the yield stress in simple shear, ``II = s_o``), read as the highest soil particle in
    each 0.1 m column whose centre is at most 1.7 m behind the front and where the profile
    is at least ``DEPOSIT_LAYERS`` elements thick (0.64 m behind the front at 36 x 12):
    nearer the front the deposit is too few elements thick for the thin-layer balance, and
    nearer the wall (front at about 2.2 m) the no-slip wall holds the mud up (+33% in the
    first column).

    Measured (2026-12-24, 36 x 12, h = 0.1 m, 3 x 3 particles per element, once at rest):
    the 10 columns 0.7 to 1.6 m behind the front +2.0% to +8.8%, mean +5.6%;
    with ``eta`` 0.1% lower or higher (the deposit's sensitivity) +0.9% to +7.9% (mean
    +4.5%) and -2.8% to +6.9% (mean +2.6%, 11 columns). The columns nearer the front (1.4 to
    1.9 elements thick) scatter under that 0.1%: the largest of them +11.6%, +18.6% and
    +22.7% in the three runs. They were compared too before 2026-12-24, against the 18%
    asked of every column (2026-12-19: at most +12.5%); commit 12f837d (each ramp increment
    lasts its 0.01 s) moved the run within that scatter and them beyond 18%. The front
    still creeps when the rest test stops the run: with a rest speed of 3 mm/s instead of
    1 cm/s it lies 1.7 cm further and the largest of those columns falls from +22.7% to
    +18.1% (the 10 columns behind them -0.7% to +8.0%, mean +3.9%). The highest
    particle lies below the surface by half a particle spacing (1.7 cm) and the highest of
    a sloping column sits at its upstream end (about +1 cm). The run takes 10 min on a
    loaded 2-core machine; one at 72 x 24 took 85 min beside other jobs (2026-12-24): front
    2.114 m, all 14 columns 0.36 to 1.66 m behind the front +3.0% to +14.2%, mean +7.4%, so
    the columns nearest the front (2.7 to 3.4 elements thick there) stay within 18%, while
    the mean offset is no smaller than at 36 x 12 (one run each). Tolerances: every column
    within 18%, the mean within 8%. Doubling ``s_o`` inside the elastic-Bingham law (the
    FLUID switch left as it is) gave a shorter deposit whose columns stood 1.82 to 2.16
    times the profile (2026-12-19).
    """
    xy, p = _deposit_at_rest()
    front = xy[:, 0].max()
    element_height = p.height / p.ny
    nearest = (DEPOSIT_LAYERS * element_height) ** 2 * p.unit_weight / (2.0 * p.so)  # [m] behind the front
    edges = np.arange(0.0, front, DEPOSIT_BIN)
    ratios = []
    for left in edges:
        behind = front - (left + DEPOSIT_BIN / 2)
        if not nearest <= behind <= 1.7:
            continue
        column = (xy[:, 0] >= left) & (xy[:, 0] < left + DEPOSIT_BIN)
        ratios.append(xy[column, 1].max() / math.sqrt(2.0 * p.so * behind / p.unit_weight))
    ratios = np.asarray(ratios)
    assert ratios.size >= 9, ratios
    assert np.all(np.abs(ratios - 1.0) < 0.18), ratios
    assert abs(ratios.mean() - 1.0) < 0.08, ratios
