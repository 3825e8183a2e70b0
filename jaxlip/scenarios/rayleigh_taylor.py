"""Isoviscous Rayleigh-Taylor instability, van Keken et al. 1997 (JGR 102:22477) case 1a.

Dimensionless: box ``0.9142 x 1``, a light layer (material 1, density 0) below
``y = 0.2 + 0.02 cos(pi x / 0.9142)`` under a dense one (material 0, density 1), both of
viscosity 1, gravity ``(0, -1)`` (buoyancy number 1); no slip on top and bottom, free slip
on the sides. Published: first peak of v_rms 0.003091 at t = 208.99.
"""

import jax.numpy as jnp
import numpy as np

from ..boundary import BoundaryConditions
from ..mesh import Mesh
from ..model import Model, State, initial_state
from ..physics import BuoyantStokes
from ..stokes import SchurComplementCG, StokesSettings
from ..swarm import PopulationControl, create_swarm, regular_layout

WIDTH = 0.9142  # aspect ratio of the box (height 1)
PEAK_V_RMS = 0.003091  # van Keken et al. 1997, case 1a
PEAK_TIME = 208.99


def interface_height(x):
    """Initial interface ``y(x)`` between the light (below) and dense layers."""
    return 0.2 + 0.02 * jnp.cos(jnp.pi * x / WIDTH)


def rayleigh_taylor(
    nx: int = 48,
    ny: int = 48,
    per_side: int = 4,
    courant: float = 0.5,
    dt_max: float = 2.0,
    advection: str = "rk2",
    settings: StokesSettings = StokesSettings(solver=SchurComplementCG(rtol=1e-6, inner_rtol=1e-7), on_failure="flag"),
    capacity_factor: float = 1.25,
) -> tuple[Model, State]:
    """The case-1a ``Model`` and its initial ``State`` (``per_side**2`` particles per element).

    The default solver tolerances are looser than ``StokesSettings()``: v_rms needs 3
    digits, and the step count dominates the run time. A failed solve is flagged in
    ``Series.converged`` rather than raised from inside the scanned chunk.

    ``capacity_factor``: particle slots per initial particle (``swarm.create_swarm``).
    Every slot, active or not, is located, weighed and moved each step, so idle room costs
    time (a step's particle functions at 1.25 against 2.0: docs/performance.md).
    Population control keeps the count near the initial one here: over the run to t = 200
    the active count rose by at most 0.4% (72 x 48 x 16: 55296 -> 55505; x 36: 124416 ->
    124449; 256 x 256 x 16 to t = 192: 1048576 -> 1050855).
    A shortfall would show as ``Series.n_still_starved`` > 0.
    """
    mesh = Mesh(nx, ny, WIDTH, 1.0)
    bc = BoundaryConditions.none(mesh).no_slip(mesh, "bottom", "top").free_slip(mesh, "left", "right")
    positions = regular_layout(mesh, per_side)
    material = (positions[:, 1] < interface_height(positions[:, 0])).astype(jnp.int32)
    physics = BuoyantStokes(
        bc=bc,
        viscosity=jnp.array([1.0, 1.0]),
        density=jnp.array([1.0, 0.0]),
        gravity=jnp.array([0.0, -1.0]),
        settings=settings,
    )
    model = Model(mesh, physics, PopulationControl(per_side), courant, dt_max, advection)
    return model, initial_state(model, create_swarm(positions, material, capacity_factor=capacity_factor))


def first_peak(time: np.ndarray, v_rms: np.ndarray) -> tuple[float, float]:
    """Time and value of the first local maximum of a sampled v_rms, refined by the
    parabola through the sample at the maximum and its two neighbours."""
    rising = np.flatnonzero((v_rms[1:-1] >= v_rms[:-2]) & (v_rms[1:-1] > v_rms[2:]))
    if rising.size == 0:
        raise ValueError("first_peak: v_rms has no interior maximum yet (run longer)")
    k = rising[0] + 1
    coefficients = np.polyfit(time[k - 1 : k + 2], v_rms[k - 1 : k + 2], 2)
    t_peak = -coefficients[1] / (2.0 * coefficients[0])
    return float(t_peak), float(np.polyval(coefficients, t_peak))
