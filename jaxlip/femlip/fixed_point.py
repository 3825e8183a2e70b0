"""The fixed-point iteration of a FEMLIP step, ``u = T(u)`` with ``T`` the map of one
iteration (package docstring): Picard or Anderson iterations, the stall test, and the
gradient of the converged velocity by the implicit function theorem.

A law update costs half a Stokes solve or more on the mudflow, so an iteration does one:
the response to the image ``u'``, which gives its nonlinear residual, is taken only when
that residual is needed and then serves as the next iteration's element data
(``_picard_map``).

Acceleration (``FixedPoint.acceleration``):

- ``Anderson(...)`` (default): type-II Anderson mixing over the last ``Anderson.memory``
  iterates (``_Anderson``): the next iterate combines the last ``m`` images ``T(u_i)``
  with the weights that minimise the linearised residual ``|T(u) - u|`` (a tiny least
  squares, normal equations with a Tikhonov term). It restarts (drops its memory, takes a
  Picard step) when those equations become ill-conditioned, and goes back to the previous
  iterate when an accelerated one raises the residual ``Anderson.restart_growth``-fold.
  The stopping test is the plain iteration's, and the value returned is the last image
  ``T(u_k)`` (the iterate whose residual was measured), so the fixed point is the same.
  Measured (``benchmarks/laws.py``): 16 x 16 Bingham cavity 22 secant iterations instead
  of 89; on the 72 x 48 inclined layer 447, where plain Picard stalls (docs/performance.md).
  Plain Picard stalls on the strip footings at collapse (``tests/test_boundary_value.py``;
  up to 724 iterations per increment with the stall test off, against 74) and on the
  mudflow's FLUID case at tolerance 1e-10 (``tests/test_simulate.py``; docs/performance.md).
  Not yet robust: on the 4 x 32 layer of the tests it does not converge in 300 iterations
  (docs/limitations.md).
- None: plain Picard ``u_k+1 = T(u_k)``.

Gradients: the loop (``optimistix.fixed_point``) runs on inputs without derivatives, and
the converged velocity enters through ``ImplicitAdjoint``: ``jax.grad`` and ``jax.jvp`` of
anything computed from the step solve one linear system with ``I - dT/du`` (matrix-free
GMRES, every product one linearised Stokes solve) instead of differentiating the
iterations. The states and the Stokes solution returned are then recomputed once from the
converged velocity with derivatives switched on. The converged velocity and the loop's
statistics carry the checkpoint name ``FIXED_POINT``, so a caller under ``jax.checkpoint``
can keep them and not replay the loop in reverse mode (``simulate`` does). Across a discrete
switch (yield, phase change) derivatives are those of the branch the converged state is on.
"""

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Bool, Float, Int, PyTree

from ..mesh import Mesh
from ..stokes.krylov import RelativeGMRES, norm
from .assembly import Problem, given_root, momentum_residual, stokes, system_at
from .settings import Anderson, FemlipSettings, FixedPoint

# The name under which ``femlip_step`` tags the converged velocity and the loop's statistics
# (``jax.checkpoint_policies.save_only_these_names``).
FIXED_POINT = "femlip_fixed_point"


class _IterationInfo(eqx.Module):
    """Aux output of one Picard iteration (not differentiated)."""

    residual: Float[Array, ""]  # of the image; inf where it was not measured (_picard_map)
    change: Float[Array, ""]  # _relative_change from the iterate to its image
    stokes_converged: Bool[Array, ""]


def _flag(condition) -> Float[Array, ""]:
    return jnp.asarray(condition).astype(float)


class _Iterate(eqx.Module):
    """What the loop iterates on: the velocity and, to spare material updates, the element
    data of the Stokes solve at that velocity.

    The flags are floats (1 / 0) because ``optimistix.fixed_point`` casts the iterate to
    inexact dtypes.
    """

    velocity: Float[Array, "n_nodes 2"]
    system: PyTree  # System at ``velocity`` where ``known``; stale otherwise
    known: Float[Array, ""]
    wants_residual: Float[Array, ""]  # measure the image's residual even if it moved
    # [Pa] of the last solve: with ``velocity``, the next solve's initial guess (MINRES)
    pressure: Float[Array, " n_elements"]


def _relative_change(difference, image, rtol, atol) -> Float[Array, ""]:
    """``|difference| / max(|image|, atol / rtol)``: below ``rtol`` exactly when
    ``|difference| < max(rtol |image|, atol)``."""
    scale = jnp.maximum(norm(image), atol / rtol)
    return norm(difference) / jnp.where(scale > 0, scale, 1.0)


class _Progress(eqx.Module):
    """Bookkeeping of the stall test (``FixedPoint.stall_window``).

    The distance to convergence of an iterate is ``max(change / rtol, residual /
    residual_rtol)`` (converged below 1). Over the plain (unaccelerated) iterations, in
    windows of ``window``: when a window closes, its least distance is compared with the
    previous window's. The iteration has stalled if it did not fall, or if falling at that
    rate it would still be above 1 at the iteration limit. Such a step would fail anyway;
    stopping it early saves up to ``max_iterations`` expensive iterations (each a Stokes
    solve) before the caller's retry with a shorter step.
    """

    iteration: Int[Array, ""]  # iterations so far
    plain: Int[Array, ""]  # plain (unaccelerated) iterations so far
    best: Float[Array, ""]  # least distance in the current window
    previous: Float[Array, ""]  # least distance in the previous window (inf before it)
    stalled: Bool[Array, ""]

    @staticmethod
    def start() -> "_Progress":
        zero, inf = jnp.asarray(0), jnp.asarray(jnp.inf)
        return _Progress(zero, zero, inf, inf, jnp.asarray(False))

    def update(self, solver, change, residual, plain) -> "_Progress":
        distance = jnp.maximum(change / solver.rtol, residual / solver.residual_rtol)
        count = self.plain + plain.astype(self.plain.dtype)
        best = jnp.where(plain, jnp.minimum(self.best, distance), self.best)
        window = max(solver.stall_window, 1)
        closes = plain & (count % window == 0) & (solver.stall_window > 0)
        remaining = solver.max_iterations - (self.iteration + 1)
        # log of the projected distance at the limit; a window without progress stalls too.
        projected = jnp.log(best) + remaining / window * jnp.log(best / self.previous)
        stalled = closes & jnp.isfinite(self.previous) & ((best >= self.previous) | (projected > 0.0))
        return _Progress(
            iteration=self.iteration + 1,
            plain=count,
            best=jnp.where(closes, jnp.inf, best),
            previous=jnp.where(closes, best, self.previous),
            stalled=self.stalled | stalled,
        )


class _AbstractLoop(optx.AbstractFixedPointSolver):
    """What the step's fixed-point solvers share: their settings (``FixedPoint``: the
    tolerances, the iteration limit, the stall window), the stopping test on the relative
    change AND the nonlinear residual, and the stall test (``_Progress``)."""

    settings: FixedPoint
    norm: Callable = optx.two_norm

    # The settings under the names optimistix's solvers and the stall test read.
    rtol = property(lambda self: self.settings.rtol)
    atol = property(lambda self: self.settings.atol)  # [m/s] absolute floor of the change test
    residual_rtol = property(lambda self: self.settings.residual_rtol)
    stall_window = property(lambda self: self.settings.stall_window)
    max_iterations = property(lambda self: self.settings.max_iterations)

    def plain(self, iteration) -> Bool[Array, ""]:
        """Whether iteration ``iteration`` (from 0) is a plain Picard one."""
        return jnp.asarray(True)

    def next_iterate(self, image: _Iterate, velocity, is_image, iteration) -> _Iterate:
        """Iterate number ``iteration`` (from 0): ``velocity``, which keeps ``image``'s cached
        element data where it is ``image``'s own velocity; its residual is wanted for the
        stall test (plain iterations) and on the last iteration (for the diagnostics)."""
        wants = (self.plain(iteration) & (self.stall_window > 0)) | (iteration >= self.max_iterations - 1)
        return _Iterate(velocity, image.system, image.known * _flag(is_image), _flag(wants), image.pressure)

    def terminate(self, fn, y, args, options, state, tags):
        done = (state.change < self.rtol) & (state.residual < self.residual_rtol)
        stalled = ~done & state.progress.stalled
        return done | stalled, optx.RESULTS.where(stalled, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


class _PicardState(eqx.Module):
    change: Float[Array, ""]
    residual: Float[Array, ""]
    stokes_converged: Bool[Array, ""]  # every solve so far
    progress: _Progress


class _Picard(_AbstractLoop):
    """``u_k+1 = T(u_k)`` until the relative change AND the nonlinear residual are small,
    or until the stall test (``_Progress``) gives up."""

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return _PicardState(jnp.asarray(jnp.inf), jnp.asarray(jnp.inf), jnp.asarray(True), _Progress.start())

    def step(self, fn, y, args, options, state, tags):
        image, aux = fn(y, args)
        progress = state.progress.update(self, aux.change, aux.residual, jnp.asarray(True))
        new_y = self.next_iterate(image, image.velocity, True, progress.iteration)
        return new_y, _PicardState(aux.change, aux.residual, state.stokes_converged & aux.stokes_converged, progress), aux


class _AndersonState(eqx.Module):
    change: Float[Array, ""]
    residual: Float[Array, ""]
    stokes_converged: Bool[Array, ""]  # every solve so far
    previous_x: Float[Array, " n"]  # last accepted iterate (flattened)
    previous_f: Float[Array, " n"]  # its fixed-point residual T(x) - x
    has_previous: Bool[Array, ""]
    dx: Float[Array, "m n"]  # ring buffer of iterate differences
    df: Float[Array, "m n"]  # and of residual differences
    valid: Bool[Array, " m"]
    head: Int[Array, ""]  # next slot of the ring
    restarts: Int[Array, ""]
    progress: _Progress


class _Anderson(_AbstractLoop):
    """Type-II Anderson acceleration of ``u = T(u)``, with restarts.

    With ``f_k = T(x_k) - x_k`` and the last ``m`` differences ``dX = [x_i+1 - x_i]``,
    ``dF = [f_i+1 - f_i]``: ``gamma = argmin |f_k - dF gamma|`` and
    ``x_k+1 = x_k + beta f_k - (dX + beta dF) gamma``. The least squares is solved through
    its (at most m x m) normal equations on unit-scaled columns plus a Tikhonov term.
    Its settings are ``FixedPoint.acceleration`` (an ``Anderson``): ``m`` is its ``memory``,
    ``beta`` its ``mixing``. Safeguards: when those equations are worse conditioned than
    ``max_condition`` the memory is dropped and the step is a (damped) Picard step; when
    an accelerated iterate has a residual ``restart_growth`` times that of the previous
    one, the memory is dropped and the iteration goes back to the previous iterate and
    takes a Picard step from it. After ``iterations`` iterations without convergence it
    gives up the acceleration and takes plain Picard steps (a stagnating Anderson iteration
    is not rescued by more of the same; the plain one, slower, can still converge). Stops on the
    same test as ``_Picard``, and then returns ``T(x_k)`` (whose residual was measured),
    so the fixed point is the plain iteration's. The stall test (``_Progress``) watches
    the plain iterations only: the accelerated ones are erratic by nature.
    """

    @property
    def anderson(self) -> Anderson:
        """The mixing's settings: ``FixedPoint.acceleration``."""
        return self.settings.acceleration

    def plain(self, iteration) -> Bool[Array, ""]:
        return jnp.asarray(iteration >= self.anderson.iterations)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        n, dtype = y.velocity.size, y.velocity.dtype
        history = jnp.zeros((self.anderson.memory, n), dtype)
        return _AndersonState(
            change=jnp.asarray(jnp.inf),
            residual=jnp.asarray(jnp.inf),
            stokes_converged=jnp.asarray(True),
            previous_x=jnp.zeros(n, dtype),
            previous_f=jnp.zeros(n, dtype),
            has_previous=jnp.asarray(False),
            dx=history,
            df=history,
            valid=jnp.zeros(self.anderson.memory, bool),
            head=jnp.asarray(0),
            restarts=jnp.asarray(0),
            progress=_Progress.start(),
        )

    def step(self, fn, y, args, options, state, tags):
        t, aux = fn(y, args)
        x, image = y.velocity.ravel(), t.velocity.ravel()
        f = image - x
        change = aux.change
        done = (change < self.rtol) & (aux.residual < self.residual_rtol)
        plain = self.plain(state.progress.iteration)
        # Growth safeguard, for accelerated iterates only (a Picard step is never undone).
        grew = ~plain & jnp.any(state.valid) & (norm(f) > self.anderson.restart_growth * norm(state.previous_f))
        add = state.has_previous & ~grew
        dx = jnp.where(add, state.dx.at[state.head].set(x - state.previous_x), state.dx)
        df = jnp.where(add, state.df.at[state.head].set(f - state.previous_f), state.df)
        valid = jnp.where(add, state.valid.at[state.head].set(True), state.valid)
        head = jnp.where(add, (state.head + 1) % self.anderson.memory, state.head)
        # min |f - dF gamma| through unit-diagonal normal equations.
        scale = jnp.sqrt(jnp.sum(df * df, axis=1))
        usable = valid & (scale > 0)
        safe = jnp.where(usable, scale, 1.0)
        columns = jnp.where(usable[:, None], df / safe[:, None], 0.0)
        eye = jnp.eye(self.anderson.memory, dtype=f.dtype)
        gram = jnp.where(usable[:, None] & usable[None, :], columns @ columns.T, eye)
        rhs = jnp.where(usable, columns @ f, 0.0)
        eigenvalues = jnp.linalg.eigvalsh(gram)
        condition = eigenvalues[-1] / jnp.maximum(eigenvalues[0], jnp.finfo(f.dtype).tiny)
        ill = jnp.any(usable) & ~(condition <= self.anderson.max_condition)  # NaN counts as ill
        gamma = jnp.linalg.solve(gram + self.anderson.regularisation * eye, rhs) / safe
        gamma = jnp.where(usable & ~ill, gamma, 0.0)
        beta = self.anderson.mixing
        accelerated = x + beta * f - (dx + beta * df).T @ gamma
        fallback = state.previous_x + beta * state.previous_f
        x_next = jnp.where(plain, image, jnp.where(grew, fallback, accelerated))
        velocity = jnp.where(done, image, x_next).reshape(y.velocity.shape)
        new_y = self.next_iterate(t, velocity, done | plain, state.progress.iteration + 1)
        restart = grew | ill
        new_state = _AndersonState(
            change=change,
            residual=aux.residual,
            stokes_converged=state.stokes_converged & aux.stokes_converged,
            previous_x=jnp.where(grew, state.previous_x, x),
            previous_f=jnp.where(grew, state.previous_f, f),
            has_previous=jnp.asarray(True),
            dx=dx,
            df=df,
            valid=valid & ~restart,
            head=jnp.where(restart, 0, head),
            restarts=state.restarts + restart.astype(state.restarts.dtype),
            progress=state.progress.update(self, change, aux.residual, plain),
        )
        return new_y, new_state, aux


def _image(mesh: Mesh, settings: FemlipSettings):
    """``T(u)``, the velocity of the Stokes solve at the material response to ``u``."""

    def fn(velocity, problem: Problem):
        return stokes(mesh, settings, problem, system_at(mesh, settings, problem, velocity)).velocity

    return fn


def _picard_map(mesh: Mesh, settings: FemlipSettings):
    """``T`` on ``_Iterate``, with its aux.

    A material update can cost more than a Stokes solve on the mudflow (where many plastic
    points iterate their return maps; docs/performance.md, "Cost of the parts of a
    nonlinear iteration"), and measuring the image's nonlinear residual takes one: the
    material response to the image. It is taken only where it is needed: when the change
    is below ``rtol`` (the residual then decides convergence) or the solver asks (the
    stall test's plain iterations, the last iteration). It is also the element data of the
    next iteration when that iterate is the image (plain steps), so it is passed on, not
    recomputed. Either way the iterates are those of the map without these shortcuts.
    """
    loop: FixedPoint = settings.solver

    def fn(iterate: _Iterate, problem: Problem):
        system = jax.lax.cond(
            iterate.known > 0, lambda: iterate.system, lambda: system_at(mesh, settings, problem, iterate.velocity)
        )
        solution = stokes(mesh, settings, problem, system, initial=(iterate.velocity, iterate.pressure))
        velocity = solution.velocity
        change = _relative_change(velocity - iterate.velocity, velocity, loop.rtol, loop.atol)
        measure = (iterate.wants_residual > 0) | (change < loop.rtol)

        def measured():
            new_system = system_at(mesh, settings, problem, velocity)
            return new_system, momentum_residual(mesh, problem.bc, new_system, velocity, solution.pressure)

        new_system, residual = jax.lax.cond(measure, measured, lambda: (system, jnp.asarray(jnp.inf)))
        return (
            _Iterate(velocity, new_system, _flag(measure), iterate.wants_residual, solution.pressure),
            _IterationInfo(residual, change, solution.converged),
        )

    return fn


def _fixed_point_rewrite(root, _, inputs):
    """``T(u) - u``: its Jacobian in ``u`` and the parameters gives the root's tangent."""
    _, image, problem, *_ = inputs
    return image(root, problem) - root


def solve(
    mesh: Mesh, settings: FemlipSettings, problem: Problem, u0: Float[Array, "n_nodes 2"]
) -> tuple[Float[Array, "n_nodes 2"], optx.RESULTS, Int[Array, ""], Float[Array, ""], Float[Array, ""],
           Bool[Array, ""], Int[Array, ""]]:
    """The fixed point ``u = T(u)`` of the step ``problem`` from ``u0``, by the Picard or
    Anderson iteration of ``settings.solver`` (a ``FixedPoint``).

    Returns the converged velocity [m/s] (differentiable by the implicit function theorem),
    the loop's result, its iterations, the relative velocity change and the relative
    nonlinear residual of the last iteration, whether every Stokes solve in it converged,
    and the Anderson restarts.
    """
    adjoint = optx.ImplicitAdjoint(
        linear_solver=RelativeGMRES(rtol=settings.adjoint_rtol, max_steps=settings.adjoint_max_steps)
    )
    loop: FixedPoint = settings.solver
    solver = _Picard(loop) if loop.acceleration is None else _Anderson(loop)
    # The iteration runs without derivatives; they enter through the implicit function
    # theorem at its converged value (below), so reverse mode never replays the loop.
    loop_problem = jax.lax.stop_gradient(problem)
    loop_u0 = jax.lax.stop_gradient(u0)
    y0 = solver.next_iterate(
        _Iterate(
            loop_u0, system_at(mesh, settings, loop_problem, loop_u0), _flag(True), _flag(False),
            jnp.zeros(mesh.n_elements),
        ),
        loop_u0,
        True,
        0,
    )
    fixed = optx.fixed_point(
        _picard_map(mesh, settings),
        solver,
        y0,
        loop_problem,
        has_aux=True,
        max_steps=loop.max_iterations,
        throw=False,
    )
    # Named so that a checkpointed caller (``simulate``) stores them instead of recomputing
    # the whole iteration on the way back: one velocity field and a few scalars per step.
    converged_velocity, loop = jax.tree.map(
        lambda x: checkpoint_name(x, FIXED_POINT),
        (fixed.value.velocity, (fixed.result, fixed.stats["num_steps"], fixed.state.change, fixed.state.residual,
                       fixed.state.stokes_converged, getattr(fixed.state, "restarts", jnp.asarray(0)))),
    )
    velocity, _ = adjoint.apply(
        given_root, _fixed_point_rewrite, (converged_velocity, eqx.filter_closure_convert(_image(mesh, settings), u0, problem), problem), frozenset()
    )
    return velocity, *loop
