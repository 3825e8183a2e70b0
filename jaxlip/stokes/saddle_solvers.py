"""The lineax solvers of the Stokes saddle point: Schur-complement CG
(``SchurComplementCG``) and block-preconditioned MINRES (``BlockMINRES``). Each carries its
own tolerances and limits, and an instance is what ``StokesSettings.solver`` takes. The
``solve`` module docstring describes the method."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx

from .krylov import dot, norm, pcg

# Residuals below this fraction of the size of their terms are rounding noise.
_ROUNDING = 1e3 * float(jnp.finfo(jnp.float64).eps)


def _check_ratio(owner: str, name: str, value) -> None:
    # Only Python floats are checked: a traced value (a solver built under jit) has no value yet.
    if isinstance(value, float) and not 0.0 < value < 1.0:
        raise ValueError(f"{owner}: {name}={value} must lie in (0, 1)")


def _check_count(owner: str, name: str, value: int) -> None:
    if value < 1:
        raise ValueError(f"{owner}: {name}={value} must be >= 1")


class _AbstractSymmetricSolver(lx.AbstractLinearSolver):
    """A solver of the (real, symmetric) saddle point: its transposed solve, which lineax
    needs for reverse mode, is the same solve with the same state."""

    def transpose(self, state, options):
        return state, options

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


class SchurComplementCG(_AbstractSymmetricSolver):
    """Schur-complement CG for the Stokes saddle point (a lineax solver; the library default).

    Attributes:
        rtol: outer (pressure) relative residual to stop at [-], in ``(0, 1)``.
        inner_rtol: relative residual of each inner (velocity) CG solve [-], in ``(0, 1)``.
        max_outer: outer CG iterations at most (static).
        max_inner: CG iterations of each inner solve at most, one V-cycle each (static).

    ``options["system"]`` is the (stop-gradient) ``SaddlePoint`` of the operator being
    solved, ``options["multigrid"]`` the velocity preconditioner, ``options["pressure_scale"]``
    the diagonal pressure preconditioner. The operator is symmetric, so the transposed
    solve lineax needs for reverse mode is the same solve.
    """

    rtol: float = 1e-8
    inner_rtol: float = 1e-9
    max_outer: int = eqx.field(static=True, default=200)
    max_inner: int = eqx.field(static=True, default=300)

    def __check_init__(self):
        for name in ("rtol", "inner_rtol"):
            _check_ratio("SchurComplementCG", name, getattr(self, name))
        for name in ("max_outer", "max_inner"):
            _check_count("SchurComplementCG", name, getattr(self, name))

    def init(self, operator, options: dict[str, Any]):
        return options["system"], options["multigrid"], options["pressure_scale"]

    def compute(self, state, vector, options):
        system, multigrid, pressure_scale = state
        f, h = vector

        def solve_velocity(rhs):
            return pcg(system.apply_a, multigrid, rhs, self.inner_rtol, self.max_inner)

        def precondition_pressure(r):
            return system.project(pressure_scale * system.project(r))

        u_first, inner_first, ok_first = solve_velocity(f)
        # Residual of S p = G^T A^{-1} f - h at p = 0.
        r0 = system.project(system.apply_gt(u_first) - h)
        z0 = precondition_pressure(r0)
        # Where A^{-1} f is already divergence-free (Poiseuille flow, a fluid at rest) r0 is
        # rounding noise and rtol |r0| is out of reach: CG then iterates on noise, and the
        # checkerboard modes of Q1-P0 let the pressure grow without bound. A floor at
        # rounding level relative to the size of the continuity equation's terms stops it
        # and leaves every other solve's criterion as it was.
        magnitude = system.gt_magnitude(u_first)
        floor = _ROUNDING * jnp.maximum(norm(h), norm(magnitude))
        target = jnp.maximum(self.rtol * norm(r0), floor)

        def cond(carry):
            *_, r, _, _, step, _, _ = carry
            return (norm(r) > target) & (step < self.max_outer)

        def body(carry):
            u, p, r, d, gamma, step, inner_total, inner_ok = carry
            w, inner, ok = solve_velocity(system.apply_g(d))
            sd = system.project(system.apply_gt(w) - system.apply_c(d))
            alpha = gamma / dot(d, sd)
            u, p, r = u - alpha * w, p + alpha * d, r - alpha * sd
            z = precondition_pressure(r)
            gamma_new = dot(r, z)
            d = z + (gamma_new / gamma) * d
            return u, p, r, d, gamma_new, step + 1, inner_total + inner, inner_ok & ok

        init = (u_first, jnp.zeros_like(h), r0, z0, dot(r0, z0), jnp.array(0), inner_first, ok_first)
        u, p, r, _, _, outer, inner_total, inner_ok = jax.lax.while_loop(cond, body, init)
        converged = inner_ok & (norm(r) <= target)
        result = lx.RESULTS.where(converged, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        stats = {"outer_iterations": outer, "inner_iterations": inner_total / (outer + 1)}
        return (u, p), result, stats


class BlockMINRES(_AbstractSymmetricSolver):
    """MINRES on the whole saddle point with a block-diagonal preconditioner (a lineax solver).

    The preconditioner is ``diag(V, D)``: one multigrid V-cycle ``V`` for the velocity block
    and the diagonal pressure scaling ``D`` of ``SchurComplementCG`` for the pressure, both
    symmetric positive definite, so the preconditioned system stays symmetric and MINRES
    (short recurrences, no restarts) applies. An iteration costs one V-cycle and one
    operator application, where ``SchurComplementCG`` pays a whole inner CG (10-20
    V-cycles) per outer iteration; it pays off where the outer count is large (Q1-P0's
    weak inf-sup modes in nearly incompressible regions; docs/stokes.md). It stops when
    the residual in the preconditioner's norm, ``sqrt(r^T P r)``, falls below ``rtol`` times
    that of the right-hand side. Same ``options`` as ``SchurComplementCG``, and
    ``options["initial"]``, a first guess (``solve_stokes(..., initial=...)``).

    Attributes:
        rtol: residual in the preconditioner's norm to stop at, relative to the right-hand
            side's [-], in ``(0, 1)``. Two orders below ``SchurComplementCG.rtol`` its
            velocities are about as accurate (docs/stokes.md).
        max_steps: MINRES iterations at most, one V-cycle each (static).
    """

    rtol: float = 1e-10
    max_steps: int = eqx.field(static=True, default=3000)

    def __check_init__(self):
        _check_ratio("BlockMINRES", "rtol", self.rtol)
        _check_count("BlockMINRES", "max_steps", self.max_steps)

    def init(self, operator, options: dict[str, Any]):
        return operator, options["system"], options["multigrid"], options["pressure_scale"]

    def compute(self, state, vector, options):
        operator, system, multigrid, pressure_scale = state

        def precondition(r):
            ru, rp = r
            return multigrid(ru), system.project(pressure_scale * system.project(rp))

        def axpy(a, x, y):  # a x + y on (u, p) pairs
            return jax.tree.map(lambda xi, yi: a * xi + yi, x, y)

        def inner(x, y):
            return sum(dot(a, b) for a, b in zip(x, y))

        zero = jax.tree.map(jnp.zeros_like, vector)
        z = precondition(vector)
        beta1 = jnp.sqrt(jnp.maximum(inner(vector, z), 0.0))
        target = self.rtol * beta1
        tiny = jnp.finfo(beta1.dtype).tiny
        # From a guess x0 MINRES solves for the correction (residual b - A x0), where that
        # residual is the smaller; the target stays relative to b.
        x0, r0, z0, beta0 = zero, vector, z, beta1
        if "initial" in options:
            guess = options["initial"]
            residual = axpy(-1.0, operator.mv(guess), vector)
            z_guess = precondition(residual)
            beta_guess = jnp.sqrt(jnp.maximum(inner(residual, z_guess), 0.0))
            use = beta_guess < beta1
            pick = lambda a, b: jax.tree.map(lambda ai, bi: jnp.where(use, ai, bi), a, b)  # noqa: E731
            x0, r0, z0 = pick(guess, zero), pick(residual, vector), pick(z_guess, z)
            beta0 = jnp.where(use, beta_guess, beta1)

        # Paige & Saunders' recurrences: Lanczos vectors r_prev, r (unpreconditioned) and
        # z = P r; the QR factorisation of the tridiagonal by Givens rotations (cs, sn);
        # search directions w_prev, w; phibar is the current residual's P-norm.
        def cond(c):
            return (c["phibar"] > target) & (c["step"] < self.max_steps) & ~c["indefinite"]

        def body(c):
            beta = c["beta"]
            v = jax.tree.map(lambda zi: zi / beta, c["z"])
            y = operator.mv(v)
            # The Lanczos three-term recurrence (no previous vector in the first step).
            first = c["beta_prev"] == 0
            y = axpy(-jnp.where(first, 0.0, beta / jnp.where(first, 1.0, c["beta_prev"])), c["r_prev"], y)
            alpha = inner(v, y)
            y = axpy(-alpha / beta, c["r"], y)
            z = precondition(y)
            curvature = inner(y, z)
            beta_new = jnp.sqrt(jnp.maximum(curvature, 0.0))
            delta = c["cs"] * c["dbar"] + c["sn"] * alpha
            gbar = c["sn"] * c["dbar"] - c["cs"] * alpha
            epsilon = c["sn"] * beta_new
            dbar = -c["cs"] * beta_new
            gamma = jnp.maximum(jnp.sqrt(gbar**2 + beta_new**2), tiny)
            cs, sn = gbar / gamma, beta_new / gamma
            phi = cs * c["phibar"]
            w = jax.tree.map(
                lambda vi, w1, w2: (vi - c["epsilon"] * w1 - delta * w2) / gamma, v, c["w_prev"], c["w"]
            )
            return {
                "x": axpy(phi, w, c["x"]), "r_prev": c["r"], "r": y, "z": z, "beta_prev": beta,
                "beta": jnp.where(beta_new > 0, beta_new, 1.0), "cs": cs, "sn": sn, "dbar": dbar,
                "epsilon": epsilon, "phibar": sn * c["phibar"], "w_prev": c["w"], "w": w,
                "step": c["step"] + 1,
                # y^T P y < 0: the preconditioner is not positive definite; MINRES would stop
                # on a spurious zero residual estimate, so this counts as a failure.
                "indefinite": c["indefinite"] | (curvature < 0.0),
            }

        init = {
            "x": x0, "r_prev": r0, "r": r0, "z": z0, "beta_prev": jnp.zeros_like(beta1),
            "beta": jnp.where(beta0 > 0, beta0, 1.0), "cs": -jnp.ones_like(beta1), "sn": jnp.zeros_like(beta1),
            "dbar": jnp.zeros_like(beta1), "epsilon": jnp.zeros_like(beta1), "phibar": beta0,
            "w_prev": zero, "w": zero, "step": jnp.array(0), "indefinite": jnp.asarray(False),
        }
        final = jax.lax.while_loop(cond, body, init)
        converged = jnp.isfinite(final["phibar"]) & (final["phibar"] <= target) & ~final["indefinite"]
        result = lx.RESULTS.where(converged, lx.RESULTS.successful, lx.RESULTS.max_steps_reached)
        # One V-cycle per iteration: reported as the outer count with one inner step each.
        stats = {"outer_iterations": final["step"], "inner_iterations": jnp.asarray(1.0)}
        return final["x"], result, stats
