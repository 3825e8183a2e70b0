"""Newton's method for the FEMLIP step (``jaxlip.femlip.newton``) against the fixed-point
iteration, closed forms and finite differences, on small meshes (3 x 3 particles per
element)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import operators
from jaxlip.boundary import BoundaryConditions
from jaxlip.femlip import FemlipSettings, FixedPoint, Materials, Newton, femlip_step, newton
from jaxlip.femlip.assembly import Problem
from jaxlip.materials import bingham, maxwell, transition, viscous
from jaxlip.materials.bingham import BinghamParams
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.maxwell import MaxwellParams
from jaxlip.materials.plasol import PlasolParams
from jaxlip.materials.state import FLUID, MaterialState
from jaxlip.materials.transition import TransitionParams
from jaxlip.materials.viscous import ViscousParams
from jaxlip.mesh import Mesh
from jaxlip.stokes import BlockMINRES, StokesSettings
from particles import regular_particles, virgin_states

PER_SIDE = 3


def _with_newton(settings: FemlipSettings, **options) -> FemlipSettings:
    return eqx.tree_at(lambda s: s.solver, settings, Newton(**options))


def _relative_difference(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def _history(diagnostics) -> np.ndarray:
    return np.asarray(diagnostics.newton.history[: int(diagnostics.iterations) + 1])


# Inclined Bingham layer (validation.md): gamma = 7.5 kN/m^3, mu = 50 Pa s, 27 degrees,
# H = 0.5 m, 4 elements along the periodic x, 32 across.
GAMMA, THETA, MU, DEPTH = 7.5e3, np.deg2rad(27.0), 50.0, 0.5


class Layer(eqx.Module):
    mesh: Mesh
    bc: BoundaryConditions
    element: jnp.ndarray
    local: jnp.ndarray
    weights: jnp.ndarray
    body: jnp.ndarray

    def step(self, settings, yield_stress, rate, regularisation="floor"):
        params = BinghamParams(
            viscosity=jnp.asarray(MU), yield_stress=yield_stress, regularisation_rate=rate,
            regularisation=regularisation,
        )
        materials = Materials((bingham.update,), (params,))
        states = virgin_states(self.element.shape[0])
        return femlip_step(
            self.mesh, self.bc, self.element, self.local, self.weights, materials, states, self.body, 1.0, settings
        )


def _layer() -> Layer:
    mesh = Mesh(4, 32, lx=4 * DEPTH / 32, ly=DEPTH)
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom").free_slip(mesh, "top")
    element, local, weights = regular_particles(mesh, PER_SIDE)
    body = jnp.tile(GAMMA * jnp.array([np.sin(THETA), -np.cos(THETA)]), (element.shape[0], 1))
    return Layer(mesh, bc, element, local, weights, operators.body_force(mesh, element, local, weights, body))


LAYER = _layer()
PICARD = FemlipSettings(solver=FixedPoint(acceleration=None), remove_pressure_mean=True, on_failure="flag")
layer_step = eqx.filter_jit(LAYER.step)


def test_layer_matches_the_fixed_point_iteration():
    # Secant Picard contracts by s_o / J at the plug edge: 51 iterations with the
    # regularisation rate e_r = 1 1/s, 1014 with the 1e-2 1/s of the closed form (measured
    # 2026-12-25). Newton is compared with it at e_r = 1 and with the closed form at 1e-2.
    yield_stress, loose = jnp.asarray(500.0), jnp.asarray(1.0)
    _, reference, reference_info = layer_step(PICARD, yield_stress, loose)
    _, solution, info = layer_step(_with_newton(PICARD), yield_stress, loose)
    assert bool(reference_info.converged) and bool(info.converged)
    # The solver object picks the method: only Newton's step reports Newton's statistics.
    assert reference_info.newton is None and info.newton is not None
    assert int(info.iterations) <= 4, _history(info)
    assert _relative_difference(solution.velocity, reference.velocity) < 1e-7
    _, solution, info = layer_step(_with_newton(PICARD), yield_stress, jnp.asarray(1e-2))
    assert bool(info.converged)
    assert int(info.iterations) <= 4, _history(info)
    surface = float(jnp.mean(solution.velocity[LAYER.mesh.boundary_nodes("top"), 0]))
    assert abs(surface / 4.2466 - 1) < 1e-2  # validation.md: 4.25 m/s


def test_layer_converges_quadratically_with_a_smooth_regularisation():
    # Papanastasiou's regularisation makes the law smooth, so Newton's convergence shows
    # its order (the floor's is piecewise linear and converges in four iterations).
    _, _, info = layer_step(
        _with_newton(PICARD, rtol=1e-9), jnp.asarray(500.0), jnp.asarray(0.05), "papanastasiou"
    )
    assert bool(info.converged)
    assert int(info.newton.picard_steps) == 0, _history(info)
    # The last iteration's linear solve stops at the forcing term's floor (no oversolving
    # near the tolerance), which sets its contraction: the order shows in the ones before.
    history = _history(info)[:-1]
    ratios = history[1:] / history[:-1]
    # Quadratic: the last contraction factors fall towards 0, with r_k+1 <~ r_k^2.
    tail = slice(-3, None)
    assert np.all(np.diff(ratios[tail]) < 0), history
    assert ratios[-1] < 1e-3, history
    assert np.all(history[1:][tail] <= 1e2 * history[:-1][tail] ** 2), history


# A soil block sheared by its lid (0.5 mm/s over 1 s) under its weight: the top elements
# yield (Plasol), the upper half of the block is already FLUID (elastic-Bingham in series):
# the transition law's two regimes in one step.
N_BLOCK, LID_SPEED = 5, 1e-3


class Block(eqx.Module):
    mesh: Mesh
    bc: BoundaryConditions
    element: jnp.ndarray
    local: jnp.ndarray
    weights: jnp.ndarray
    states: MaterialState
    body: jnp.ndarray

    def materials(self, cohesion):
        params = TransitionParams(plasol=PlasolParams(cohesion_0=cohesion))
        return Materials((transition.update,), (params,))

    def step(self, settings, cohesion):
        return femlip_step(
            self.mesh, self.bc, self.element, self.local, self.weights, self.materials(cohesion), self.states,
            self.body, 1.0, settings,
        )


def _block() -> Block:
    mesh = Mesh(N_BLOCK, N_BLOCK, lx=1.0, ly=1.0)
    bc = (
        BoundaryConditions.none(mesh)
        .no_slip(mesh, "left", "right", "bottom")
        .no_slip(mesh, "top", velocity=(LID_SPEED, 0.0))
    )
    element, local, weights = regular_particles(mesh, PER_SIDE)
    n = element.shape[0]
    fluid = mesh.to_physical(element, local)[:, 1] > 0.6
    states = eqx.tree_at(
        lambda s: (s.phase, s.failure),
        virgin_states(n),
        (jnp.where(fluid, FLUID, 0).astype(jnp.int32), fluid.astype(float)),
    )
    body = jnp.tile(jnp.array([0.0, -16e3]), (n, 1))
    return Block(mesh, bc, element, local, weights, states, operators.body_force(mesh, element, local, weights, body))


BLOCK = _block()
SECANT = FemlipSettings(on_failure="flag", stokes=StokesSettings(solver=BlockMINRES()))
BLOCK_NEWTON = _with_newton(SECANT, rtol=1e-10)
block_step = eqx.filter_jit(BLOCK.step)


def test_yielding_block_converges_quadratically():
    states, solution, info = block_step(BLOCK_NEWTON, jnp.asarray(2e3))
    assert bool(info.converged)
    plastic = jnp.any(states.plastic_strain != 0.0, axis=-1) & (BLOCK.states.phase == 0)
    assert int(jnp.sum(plastic)) >= 5  # the solid part yields under the lid
    history = _history(info)
    ratios = history[1:] / history[:-1]
    assert ratios[-1] < 1e-2 and ratios[-1] < ratios[-2], history
    assert history[-1] <= 1e3 * history[-2] ** 2, history


@pytest.mark.slow
def test_yielding_block_matches_the_fixed_point_iteration():
    """Slow for the fixed point's own program (22 s to compile, 2026-12-24); the layer's
    comparison above runs in the default suite."""
    cohesion = jnp.asarray(2e3)
    _, reference, reference_info = block_step(SECANT, cohesion)
    _, solution, info = block_step(BLOCK_NEWTON, cohesion)
    assert bool(reference_info.converged) and bool(info.converged)
    # The fixed point stops at a relative change of 1e-7 (its error is about that).
    assert _relative_difference(solution.velocity, reference.velocity) < 1e-6
    assert _relative_difference(solution.pressure, reference.pressure) < 1e-6


def test_residual_jacobian_matches_central_differences():
    """``jax.jvp`` of the residual (return maps, phase switches, compaction included) at a
    converged step's solution, against central differences of the residual itself."""
    settings = BLOCK_NEWTON
    _, solution, info = block_step(settings, jnp.asarray(2e3))
    assert bool(info.converged)
    mesh, bc = BLOCK.mesh, BLOCK.bc
    problem = Problem(
        bc, BLOCK.element, BLOCK.local, BLOCK.weights, BLOCK.materials(jnp.asarray(2e3)), BLOCK.states,
        BLOCK.body, jnp.asarray(1.0), None,
    )
    residual = newton._residual(mesh, settings)
    weight = jnp.full(mesh.n_elements, 1e6)
    x = newton._unknowns(mesh, bc, solution.velocity, solution.pressure, lambda p: p)
    keys = jax.random.split(jax.random.PRNGKey(0))
    dx = (
        bc.free_mask(mesh) * jax.random.normal(keys[0], x[0].shape) * LID_SPEED,
        jax.random.normal(keys[1], x[1].shape) * float(jnp.std(solution.pressure)),
    )

    @jax.jit
    def error(h):
        def flat(x):
            return jax.flatten_util.ravel_pytree(residual(x, problem, weight))[0]

        _, product = jax.jvp(flat, (x,), (dx,))
        shifted = lambda s: jax.tree.map(lambda a, b: a + s * h * b, x, dx)  # noqa: E731
        central = (flat(shifted(1.0)) - flat(shifted(-1.0))) / (2 * h)
        return jnp.linalg.norm(central - product) / jnp.linalg.norm(product)

    errors = [float(error(h)) for h in (1e-4, 1e-5)]
    assert errors[1] < 1e-6, errors
    assert errors[1] < 0.05 * errors[0], errors  # second order in h: the tangent is exact


@pytest.mark.slow
def test_yielding_block_gradient_matches_central_differences():
    """d(lid reaction) / d(initial cohesion) through the return maps' consistent tangent."""
    lid = jnp.asarray(BLOCK.mesh.boundary_nodes("top"))

    def lid_force(cohesion):
        _, _, info = BLOCK.step(BLOCK_NEWTON, cohesion)
        return jnp.sum(info.reactions[lid, 0]), info

    value_and_grad = eqx.filter_jit(jax.value_and_grad(lid_force, has_aux=True))
    cohesion, h = 2e3, 1.0
    (_, info), gradient = value_and_grad(jnp.asarray(cohesion))
    assert bool(info.converged)
    (plus, plus_info), _ = value_and_grad(jnp.asarray(cohesion + h))
    (minus, minus_info), _ = value_and_grad(jnp.asarray(cohesion - h))
    assert bool(plus_info.converged) and bool(minus_info.converged)
    central = (float(plus) - float(minus)) / (2 * h)
    assert abs(float(gradient) / central - 1) < 1e-4, (float(gradient), central)


# Two-layer Bingham Couette flow: periodic in x, the bottom at rest, the top wall moving at
# U, no body force. The shear stress tau is uniform; a layer whose tau exceeds its yield
# stress shears at (tau - s_o) / eta (J = |tau_xy|, floor regularisation below it).
U, H1, H2 = 1.0, 0.25, 0.75
LOWER, UPPER = (2.0, 0.5), (0.5, 0.4)  # (eta [Pa s], s_o [Pa]) of each layer


def _couette_exact(lower, upper):
    (eta1, s1), (eta2, s2) = lower, upper
    tau = (U + H1 * s1 / eta1 + H2 * s2 / eta2) / (H1 / eta1 + H2 / eta2)
    return tau, H1 * (tau - s1) / eta1


class Couette(eqx.Module):
    mesh: Mesh
    bc: BoundaryConditions
    element: jnp.ndarray
    local: jnp.ndarray
    weights: jnp.ndarray
    material: jnp.ndarray

    def step(self, settings, lower, upper):
        def params(eta, so):
            return BinghamParams(viscosity=eta, yield_stress=so, regularisation_rate=jnp.asarray(1e-3))

        materials = Materials((bingham.update, bingham.update), (params(*lower), params(*upper)), self.material)
        n = self.element.shape[0]
        return femlip_step(
            self.mesh, self.bc, self.element, self.local, self.weights, materials, virgin_states(n),
            jnp.zeros((self.mesh.n_nodes, 2)), 1.0, settings,
        )


def _couette() -> Couette:
    mesh = Mesh(2, 8, lx=0.25, ly=H1 + H2)
    bc = (
        BoundaryConditions.none(mesh, periodic_x=True)
        .no_slip(mesh, "bottom")
        .no_slip(mesh, "top", velocity=(U, 0.0))
    )
    element, local, weights = regular_particles(mesh, PER_SIDE)
    material = (mesh.to_physical(element, local)[:, 1] > H1).astype(jnp.int32)
    return Couette(mesh, bc, element, local, weights, material)


COUETTE = _couette()
AT_INTERFACE = np.isclose(np.asarray(COUETTE.mesh.node_coordinates()[:, 1]), H1)
COUETTE_SETTINGS = _with_newton(FemlipSettings(remove_pressure_mean=True, on_failure="flag"))
couette_step = eqx.filter_jit(COUETTE.step)


def _as_arrays(*pairs):
    return [tuple(jnp.asarray(v) for v in pair) for pair in pairs]


def test_wall_driven_couette_flow_converges_to_the_closed_form():
    states, solution, info = couette_step(COUETTE_SETTINGS, *_as_arrays(LOWER, UPPER))
    # No body force: the stopping test's scale is the wall's lifting force, not |f| = 0.
    assert bool(info.converged), _history(info)
    assert float(info.residual) < 1e-8
    assert float(info.newton.scale) > 0
    tau, interface = _couette_exact(LOWER, UPPER)
    speed = np.asarray(solution.velocity[AT_INTERFACE, 0])
    np.testing.assert_allclose(speed, interface, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(solution.velocity[:, 1]), 0.0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(states.stress[:, 3]), tau, rtol=1e-8)


def test_wall_driven_couette_flow_under_picard_stops_and_reports_convergence():
    """The fixed-point iteration's stopping test takes the wall's lifting force into its
    scale: with ``|f| = 0`` and ``K u`` vanishing on the free dofs at the solution, the
    relative residual would be round-off over round-off and the solve run to its limit."""
    settings = FemlipSettings(remove_pressure_mean=True, on_failure="flag")
    assert isinstance(settings.solver, FixedPoint)
    _, solution, info = couette_step(settings, *_as_arrays(LOWER, UPPER))
    assert bool(info.converged) and float(info.residual) < settings.solver.residual_rtol
    assert int(info.iterations) < settings.solver.max_iterations // 4
    _, interface = _couette_exact(LOWER, UPPER)
    np.testing.assert_allclose(np.asarray(solution.velocity[AT_INTERFACE, 0]), interface, rtol=1e-6)


def test_couette_gradient_matches_central_differences_and_the_closed_form():
    def interface_speed(upper_yield_stress):
        (lower,) = _as_arrays(LOWER)
        upper = (jnp.asarray(UPPER[0]), upper_yield_stress)
        _, solution, info = COUETTE.step(COUETTE_SETTINGS, lower, upper)
        return jnp.mean(solution.velocity[AT_INTERFACE, 0]), info

    value_and_grad = eqx.filter_jit(jax.value_and_grad(interface_speed, has_aux=True))
    so = UPPER[1]
    (speed, info), gradient = value_and_grad(jnp.asarray(so))
    assert bool(info.converged)
    h = 1e-3
    (plus, _), _ = value_and_grad(jnp.asarray(so + h))
    (minus, _), _ = value_and_grad(jnp.asarray(so - h))
    central = (float(plus) - float(minus)) / (2 * h)
    (eta1, _), (eta2, _) = LOWER, UPPER
    # d interface / d s2 = (H1 / eta1) (H2 / eta2) / (H1 / eta1 + H2 / eta2)
    exact = (H1 / eta1) * (H2 / eta2) / (H1 / eta1 + H2 / eta2)
    assert abs(float(gradient) / central - 1) < 1e-6, (float(gradient), central)
    assert abs(float(gradient) / exact - 1) < 1e-6, (float(gradient), exact)


# An air pocket (viscous, 1e-2 Pa s, incompressible, no weight) under 0.5 m of compressible
# viscoelastic mud (E 5 MPa, nu 0.29, eta 150 Pa s, 16 kN/m^3, with inertia) in a 1 x 1 m box
# open at the top: one step from rest. The pocket carries the mud's weight; weighing its
# continuity rows by its own viscosity left it swelling by 5e-4 of |G^T| |u| in a step that
# reported convergence (the energy source of the mudflow's trapped air).
def _pocket_step():
    mesh = Mesh(8, 8, lx=1.0, ly=1.0)
    bc = BoundaryConditions.none(mesh).free_slip(mesh, "bottom").free_slip(mesh, "left").free_slip(mesh, "right")
    element, local, weights = regular_particles(mesh, PER_SIDE)

    def in_pocket(points):
        return (points[:, 0] > 0.375) & (points[:, 0] < 0.625) & (points[:, 1] > 0.25) & (points[:, 1] < 0.5)

    pocket = in_pocket(mesh.to_physical(element, local))
    mud = MaxwellParams(elastic=ElasticParams(jnp.asarray(5e6), jnp.asarray(0.29)), viscosity=jnp.asarray(150.0))
    air = ViscousParams(viscosity=jnp.asarray(1e-2), bulk_viscosity=jnp.asarray(jnp.inf))
    materials = Materials((maxwell.update, viscous.update), (mud, air), pocket.astype(jnp.int32))
    body = jnp.where(pocket[:, None], 0.0, jnp.array([0.0, -16e3]))
    dt = 0.02
    inertia = operators.lumped_mass(mesh, element, local, weights, jnp.where(pocket, 0.0, 16e3 / 9.8)) / dt
    settings = _with_newton(FemlipSettings(on_failure="flag"))
    _, solution, info = femlip_step(
        mesh, bc, element, local, weights, materials, virgin_states(element.shape[0]),
        operators.body_force(mesh, element, local, weights, body), dt, settings, None, inertia,
    )
    grid = mesh.to_grid(solution.velocity)
    swelling = jnp.abs(operators.apply_divergence(mesh, grid)) / jnp.max(operators.divergence_magnitude(mesh, grid))
    return info, jnp.max(jnp.where(in_pocket(mesh.element_centres()), swelling, 0.0))


def test_an_air_pocket_under_mud_stays_incompressible():
    info, swelling = eqx.filter_jit(_pocket_step)()
    assert bool(info.converged), _history(info)
    assert float(swelling) < 1e-7, float(swelling)


def test_newton_settings_are_checked():
    with pytest.raises(ValueError, match="forcing_max"):
        Newton(forcing_max=1.5)
    with pytest.raises(ValueError, match="forcing_exponent"):
        Newton(forcing_exponent=3.0)
    with pytest.raises(ValueError, match="Newton: max_backtracks=-1 must be >= 0"):
        Newton(max_backtracks=-1)
    with pytest.raises(ValueError, match="FemlipSettings: solver='newton' must be a jaxlip.femlip.FixedPoint or Newton"):
        FemlipSettings(solver="newton")
