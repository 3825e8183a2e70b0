"""Stokes core against analytic solutions (validation.md) and its implicit gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import operators, quadrature
from jaxlip.mesh import Mesh
from jaxlip.scenarios import solcx, solkz
from jaxlip.scenarios.block_in_air import block_in_air, default_soil_viscosity
from jaxlip.scenarios.analytic_stokes import build_case, l2_errors
from jaxlip.stokes import BlockMINRES, SchurComplementCG, StokesSettings, solve_stokes

# fieldstone_05 (Q1-P0, jump on an element edge), validation.md
PUBLISHED_SOLCX = {16: (5.36e-5, 8.73e-3), 32: (1.35e-5, 4.41e-3), 64: (3.37e-6, 2.30e-3)}


def _solve_case(n, solution_fn, settings=StokesSettings()):
    mesh = Mesh(n, n)
    case = build_case(mesh, solution_fn)
    solution = jax.jit(lambda m, f: solve_stokes(mesh, case.bc, m, f, settings=settings))(case.moments, case.force)
    return mesh, solution, l2_errors(mesh, solution.velocity, solution.pressure, solution_fn)


def _fitted_rate(ns, errors):
    return -np.polyfit(np.log(ns), np.log(errors), 1)[0]


@pytest.fixture(scope="module")
def solcx_runs():
    return {n: _solve_case(n, solcx.analytic_solution) for n in (8, 16, 32, 64)}


def test_solcx_errors_match_published_q1p0(solcx_runs):
    for n, (ref_u, ref_p) in PUBLISHED_SOLCX.items():
        _, solution, (err_u, err_p) = solcx_runs[n]
        assert bool(solution.converged)
        # Measured 2026-12-19: velocity +4.6%, +4.4%, +4.7% and pressure -0.1%, -1.1%, -5.2%
        # at 16, 32, 64 (a systematic offset, not noise); the test allows 1.5x the largest, 8%.
        print(f"SolCx {n}: velocity {err_u / ref_u - 1:+.4f}, pressure {err_p / ref_p - 1:+.4f} against published")
        assert abs(err_u / ref_u - 1) < 0.08, (n, err_u, ref_u)
        assert abs(err_p / ref_p - 1) < 0.08, (n, err_p, ref_p)


def test_solcx_convergence_rates(solcx_runs):
    ns = np.array(sorted(solcx_runs))
    err_u = [solcx_runs[n][2][0] for n in ns]
    err_p = [solcx_runs[n][2][1] for n in ns]
    assert _fitted_rate(ns, err_u) >= 1.8
    assert _fitted_rate(ns, err_p) >= 0.7


def test_solcx_multigrid_keeps_iterations_flat(solcx_runs):
    # One V-cycle per inner CG step: a broken hierarchy shows up as tens to hundreds.
    for n in (16, 32, 64):
        solution = solcx_runs[n][1]
        assert int(solution.inner_iterations) <= 14, (n, int(solution.inner_iterations))
        assert int(solution.outer_iterations) <= 8, (n, int(solution.outer_iterations))


# Slow: three meshes, three compiles; the SolCx rates above are in the default suite.
@pytest.mark.slow
def test_solkz_velocity_rate():
    ns = np.array([16, 32, 64])
    errors = [_solve_case(n, solkz.analytic_solution)[2][0] for n in ns]
    assert _fitted_rate(ns, errors) >= 1.8, errors


def _jittered_particles(mesh, per_side, key):
    """``per_side^2`` particles per element, each uniformly random in its own sub-cell."""
    sub = (np.arange(per_side) + 0.5) / per_side * 2 - 1
    centres = np.stack(np.meshgrid(sub, sub), axis=-1).reshape(-1, 2)
    n = mesh.n_elements * centres.shape[0]
    jitter = jax.random.uniform(key, (n, 2), minval=-1.0, maxval=1.0) / per_side
    local = jnp.tile(jnp.asarray(centres), (mesh.n_elements, 1)) + jitter
    element = jnp.repeat(jnp.arange(mesh.n_elements), centres.shape[0])
    weights, report = quadrature.particle_weights(mesh, element, local)
    return (element, local, weights), report


def test_particle_path_equals_gauss_path_for_element_constant_viscosity():
    mesh = Mesh(16, 16)

    def element_constant_data(x, y):
        # Element-constant (sampled at element centres), smoothly varying viscosity (contrast
        # 100) and buoyancy: the particle and Gauss element integrals must then agree exactly.
        xc, yc = (np.floor(x * mesh.nx) + 0.5) / mesh.nx, (np.floor(y * mesh.ny) + 0.5) / mesh.ny
        eta = 10.0 ** (1.0 + np.sin(2 * np.pi * xc) * np.cos(np.pi * yc))
        return {"eta": eta, "fx": 0.0 * x, "fy": np.cos(np.pi * xc) * np.sin(np.pi * yc)}

    points, report = _jittered_particles(mesh, 4, jax.random.PRNGKey(0))
    assert int(report.n_quadratic) == mesh.n_elements
    particle_case = build_case(mesh, element_constant_data, points)
    gauss_case = build_case(mesh, element_constant_data)
    ke_particles = operators.element_matrices(mesh, particle_case.moments)
    ke_gauss = operators.element_matrices(mesh, gauss_case.moments)
    assert float(jnp.max(jnp.abs(ke_particles - ke_gauss)) / jnp.max(jnp.abs(ke_gauss))) < 1e-10
    assert float(jnp.max(jnp.abs(particle_case.force - gauss_case.force)) / jnp.max(jnp.abs(gauss_case.force))) < 1e-10
    settings = StokesSettings(solver=SchurComplementCG(rtol=1e-12, inner_rtol=1e-12))
    solve = jax.jit(lambda moments, force: solve_stokes(mesh, gauss_case.bc, moments, force, settings=settings))
    sols = [solve(c.moments, c.force) for c in (particle_case, gauss_case)]
    du = float(jnp.linalg.norm(sols[0].velocity - sols[1].velocity) / jnp.linalg.norm(sols[1].velocity))
    dp = float(jnp.linalg.norm(sols[0].pressure - sols[1].pressure) / jnp.linalg.norm(sols[1].pressure))
    assert du < 1e-10 and dp < 1e-10, (du, dp)


def test_viscous_operator_symmetric_and_moment_form_matches_stencil():
    mesh = Mesh(6, 5, lx=1.2, ly=1.0)
    rng = np.random.default_rng(0)
    points, _ = _jittered_particles(mesh, 3, jax.random.PRNGKey(1))
    viscosity = jnp.asarray(10.0 ** rng.uniform(-2, 4, size=points[0].shape))
    moments = operators.viscous_moments(mesh, *points, viscosity)
    u = jnp.asarray(rng.normal(size=(mesh.ny + 1, mesh.nx + 1, 2)))
    v = jnp.asarray(rng.normal(size=u.shape))
    ku, kv = operators.apply_viscous(mesh, moments, u), operators.apply_viscous(mesh, moments, v)
    a, b = float(jnp.vdot(ku, v)), float(jnp.vdot(u, kv))
    assert abs(a - b) <= 1e-12 * max(abs(a), abs(b))
    stencil = operators.element_matrices_to_stencil(
        operators.element_matrices(mesh, moments).reshape(mesh.ny, mesh.nx, 8, 8)
    )
    assembled = operators.apply_stencil(stencil, u)
    np.testing.assert_allclose(ku, assembled, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(ku))))
    # positive semi-definite: rigid motions are its only zero modes
    assert float(jnp.vdot(u, ku)) > 0


# Gradients: implicit differentiation through the solve (validation.md, Taylor test).

def _taylor_rates(fn, m0, direction, gradient, eps=0.1, halvings=4):
    j0 = fn(m0)
    slope = jnp.vdot(gradient, direction)
    residuals = []
    for _ in range(halvings + 1):
        residuals.append(abs(float(fn(m0 + eps * direction) - j0 - eps * slope)))
        eps /= 2
    residuals = np.array(residuals)
    return np.log2(residuals[:-1] / residuals[1:])


@pytest.fixture(scope="module")
def gradient_problem():
    mesh = Mesh(12, 12)
    element, local, weights = quadrature.gauss_points(mesh)
    case = build_case(mesh, solcx.analytic_solution)
    xy = mesh.to_physical(element, local)
    left = xy[:, 0] < 0.5
    settings = StokesSettings(solver=SchurComplementCG(rtol=1e-12, inner_rtol=1e-13))

    def functional(viscosity, force_density):
        moments = operators.viscous_moments(mesh, element, local, weights, viscosity)
        force = operators.body_force(mesh, element, local, weights, force_density)
        s = solve_stokes(mesh, case.bc, moments, force, settings=settings)
        return 1e6 * jnp.sum(s.velocity[:, 1] ** 3) + jnp.sum(s.pressure**2)

    return mesh, case, left, jax.jit(functional)


def test_gradient_wrt_viscosity_of_left_half(gradient_problem):
    _, case, left, functional = gradient_problem
    direction = jnp.where(left, jnp.asarray(np.random.default_rng(4).uniform(0.5, 1.0, left.shape)), 0.0)

    def fn(eta_left):
        return functional(jnp.where(left, eta_left, case.viscosity), case.density_force)

    m0 = jnp.where(left, case.viscosity, 0.0)
    gradient = jax.jit(jax.grad(fn))(m0)
    assert float(jnp.max(jnp.abs(gradient[~left]))) == 0.0
    assert min(_taylor_rates(fn, m0, direction, gradient)) >= 1.9
    delta = 1e-4
    central = (fn(m0 + delta * direction) - fn(m0 - delta * direction)) / (2 * delta)
    slope = jnp.vdot(gradient, direction)
    assert abs(float(central - slope)) <= 1e-6 * abs(float(slope))
    _, forward = jax.jvp(fn, (m0,), (direction,))
    assert abs(float(forward - slope)) <= 1e-8 * abs(float(slope))


def test_gradient_wrt_density(gradient_problem):
    _, case, _, functional = gradient_problem
    rng = np.random.default_rng(5)
    density = case.density_force[:, 1]
    direction = jnp.asarray(rng.uniform(-1.0, 1.0, density.shape))

    def fn(rho):
        return functional(case.viscosity, jnp.stack([0.0 * rho, rho], axis=-1))

    gradient = jax.jit(jax.grad(fn))(density)
    assert min(_taylor_rates(fn, density, direction, gradient, eps=0.5)) >= 1.9
    delta = 1e-3
    central = (fn(density + delta * direction) - fn(density - delta * direction)) / (2 * delta)
    slope = jnp.vdot(gradient, direction)
    assert abs(float(central - slope)) <= 1e-6 * abs(float(slope))


def test_non_convergence_is_flagged_or_raised():
    mesh = Mesh(16, 16)
    case = build_case(mesh, solcx.analytic_solution)
    starved = StokesSettings(solver=SchurComplementCG(max_inner=2, max_outer=2), on_failure="flag")
    solution = solve_stokes(mesh, case.bc, case.moments, case.force, settings=starved)
    assert not bool(solution.converged)
    with pytest.raises(RuntimeError, match="did not converge.*outer iterations 2"):
        solution.raise_if_failed()
    raising = StokesSettings(solver=SchurComplementCG(max_inner=2, max_outer=2), on_failure="raise")
    with pytest.raises(Exception, match="did not converge"):
        jax.block_until_ready(solve_stokes(mesh, case.bc, case.moments, case.force, settings=raising))


def test_compressible_block_tends_to_incompressible_limit():
    mesh = Mesh(16, 16)
    case = build_case(mesh, solcx.analytic_solution)
    incompressible = solve_stokes(mesh, case.bc, case.moments, case.force)
    changes = []
    for c in (1e-2, 1e-6, 1e-7):
        s = solve_stokes(mesh, case.bc, case.moments, case.force, compressibility=jnp.full(mesh.n_elements, c))
        assert float(s.continuity_residual) < 1e-7
        changes.append(float(jnp.max(jnp.abs(s.velocity - incompressible.velocity))))
    scale = float(jnp.max(jnp.abs(incompressible.velocity)))
    assert changes[0] > 1e-3 * scale  # a compressible bulk changes the flow ...
    assert 8.0 < changes[1] / changes[2] < 12.0  # ... by an amount linear in c: it vanishes with c


def test_element_without_particles_is_refused_or_flagged():
    mesh = Mesh(4, 4)
    element, local, weights = quadrature.gauss_points(mesh)
    keep = element != 5  # element 5 loses its integration points
    weights, report = quadrature.particle_weights(mesh, element, local, keep)
    assert int(report.n_empty) == 1
    moments = operators.viscous_moments(mesh, element, local, weights, jnp.ones(element.shape))
    case = build_case(mesh, solcx.analytic_solution)
    with pytest.raises(Exception, match="zero .*integrated viscosity"):
        jax.block_until_ready(solve_stokes(mesh, case.bc, moments, case.force))
    # Flagged instead (a program without a host callback): the solve says it did not converge.
    flagged = solve_stokes(mesh, case.bc, moments, case.force, settings=StokesSettings(on_failure="flag"))
    assert not bool(flagged.converged)


MINRES = StokesSettings(solver=BlockMINRES(rtol=1e-11))


@pytest.fixture(scope="module")
def soil_block():
    """The mudflow's first elastic step on a coarse mesh (scenarios.block_in_air), where the
    Schur-complement CG needs many outer iterations."""
    mesh = Mesh(36, 24, 3.6, 2.4)
    bc, solve_inputs = block_in_air(mesh)

    @eqx.filter_jit  # one program per solver instead of many small eager ones
    def solve(soil_viscosity, settings):
        moments, force, compressibility = solve_inputs(soil_viscosity)
        return solve_stokes(mesh, bc, moments, force, compressibility=compressibility, settings=settings)

    return solve


def test_minres_agrees_with_schur_cg_on_a_block_in_air(soil_block):
    tight = soil_block(default_soil_viscosity(), StokesSettings(solver=SchurComplementCG(rtol=1e-12, inner_rtol=1e-13)))
    minres = soil_block(default_soil_viscosity(), MINRES)
    assert bool(minres.converged) and bool(tight.converged)
    # The solver object picks the method: MINRES reports one V-cycle per iteration, Schur
    # CG a whole inner solve per outer iteration.
    assert float(minres.inner_iterations) == 1.0 and float(tight.inner_iterations) > 5.0
    for a, b in ((minres.velocity, tight.velocity), (minres.pressure, tight.pressure)):
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b)) < 1e-8
    assert float(minres.momentum_residual) < 1e-9 and float(minres.continuity_residual) < 1e-8


def test_minres_gradient_matches_central_differences(soil_block):
    def fn(log_eta):
        s = soil_block(jnp.exp(log_eta), StokesSettings(solver=BlockMINRES(rtol=1e-13)))
        return jnp.sum(s.velocity[:, 0] ** 2) * 1e6 + jnp.sum(s.pressure) * 1e-3

    x0 = jnp.log(default_soil_viscosity())
    slope = jax.jit(jax.grad(fn))(x0)
    delta = 1e-4
    value = jax.jit(fn)
    central = (value(x0 + delta) - value(x0 - delta)) / (2 * delta)
    assert abs(float(central - slope)) <= 1e-6 * abs(float(slope)), (float(central), float(slope))
    _, forward = jax.jit(lambda x: jax.jvp(fn, (x,), (jnp.ones(()),)))(x0)
    assert abs(float(forward - slope)) <= 1e-8 * abs(float(slope))


def test_minres_from_a_guess_saves_iterations_not_accuracy():
    mesh = Mesh(36, 24, 3.6, 2.4)
    bc, solve_inputs = block_in_air(mesh)
    moments, force, compressibility = solve_inputs(default_soil_viscosity())

    @eqx.filter_jit  # cold (None) and warm: two programs instead of many small eager ones
    def solve(initial):
        return solve_stokes(mesh, bc, moments, force, compressibility=compressibility, settings=MINRES, initial=initial)

    cold = solve(None)
    assert bool(cold.converged)
    # A guess near the solution (the nonlinear loop's previous iterate) starts nearer: fewer
    # iterations, the same solution to the solver's tolerance.
    key = jax.random.PRNGKey(0)
    near = (cold.velocity * (1.0 + 1e-4 * jax.random.normal(key, cold.velocity.shape)), 0.999 * cold.pressure)
    warm = solve(near)
    assert bool(warm.converged)
    assert int(warm.outer_iterations) < 0.8 * int(cold.outer_iterations)
    for a, b in ((warm.velocity, cold.velocity), (warm.pressure, cold.pressure)):
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b)) < 1e-8
    # A guess worse than zero is not used: the cold iterations, the cold solution.
    worse = solve((1e3 * cold.velocity, -1e3 * cold.pressure))
    assert int(worse.outer_iterations) == int(cold.outer_iterations)
    scale = float(jnp.max(jnp.abs(cold.velocity)))
    np.testing.assert_allclose(worse.velocity, cold.velocity, rtol=0, atol=1e-12 * scale)
    with pytest.raises(ValueError, match=r"initial guess needs StokesSettings\(solver=BlockMINRES"):
        solve_stokes(mesh, bc, moments, force, compressibility=compressibility, initial=near)


def test_minres_non_convergence_is_flagged():
    mesh = Mesh(16, 16)
    case = build_case(mesh, solcx.analytic_solution)
    starved = StokesSettings(solver=BlockMINRES(max_steps=3), on_failure="flag")
    solution = solve_stokes(mesh, case.bc, case.moments, case.force, settings=starved)
    assert not bool(solution.converged)
    with pytest.raises(RuntimeError, match="did not converge.*outer iterations 3"):
        solution.raise_if_failed()
    assert float(solution.inner_iterations) == 1.0  # one V-cycle per MINRES iteration


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: SchurComplementCG(rtol=0.0), r"SchurComplementCG: rtol=0.0 must lie in \(0, 1\)"),
        (lambda: SchurComplementCG(inner_rtol=1.5), r"SchurComplementCG: inner_rtol=1.5 must lie in \(0, 1\)"),
        (lambda: SchurComplementCG(max_outer=0), r"SchurComplementCG: max_outer=0 must be >= 1"),
        (lambda: SchurComplementCG(max_inner=0), r"SchurComplementCG: max_inner=0 must be >= 1"),
        (lambda: BlockMINRES(rtol=1.0), r"BlockMINRES: rtol=1.0 must lie in \(0, 1\)"),
        (lambda: BlockMINRES(max_steps=0), r"BlockMINRES: max_steps=0 must be >= 1"),
        (lambda: StokesSettings(solver="gmres"), r"StokesSettings: solver='gmres' must be a"),
        (lambda: StokesSettings(on_failure="warn"), r"StokesSettings: on_failure='warn' must be"),
    ],
)
def test_solver_objects_check_their_settings_at_construction(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_the_default_solver_is_schur_cg_with_its_tolerances():
    assert StokesSettings().solver == SchurComplementCG(rtol=1e-8, inner_rtol=1e-9, max_outer=200, max_inner=300)
    assert BlockMINRES() == BlockMINRES(rtol=1e-10, max_steps=3000)
