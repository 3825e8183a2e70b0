"""The per-step physics of a time loop (``jaxlip.model``): the ``Physics`` interface and
what it returns (``PhysicsOutput``, with the solve's totals ``Loads``), and its two
implementations.

``BuoyantStokes`` (per-material viscosity and density, one linear Stokes solve) is enough
for Rayleigh-Taylor; ``FemlipPhysics`` wraps ``femlip.femlip_step`` (material laws, nonlinear
iterations, inertia), keeping the material states in ``swarm.fields``.
"""

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import operators
from .boundary import BoundaryConditions, reaction_forces
from .femlip import FemlipSettings, Materials, femlip_step
from .mesh import Mesh
from .stokes import StokesSettings, residual_forces, solve_stokes
from .swarm import PARTICLE_MASS, Swarm, integration_points, interpolate


class Loads(eqx.Module):
    """The totals of a solve, overall and per material: what a time loop records of it
    (``PhysicsOutput.loads``, then ``model.Series.loads`` per step)."""

    # [N/m] total body force int rho g dA of the solve; with inertia minus the rate of change
    # of momentum (the d'Alembert force), so that the reactions balance it in either case.
    body_force: Float[Array, "2"]
    material_area: Float[Array, " n_materials"]  # [m^2] sum of the integration weights per material
    material_flux: Float[Array, "n_materials 2"]  # [m^3/s per m] area integral of the velocity per material
    material_mass: Float[Array, " n_materials"]  # [kg/m] the particles' mass per material
    material_speed2: Float[Array, " n_materials"]  # [kg m/s^2] mass integral of |u|^2 per material
    material_moment: Float[Array, "n_materials 2"]  # [kg m per m] mass integral of the position at the end of the step


class PhysicsOutput(eqx.Module):
    """What the per-step physics returns."""

    velocity: Float[Array, "n_nodes 2"]  # [m/s]
    pressure: Float[Array, " n_elements"]  # [Pa]
    swarm: Swarm  # with updated per-particle fields (stress, ...), positions unchanged
    iterations: Int[Array, ""]  # solver iterations (outer Stokes or Picard)
    converged: Bool[Array, ""]
    residual: Float[Array, ""]  # relative residual of the (last) solve [-]
    reactions: Float[Array, "n_nodes 2"]  # [N/m] support forces at the fixed dofs, 0 elsewhere
    loads: Loads
    linear_converged: Bool[Array, ""] = True  # every Stokes solve met its tolerance
    material_converged: Bool[Array, ""] = True  # every local material solve (return map) converged
    # Linear solver work of the step: Newton's Krylov products with the Jacobian, all its
    # iterations together (0 where the solver does not count it: the fixed point)
    linear_iterations: Int[Array, ""] = 0


class Physics(eqx.Module):
    """Interface of the per-step physics: ``physics(mesh, swarm, element, local, weights,
    dt, velocity) -> PhysicsOutput``, with ``velocity`` the previous nodal velocity [m/s]
    (a first iterate) and ``dt`` [s] the step about to be taken (``dt_max`` where
    ``depends_on_dt`` is False)."""

    depends_on_dt: ClassVar[bool] = True

    @abc.abstractmethod
    def __call__(
        self,
        mesh: Mesh,
        swarm: Swarm,
        element: Int[Array, " capacity"],
        local: Float[Array, "capacity 2"],
        weights: Float[Array, " capacity"],
        dt: Float[Array, ""],
        velocity: Float[Array, "n_nodes 2"],
    ) -> PhysicsOutput:
        ...


def _loads(mesh, element, local, weights, material, mass, acceleration, velocity, n_materials, dt=0.0) -> Loads:
    """Of a solve with particle masses ``mass`` [kg/m] under the body force per unit mass
    ``acceleration`` [m/s^2] (n, 2): the total body force [N/m]; per material the
    integration area [m^2], the area integral of the velocity [m^3/s per m], the mass [kg/m]
    and the mass integral of the squared speed [kg m/s^2] (twice the kinetic energy per
    metre) and of the position [kg m] moved on by ``velocity`` over ``dt`` [s] (the end of
    the step, as the speed: minus the gravity's potential energy per metre, dotted with the
    gravity)."""
    total = jnp.sum(mass[:, None] * acceleration, axis=0)
    at_points = interpolate(mesh, velocity, element, local)

    def per_material(values):
        return jax.ops.segment_sum(values, material, num_segments=n_materials)

    return Loads(
        body_force=total,
        material_area=per_material(weights),
        material_flux=per_material(weights[:, None] * at_points),
        material_mass=per_material(mass),
        material_speed2=per_material(mass * jnp.sum(at_points**2, axis=1)),
        material_moment=per_material(mass[:, None] * (mesh.to_physical(element, local) + dt * at_points)),
    )


class BuoyantStokes(Physics):
    """Incompressible Stokes flow driven by buoyancy, material properties by material id.

    ``viscosity[m]`` [Pa s] and ``density[m]`` [kg/m^3] of material ``m``; body force
    ``density * gravity`` [N/m^3]. Instantaneous: ``dt`` and the particle fields are unused.
    """

    depends_on_dt: ClassVar[bool] = False

    bc: BoundaryConditions
    viscosity: Float[Array, " n_materials"]
    density: Float[Array, " n_materials"]
    gravity: Float[Array, "2"]  # [m/s^2]
    settings: StokesSettings = StokesSettings()

    def __call__(self, mesh, swarm, element, local, weights, dt, velocity):
        eta = self.viscosity[swarm.material]
        force_density = self.density[swarm.material][:, None] * self.gravity
        moments = operators.viscous_moments(mesh, element, local, weights, eta)
        force = operators.body_force(mesh, element, local, weights, force_density)
        solution = solve_stokes(mesh, self.bc, moments, force, settings=self.settings)
        reactions = reaction_forces(mesh, self.bc, residual_forces(mesh, self.bc, moments, force, solution))
        loads = _loads(
            mesh, element, local, weights, swarm.material, weights * self.density[swarm.material],
            jnp.broadcast_to(self.gravity, (swarm.capacity, 2)), solution.velocity, self.density.shape[0],
        )
        return PhysicsOutput(
            solution.velocity, solution.pressure, swarm, solution.outer_iterations, solution.converged,
            solution.momentum_residual, reactions, loads,
        )


MATERIAL_STATE = "material_state"  # key of the batched MaterialState in Swarm.fields
PARTICLE_VELOCITY = "velocity"  # key of the particles' velocity [m/s] (n, 2) with inertia


class FemlipPhysics(Physics):
    """The nonlinear FEMLIP step (``femlip.femlip_step``) as the physics of a time loop.

    The swarm's ``fields`` must be a dict holding the particles' batched
    ``materials.state.MaterialState`` under ``MATERIAL_STATE`` and their masses [kg/m]
    under ``PARTICLE_MASS`` (:func:`particle_masses`); the swarm's material id selects the
    law: ``laws[m]`` with ``params[m]``. ``names`` (static, optional) names the materials by
    id, so that code reaches a law's parameters by name (:meth:`law_params`,
    :meth:`with_law_params`), not by slot. A point carries its mass (model.md section 6):
    the body force is ``sum_p m_p N_a(x_p) gravity``, whatever the integration weights of the
    point (the quadrature's, not its volume: an opening adds volume, never weight);
    ``gravity`` [m/s^2] is an array leaf, so a load ramp changes it without recompiling
    (``eqx.tree_at``). The previous step's velocity is the first Picard iterate. Inactive
    particles keep their old state.
    ``capacities`` (static, per law: None or the most particles of that law) lets an
    expensive law run on its own particles only (``femlip.Materials``).

    With ``inertia`` (static; model.md section 8) the momentum balance gains
    ``rho (u - u_old) / dt``: the particles carry their velocity under
    ``PARTICLE_VELOCITY``, the old momentum enters as a body force ``m_p u_old / dt``
    and the lumped mass ``sum_p m_p N_a`` over ``dt`` joins the velocity block (``solve_stokes``). After the
    step each particle takes the new nodal velocity at its position (PIC transfer: stable,
    but the projection onto the mesh smooths the velocity at every step, like a numerical
    viscosity; measured on a start-up layer, ``tests/test_inertia.py``, about
    ``0.02 h^2 / dt``). ``flip`` in [0, 1] blends in the FLIP update, the particle's old
    velocity plus the change of the nodal velocity over the step (the old nodal velocity
    being the mass projection of the particles'): ``flip = 1`` does not smooth, but keeps
    the particles' sub-element noise, which the mesh does not see; the smoothing left is
    about ``(1 - flip)`` times PIC's.
    """

    bc: BoundaryConditions
    laws: tuple = eqx.field(static=True)
    params: tuple
    gravity: Float[Array, "2"]
    settings: FemlipSettings = FemlipSettings()
    capacities: tuple | None = eqx.field(static=True, default=None)
    inertia: bool = eqx.field(static=True, default=False)
    flip: float = 0.0
    names: tuple[str, ...] = eqx.field(static=True, default=())

    def __check_init__(self):
        if isinstance(self.flip, (int, float)) and not 0.0 <= self.flip <= 1.0:
            raise ValueError(f"FemlipPhysics: flip = {self.flip!r} must lie in [0, 1]")
        if self.names and (len(self.names) != len(self.laws) or len(set(self.names)) != len(self.names)):
            raise ValueError(f"FemlipPhysics: names = {self.names!r} must name each of the {len(self.laws)} laws once")

    def material_id(self, name: str) -> int:
        """The id of the material called ``name``."""
        if name not in self.names:
            known = ", ".join(map(repr, self.names)) if self.names else "none (this physics has no names)"
            raise ValueError(f"FemlipPhysics: no material is called {name!r}; the materials are {known}")
        return self.names.index(name)

    def law_params(self, name: str):
        """The parameters of the law of the material called ``name``."""
        return self.params[self.material_id(name)]

    def with_law_params(self, name: str, params) -> "FemlipPhysics":
        """This physics with the law parameters of the material called ``name`` replaced
        (tracers allowed)."""
        return eqx.tree_at(lambda physics: physics.params[self.material_id(name)], self, params)

    def step_problem(self, mesh, swarm, element, local, weights, dt) -> tuple:
        """The swarm's part of ``femlip_step`` over ``dt`` [s]: ``(materials, old states,
        nodal body force [N/m] (n_nodes, 2), inertia [kg/(m s)] or None)``. The physics
        solves ``femlip_step(mesh, bc, element, local, weights, materials, states,
        body_force, dt, settings, velocity, inertia)`` with them; a study of the nonlinear
        step can too."""
        needed = (MATERIAL_STATE, PARTICLE_MASS) + ((PARTICLE_VELOCITY,) if self.inertia else ())
        if not isinstance(swarm.fields, dict) or any(key not in swarm.fields for key in needed):
            raise ValueError(f"FemlipPhysics: swarm.fields must be a dict with the keys {needed}")
        old = swarm.fields[MATERIAL_STATE]
        materials = Materials(
            self.laws,
            self.params,
            swarm.material if len(self.laws) > 1 else None,
            capacities=self.capacities,
            active=swarm.active,
        )
        mass, acceleration = _masses(swarm), self._acceleration(swarm, dt)
        inertia = None
        if self.inertia:
            inertia = operators.lumped_mass(mesh, element, local, mass, jnp.ones_like(mass)) / dt
        return materials, old, operators.body_force(mesh, element, local, mass, acceleration), inertia

    def _acceleration(self, swarm, dt) -> Float[Array, "capacity 2"]:
        """The body force per unit mass [m/s^2]: gravity, with inertia plus the old velocity
        over ``dt`` (the old momentum's share of the right-hand side)."""
        acceleration = jnp.broadcast_to(self.gravity, (swarm.capacity, 2))
        return acceleration + swarm.fields[PARTICLE_VELOCITY] / dt if self.inertia else acceleration

    def __call__(self, mesh, swarm, element, local, weights, dt, velocity):
        materials, old, body_force, inertia = self.step_problem(mesh, swarm, element, local, weights, dt)
        states, solution, diagnostics = femlip_step(
            mesh, self.bc, element, local, weights, materials, old, body_force, dt, self.settings, velocity, inertia
        )
        mass, acceleration = _masses(swarm), self._acceleration(swarm, dt)
        active = swarm.active
        states = jax.tree.map(
            lambda new, previous: jnp.where(active.reshape(-1, *([1] * (new.ndim - 1))), new, previous), states, old
        )
        fields = {**swarm.fields, MATERIAL_STATE: states}
        if self.inertia:
            old_velocity = swarm.fields[PARTICLE_VELOCITY]
            new_velocity = interpolate(mesh, solution.velocity, element, local)
            if not (isinstance(self.flip, (int, float)) and self.flip == 0):
                change = solution.velocity - _projected(mesh, element, local, mass, old_velocity)
                flip_velocity = old_velocity + interpolate(mesh, change, element, local)
                new_velocity = self.flip * flip_velocity + (1.0 - self.flip) * new_velocity
            fields[PARTICLE_VELOCITY] = jnp.where(active[:, None], new_velocity, old_velocity)
        swarm = eqx.tree_at(lambda s: s.fields, swarm, fields)
        loads = _loads(
            mesh, element, local, weights, swarm.material, mass, acceleration, solution.velocity,
            len(self.laws), dt,
        )
        if self.inertia:
            new_momentum = operators.apply_lumped_mass(mesh, inertia, mesh.to_grid(solution.velocity))
            loads = dataclasses.replace(loads, body_force=loads.body_force - jnp.sum(new_momentum, axis=(0, 1)))
        return PhysicsOutput(
            solution.velocity, solution.pressure, swarm, diagnostics.iterations, diagnostics.converged,
            diagnostics.residual, diagnostics.reactions, loads, diagnostics.stokes_converged,
            diagnostics.material_converged,
            0 if diagnostics.newton is None else diagnostics.newton.linear_products,
        )


def _projected(mesh, element, local, mass, values: Float[Array, "n 2"]) -> Float[Array, "n_nodes 2"]:
    """Lumped-mass projection of particle vectors onto the nodes (0 where no mass is), for
    particle masses ``mass`` [kg/m]."""
    nodal_mass = operators.body_force(mesh, element, local, mass, jnp.ones_like(values))
    momentum = operators.body_force(mesh, element, local, mass, values)
    return jnp.where(nodal_mass > 0, momentum / jnp.where(nodal_mass > 0, nodal_mass, 1.0), 0.0)


def _masses(swarm: Swarm) -> Float[Array, " capacity"]:
    """The active particles' masses [kg/m], 0 at inactive slots (which hold stale copies)."""
    return jnp.where(swarm.active, swarm.fields[PARTICLE_MASS], 0.0)


def particle_masses(mesh: Mesh, swarm: Swarm, density: Float[Array, " n_materials"]) -> Float[Array, " capacity"]:
    """The masses [kg/m] of particles of ``density[material]`` [kg/m^3] that fill their
    integration weights (``swarm.integration_points``) at the start of a run: the
    ``PARTICLE_MASS`` field :class:`FemlipPhysics` needs (0 at inactive slots)."""
    _, _, weights, _ = integration_points(mesh, swarm)
    return jnp.where(swarm.active, weights * jnp.asarray(density)[swarm.material], 0.0)
