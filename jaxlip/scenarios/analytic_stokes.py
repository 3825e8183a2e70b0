"""Stokes problems with an analytic solution (SolCx, SolKz): set-up and error norms.

``solution_fn(x, y) -> {"vx", "vy", "p", "eta", "fx", "fy"}`` is one of the NumPy
reference solutions (``solcx.analytic_solution``, ``solkz.analytic_solution``). The
material data are sampled at integration points, given either as particles (element,
local coordinates, weights) or, by default, as the 2 x 2 Gauss points of every element.
"""

from typing import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import fem, operators, quadrature
from ..boundary import BoundaryConditions
from ..mesh import Mesh

SolutionFn = Callable[[np.ndarray, np.ndarray], dict]


class StokesCase(eqx.Module):
    """Everything ``stokes.solve_stokes`` needs, plus the points the data came from."""

    mesh: Mesh
    bc: BoundaryConditions
    moments: Float[Array, "n_elements 6"]
    force: Float[Array, "n_nodes 2"]
    viscosity: Float[Array, " n"]
    density_force: Float[Array, "n 2"]


def free_slip_box(mesh: Mesh) -> BoundaryConditions:
    return BoundaryConditions.none(mesh).free_slip(mesh, "left", "right", "bottom", "top")


def build_case(mesh: Mesh, solution_fn: SolutionFn, points=None) -> StokesCase:
    """Sample viscosity and body force of ``solution_fn`` at ``points`` = (element, local, weights)."""
    element, local, weights = quadrature.gauss_points(mesh) if points is None else points
    xy = np.asarray(mesh.to_physical(element, local))
    exact = solution_fn(xy[:, 0], xy[:, 1])
    viscosity = jnp.asarray(exact["eta"])
    force_density = jnp.asarray(np.stack([exact["fx"], exact["fy"]], axis=-1))
    return StokesCase(
        mesh=mesh,
        bc=free_slip_box(mesh),
        moments=operators.viscous_moments(mesh, element, local, weights, viscosity),
        force=operators.body_force(mesh, element, local, weights, force_density),
        viscosity=viscosity,
        density_force=force_density,
    )


def _gauss_3x3(mesh: Mesh):
    g = np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
    gw = np.array([5.0, 8.0, 5.0]) / 9.0
    local = np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1).reshape(-1, 2)
    weights = np.outer(gw, gw).ravel() * mesh.element_area / 4.0
    element = np.repeat(np.arange(mesh.n_elements), local.shape[0])
    return element, np.tile(local, (mesh.n_elements, 1)), np.tile(weights, mesh.n_elements)


def l2_errors(
    mesh: Mesh, velocity: Float[Array, "n_nodes 2"], pressure: Float[Array, " n_elements"], solution_fn: SolutionFn
) -> tuple[float, float]:
    """``(||u_h - u||_L2, ||p_h - p||_L2)`` by 3 x 3 Gauss quadrature per element.

    The discrete pressure's mean is matched to the exact one first (pressure is defined
    up to a constant in a closed incompressible box).
    """
    element, local, weights = _gauss_3x3(mesh)
    xy = np.asarray(mesh.to_physical(jnp.asarray(element), jnp.asarray(local)))
    exact = solution_fn(xy[:, 0], xy[:, 1])
    nodes = np.asarray(mesh.element_nodes())[element]  # (n, 4)
    n = np.asarray(fem.shape_functions(jnp.asarray(local)))
    u_h = np.einsum("na,nak->nk", n, np.asarray(velocity)[nodes])
    du = u_h - np.stack([exact["vx"], exact["vy"]], axis=-1)
    p_h = np.asarray(pressure)[element]
    total = weights.sum()
    p_h = p_h - np.sum(weights * p_h) / total + np.sum(weights * exact["p"]) / total
    dp = p_h - exact["p"]
    return float(np.sqrt(np.sum(weights * np.sum(du**2, axis=-1)))), float(np.sqrt(np.sum(weights * dp**2)))
