"""Newton's method for one FEMLIP step (opt-in: ``FemlipSettings(solver=Newton())``).

The unknowns are ``x = (v, p)``: the free velocity dofs ``v`` on the nodal grid (fixed and
periodic-slave dofs are zero; the velocity is ``tie(v) + prescribed``) and one pressure
per element. The discrete residual of the step is the Stokes residual with the element
data assembled at the iterate itself (``assembly.assemble`` of every law's response, from
the step's OLD states, return maps included):

    R_u = K(u) u + G p - f(u)          = int B^T sigma(u) dA + G p - f_body   (free dofs)
    R_c = G^T u + C(u) p - h(u)                                            (per element)

``K(u) u - f(u)`` is ``int B^T dev(sigma(u))`` minus the body force whatever the split of
``sigma`` into viscosity and forces (``materials.state.MaterialInfo``), so ``R = 0`` is the
fixed point of the Picard iteration (same discretisation), and ``jax.jvp`` of ``R`` is the
exact Jacobian: the consistent tangent of every return map comes from differentiating
through it (Plasol's return differentiates itself implicitly,
``materials._plasol_return._converged_return``). The residual uses the laws' plain split (no
plastic-secant viscosity): the split changes nothing in ``R`` but costs work in
every product.

Each iteration linearises ``R`` once (``jax.linearize``: each Jacobian product then costs
the linear part only) and solves ``J dx = -R`` inexactly by restarted GMRES, right
preconditioned by the block upper-triangular preconditioner of the Stokes solve
(``stokes.BlockPreconditioner``: a V-cycle on the velocity block and the diagonal Schur
approximation) of the secant element data at the iterate (``assembly.system_at``, with the
step's linearisation settings), so that GMRES's residual is the true linear residual. The
forcing term follows Eisenstat & Walker (1996), choice 2, with their safeguard and a floor
that avoids oversolving near the tolerance. A backtracking line search on ``|R|`` (with
the inexact-Newton sufficient decrease ``|R(x + a dx)| <= (1 - t a (1 - eta)) |R(x)|``)
globalises it; where it fails the iteration takes a Picard step instead (one Stokes solve
at the iterate's secant data, ``assembly.stokes``). Everything runs in ``lax.while_loop``.

Norm: momentum rows are forces [N/m]; continuity rows [m^2/s] are weighted by
``sqrt(area) max_e 1 / (area / eta_e + area c_e)`` [Pa s / m], the largest of the
preconditioner's Schur scalings (the stiffest element's) times the element size at the first
iterate, which makes them forces too (frozen for the step, so the line search compares one
norm). One weight for all elements: with each element's own scaling, the continuity of
near-inviscid air (1e-2 Pa s) weighed some 1e6 times less than the mud's, and converged
steps left air pockets under the mud swelling (docs/limitations.md). The step has
converged when that norm is below ``rtol`` times a force scale that does not vanish with
the answer: the larger of the external force (body force, old momentum and the force that lifts the prescribed
velocities, on the free dofs) and the first iterate's internal force ``int B^T sigma(u0)
+ G p0`` on all dofs (supports included). A wall-driven flow without body force has the
lifting force; a flow driven by its stress history has the internal one.

Gradients: the converged ``x`` enters through the implicit function theorem with ``R``
itself as the rewrite (``optimistix.ImplicitAdjoint``): ``dx/dtheta = -J^-1 dR/dtheta``,
solved by GMRES with the same (transposable) preconditioner at the converged iterate.
"""

import dataclasses
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int, PyTree

from .. import operators
from ..boundary import fold, tie
from ..materials.tensors import mean_pressure
from ..mesh import Mesh
from ..stokes import BlockPreconditioner, StokesSolution, block_preconditioner, pressure_scaling, residual_forces
from ..stokes.krylov import gmres, norm
from . import assembly
from .settings import FemlipSettings, Newton, NewtonStats, Secant


Unknowns = tuple[Float[Array, "ny1 nx1 2"], Float[Array, " n_elements"]]


# Named scopes of an iteration's parts (``op_name`` in the optimised HLO, for a profile of
# the compiled step: ``benchmarks/mudflow_profile.py``): the residual's linearisation (one law
# update and the tangent) with the preconditioner's set-up, the Krylov solve (its Jacobian
# products and preconditioner applications) and the line search (a law update per trial).
LINEARISATION_SCOPE, LINEAR_SOLVE_SCOPE, LINE_SEARCH_SCOPE = "newton_linearisation", "newton_linear_solve", "newton_line_search"


def _velocity(mesh: Mesh, bc, v) -> Float[Array, "n_nodes 2"]:
    """The nodal velocity [m/s] of the unknowns ``v``. Masked, so that ``R`` does not depend on
    the entries of ``v`` at fixed and slave dofs: its transpose then maps the cotangent of a
    velocity, zero there, into its own range (the adjoint solve is consistent)."""
    return mesh.from_grid(tie(bc, bc.free_mask(mesh) * v) + bc.prescribed_grid(mesh))


def _unknowns(mesh: Mesh, bc, velocity, pressure, project) -> Unknowns:
    """The free dofs of a nodal velocity [m/s] and a pressure [Pa]."""
    return bc.free_mask(mesh) * (mesh.to_grid(velocity) - bc.prescribed_grid(mesh)), project(pressure)


def _projector(settings: FemlipSettings) -> Callable:
    if settings.remove_pressure_mean:
        return lambda p: p - jnp.mean(p)
    return lambda p: p


def _exact(settings: FemlipSettings) -> FemlipSettings:
    """Settings whose linearisation is each law's own split (no secant shift)."""
    return dataclasses.replace(settings, linearisation=Secant(plastic=False))


def _rows(mesh: Mesh, settings, problem, system, velocity, p):
    """``K u + G p - f`` [N/m] on all dofs (folded, nodal) and ``G^T u + C p - h`` [m^2/s]
    per element, for the element data ``system``. With ``remove_pressure_mean`` only the
    pressure's deviation from its mean counts, as in the Stokes solve."""
    p = _projector(settings)(p)
    zero = jnp.zeros(())
    state = StokesSolution(velocity, p, zero, zero, zero, zero, jnp.asarray(True))
    momentum = residual_forces(mesh, problem.bc, system.moments, system.force, state, system.inertia)
    continuity = (
        operators.apply_divergence(mesh, tie(problem.bc, mesh.to_grid(velocity)))
        - mesh.element_area * system.compressibility * p
        - system.continuity_rhs
    )
    return momentum, _projector(settings)(continuity)


def _weighted(mesh: Mesh, bc, momentum, continuity, weight) -> Unknowns:
    """``R``: the free momentum rows [N/m] and the weighted continuity rows."""
    return bc.free_mask(mesh) * mesh.to_grid(momentum), weight * continuity


def _residual(mesh: Mesh, settings: FemlipSettings):
    """``R(x; problem, weight)`` (module docstring), for linearisation and the adjoint."""

    def fn(x: Unknowns, problem, weight) -> Unknowns:
        v, p = x
        velocity = _velocity(mesh, problem.bc, v)
        _, infos, _ = assembly.material_responses(mesh, _exact(settings), problem, velocity)
        momentum, continuity = _rows(mesh, settings, problem, assembly.assemble(mesh, problem, infos), velocity, p)
        return _weighted(mesh, problem.bc, momentum, continuity, weight)

    return fn


class _Evaluation(eqx.Module):
    """The residual rows at an iterate and its element data, from one law update."""

    momentum: Float[Array, "n_nodes 2"]  # K u + G p - f on all dofs [N/m]
    continuity: Float[Array, " n_elements"]  # [m^2/s]
    exact: PyTree  # assembly.System of the laws' own split
    secant: PyTree  # assembly.System of the step's linearisation (the preconditioner's)


def _evaluate(mesh: Mesh, settings, problem, x: Unknowns) -> _Evaluation:
    v, p = x
    velocity = _velocity(mesh, problem.bc, v)
    _, infos, linearised = assembly.material_responses(mesh, settings, problem, velocity)
    exact = assembly.assemble(mesh, problem, infos)
    momentum, continuity = _rows(mesh, settings, problem, exact, velocity, p)
    return _Evaluation(momentum, continuity, exact, assembly.assemble(mesh, problem, linearised))


class _Preconditioner(eqx.Module):
    """``P = M^-1 W^-1``: the block preconditioner after undoing the continuity weight."""

    blocks: BlockPreconditioner
    weight: Float[Array, " n_elements"]

    def __call__(self, z: Unknowns) -> Unknowns:
        zu, zc = z
        if self.blocks.transposed:  # P^T = W^-1 M^-T
            u, p = self.blocks(z)
            return u, p / self.weight
        return self.blocks((zu, zc / self.weight))

    def transpose(self) -> "_Preconditioner":
        return _Preconditioner(self.blocks.transpose(), self.weight)


def _preconditioner(mesh, settings, problem, system, weight) -> _Preconditioner:
    blocks = block_preconditioner(
        mesh, problem.bc, system.moments, system.compressibility, settings.stokes,
        settings.remove_pressure_mean, system.inertia,
    )
    return _Preconditioner(blocks, weight)


def _solve(apply: Callable, precondition: Callable, b: Unknowns, rtol, max_steps: int, restart: int):
    """Right-preconditioned GMRES for ``apply(x) = b``: ``x = P y`` with ``apply(P y) = b``, so
    the residual GMRES measures is that of ``x``. Returns ``x``, the products and whether
    ``|b - apply(x)| <= rtol |b|``."""
    flat, unravel = ravel_pytree(b)

    def product(y):
        return ravel_pytree(apply(precondition(unravel(y))))[0]

    y, products, converged = gmres(product, flat, rtol, max_steps, restart)
    return precondition(unravel(y)), products, converged


class PreconditionedGMRES(lx.AbstractLinearSolver):
    """Right-preconditioned restarted GMRES as a lineax solver (the step's adjoint solve).

    Attributes:
        rtol: relative residual [-] (2-norm over the whole pytree).
        preconditioner: ``P`` with ``P.transpose()`` (no derivatives).
        max_steps: products with the operator at most (static).
        restart: Krylov vectors per cycle (static).
    """

    rtol: float
    preconditioner: _Preconditioner
    max_steps: int = eqx.field(static=True, default=400)
    restart: int = eqx.field(static=True, default=100)

    def init(self, operator, options):
        return operator, self.preconditioner

    def compute(self, state, vector, options):
        operator, preconditioner = state
        x, products, converged = _solve(operator.mv, preconditioner, vector, self.rtol, self.max_steps, self.restart)
        result = lx.RESULTS.where(converged, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        return x, result, {"num_steps": products, "max_steps": self.max_steps}

    def transpose(self, state, options):
        operator, preconditioner = state
        return (operator.transpose(), preconditioner.transpose()), options

    def conj(self, state, options):
        return state, options  # real operators only

    def assume_full_rank(self):
        return True


class _Carry(eqx.Module):
    x: Unknowns
    secant: PyTree  # assembly.System of the step's linearisation at x
    residual: Float[Array, ""]  # |R(x)| [N/m]
    forcing: Float[Array, ""]
    iteration: Int[Array, ""]
    change: Float[Array, ""]  # |du| / |u| of the last step [-]
    history: Float[Array, " k"]
    products: Int[Array, ""]
    failures: Int[Array, ""]
    backtracks: Int[Array, ""]
    picard_steps: Int[Array, ""]
    stokes_converged: Bool[Array, ""]
    scale: Float[Array, ""]  # the stopping test's force scale [N/m]
    weight: Float[Array, " n_elements"]  # the continuity weight [Pa s / m]


class _Search(eqx.Module):
    alpha: Float[Array, ""]  # step length of the next trial
    tries: Int[Array, ""]
    accepted: Bool[Array, ""]
    fallback: Bool[Array, ""]  # the accepted point is a Picard step
    x: Unknowns
    residual: Float[Array, ""]
    secant: PyTree
    stokes_converged: Bool[Array, ""]
    scale: Float[Array, ""]
    weight: Float[Array, " n_elements"]


def _scale_and_weight(mesh: Mesh, problem, first: _Evaluation, body_force: Float[Array, "n_nodes 2"]):
    """The force scale of the stopping test [N/m] and the continuity weight [Pa s / m]
    (module docstring) from the evaluation at the first iterate; ``body_force`` is the folded
    body force [N/m]."""
    bc = problem.bc
    lifting = assembly.lifting_force(mesh, bc, first.exact.moments, first.exact.inertia)
    external = bc.free_mask(mesh) * mesh.to_grid(body_force - lifting)
    internal = first.momentum + body_force
    scale = jnp.maximum(norm(external), norm(internal))
    secant = first.secant
    # One weight for every element, the stiffest element's: an element's own Schur scaling
    # would weigh the continuity of near-inviscid air (eta 1e-2 Pa s) some 1e6 times below the
    # mud's, and a converged step could leave air pockets swelling under the mud's weight.
    stiffest = jnp.max(pressure_scaling(mesh, secant.moments, secant.compressibility, secant.inertia))
    weight = jnp.full(mesh.n_elements, jnp.sqrt(mesh.element_area) * stiffest)
    return jnp.where(scale > 0, scale, 1.0), weight


def _iterate(mesh: Mesh, settings: FemlipSettings, problem, x0: Unknowns) -> _Carry:
    """The Newton loop from ``x0`` (no derivatives): the final carry.

    Its first pass evaluates the laws at ``x0`` only (no linear solve), through the line
    search's own evaluation: that pass sets the force scale and the continuity weight. Every
    trial point then shares one law update in the program: XLA inlines each call site, and
    a law update is a fifth of the compiled step (docs/performance.md)."""
    newton: Newton = settings.solver
    bc = problem.bc
    residual = _residual(mesh, settings)
    project = _projector(settings)
    body_force = mesh.from_grid(fold(bc, mesh.to_grid(problem.body_force)))

    def size(evaluation: _Evaluation, weight):
        value = norm(ravel_pytree(_weighted(mesh, bc, evaluation.momentum, evaluation.continuity, weight))[0])
        return jnp.where(jnp.isfinite(value), value, jnp.inf)

    def cond(c: _Carry):
        going = (c.residual > newton.rtol * c.scale) & jnp.isfinite(c.residual) & (c.iteration < newton.max_iterations)
        return (c.iteration < 0) | going

    def body(c: _Carry):
        first = c.iteration < 0

        def direction():
            with jax.named_scope(LINEARISATION_SCOPE):
                r, jvp = jax.linearize(lambda x: residual(x, problem, c.weight), c.x)
                precondition = _preconditioner(mesh, settings, problem, c.secant, c.weight)
            with jax.named_scope(LINEAR_SOLVE_SCOPE):
                dx, products, solved = _solve(
                    jvp, precondition, jax.tree.map(jnp.negative, r), c.forcing, newton.gmres_max_steps,
                    newton.gmres_restart,
                )
            return dx, jnp.asarray(products, jnp.int32), jnp.asarray(solved)

        def stay():
            return jax.tree.map(jnp.zeros_like, c.x), jnp.zeros((), jnp.int32), jnp.asarray(True)

        dx, products, solved = jax.lax.cond(first, stay, direction)
        velocity = _velocity(mesh, bc, c.x[0])

        def picard():
            solution = assembly.stokes(mesh, settings, problem, c.secant, initial=(velocity, c.x[1]))
            return _unknowns(mesh, bc, solution.velocity, solution.pressure, project), solution.converged

        def newton_trial(alpha):
            return jax.tree.map(lambda a, b: a + alpha * b, c.x, dx), jnp.asarray(True)

        # Trials x + alpha dx, alpha = 1, 1/2, ...; past max_backtracks the Picard step,
        # accepted whatever its residual. One law update per trial, in one place; on the
        # first pass the one trial is x0 itself.
        def search(s: _Search):
            fallback = (s.tries > newton.max_backtracks) & ~first
            x, stokes_ok = jax.lax.cond(fallback, picard, lambda: newton_trial(s.alpha))
            evaluation = _evaluate(mesh, settings, problem, x)
            # Only the first pass sets them: no operator product for them at later trials.
            scale, weight = jax.lax.cond(
                first, lambda: _scale_and_weight(mesh, problem, evaluation, body_force), lambda: (c.scale, c.weight)
            )
            new_size = size(evaluation, weight)
            decrease = 1.0 - newton.sufficient_decrease * s.alpha * (1.0 - c.forcing)
            return _Search(
                alpha=0.5 * s.alpha,
                tries=s.tries + 1,
                accepted=first | fallback | (new_size <= decrease * c.residual),
                fallback=fallback,
                x=x,
                residual=new_size,
                secant=evaluation.secant,
                stokes_converged=stokes_ok,
                scale=scale,
                weight=weight,
            )

        start = _Search(
            jnp.asarray(1.0), jnp.asarray(0), jnp.asarray(False), jnp.asarray(False), c.x, c.residual, c.secant,
            jnp.asarray(True), c.scale, c.weight,
        )
        with jax.named_scope(LINE_SEARCH_SCOPE):
            found = jax.lax.while_loop(lambda s: ~s.accepted, search, start)
        # Eisenstat-Walker choice 2, safeguarded against a sudden drop of the forcing term
        # and floored where the tolerance is near (no oversolving of the last step).
        exponent, gamma = newton.forcing_exponent, newton.forcing_gamma
        target = newton.rtol * found.scale
        forcing = gamma * (found.residual / c.residual) ** exponent
        safeguard = gamma * c.forcing**exponent
        forcing = jnp.where(safeguard > 0.1, jnp.maximum(forcing, safeguard), forcing)
        forcing = jnp.minimum(newton.forcing_max, jnp.maximum(forcing, 0.5 * target / found.residual))
        forcing = jnp.where(jnp.isfinite(forcing), forcing, newton.forcing_max)
        new_velocity = _velocity(mesh, bc, found.x[0])
        change = norm(new_velocity - velocity) / jnp.maximum(norm(new_velocity), jnp.finfo(float).tiny)
        return _Carry(
            x=found.x,
            secant=found.secant,
            residual=found.residual,
            forcing=jnp.where(first, c.forcing, forcing),
            iteration=c.iteration + 1,
            change=jnp.where(first, jnp.inf, change),
            history=c.history.at[c.iteration + 1].set(found.residual / found.scale),
            products=c.products + products,
            failures=c.failures + (~solved).astype(jnp.int32),
            backtracks=c.backtracks + found.tries - 1,
            picard_steps=c.picard_steps + found.fallback.astype(jnp.int32),
            stokes_converged=c.stokes_converged & found.stokes_converged,
            scale=found.scale,
            weight=found.weight,
        )

    zero = jnp.asarray(0)
    # The first pass replaces every placeholder: the element data's shapes, an infinite
    # residual, a unit scale and weight.
    secant = jax.tree.map(
        lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), jax.eval_shape(lambda: _evaluate(mesh, settings, problem, x0).secant)
    )
    start = _Carry(
        x0, secant, jnp.asarray(jnp.inf), jnp.asarray(newton.forcing_initial), jnp.asarray(-1), jnp.asarray(jnp.inf),
        jnp.full(newton.max_iterations + 1, jnp.nan), zero, zero, zero, zero, jnp.asarray(True), jnp.asarray(1.0),
        jnp.ones(mesh.n_elements),
    )
    return jax.lax.while_loop(cond, body, start)


def _residual_rewrite(root, _, inputs):
    """``R(x)``: its Jacobian in ``x`` and the parameters gives the root's tangent."""
    _, residual, problem, weight, *_ = inputs  # the adjoint appends its loop
    return residual(root, problem, weight)


def solve(
    mesh: Mesh, settings: FemlipSettings, problem, initial_velocity: Float[Array, "n_nodes 2"]
) -> tuple[Float[Array, "n_nodes 2"], Float[Array, " n_elements"], Bool[Array, ""], Float[Array, ""],
           Float[Array, ""], Int[Array, ""], Bool[Array, ""], NewtonStats]:
    """Newton's method for the step ``problem`` (an ``assembly.Problem``) from ``initial_velocity``.

    The first pressure is the particles' mean pressure per element (their old one). Returns
    the velocity [m/s] and pressure [Pa] (differentiable by the implicit function theorem),
    whether the residual met ``rtol``, the relative residual and velocity change of the
    last iteration, the iterations, whether every fallback Stokes solve converged, and the
    statistics.
    """
    newton: Newton = settings.solver
    project = _projector(settings)
    loop_problem = jax.lax.stop_gradient(problem)
    loop_u0 = jax.lax.stop_gradient(initial_velocity)
    area = jax.ops.segment_sum(loop_problem.weights, loop_problem.element, num_segments=mesh.n_elements)
    old_pressure = jax.ops.segment_sum(
        loop_problem.weights * jax.vmap(mean_pressure)(loop_problem.states.stress), loop_problem.element,
        num_segments=mesh.n_elements,
    ) / jnp.where(area > 0, area, 1.0)
    x0 = _unknowns(mesh, loop_problem.bc, loop_u0, old_pressure, project)
    final = _iterate(mesh, settings, loop_problem, x0)
    scale, weight = final.scale, final.weight
    converged = final.residual <= newton.rtol * scale
    adjoint = optx.ImplicitAdjoint(
        linear_solver=PreconditionedGMRES(
            rtol=settings.adjoint_rtol,
            preconditioner=_preconditioner(mesh, settings, loop_problem, final.secant, weight),
            max_steps=settings.adjoint_max_steps,
            restart=newton.gmres_restart,
        )
    )
    residual = eqx.filter_closure_convert(_residual(mesh, settings), final.x, problem, weight)
    x, _ = adjoint.apply(assembly.given_root, _residual_rewrite, (final.x, residual, problem, weight), frozenset())
    stats = NewtonStats(
        history=final.history,
        linear_products=final.products,
        linear_failures=final.failures,
        backtracks=final.backtracks,
        picard_steps=final.picard_steps,
        scale=scale,
    )
    return (
        _velocity(mesh, problem.bc, x[0]), project(x[1]), converged, final.residual / scale, final.change, final.iteration,
        final.stokes_converged, stats,
    )
