"""The nonlinear FEMLIP step against closed forms (validation.md) and its implicit gradients.

1-D flows use 4 elements along the periodic x direction and 32 across, 3 x 3 particles
per element. Jitted steps are module-level so that cases sharing a configuration share
one compilation (parameters such as ``s_o``, ``eta``, ``e_r`` and gravity are traced).
"""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxlip import fem, operators
from jaxlip.boundary import BoundaryConditions
from jaxlip.femlip import (
    Anderson,
    FemlipSettings,
    FixedPoint,
    Materials,
    Newton,
    Secant,
    femlip_step,
    fixed_point,
    velocity_gradient,
)
from jaxlip.materials import bingham, maxwell
from jaxlip.materials.bingham import BinghamParams, strain_rate_norm
from jaxlip.materials.elasticity import ElasticParams
from jaxlip.materials.maxwell import MaxwellParams
from jaxlip.materials.tensors import strain_increment_and_rotation
from jaxlip.mesh import Mesh
from particles import regular_particles, virgin_states

N_ACROSS, N_ALONG, PER_SIDE = 32, 4, 3
# Newton's method: plain secant Picard needs about 1000 iterations on the layer (contraction
# s_o / J at the plug edge), Newton 4.
BINGHAM_SETTINGS = FemlipSettings(solver=Newton(), remove_pressure_mean=True, on_failure="flag")

# validation.md, "Layer on an incline": gamma = 7.5 kN/m^3, mu = 50 Pa s, 27 degrees, H = 0.5 m.
GAMMA, THETA, MU, DEPTH = 7.5e3, np.deg2rad(27.0), 50.0, 0.5
GAMMA_SIN = GAMMA * np.sin(THETA)


def _velocity_at(mesh, velocity, element, local):
    corners = velocity[mesh.element_nodes()[element]]
    return jnp.einsum("na,nak->nk", fem.shape_functions(local), corners)


def _relative_l2(weights, numerical, exact):
    return float(jnp.sqrt(jnp.sum(weights * (numerical - exact) ** 2) / jnp.sum(weights * exact**2)))


def _rate_norm(mesh, velocity, element, local):
    gradient = velocity_gradient(mesh, element, local, velocity)
    increment, _ = jax.vmap(strain_increment_and_rotation, in_axes=(0, None))(gradient, 1.0)
    return jax.vmap(strain_rate_norm)(increment)


class BinghamCase(eqx.Module):
    """A periodic-in-x Bingham flow at 32 elements across, and its jitted step."""

    mesh: Mesh
    bc: BoundaryConditions
    element: jnp.ndarray
    local: jnp.ndarray
    weights: jnp.ndarray
    body: jnp.ndarray
    settings: FemlipSettings = BINGHAM_SETTINGS

    def step(self, yield_stress, viscosity, rate):
        materials = Materials(
            (bingham.update,),
            (BinghamParams(viscosity=viscosity, yield_stress=yield_stress, regularisation_rate=rate),),
        )
        states = virgin_states(self.element.shape[0])
        return femlip_step(
            self.mesh, self.bc, self.element, self.local, self.weights, materials, states, self.body,
            1.0, self.settings,
        )

    def points(self):
        return self.mesh.to_physical(self.element, self.local)


def _layer_case():
    mesh = Mesh(N_ALONG, N_ACROSS, lx=N_ALONG * DEPTH / N_ACROSS, ly=DEPTH)
    # A free-slip top is the exact free surface of this 1-D flow (no shear, no normal flow).
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom").free_slip(mesh, "top")
    element, local, weights = regular_particles(mesh, PER_SIDE)
    body = jnp.tile(GAMMA * jnp.array([np.sin(THETA), -np.cos(THETA)]), (element.shape[0], 1))
    return BinghamCase(mesh, bc, element, local, weights, operators.body_force(mesh, element, local, weights, body))


def _layer_exact(z, yield_stress, viscosity=MU):
    """validation.md: sheared below ``z0``, plug above; at rest if ``z0 <= 0``."""
    z0 = max(DEPTH - yield_stress / GAMMA_SIN, 0.0)
    zc = np.minimum(z, z0)
    return GAMMA_SIN / viscosity * (z0 * zc - zc**2 / 2), z0


LAYER = _layer_case()
layer_step = eqx.filter_jit(LAYER.step)


def _layer_error(yield_stress, rate):
    _, solution, diagnostics = layer_step(jnp.asarray(yield_stress), jnp.asarray(MU), jnp.asarray(rate))
    assert bool(diagnostics.converged)
    z = np.asarray(LAYER.points()[:, 1])
    exact, z0 = _layer_exact(z, yield_stress)
    numerical = _velocity_at(LAYER.mesh, solution.velocity, LAYER.element, LAYER.local)
    return _relative_l2(LAYER.weights, numerical[:, 0], exact), solution, diagnostics, z0


def test_inclined_layer_matches_bingham_profile_and_plug_edge():
    rate = 1e-2
    error, solution, diagnostics, z0 = _layer_error(500.0, rate)
    assert error < 1e-2, error
    assert int(diagnostics.iterations) <= 10
    assert float(jnp.max(jnp.abs(solution.velocity[:, 1]))) < 1e-8  # 1-D flow
    # Plug edge: the lowest point whose strain rate sits at the regularisation floor.
    rates = _rate_norm(LAYER.mesh, solution.velocity, LAYER.element, LAYER.local)
    z = LAYER.points()[:, 1]
    edge = float(jnp.min(jnp.where(rates <= rate, z, jnp.inf)))
    assert abs(edge - z0) <= LAYER.mesh.hy, (edge, z0)
    surface = float(jnp.mean(solution.velocity[LAYER.mesh.boundary_nodes("top"), 0]))
    assert abs(surface / 4.2466 - 1) < 1e-2  # validation.md: 4.25 m/s


def test_layer_thinner_than_yield_depth_stays_at_rest():
    rate = 1e-2
    yield_stress = 2000.0  # tau_y / (gamma sin theta) = 0.587 m > H = 0.5 m
    _, solution, diagnostics = layer_step(jnp.asarray(yield_stress), jnp.asarray(MU), jnp.asarray(rate))
    assert bool(diagnostics.converged)
    rates = _rate_norm(LAYER.mesh, solution.velocity, LAYER.element, LAYER.local)
    assert float(jnp.max(rates)) <= rate
    # |u| <= int 2 e_xy dz <= 2 e_r H: the speed stays below what the floor allows.
    assert float(jnp.max(jnp.abs(solution.velocity))) < 2 * rate * DEPTH


def test_layer_converges_as_regularisation_tightens():
    rates = (1.0, 0.1, 0.01, 0.001)
    errors = [_layer_error(1000.0, rate)[0] for rate in rates]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-2, errors


def test_plane_channel_matches_bingham_profile_and_plug():
    half, pressure_gradient, viscosity, yield_stress, rate = 1.0, 1.0, 1.0, 0.3, 1e-3
    mesh = Mesh(N_ALONG, N_ACROSS, lx=N_ALONG * 2 * half / N_ACROSS, ly=2 * half, y0=-half)
    bc = BoundaryConditions.none(mesh, periodic_x=True).no_slip(mesh, "bottom", "top")
    element, local, weights = regular_particles(mesh, PER_SIDE)
    body = jnp.tile(jnp.array([pressure_gradient, 0.0]), (element.shape[0], 1))
    case = BinghamCase(mesh, bc, element, local, weights, operators.body_force(mesh, element, local, weights, body))
    _, solution, diagnostics = eqx.filter_jit(case.step)(
        jnp.asarray(yield_stress), jnp.asarray(viscosity), jnp.asarray(rate)
    )
    assert bool(diagnostics.converged)
    y = np.abs(np.asarray(case.points()[:, 1]))
    y0 = yield_stress / pressure_gradient
    yc = np.maximum(y, y0)
    exact = pressure_gradient / (2 * viscosity) * ((half**2 - yc**2) - 2 * y0 * (half - yc))
    numerical = _velocity_at(mesh, solution.velocity, element, local)[:, 0]
    assert _relative_l2(weights, numerical, exact) < 1e-2
    plug_speed = pressure_gradient * (half - y0) ** 2 / (2 * viscosity)
    assert abs(float(jnp.max(solution.velocity[:, 0])) / plug_speed - 1) < 1e-2
    rates = _rate_norm(mesh, solution.velocity, element, local)
    edge = float(jnp.max(jnp.where(rates <= rate, jnp.asarray(y), -jnp.inf)))  # plug: |y| <= y0
    assert abs(edge - y0) <= mesh.hy, (edge, y0)


def _surface_speed(settings, yield_stress, viscosity, rate):
    _, solution, diagnostics = eqx.tree_at(lambda c: c.settings, LAYER, settings).step(yield_stress, viscosity, rate)
    return jnp.mean(solution.velocity[LAYER.mesh.boundary_nodes("top"), 0]), diagnostics


# d(surface speed) / d(s_o, mu) and the step's diagnostics: one compilation per solver.
surface_speed_gradient = eqx.filter_jit(jax.grad(_surface_speed, argnums=(1, 2), has_aux=True))


def test_surface_speed_gradients_match_analytic_derivatives():
    yield_stress = 500.0
    (d_yield, d_viscosity), diagnostics = surface_speed_gradient(
        BINGHAM_SETTINGS, jnp.asarray(yield_stress), jnp.asarray(MU), jnp.asarray(1e-2)
    )
    # The gradient is that of the converged step (implicit function theorem): check it is.
    assert bool(diagnostics.converged)
    z0 = DEPTH - yield_stress / GAMMA_SIN
    speed = GAMMA_SIN * z0**2 / (2 * MU)
    # U = gamma sin(theta) z0^2 / (2 mu): dU/ds_o = -z0 / mu, dU/dmu = -U / mu.
    assert abs(float(d_yield) / (-z0 / MU) - 1) < 2e-2, float(d_yield)
    assert abs(float(d_viscosity) / (-speed / MU) - 1) < 2e-2, float(d_viscosity)


def test_fixed_point_gradients_match_newtons():
    """The fixed point's implicit gradient (``I - dT/du``) against Newton's (``dR/dx``) on
    the same step, at ``e_r = 1`` 1/s, where plain secant Picard converges in 51 iterations
    (1014 at the ``1e-2`` above)."""
    args = (jnp.asarray(500.0), jnp.asarray(MU), jnp.asarray(1.0))
    newton, newton_info = surface_speed_gradient(BINGHAM_SETTINGS, *args)
    picard, picard_info = surface_speed_gradient(_secant(None), *args)
    assert bool(newton_info.converged) and bool(picard_info.converged)
    for name, a, b in zip(("s_o", "mu"), picard, newton):
        assert abs(float(a) / float(b) - 1) < 1e-5, (name, float(a), float(b))


def test_elastic_column_under_ramped_gravity():
    height, density, gravity, poisson = 1.0, 1600.0, 9.8, 0.29
    mesh = Mesh(N_ALONG, 16, lx=N_ALONG * height / 16, ly=height)
    bc = BoundaryConditions.none(mesh).free_slip(mesh, "left", "right", "bottom")
    element, local, weights = regular_particles(mesh, PER_SIDE)
    n = element.shape[0]
    params = MaxwellParams(elastic=ElasticParams(youngs_modulus=1e6, poisson_ratio=poisson))
    materials = Materials((maxwell.update,), (params,))
    settings = FemlipSettings()

    @eqx.filter_jit
    def step(states, g):
        body = operators.body_force(mesh, element, local, weights, jnp.tile(jnp.array([0.0, -density * g]), (n, 1)))
        return femlip_step(mesh, bc, element, local, weights, materials, states, body, 1.0, settings)

    states = virgin_states(n)
    increments = 4
    for k in range(1, increments + 1):
        # The stress accumulates the increments: only the added gravity loads each step.
        states, _, diagnostics = step(states, jnp.asarray(gravity * k / increments))
        assert bool(diagnostics.converged)
        assert int(diagnostics.iterations) <= 3  # linear law: the second iterate repeats the first
    # Q1 strain is constant per element, so compare element means with the exact stress at
    # the element centre, relative to the largest stress rho g H.
    count = jax.ops.segment_sum(weights, element, num_segments=mesh.n_elements)
    mean_stress = jax.ops.segment_sum(weights[:, None] * states.stress, element, mesh.n_elements) / count[:, None]
    centre_y = np.asarray(mesh.element_centres()[:, 1])
    sigma_yy = -density * gravity * (height - centre_y)
    scale = density * gravity * height
    lateral = sigma_yy * poisson / (1 - poisson)
    errors = [
        np.max(np.abs(np.asarray(mean_stress[:, 1]) - sigma_yy)) / scale,
        np.max(np.abs(np.asarray(mean_stress[:, 0]) - lateral)) / scale,
        np.max(np.abs(np.asarray(mean_stress[:, 3]))) / scale,
    ]
    print("elastic column: sigma_yy, sigma_xx, sigma_xy errors / (rho g H)", errors)
    # Measured 2026-12-19: 4.2e-15, 1.9e-15, 1.6e-15 (earlier 7e-15); the test allows 2e-14.
    assert max(errors) < 2e-14, errors


def _secant(acceleration: Anderson | None, **fixed_point_options):
    return FemlipSettings(
        solver=FixedPoint(acceleration=acceleration, **fixed_point_options), remove_pressure_mean=True, on_failure="flag"
    )


def _cavity_case(n=16):
    """``n x n`` lid-driven Bingham cavity: unit square, lid speed 1, no body force."""
    mesh = Mesh(n, n, lx=1.0, ly=1.0)
    bc = (
        BoundaryConditions.none(mesh)
        .no_slip(mesh, "left", "right", "bottom")
        .no_slip(mesh, "top", velocity=(1.0, 0.0))
    )
    element, local, weights = regular_particles(mesh, PER_SIDE)
    return BinghamCase(mesh, bc, element, local, weights, jnp.zeros((mesh.n_nodes, 2)))


def _secant_vs_anderson(case, yield_stress, viscosity, rate, max_iterations):
    results = {}
    for name, acceleration in (("none", None), ("anderson", Anderson())):
        case = eqx.tree_at(lambda c: c.settings, case, _secant(acceleration, max_iterations=max_iterations))
        _, solution, diagnostics = eqx.filter_jit(case.step)(
            jnp.asarray(yield_stress), jnp.asarray(viscosity), jnp.asarray(rate)
        )
        assert bool(diagnostics.converged), name
        results[name] = (solution, diagnostics)
    return results


def _relative_difference(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


@pytest.mark.slow
def test_anderson_matches_picard_on_bingham_cavity_in_fewer_iterations():
    # Secant Picard needs ~95 iterations here.
    results = _secant_vs_anderson(_cavity_case(), 2.0, 1.0, 1e-2, max_iterations=300)
    (picard, picard_info), (anderson, anderson_info) = results["none"], results["anderson"]
    assert int(anderson_info.iterations) * 2 < int(picard_info.iterations), (
        int(anderson_info.iterations), int(picard_info.iterations),
    )
    # Both stop at a relative change of 1e-7; Picard's error is that over (1 - contraction).
    assert _relative_difference(anderson.velocity, picard.velocity) < 1e-5
    assert _relative_difference(anderson.pressure, picard.pressure) < 1e-4
    assert float(jnp.max(jnp.abs(anderson.velocity[:, 0]))) <= 1.0 + 1e-9  # lid speed bounds the flow


@pytest.mark.slow
def test_anderson_hands_over_to_picard_on_bingham_cavity():
    # Anderson for 3 iterations, then plain Picard: the Picard fixed point, in about as
    # many iterations as Picard alone (the hand-over of a stagnating accelerated step).
    picard_case = eqx.tree_at(lambda c: c.settings, _cavity_case(), _secant(None, max_iterations=300))
    _, picard, picard_info = eqx.filter_jit(picard_case.step)(jnp.asarray(2.0), jnp.asarray(1.0), jnp.asarray(1e-2))
    assert bool(picard_info.converged)
    handed_over = eqx.tree_at(
        lambda c: c.settings, _cavity_case(), _secant(Anderson(iterations=3), max_iterations=300)
    )
    _, solution, info = eqx.filter_jit(handed_over.step)(jnp.asarray(2.0), jnp.asarray(1.0), jnp.asarray(1e-2))
    assert bool(info.converged)
    assert abs(int(info.iterations) - int(picard_info.iterations)) < 0.2 * int(picard_info.iterations)
    assert _relative_difference(solution.velocity, picard.velocity) < 1e-5


# Slow: its compile (one to two minutes on 2 cores) for a path the mudflow no longer takes by default.
@pytest.mark.slow
def test_anderson_step_gradient_matches_central_differences():
    """The implicit gradient at the fixed point Anderson reaches (8 x 8 Bingham cavity;
    the inclined layer of the test above has no Anderson fixed point to differentiate)."""
    case = eqx.tree_at(lambda c: c.settings, _cavity_case(8), _secant(Anderson(), max_iterations=300))

    def mean_speed(yield_stress):
        _, solution, diagnostics = case.step(yield_stress, jnp.asarray(1.0), jnp.asarray(1e-2))
        return jnp.mean(jnp.abs(solution.velocity[:, 0])), diagnostics

    # One compilation: the differences take their values from the same function.
    value_and_grad = eqx.filter_jit(jax.value_and_grad(mean_speed, has_aux=True))
    (_, diagnostics), gradient = value_and_grad(jnp.asarray(2.0))
    assert bool(diagnostics.converged)
    h = 2e-3
    (plus, plus_info), _ = value_and_grad(jnp.asarray(2.0 + h))
    (minus, minus_info), _ = value_and_grad(jnp.asarray(2.0 - h))
    assert bool(plus_info.converged) and bool(minus_info.converged)
    central = (float(plus) - float(minus)) / (2 * h)
    assert float(gradient) < 0  # a stiffer plug moves less
    assert abs(float(gradient) / central - 1) < 1e-3, (float(gradient), central)


@pytest.mark.xfail(
    strict=True,
    reason="known limitation (docs/limitations.md): secant + Anderson does not converge in 300 "
    "iterations on the 4 x 32 layer (it does on 72 x 48, 138 iterations)",
)
def test_anderson_secant_reaches_newtons_fixed_point_on_inclined_layer():
    # Plain secant Picard meets the tolerances here after 1014 iterations; Newton's method
    # solves the same step in 4.
    anderson_case = eqx.tree_at(lambda c: c.settings, LAYER, _secant(Anderson(), max_iterations=300))
    args = (jnp.asarray(500.0), jnp.asarray(MU), jnp.asarray(1e-2))
    _, anderson, anderson_info = eqx.filter_jit(anderson_case.step)(*args)
    _, newton, newton_info = layer_step(*args)
    assert bool(anderson_info.converged) and bool(newton_info.converged)
    assert int(anderson_info.iterations) < 300
    assert _relative_difference(anderson.velocity, newton.velocity) < 1e-5
    z = np.asarray(LAYER.points()[:, 1])
    numerical = _velocity_at(LAYER.mesh, anderson.velocity, LAYER.element, LAYER.local)
    assert _relative_l2(LAYER.weights, numerical[:, 0], _layer_exact(z, 500.0)[0]) < 1e-2


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: Anderson(memory=0), r"Anderson: memory=0 must be >= 1"),
        (lambda: Anderson(iterations=0), r"Anderson: iterations=0 must be >= 1"),
        (lambda: Anderson(mixing=1.5), r"Anderson: mixing=1.5 must lie in \(0, 1\]"),
        (lambda: Anderson(restart_growth=1.0), r"Anderson: restart_growth=1.0 must be > 1"),
        (lambda: FixedPoint(rtol=0.0), r"FixedPoint: rtol=0.0 must lie in \(0, 1\)"),
        (lambda: FixedPoint(residual_rtol=1.0), r"FixedPoint: residual_rtol=1.0 must lie in \(0, 1\)"),
        (lambda: FixedPoint(atol=-1e-9), r"FixedPoint: atol=-1e-09 \[m/s\] must be >= 0"),
        (lambda: FixedPoint(max_iterations=0), r"FixedPoint: max_iterations=0 must be >= 1"),
        (lambda: FixedPoint(stall_window=-1), r"FixedPoint: stall_window=-1 must be >= 0 \(0: no stall test\)"),
        (lambda: FixedPoint(acceleration="anderson"), r"FixedPoint: acceleration='anderson' must be a"),
        (lambda: Secant(floor=0.0), r"Secant: floor=0.0 must lie in \(0, 1\]"),
        (lambda: FemlipSettings(solver="picard"), r"FemlipSettings: solver='picard' must be a"),
        (lambda: FemlipSettings(linearisation="tangent"), r"FemlipSettings: linearisation='tangent' must be a"),
        (lambda: FemlipSettings(adjoint_rtol=2.0), r"FemlipSettings: adjoint_rtol=2.0 must lie in \(0, 1\)"),
        (lambda: FemlipSettings(on_failure="warn"), r"FemlipSettings: on_failure='warn' must be"),
    ],
)
def test_solver_objects_check_their_settings_at_construction(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_the_default_step_is_secant_picard_with_anderson():
    settings = FemlipSettings()
    assert isinstance(settings.solver, FixedPoint) and settings.solver.acceleration == Anderson()
    assert settings.linearisation == Secant(plastic=True, floor=1e-3)
    assert isinstance(FemlipSettings(solver=Newton()).solver, Newton)


def test_change_test_has_an_absolute_floor_for_a_state_at_rest():
    from jaxlip.femlip.fixed_point import _relative_change

    rtol = 1e-5
    # At rest the velocity is round-off: a 10% relative change of 1e-12 m/s.
    rest, noise = jnp.full(10, 1e-12), jnp.full(10, 1e-13)
    assert float(_relative_change(noise, rest, rtol, 0.0)) == pytest.approx(0.1)
    assert float(_relative_change(noise, rest, rtol, 1e-9)) < rtol
    # A moving state is judged relatively whatever the floor.
    moving = jnp.full(10, 1.0)
    assert float(_relative_change(1e-3 * moving, moving, rtol, 1e-9)) == pytest.approx(1e-3)
    # Exactly at rest, no floor: no division by zero.
    assert float(_relative_change(jnp.zeros(3), jnp.zeros(3), rtol, 0.0)) == 0.0


def _too_few_iterations(on_failure):
    # Secant Picard needs hundreds of iterations on this layer; 2 are too few.
    settings = FemlipSettings(solver=FixedPoint(max_iterations=2), remove_pressure_mean=True, on_failure=on_failure)
    materials = Materials((bingham.update,), (BinghamParams(viscosity=MU, yield_stress=500.0, regularisation_rate=1e-2),))
    states = virgin_states(LAYER.element.shape[0])
    return femlip_step(
        LAYER.mesh, LAYER.bc, LAYER.element, LAYER.local, LAYER.weights, materials, states, LAYER.body, 1.0, settings
    )


def test_non_convergence_is_flagged():
    _, _, diagnostics = _too_few_iterations("flag")
    assert not bool(diagnostics.converged)
    assert int(diagnostics.iterations) == 2
    with pytest.raises(RuntimeError, match="did not converge"):
        diagnostics.raise_if_failed()


@pytest.mark.slow
def test_non_convergence_raises():
    with pytest.raises(Exception, match="FEMLIP step did not converge"):
        jax.block_until_ready(_too_few_iterations("raise"))


@eqx.filter_jit
def _toy_fixed_point(solver, rate, residual=-1.0, max_steps=300):
    """``x -> t + rate (x - t)`` (a contraction for ``|rate| < 1``) through a FEMLIP loop
    solver; the "momentum residual" is the error, or ``residual`` where that is >= 0.
    Jitted with ``rate`` and ``residual`` traced: one compilation per solver."""
    target = jnp.array([1.0, 2.0, 3.0])

    def fn(y, _):
        new = target + rate * (y.velocity - target)
        error = jnp.linalg.norm(new - target) / jnp.linalg.norm(target)
        change = fixed_point._relative_change(new - y.velocity, new, solver.rtol, 0.0)
        info = fixed_point._IterationInfo(jnp.where(residual < 0, error, residual), change, jnp.asarray(True))
        return eqx.tree_at(lambda i: i.velocity, y, new), info

    no_cache = fixed_point._flag(False)
    y0 = fixed_point._Iterate(jnp.zeros(3), jnp.zeros(()), no_cache, no_cache, jnp.zeros(()))
    solution = optx.fixed_point(fn, solver, y0, has_aux=True, max_steps=max_steps, throw=False)
    return solution.stats["num_steps"], solution.result


@pytest.mark.parametrize("accelerated", [False, True])
def test_stall_test_stops_only_iterations_that_cannot_converge_in_time(accelerated):
    # Tolerance 1e-5 from an error of 1: a rate of 0.96 needs 283 of the 300 iterations, 0.97
    # would need 378. With one accelerated iteration (the first, without memory: a Picard
    # step), every later Anderson iteration is a plain one; the stall test counts from it.
    def solver(window):
        acceleration = Anderson(iterations=1) if accelerated else None
        settings = FixedPoint(rtol=1e-5, residual_rtol=1e-5, stall_window=window, max_iterations=300, acceleration=acceleration)
        return fixed_point._Anderson(settings) if accelerated else fixed_point._Picard(settings)

    for rate in (0.9, 0.96, 0.97, 0.99, -1.0):
        without, without_result = _toy_fixed_point(solver(0), jnp.asarray(rate))
        with_test, with_result = _toy_fixed_point(solver(25), jnp.asarray(rate))
        if abs(rate) <= 0.96:
            assert without_result == optx.RESULTS.successful and with_result == optx.RESULTS.successful, rate
            assert int(with_test) == int(without), rate
        else:
            assert int(without) == 300 and without_result == optx.RESULTS.nonlinear_max_steps_reached, rate
            # Two windows of plain iterations: the first closes at 25, the second compares with it.
            assert int(with_test) == int(accelerated) + 50 and with_result == optx.RESULTS.nonlinear_divergence, rate


def test_stall_test_watches_only_the_plain_iterations_after_anderson():
    # A residual that never falls: Anderson's 40 accelerated iterations, then two windows.
    settings = FixedPoint(rtol=1e-5, residual_rtol=1e-5, stall_window=25, max_iterations=300, acceleration=Anderson(iterations=40))
    solver = fixed_point._Anderson(settings)
    steps, result = _toy_fixed_point(solver, jnp.asarray(0.5), jnp.asarray(1e-2))
    assert int(steps) == 40 + 50 and result == optx.RESULTS.nonlinear_divergence


def test_materials_select_each_particles_law():
    n = 6
    increment = jnp.tile(jnp.array([1e-4, -1e-4, 0.0, 2e-4]), (n, 1))
    rotation = jnp.zeros(n)
    laws = (bingham.update, maxwell.update)
    params = (BinghamParams(viscosity=MU, yield_stress=500.0), MaxwellParams())
    material = jnp.array([0, 1, 0, 1, 1, 0])
    states = virgin_states(n)
    mixed, mixed_info = Materials(laws, params, material).update(states, increment, jnp.asarray(0.1), rotation)
    for index in range(2):
        alone, alone_info = Materials(laws[index : index + 1], params[index : index + 1]).update(
            states, increment, jnp.asarray(0.1), rotation
        )
        here = np.asarray(material == index)
        np.testing.assert_array_equal(np.asarray(mixed.stress)[here], np.asarray(alone.stress)[here])
        np.testing.assert_array_equal(
            np.asarray(mixed_info.effective_viscosity)[here], np.asarray(alone_info.effective_viscosity)[here]
        )
    with pytest.raises(ValueError, match="material"):
        Materials(laws, params)


def test_materials_with_capacities_match_and_report_overflow():
    n = 6
    increment = jnp.tile(jnp.array([1e-4, -1e-4, 0.0, 2e-4]), (n, 1))
    rotation, dt = jnp.zeros(n), jnp.asarray(0.1)
    laws = (bingham.update, maxwell.update)
    params = (BinghamParams(viscosity=MU, yield_stress=500.0), MaxwellParams())
    material = jnp.array([0, 1, 0, 1, 1, 0])
    states = virgin_states(n)
    full, full_info = Materials(laws, params, material).update(states, increment, dt, rotation)
    active = jnp.array([True, True, True, True, False, True])
    compact, compact_info = Materials(laws, params, material, capacities=(None, 3), active=active).update(
        states, increment, dt, rotation
    )
    evaluated = np.asarray(active)
    np.testing.assert_array_equal(np.asarray(compact.stress)[evaluated], np.asarray(full.stress)[evaluated])
    assert bool(jnp.all(compact_info.converged))
    # Three Maxwell particles with room for two: one is left out and says so.
    _, short_info = Materials(laws, params, material, capacities=(None, 2)).update(states, increment, dt, rotation)
    assert int(jnp.sum(~short_info.converged)) == 1


def test_fill_slots_of_a_compacted_law_hold_a_zero_state_at_rest():
    """The slots past a law's particles are evaluated (shapes are static) and dropped; they
    must hold a state that costs the law least (zero stress, no strain: no return map),
    not a copy of some other particle's."""
    n = 9
    increment = jnp.tile(jnp.array([1e-4, -1e-4, 0.0, 2e-4]), (n, 1)) * jnp.arange(1, n + 1)[:, None]
    rotation, dt = jnp.zeros(n), jnp.asarray(0.1)
    material = jnp.array([0, 1, 0, 1, 1, 0, 1, 0, 0])  # the last particle is Bingham's
    states = eqx.tree_at(lambda s: s.stress, virgin_states(n), jnp.full((n, 4), -1e3))
    seen = []

    def recorded_maxwell(params, state, strain_increment, dt, rotation):
        jax.debug.callback(lambda *v: seen.append(v), jnp.abs(strain_increment).sum(), jnp.abs(state.stress).sum())
        return maxwell.update(params, state, strain_increment, dt, rotation)

    laws = (bingham.update, recorded_maxwell)
    params = (BinghamParams(viscosity=MU, yield_stress=500.0), MaxwellParams())
    full, _ = Materials((bingham.update, maxwell.update), params, material).update(states, increment, dt, rotation)
    compact, info = jax.jit(
        lambda s: Materials(laws, params, material, capacities=(None, 9)).update(s, increment, dt, rotation)
    )(states)
    jax.effects_barrier()
    np.testing.assert_allclose(np.asarray(compact.stress), np.asarray(full.stress), rtol=1e-14)  # jit vs eager
    assert bool(jnp.all(info.converged))
    sizes = np.array([[float(x) for x in v] for v in seen])
    assert sizes.shape == (9, 2)  # 4 Maxwell particles, 5 fill slots
    assert int(np.sum(np.all(sizes == 0.0, axis=1))) == 5
