"""The Q1-P0 Stokes saddle-point solve and its implicit differentiation.

Unknowns: nodal velocity ``u`` and element pressure ``p``. With the sign conventions of
``operators``::

    K u + G p = f          (momentum, free dofs; fixed dofs take prescribed values)
    G^T u + C p = h        (continuity; C = -area * compressibility <= 0)

With the optional inertia of model.md section 8 the velocity block is ``K + M / dt``
(``M`` the particles' lumped mass, ``operators.lumped_mass``), everywhere ``K`` appears:
the solve, its multigrid hierarchy, residuals and reactions.

Method: one ``lineax.linear_solve`` of the whole (symmetric, indefinite) saddle point
with ``SchurComplementCG`` passed explicitly. Inside it, the outer CG iterates on the
pressure with ``S = G^T A^{-1} G - C`` (symmetric positive semi-definite),
preconditioned by ``1 / (area / eta_e + area * c_e)``; every application of ``S`` is an
inner CG on the constrained velocity block ``A`` preconditioned by one multigrid
V-cycle, and the velocity is accumulated alongside the pressure (no final velocity
solve). Because the solve is a lineax solve, ``jax.grad`` and ``jax.jvp`` of anything
computed from ``(u, p)`` use lineax's implicit rules: one more saddle-point solve with the
same (symmetric) operator, never a differentiated Krylov iteration. The solver's data
(multigrid hierarchy, preconditioners) are ``stop_gradient``-ed copies of the operator's.

``StokesSettings(method="minres")`` solves the same system with ``BlockMINRES`` instead
(MINRES preconditioned by one V-cycle and the same pressure scaling; no inner solves), which
is 3-4x faster where the outer CG needs tens of iterations, as in the mudflow
(docs/stokes.md); differentiation is the same.

A closed box of incompressible material defines ``p`` up to a constant; then
(``remove_pressure_mean``) the outer operator, its preconditioner and its right-hand
side are projected onto zero-mean pressures, which also holds for the adjoint solve.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Bool, Float, Int

from . import operators
from .boundary import BoundaryConditions, fold, tie
from .mesh import Mesh
from .multigrid import ConstrainedOperator, Multigrid, build_multigrid, constrained_operator, mask_element_matrices
from .solvers import dot, norm, pcg


class StokesSolution(eqx.Module):
    """Velocity [m/s] ``(n_nodes, 2)``, pressure [Pa] ``(n_elements,)`` and solver diagnostics.

    ``inner_iterations`` is the mean number of velocity CG steps per inner solve (1 for
    ``BlockMINRES``, whose ``outer_iterations`` are its iterations, one V-cycle each).
    ``momentum_residual`` and ``continuity_residual`` are true relative residuals of the
    full system recomputed from ``(u, p)``; ``converged`` says whether both Krylov levels
    met their tolerance and the residuals are finite.
    """

    velocity: Float[Array, "n_nodes 2"]
    pressure: Float[Array, " n_elements"]
    outer_iterations: Int[Array, ""]
    inner_iterations: Float[Array, ""]
    momentum_residual: Float[Array, ""]
    continuity_residual: Float[Array, ""]
    converged: Bool[Array, ""]

    def raise_if_failed(self) -> "StokesSolution":
        """Eager check with the figures in the message (outside ``jit``)."""
        if not bool(self.converged):
            raise RuntimeError(
                "Stokes solve did not converge: "
                f"outer iterations {int(self.outer_iterations)}, mean inner iterations "
                f"{float(self.inner_iterations):.1f}, relative momentum residual "
                f"{float(self.momentum_residual):.3e}, continuity residual "
                f"{float(self.continuity_residual):.3e}"
            )
        return self


class StokesSettings(eqx.Module):
    """Solver tolerances and limits (all dimensionless counts or ratios)."""

    rtol: float = 1e-8  # outer (pressure) relative residual
    inner_rtol: float = 1e-9  # inner (velocity) relative residual
    max_outer: int = eqx.field(static=True, default=200)
    max_inner: int = eqx.field(static=True, default=300)
    on_failure: str = eqx.field(static=True, default="raise")  # "raise" or "flag"
    method: str = eqx.field(static=True, default="schur_cg")  # "schur_cg" or "minres"
    minres_rtol: float = 1e-10
    max_minres: int = eqx.field(static=True, default=3000)
    # Two damped-Jacobi sweeps at 0.8 did the least work per solve on SolCx 72x48 and
    # 128x128 among (2, 3) sweeps x (0.6, 0.8) damping (docs/stokes.md).
    mg_sweeps: int = eqx.field(static=True, default=2)
    mg_damping: float = eqx.field(static=True, default=0.8)

    def __check_init__(self):
        if self.method not in ("schur_cg", "minres"):
            raise ValueError(f"StokesSettings: method={self.method!r} must be 'schur_cg' or 'minres'")
        if self.on_failure not in ("raise", "flag"):
            raise ValueError(f"StokesSettings: on_failure={self.on_failure!r} must be 'raise' or 'flag'")
        for name in ("rtol", "inner_rtol", "minres_rtol"):
            value = getattr(self, name)
            if isinstance(value, float) and not 0.0 < value < 1.0:
                raise ValueError(f"StokesSettings: {name}={value} must lie in (0, 1)")


class SaddlePoint(eqx.Module):
    """The blocks of the constrained saddle point on grid arrays, and their actions."""

    mesh: Mesh
    bc: BoundaryConditions
    moments: Float[Array, "n_elements 6"]
    apply_a: ConstrainedOperator  # velocity block: K on the unknowns, identity elsewhere
    compressibility: Float[Array, " n_elements"]
    free: Float[Array, "ny1 nx1 2"]
    remove_pressure_mean: bool = eqx.field(static=True)
    inertia: Float[Array, "n_elements 4"] | None = None

    def project(self, p):
        return p - jnp.mean(p) if self.remove_pressure_mean else p

    def apply_k(self, u):
        """Unconstrained ``K u`` on the periodic dof space (lifting and residuals only)."""
        return fold(self.bc, _apply_velocity_block(self.mesh, self.moments, self.inertia, tie(self.bc, u)))

    def apply_g(self, p):
        return self.free * fold(self.bc, operators.apply_gradient(self.mesh, p))

    def apply_gt(self, u):
        return operators.apply_divergence(self.mesh, tie(self.bc, self.free * u))

    def gt_magnitude(self, u):
        """``|G^T| |u|``: the size of the terms of ``apply_gt(u)``."""
        return operators.divergence_magnitude(self.mesh, tie(self.bc, self.free * u))

    def apply_c(self, p):
        return -self.mesh.element_area * self.compressibility * p

    def mv(self, x):
        u, p = x
        p = self.project(p)
        return self.apply_a(u) + self.apply_g(p), self.project(self.apply_gt(u) + self.apply_c(p))


# Residuals below this fraction of the size of their terms are rounding noise.
_ROUNDING = 1e3 * float(jnp.finfo(jnp.float64).eps)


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
    """Schur-complement CG for the Stokes saddle point (a lineax solver).

    ``options["system"]`` is the (stop-gradient) ``SaddlePoint`` of the operator being
    solved, ``options["multigrid"]`` the velocity preconditioner, ``options["pressure_scale"]``
    the diagonal pressure preconditioner. The operator is symmetric, so the transposed
    solve lineax needs for reverse mode is the same solve.
    """

    rtol: float
    inner_rtol: float
    max_outer: int = eqx.field(static=True)
    max_inner: int = eqx.field(static=True)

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
    that of the right-hand side. Same ``options`` as ``SchurComplementCG``.
    """

    rtol: float
    max_steps: int = eqx.field(static=True)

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


def _apply_velocity_block(mesh: Mesh, moments, inertia, u_grid):
    """``K u`` (plus ``M u / dt`` with inertia) on grid arrays, unconstrained."""
    ku = operators.apply_viscous(mesh, moments, u_grid)
    return ku if inertia is None else ku + operators.apply_lumped_mass(mesh, inertia, u_grid)


def _blocks(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"] | None,
    settings: StokesSettings,
    remove_pressure_mean: bool,
    inertia: Float[Array, "n_elements 4"] | None,
) -> tuple[SaddlePoint, Multigrid, Float[Array, " n_elements"]]:
    """The saddle point of one set of element data, the V-cycle of its velocity block and
    the pressure scaling (``pressure_scaling``); the preconditioner's data carry no
    derivatives."""
    c = jnp.zeros(mesh.n_elements) if compressibility is None else compressibility
    matrices = operators.element_matrices(mesh, moments)
    if inertia is not None:
        matrices = matrices + operators.lumped_mass_matrices(inertia)
    matrices = matrices.reshape(mesh.ny, mesh.nx, 8, 8)
    not_fixed = 1.0 - bc.fixed_grid_mask(mesh)
    free = bc.free_mask(mesh)
    velocity_block = constrained_operator(
        mesh,
        mask_element_matrices(mesh, matrices, not_fixed),
        not_fixed,
        jnp.asarray(bc.slave_mask(mesh), dtype=free.dtype),
        bc.periodic_x,
        bc.periodic_y,
    )
    system = SaddlePoint(
        mesh=mesh,
        bc=bc,
        moments=moments,
        apply_a=velocity_block,
        compressibility=c,
        free=free,
        remove_pressure_mean=remove_pressure_mean,
        inertia=inertia,
    )
    multigrid: Multigrid = build_multigrid(
        mesh, bc, jax.lax.stop_gradient(matrices), sweeps=settings.mg_sweeps, damping=settings.mg_damping
    )
    return system, multigrid, pressure_scaling(mesh, moments, c, inertia)


def pressure_scaling(
    mesh: Mesh,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"],
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> Float[Array, " n_elements"]:
    """``1 / (area / eta_e + area c_e)`` [Pa s / m^2], the diagonal approximation of the
    inverse Schur complement that preconditions the pressure (no derivatives)."""
    eta_e = operators.element_viscosity(mesh, moments)
    if inertia is not None:
        # Where the mass term dominates, the Schur complement's diagonal is about
        # 2 dt / rho per element, i.e. that of a viscosity rho h^2 / (2 dt).
        eta_e = eta_e + 0.5 * jnp.sum(inertia, axis=-1)
    eta_e = jax.lax.stop_gradient(eta_e)
    area = mesh.element_area
    return 1.0 / (area / eta_e + area * jax.lax.stop_gradient(compressibility))


def solve_stokes(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    compressibility: Float[Array, " n_elements"] | None = None,
    continuity_rhs: Float[Array, " n_elements"] | None = None,
    settings: StokesSettings = StokesSettings(),
    remove_pressure_mean: bool | None = None,
    inertia: Float[Array, "n_elements 4"] | None = None,
    initial: tuple[Float[Array, "n_nodes 2"], Float[Array, " n_elements"]] | None = None,
) -> StokesSolution:
    """Solve the Stokes saddle point for one set of element data.

    Args:
        mesh, bc: the mesh and its velocity boundary conditions.
        moments: viscosity moments per element (``operators.viscous_moments``) [Pa s m^2].
        force: nodal right-hand side ``f`` [N/m] (body forces, stress-history forces).
        compressibility: element compressibility ``c`` [1/(Pa s)] (``1/(K dt)``,
            ``1/eta_bulk``); None for incompressible.
        continuity_rhs: ``h`` per element [m^2/s], e.g. ``-area * c * p_old``; None is 0.
        remove_pressure_mean: project out constant pressures; default: when
            ``compressibility`` is None (a closed incompressible box).
        inertia: lumped mass over the time step per element corner, ``m_ea / dt``
            [kg/(m s)] (``operators.lumped_mass``), added to the velocity block: the
            momentum balance becomes ``(K + M/dt) u + G p = f`` with the old momentum
            ``M u_old / dt`` in ``f`` (model.md section 8). None: quasi-static.
        initial: a guess (velocity [m/s], pressure [Pa]) for ``method="minres"``: MINRES
            starts from it where its residual is smaller than the right-hand side's (both
            in the preconditioner's norm), else from zero; the tolerance stays relative to
            the right-hand side, so a good guess saves iterations, not accuracy.
    """
    if initial is not None and settings.method != "minres":
        raise ValueError(f"solve_stokes: an initial guess needs method='minres', not {settings.method!r}")
    if remove_pressure_mean is None:
        remove_pressure_mean = compressibility is None
    # An element without integration points has no stiffness: refuse it here, naming the
    # likely cause, rather than failing later as a non-converged (singular) solve.
    moments = eqx.error_if(
        moments,
        jnp.any(~(moments[:, 0] > 0)),
        "solve_stokes: an element has zero (or non-finite) integrated viscosity, i.e. no "
        "particle with positive weight and viscosity; check QuadratureReport.n_empty and "
        "refill the swarm (population control)",
    )
    h = jnp.zeros(mesh.n_elements) if continuity_rhs is None else continuity_rhs
    system, multigrid, pressure_scale = _blocks(
        mesh, bc, moments, compressibility, settings, remove_pressure_mean, inertia
    )
    frozen = jax.lax.stop_gradient(system)

    # Lifting: prescribed velocities move to the right-hand sides.
    prescribed = bc.prescribed_grid(mesh)
    force_grid = fold(bc, mesh.to_grid(force))
    f0 = system.free * (force_grid - system.apply_k(prescribed))
    h0 = system.project(h - operators.apply_divergence(mesh, prescribed))

    structure = (
        jax.ShapeDtypeStruct(system.free.shape, system.free.dtype),
        jax.ShapeDtypeStruct((mesh.n_elements,), system.free.dtype),
    )
    operator = lx.FunctionLinearOperator(system.mv, structure, tags=lx.symmetric_tag)
    if settings.method == "minres":
        solver = BlockMINRES(settings.minres_rtol, settings.max_minres)
    else:
        solver = SchurComplementCG(settings.rtol, settings.inner_rtol, settings.max_outer, settings.max_inner)
    options = {"system": frozen, "multigrid": multigrid, "pressure_scale": pressure_scale}
    if initial is not None:
        guess_velocity, guess_pressure = jax.lax.stop_gradient(initial)
        options["initial"] = (
            system.free * (mesh.to_grid(guess_velocity) - prescribed),
            system.project(guess_pressure),
        )
    solution = lx.linear_solve(operator, (f0, h0), solver, options=options, throw=False)
    velocity_free, pressure = solution.value
    velocity_grid = tie(bc, velocity_free) + prescribed

    # True residuals of the full system, relative to the size of its terms.
    ku = system.apply_k(velocity_grid)
    gp = fold(bc, operators.apply_gradient(mesh, pressure))
    momentum = system.free * (ku + gp - force_grid)
    # K u over all dofs: at the constrained ones it is the reactions, the size of the stresses
    # even where the free rows of K u cancel (a shear flow driven by a moving wall).
    momentum_scale = jnp.maximum(norm(system.free * force_grid), norm(ku))
    continuity = operators.apply_divergence(mesh, velocity_grid) + system.apply_c(pressure) - h
    continuity_scale = jnp.maximum(norm(h), norm(operators.divergence_magnitude(mesh, velocity_grid)))
    momentum_residual = norm(momentum) / jnp.where(momentum_scale > 0, momentum_scale, 1.0)
    continuity_residual = norm(continuity) / jnp.where(continuity_scale > 0, continuity_scale, 1.0)
    converged = (
        (solution.result == lx.RESULTS.successful)
        & jnp.isfinite(momentum_residual)
        & jnp.isfinite(continuity_residual)
    )
    velocity = mesh.from_grid(velocity_grid)
    if settings.on_failure == "raise":
        velocity = eqx.error_if(
            velocity,
            ~converged,
            "Stokes solve did not converge (inner or outer CG reached its step limit or "
            "produced non-finite values); re-run with StokesSettings(on_failure='flag') and "
            "inspect StokesSolution.raise_if_failed() for iterations and residuals",
        )
    return StokesSolution(
        velocity=velocity,
        pressure=pressure,
        outer_iterations=solution.stats["outer_iterations"],
        inner_iterations=solution.stats["inner_iterations"],
        momentum_residual=momentum_residual,
        continuity_residual=continuity_residual,
        converged=converged,
    )


def residual_forces(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    force: Float[Array, "n_nodes 2"],
    solution: StokesSolution,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> Float[Array, "n_nodes 2"]:
    """Unconstrained nodal residual ``K u + G p - f`` [N/m] (``K + M/dt`` with ``inertia``);
    at fixed dofs, the reactions.

    Periodic slaves are folded into their masters (their rows are zero).
    """
    u_grid = mesh.to_grid(solution.velocity)
    ku = _apply_velocity_block(mesh, moments, inertia, u_grid)
    gp = operators.apply_gradient(mesh, solution.pressure)
    return mesh.from_grid(fold(bc, ku + gp - mesh.to_grid(force)))


class BlockPreconditioner(eqx.Module):
    """Block upper-triangular approximate inverse of the saddle point, for GMRES.

    ``[[A, G], [0, -S]]^-1`` with one V-cycle for ``A^-1`` and the diagonal pressure
    scaling of the Schur solvers for ``S^-1`` (``S = G^T A^-1 G - C``): where both were
    exact the preconditioned operator would have the single eigenvalue 1, so a Krylov
    method on a non-symmetric operator near the saddle point (Newton's Jacobian of the
    nonlinear step) needs few products. ``transposed`` applies the transpose (lower
    triangular), for adjoint solves; the V-cycle and the scaling are symmetric. Carries
    no derivatives.
    """

    system: SaddlePoint
    multigrid: Multigrid
    pressure_scale: Float[Array, " n_elements"]
    transposed: bool = eqx.field(static=True, default=False)

    def _scale(self, rp):
        return self.system.project(self.pressure_scale * self.system.project(rp))

    def __call__(
        self, r: tuple[Float[Array, "ny1 nx1 2"], Float[Array, " n_elements"]]
    ) -> tuple[Float[Array, "ny1 nx1 2"], Float[Array, " n_elements"]]:
        ru, rp = r
        if self.transposed:
            u = self.multigrid(ru)
            return u, -self._scale(rp - self.system.apply_gt(u))
        p = -self._scale(rp)
        return self.multigrid(ru - self.system.apply_g(p)), p

    def transpose(self) -> "BlockPreconditioner":
        return BlockPreconditioner(self.system, self.multigrid, self.pressure_scale, not self.transposed)


def block_preconditioner(
    mesh: Mesh,
    bc: BoundaryConditions,
    moments: Float[Array, "n_elements 6"],
    compressibility: Float[Array, " n_elements"] | None = None,
    settings: StokesSettings = StokesSettings(),
    remove_pressure_mean: bool = False,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> BlockPreconditioner:
    """The ``BlockPreconditioner`` of one set of element data (arguments as ``solve_stokes``),
    acting on the free dofs (grid arrays) and element pressures."""
    system, multigrid, pressure_scale = _blocks(
        mesh, bc, moments, compressibility, settings, remove_pressure_mean, inertia
    )
    return jax.lax.stop_gradient(BlockPreconditioner(system, multigrid, pressure_scale))
