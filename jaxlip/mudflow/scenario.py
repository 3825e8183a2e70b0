"""The seed scenario (model.md section 7): a soil square that fails under its own weight on
a 27 degree slope, flows as a Bingham mud and stops against an elastic obstacle.

Frame aligned with the slope: x down the slope, y normal to it; gravity
``g (sin 27, -cos 27)``. Materials: ``AIR = 0`` (incompressible unless ``air_bulk_viscosity`` is set, near-inviscid,
weightless),
``SOIL = 1`` (Plasol -> second-order-work failure -> elastic-Bingham, ``materials.transition``),
``OBSTACLE = 2`` (linear elastic, weightless, its base nodes fixed).

Loading: gravity rises from 0 to ``gravity`` in ``gravity_steps`` equal increments, one
FEMLIP step of ``ramp_dt`` each (quasi-static: the elastic time step is then a numerical
parameter), then stays while the flow runs with a Courant-bounded step (bounded by the soil
and obstacle particles) until the soil is at rest or ``t_end``. Inertia is on unless
``quasi_static``. Time ``t`` is 0 at the end of the ramp and negative during it.

:func:`mudflow` builds the model and its initial state from ``MudflowParameters``
(:mod:`jaxlip.mudflow.parameters`); :mod:`jaxlip.mudflow.stepping` advances it.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ..boundary import BoundaryConditions
from ..femlip import Anderson, FemlipSettings, FixedPoint, Newton
from ..materials import maxwell, transition, viscous
from ..materials.bingham import BinghamParams
from ..materials.elasticity import ElasticParams
from ..materials.maxwell import MaxwellParams
from ..materials.plasol import PlasolParams
from ..materials.state import FLUID, SOLID, MaterialState
from ..materials.transition import TransitionParams
from ..materials.viscous import ViscousParams
from ..mesh import Mesh
from ..model import Model, State
from ..physics import MATERIAL_STATE, PARTICLE_VELOCITY, FemlipPhysics, particle_masses
from ..stokes import BlockMINRES, SchurComplementCG, StokesSettings
from ..swarm import PARTICLE_MASS, PopulationControl, assign_material, create_swarm, rectangle, regular_layout
from .parameters import MudflowParameters


AIR, SOIL, OBSTACLE = 0, 1, 2
MATERIAL_NAMES = ("air", "soil", "obstacle")
PHASE_NAMES = ("solid", "failed", "fluid", "rest")


class Tracking(eqx.Module):
    """Constants of the per-step observation."""

    obstacle_base: Float[Array, " n_nodes"]  # 1.0 at the obstacle's fixed base nodes
    point_p: Int[Array, ""]  # particle slot followed as P (obstacle's top upstream corner)
    point_p_prime: Int[Array, ""]  # particle slot followed as P' (its upstream base)
    p_initial_x: Float[Array, ""]  # [m]


class Mudflow(eqx.Module):
    """A built scenario: the model, its initial state and what a step records (its loads
    are the schedule's, :func:`jaxlip.mudflow.stepping.step_inputs`). It holds no Python
    numbers of the parameters, so scenarios that differ only in material parameters compile
    once."""

    model: Model
    state: State
    tracking: Tracking


def _array(value):
    # Parameters as arrays are traced, not compiled in: runs that differ only in them
    # (a study, a calibration) share one compilation, and they can be differentiated.
    return jnp.asarray(value, dtype=float)


def soil_law_params(p: MudflowParameters, eta=None, so=None, cf=None) -> TransitionParams:
    """The soil's transition-law parameters; ``eta``, ``so``, ``cf`` override ``p``'s (they
    may be tracers). ``C_0`` stays ``C_f / 5`` unless ``p.c0`` is given."""
    eta = p.eta if eta is None else eta
    so = p.so if so is None else so
    cf = p.cf if cf is None else cf
    c0 = cf / 5.0 if p.c0 is None else p.c0
    elastic = ElasticParams(youngs_modulus=_array(p.youngs_modulus), poisson_ratio=_array(p.poisson_ratio))
    plasol = PlasolParams(
        elastic=elastic,
        phi_c0=_array(p.phi_0),
        phi_cf=_array(p.phi_f),
        phi_e0=_array(p.phi_0),
        phi_ef=_array(p.phi_f),
        psi_cf=_array(p.psi_f),
        psi_ef=_array(p.psi_f),
        cohesion_0=_array(c0),
        cohesion_f=_array(cf),
        b_p=_array(p.b_p),
        b_c=_array(p.b_c),
        lode_exponent=_array(p.lode_exponent),
    )
    bingham = BinghamParams(viscosity=_array(eta), yield_stress=_array(so))
    return TransitionParams(
        plasol=plasol,
        bingham=bingham,
        d2w_threshold=_array(p.d2w_threshold),
        refluidize=jnp.asarray(p.refluidize),
        mud_tensile_strength=_array(p.mud_tensile_strength),
        apex_fluidises=jnp.asarray(p.apex_fluidises),
        smooth_width=p.smooth_width,
    )


# The parameters' solver names (``MudflowParameters.nonlinear_solver``, ``stokes_solver``,
# the command line's strings) become solver objects here and nowhere else.
def _nonlinear_solver(p: MudflowParameters) -> FixedPoint | Newton:
    if p.nonlinear_solver == "newton":
        # A Newton step that needs more than 40 iterations is failing: let the retry halve dt.
        return Newton(rtol=p.nonlinear_residual, max_iterations=p.iteration_limit)
    return FixedPoint(
        rtol=p.nonlinear_rtol,
        atol=p.nonlinear_atol,
        residual_rtol=p.nonlinear_residual,
        max_iterations=p.max_iterations,
        acceleration=Anderson(iterations=p.accelerated_iterations),
        stall_window=p.stall_window,
    )


def _stokes_solver(p: MudflowParameters) -> BlockMINRES | SchurComplementCG:
    if p.stokes_solver == "minres":
        # MINRES's test is on the preconditioned residual of the whole system; two orders
        # below stokes_rtol its velocities are as accurate as Schur CG's at stokes_rtol
        # (docs/stokes.md, "The mudflow's solves").
        return BlockMINRES(rtol=p.stokes_rtol / 100)
    return SchurComplementCG(rtol=p.stokes_rtol, inner_rtol=p.stokes_rtol / 10)


# The fields mudflow() builds the initial state from (mesh, particles and their materials,
# phases and fields, the clock of the ramp): a checkpoint holds a state built with them,
# which a run with other values cannot resume.
INITIAL_STATE_FIELDS = (
    "length", "height", "nx", "ny", "particles_per_side", "soil_x0", "soil_length", "soil_height", "obstacle",
    "obstacle_x0",
    "obstacle_x1", "obstacle_height", "fluid_from_start", "quasi_static", "gravity_steps", "ramp_dt",
)


def mudflow(parameters: MudflowParameters | None = None, **overrides) -> Mudflow:
    """Build the seed scenario; ``overrides`` replace fields of ``MudflowParameters``
    (e.g. ``mudflow(nx=36, ny=24, cf=15e3)``). Keep the parameters: :func:`step_inputs`
    and ``jaxlip.mudflow.run`` need them beside the returned ``Mudflow``."""
    p = dataclasses.replace(parameters or MudflowParameters(), **overrides)
    mesh = Mesh(p.nx, p.ny, p.length, p.height)
    walls = ("bottom", "right") if p.open_top else ("bottom", "right", "top")
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "left").free_slip(mesh, *walls)
    base = np.zeros(mesh.n_nodes)
    if p.obstacle:
        base_nodes = mesh.nodes_in_box(p.obstacle_x0, p.obstacle_x1, 0.0, 0.0)  # not empty (MudflowParameters checks)
        bc = bc.fix(base_nodes, (0, 1), 0.0)
        base[base_nodes] = 1.0

    positions = regular_layout(mesh, p.particles_per_side)
    rules = [(rectangle(p.soil_x0, p.soil_x0 + p.soil_length, 0.0, p.soil_height), SOIL)]
    if p.obstacle:
        rules.append((rectangle(p.obstacle_x0, p.obstacle_x1, 0.0, p.obstacle_height), OBSTACLE))
    material = assign_material(positions, rules, background=AIR)
    n = positions.shape[0]
    states = jax.vmap(lambda _: MaterialState.initial())(jnp.arange(n))
    if p.fluid_from_start:
        fluid = jnp.where(material == SOIL, FLUID, SOLID).astype(jnp.int32)
        states = eqx.tree_at(lambda s: (s.phase, s.failure), states, (fluid, (fluid == FLUID).astype(float)))
    fields = {MATERIAL_STATE: states}
    if p.inertia:
        fields[PARTICLE_VELOCITY] = jnp.zeros((n, 2))
    swarm = create_swarm(positions, material, fields={**fields, PARTICLE_MASS: jnp.zeros(n)}, capacity_factor=1.5)
    # Only the soil weighs (air and the obstacle are weightless, model.md 7).
    swarm = eqx.tree_at(
        lambda s: s.fields[PARTICLE_MASS], swarm, particle_masses(mesh, swarm, jnp.zeros(3).at[SOIL].set(p.density))
    )

    counts = np.bincount(np.asarray(material), minlength=3)
    laws = (viscous.update, transition.update, maxwell.update)
    params = (
        ViscousParams(
            viscosity=_array(p.air_viscosity),
            bulk_viscosity=_array(math.inf if p.air_bulk_viscosity is None else p.air_bulk_viscosity),
        ),
        soil_law_params(p),
        MaxwellParams(
            elastic=ElasticParams(
                youngs_modulus=_array(p.obstacle_youngs_modulus), poisson_ratio=_array(p.obstacle_poisson_ratio)
            )
        ),
    )
    # The soil's return map runs on the soil only (compacted to its capacity); population
    # control may grow the soil to twice its initial particle count before a step reports
    # the shortage (as an unconverged material update).
    capacities = (
        None,
        min(swarm.capacity, 2 * max(int(counts[SOIL]), 1)),
        min(swarm.capacity, 2 * max(int(counts[OBSTACLE]), 1)),
    )
    settings = FemlipSettings(
        solver=_nonlinear_solver(p),
        on_failure="flag",
        adjoint_rtol=p.adjoint_rtol,
        stokes=StokesSettings(solver=_stokes_solver(p), on_failure="flag"),
    )
    physics = FemlipPhysics(
        bc=bc,
        laws=laws,
        params=params,
        gravity=jnp.zeros(2),
        settings=settings,
        capacities=capacities,
        inertia=p.inertia,
        flip=_array(p.flip_fraction),
        names=MATERIAL_NAMES,
    )
    model = Model(
        mesh,
        physics,
        PopulationControl(p.particles_per_side),
        courant=jnp.asarray(p.courant, dtype=float),
        dt_max=jnp.asarray(p.dt_max, dtype=float),
        retries=p.retries,
        # Escapes are counted, not raised, so that the chunk's program holds no host
        # callback (the persistent compilation cache keeps it); the run names the particle.
        check_escapes=False,
        filler_materials=(AIR,),
        open_top=p.open_top,
    )
    zero = jnp.zeros((mesh.n_nodes, 2))
    state = State(
        swarm,
        zero,
        jnp.zeros(mesh.n_elements),
        # float64, not weak: a state read back from a checkpoint (strong) then runs the same
        # compiled chunk as a fresh one, and hits the same persistent cache entry.
        jnp.asarray(-p.gravity_steps * p.ramp_dt, dtype=float),
        jnp.zeros((), jnp.int32),
        jnp.zeros(()),
        zero,
    )
    tracking = _tracking(p, swarm, base)
    return Mudflow(model, state, tracking)


def _tracking(p: MudflowParameters, swarm, base) -> Tracking:
    positions = np.asarray(swarm.positions)
    obstacle = np.asarray(swarm.active & (swarm.material == OBSTACLE))

    def nearest(point):
        if not obstacle.any():
            return 0
        distance = np.linalg.norm(positions - np.asarray(point), axis=1)
        return int(np.argmin(np.where(obstacle, distance, np.inf)))

    p_slot = nearest((p.obstacle_x0, p.obstacle_height))
    return Tracking(
        obstacle_base=jnp.asarray(base),
        point_p=jnp.asarray(p_slot),
        point_p_prime=jnp.asarray(nearest((p.obstacle_x0, 0.0))),
        p_initial_x=jnp.asarray(positions[p_slot, 0]),
    )
