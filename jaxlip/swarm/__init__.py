"""Material points (the "particles" of FEMLIP): layout, materials, interpolation, advection
and population control.

A ``Swarm`` has a fixed ``capacity`` and an ``active`` mask, so every array keeps its shape
for a whole run (one compilation of the time step). Inactive slots hold stale copies and are
ignored everywhere; population control reuses them for new particles.

Where each function belongs in a time step (model.md section 2)::

    element, local, weights, _ = integration_points(mesh, swarm)   # quadrature
    ... Stokes solve -> nodal velocity; material update on particles ...
    swarm = advect(mesh, swarm, velocity, dt)                       # RK4, walls checked
    swarm, report = control_population(mesh, swarm, PopulationControl(per_side))

All functions are pure and jit-able (``Mesh`` and ``PopulationControl`` are static).
Advection is differentiable with respect to positions and velocity; population control is
a discrete operation (it chooses particles) and carries gradients only through the copied
values.

Modules: ``swarm`` (the particle arrays), ``layout`` (initial positions), ``regions``
(material assignment), ``interpolation`` (nodal fields at particles), ``advection``,
``integration`` (the particles as integration points) and ``population`` (counts per element,
population control).
"""

from .advection import ESCAPE_TOLERANCE, RUNGE_KUTTA, advect, box_text, escape_report, escaped_particles, raise_if_outside
from .integration import integration_points
from .interpolation import interpolate, interpolate_gradient, max_speed, particle_velocities
from .layout import jittered_layout, regular_layout, subcell_centres
from .population import SMALL_REFILL, PopulationControl, PopulationReport, control_population, particles_per_element
from .regions import Region, assign_material, half_plane, polygon, rectangle
from .swarm import PARTICLE_MASS, Swarm, create_swarm

__all__ = [
    "ESCAPE_TOLERANCE",
    "PARTICLE_MASS",
    "RUNGE_KUTTA",
    "SMALL_REFILL",
    "PopulationControl",
    "PopulationReport",
    "Region",
    "Swarm",
    "advect",
    "assign_material",
    "box_text",
    "control_population",
    "create_swarm",
    "escape_report",
    "escaped_particles",
    "half_plane",
    "integration_points",
    "interpolate",
    "interpolate_gradient",
    "jittered_layout",
    "max_speed",
    "particle_velocities",
    "particles_per_element",
    "polygon",
    "raise_if_outside",
    "rectangle",
    "regular_layout",
    "subcell_centres",
]
