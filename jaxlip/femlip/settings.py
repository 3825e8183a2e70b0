"""The records of a FEMLIP step: the laws per particle (``Materials``), the settings of
the step (``FemlipSettings``), the nonlinear solvers it takes, each with its own tolerances
(``FixedPoint`` with its optional ``Anderson`` acceleration, ``Newton``), the
linearisation of the Picard map (``Secant``), and the diagnostics (``StepDiagnostics``,
``NewtonStats``)."""

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PyTree

from ..materials.state import MaterialInfo, MaterialState
from ..stokes import StokesSettings

# Law signature of jaxlip.materials: update(params, state, strain_increment, dt, rotation).
Law = Callable[..., tuple[MaterialState, MaterialInfo]]


def _check_ratio(owner: str, name: str, value, high_closed: bool = False) -> None:
    """``value`` in ``(0, 1)`` (``(0, 1]`` with ``high_closed``). Only Python floats are
    checked: a traced value (settings built under jit) has no value yet."""
    if isinstance(value, float) and not (0.0 < value <= 1.0 if high_closed else 0.0 < value < 1.0):
        raise ValueError(f"{owner}: {name}={value} must lie in (0, 1{']' if high_closed else ')'}")


def _check_count(owner: str, name: str, value: int, low: int = 1, why: str = "") -> None:
    if value < low:
        raise ValueError(f"{owner}: {name}={value} must be >= {low}{why}")


class Anderson(eqx.Module):
    """Type-II Anderson mixing of the fixed-point map, with restarts (``fixed_point``
    module docstring), for ``FixedPoint.acceleration``.

    Attributes:
        memory: previous iterates the Anderson step combines, ``m`` (static).
        mixing: damping ``beta`` in ``(0, 1]`` of the Anderson step (1: undamped) [-].
        regularisation: Tikhonov term added to the unit-diagonal normal equations of the
            Anderson least squares [-].
        max_condition: restart (drop the memory, take a Picard step) when the condition
            number of those normal equations exceeds this [-].
        restart_growth: restart from the last accepted iterate with a Picard step when the
            fixed-point residual ``|T(u) - u|`` grows by more than this factor [-], > 1.
        iterations: accelerated iterations at most; a step not converged by then goes on
            with plain Picard iterations up to ``FixedPoint.max_iterations`` (static).
    """

    memory: int = eqx.field(static=True, default=5)
    mixing: float = 1.0
    regularisation: float = 1e-12
    max_condition: float = 1e10
    restart_growth: float = 10.0
    iterations: int = eqx.field(static=True, default=100)

    def __check_init__(self):
        _check_count("Anderson", "memory", self.memory)
        _check_count("Anderson", "iterations", self.iterations)
        _check_ratio("Anderson", "mixing", self.mixing, high_closed=True)
        if isinstance(self.restart_growth, float) and not self.restart_growth > 1.0:
            raise ValueError(f"Anderson: restart_growth={self.restart_growth} must be > 1")


class FixedPoint(eqx.Module):
    """The fixed-point (Picard) iteration ``u = T(u)`` of the FEMLIP step (``fixed_point``),
    the default nonlinear solver.

    Attributes:
        rtol: relative velocity change ``|u_k+1 - u_k| / |u_k+1|`` to stop at [-].
        atol: absolute velocity change [m/s] (2-norm over the nodal velocities) that also
            counts as converged: the test is ``|u_k+1 - u_k| < max(rtol |u_k+1|, atol)``.
            At rest the velocity is round-off and its relative change never falls below
            ``rtol``; 0 (default) keeps the purely relative test.
        residual_rtol: relative nonlinear momentum residual to stop at [-]: the residual
            of the new velocity and pressure with the element data of the new velocity,
            over ``max(|f - K u_b|, |K u|)`` on the free dofs (``K u_b``: the force of the
            prescribed boundary velocity, which drives a flow without body force).
        max_iterations: Picard iterations at most (static).
        acceleration: ``Anderson(...)`` (default) or None (plain Picard ``u_k+1 =
            T(u_k)``).
        stall_window: plain iterations per window of the stall test (static; 0: off). When
            a window closes, its least distance to the tolerances (``max(change / rtol,
            residual / residual_rtol)``) is compared with the previous window's; the step
            stops as not converged (``StepDiagnostics.stalled``) if it did not fall, or if
            at that rate it would not reach the tolerances by ``max_iterations``. A step
            caught in a limit cycle (points switching state from one iterate to the next)
            then fails after ``Anderson.iterations + 2 stall_window`` iterations or so
            instead of ``max_iterations``, each of them a Stokes solve.
    """

    rtol: float = 1e-7
    atol: float = 0.0
    residual_rtol: float = 1e-6
    max_iterations: int = eqx.field(static=True, default=200)
    acceleration: Anderson | None = Anderson()
    stall_window: int = eqx.field(static=True, default=25)

    def __check_init__(self):
        for name in ("rtol", "residual_rtol"):
            _check_ratio("FixedPoint", name, getattr(self, name))
        if isinstance(self.atol, float) and not self.atol >= 0.0:
            raise ValueError(f"FixedPoint: atol={self.atol} [m/s] must be >= 0")
        _check_count("FixedPoint", "max_iterations", self.max_iterations)
        _check_count("FixedPoint", "stall_window", self.stall_window, low=0, why=" (0: no stall test)")
        if self.acceleration is not None and not isinstance(self.acceleration, Anderson):
            raise ValueError(
                f"FixedPoint: acceleration={self.acceleration!r} must be a jaxlip.femlip.Anderson or None"
            )


class Newton(eqx.Module):
    """Newton's method for the FEMLIP step (``newton`` module docstring), the alternative
    to ``FixedPoint``.

    Attributes:
        rtol: relative residual to stop at [-] (norm and scale: ``newton`` module docstring).
        max_iterations: Newton iterations at most (static).
        forcing_initial: GMRES relative tolerance of the first iteration, ``eta_0`` [-].
        forcing_max: largest forcing term ``eta_max`` [-], in ``(0, 1)``.
        forcing_gamma: ``gamma`` of Eisenstat-Walker choice 2, ``eta_k = gamma
            (|R_k| / |R_k-1|)^alpha``, in ``(0, 1]`` [-].
        forcing_exponent: ``alpha`` of that choice, in ``(1, 2]`` [-] (2: quadratic).
        gmres_restart: Krylov vectors per GMRES cycle (static). The default keeps all
            ``gmres_max_steps`` (no restart): with air pockets under the mud, restarted
            GMRES(60) stalled on the pockets' pressure modes (docs/performance.md).
        gmres_max_steps: GMRES products per Newton iteration at most (static).
        max_backtracks: halvings of the step in the line search before the Picard
            fallback (static).
        sufficient_decrease: ``t`` of the line search's decrease test [-], in ``(0, 1)``.
    """

    rtol: float = 1e-8
    max_iterations: int = eqx.field(static=True, default=40)
    forcing_initial: float = 0.1
    forcing_max: float = 0.9
    forcing_gamma: float = 0.9
    forcing_exponent: float = 2.0
    gmres_restart: int = eqx.field(static=True, default=300)
    gmres_max_steps: int = eqx.field(static=True, default=300)
    max_backtracks: int = eqx.field(static=True, default=6)
    sufficient_decrease: float = 1e-4

    def __check_init__(self):
        for name in ("rtol", "forcing_initial", "forcing_max", "sufficient_decrease"):
            _check_ratio("Newton", name, getattr(self, name))
        _check_ratio("Newton", "forcing_gamma", self.forcing_gamma, high_closed=True)
        if isinstance(self.forcing_exponent, float) and not 1.0 < self.forcing_exponent <= 2.0:
            raise ValueError(f"Newton: forcing_exponent={self.forcing_exponent} must lie in (1, 2]")
        for name in ("max_iterations", "gmres_restart", "gmres_max_steps"):
            _check_count("Newton", name, getattr(self, name))
        _check_count("Newton", "max_backtracks", self.max_backtracks, low=0)


class Secant(eqx.Module):
    """The secant linearisation of the Picard map: ``eta_eff`` as the law gives it
    (``assembly`` module docstring).

    Attributes:
        plastic: give plastic points (those with a plastic correction) their secant
            viscosity (``assembly._plastic_secant_split``; same fixed point) instead of the
            elastic one (static).
        floor: lower bound of that secant over the elastic viscosity [-], in ``(0, 1]``.
    """

    plastic: bool = eqx.field(static=True, default=True)
    floor: float = 1e-3

    def __check_init__(self):
        _check_ratio("Secant", "floor", self.floor, high_closed=True)


class NewtonStats(eqx.Module):
    """How Newton's method went in one step.

    Attributes:
        history: relative residual after each iteration, entry 0 the first iterate's,
            ``(max_iterations + 1,)``; NaN past the last iteration [-].
        linear_products: GMRES products with the Jacobian, all iterations together.
        linear_failures: iterations whose GMRES did not reach its forcing term.
        backtracks: rejected trials of the line search (each one law update), all
            iterations together.
        picard_steps: iterations that fell back to a Picard step.
        scale: the force scale of the relative residual [N/m].
    """

    history: Float[Array, " k"]
    linear_products: Int[Array, ""]
    linear_failures: Int[Array, ""]
    backtracks: Int[Array, ""]
    picard_steps: Int[Array, ""]
    scale: Float[Array, ""]


class Materials(eqx.Module):
    """The constitutive laws of a particle set and which particle follows which.

    Attributes:
        laws: update functions ``law(params, state, strain_increment, dt, rotation)`` of
            ``jaxlip.materials`` (static).
        params: one parameter module per law. With ``per_particle`` its array leaves carry
            a leading particle axis ``(n, ...)``; otherwise they are shared.
        material: ``(n,)`` index into ``laws`` per particle; None when there is one law.
        per_particle: parameters vary by particle (static).
        capacities: per law, None (evaluate the law on every particle and select) or the
            most particles that follow it (static): the law then runs on a compacted
            set of that size only, which pays for expensive laws on a minority of the
            particles (the soil's return map among the air). More particles of the law
            than its capacity are reported as unconverged (``MaterialInfo.converged``).
        active: ``(n,)`` particles to evaluate with a capacity (inactive slots are skipped
            and report converged); None means all.
    """

    laws: tuple[Law, ...] = eqx.field(static=True)
    params: tuple[PyTree, ...]
    material: Int[Array, " n"] | None = None
    per_particle: bool = eqx.field(static=True, default=False)
    capacities: tuple[int | None, ...] | None = eqx.field(static=True, default=None)
    active: Bool[Array, " n"] | None = None

    def __check_init__(self):
        if len(self.laws) != len(self.params) or not self.laws:
            raise ValueError(
                f"Materials: {len(self.laws)} laws and {len(self.params)} parameter sets; "
                "give one parameter set per law, and at least one law"
            )
        if len(self.laws) > 1 and self.material is None:
            raise ValueError("Materials: several laws need a per-particle `material` index")
        if self.capacities is not None:
            if len(self.capacities) != len(self.laws):
                raise ValueError(f"Materials: {len(self.capacities)} capacities for {len(self.laws)} laws")
            if self.per_particle and any(c is not None for c in self.capacities):
                raise ValueError("Materials: capacities need shared (not per-particle) parameters")

    def update(
        self,
        states: MaterialState,
        strain_increment: Float[Array, "n 4"],
        dt: Float[Array, ""],
        rotation: Float[Array, " n"],
    ) -> tuple[MaterialState, MaterialInfo]:
        """All particles' laws from their old ``states`` (batched ``MaterialState``)."""
        params_axis = 0 if self.per_particle else None
        capacities = self.capacities or (None,) * len(self.laws)
        n = strain_increment.shape[0]
        material = jnp.zeros(n, jnp.int32) if self.material is None else self.material
        active = jnp.ones(n, bool) if self.active is None else self.active
        chosen, covered = None, jnp.zeros(n, bool)
        for index, (law, params, capacity) in enumerate(zip(self.laws, self.params, capacities)):
            batched = jax.vmap(law, in_axes=(params_axis, 0, 0, None, 0))
            here = material == index
            if capacity is None:
                result = batched(params, states, strain_increment, dt, rotation)
                if chosen is None:
                    chosen = result
                else:
                    chosen = jax.tree.map(
                        lambda a, b: jnp.where(here.reshape(-1, *([1] * (a.ndim - 1))), a, b), result, chosen
                    )
                covered = covered | here
                continue
            mine = here & active
            # Slots past the law's particles point outside the arrays and are dropped on the
            # scatter; they hold a zero state at rest, which costs any law least (no return map).
            (indices,) = jnp.nonzero(mine, size=capacity, fill_value=n)
            slot_used = indices < n

            def take(a):
                taken = jnp.take(a, indices, axis=0, mode="clip")
                return jnp.where(slot_used.reshape(-1, *([1] * (a.ndim - 1))), taken, jnp.zeros_like(taken))

            result = batched(params, *jax.tree.map(take, (states, strain_increment)), dt, take(rotation))
            if chosen is None:
                chosen = jax.tree.map(lambda r: jnp.zeros((n, *r.shape[1:]), r.dtype), result)
            chosen = jax.tree.map(lambda c, r: c.at[indices].set(r, mode="drop"), chosen, result)
            covered = covered.at[indices].set(True, mode="drop")
        new_states, infos = chosen
        converged = jnp.where(active, infos.converged & covered, True)
        return new_states, eqx.tree_at(lambda i: i.converged, infos, converged)


class FemlipSettings(eqx.Module):
    """How to solve the nonlinear step: the solver, with its own tolerances, the
    linearisation of the Picard map, and what every solver shares.

    The defaults, ``FixedPoint()`` (with ``Anderson()``) and ``Secant()``, are the secant
    Picard iteration with Anderson mixing.

    Attributes:
        solver: ``FixedPoint(...)`` (default) or ``Newton(...)`` (``newton``; its own
            tolerance ``Newton.rtol``, no acceleration or stall test).
        linearisation: ``Secant(...)`` (``assembly`` module docstring): the map of the
            fixed-point iteration; with ``Newton`` the element data of its preconditioner
            and of its Picard fallback.
        on_failure: ``"raise"`` (``eqx.error_if``, also under jit) or ``"flag"`` (static).
        remove_pressure_mean: project out constant pressures; set it for a closed box filled
            with incompressible material only (static).
        stokes: settings of every Stokes solve (their failures are collected, not raised).
        adjoint_rtol: relative residual of the implicit-function-theorem solve [-].
        adjoint_max_steps: products with the linearised map at most in that solve (static;
            each one linearised Stokes solve, ``stokes.krylov.RelativeGMRES``; with
            ``Newton``, one Jacobian product and one preconditioner application).
    """

    solver: FixedPoint | Newton = FixedPoint()
    linearisation: Secant = Secant()
    on_failure: str = eqx.field(static=True, default="raise")
    remove_pressure_mean: bool = eqx.field(static=True, default=False)
    stokes: StokesSettings = StokesSettings()
    # Every product in the adjoint GMRES is a Stokes solve accurate to about its own rtol
    # (1e-8): asking the adjoint for much less than that makes it stagnate on solver noise.
    adjoint_rtol: float = 1e-6
    adjoint_max_steps: int = eqx.field(static=True, default=400)

    def __check_init__(self):
        if not isinstance(self.solver, (FixedPoint, Newton)):
            raise ValueError(
                f"FemlipSettings: solver={self.solver!r} must be a jaxlip.femlip.FixedPoint or Newton"
            )
        if not isinstance(self.linearisation, Secant):
            raise ValueError(f"FemlipSettings: linearisation={self.linearisation!r} must be a jaxlip.femlip.Secant")
        if self.on_failure not in ("raise", "flag"):
            raise ValueError(f"FemlipSettings: on_failure={self.on_failure!r} must be 'raise' or 'flag'")
        _check_ratio("FemlipSettings", "adjoint_rtol", self.adjoint_rtol)


class StepDiagnostics(eqx.Module):
    """How the nonlinear step went.

    Attributes:
        iterations: nonlinear iterations (fixed point: Picard iterations, each a Stokes
            solve; Newton: Newton iterations).
        velocity_change: relative velocity change of the last iteration [-].
        residual: relative nonlinear residual of the last iterate [-] (fixed point: the
            momentum residual; Newton: its norm and scale, ``newton`` module docstring).
        stokes_converged: every Stokes solve inside the loop met its tolerances.
        material_converged: every particle's local solve (return map) converged.
        converged: all of the above within tolerance and iteration limit.
        reactions: nodal reaction forces [N/m] at the fixed dofs (0 elsewhere): the force
            the supports exert on the material, ``boundary.reaction_forces``.
        restarts: fixed point: Anderson restarts (memory dropped; always 0 without
            acceleration); Newton: its Picard fallbacks (``NewtonStats.picard_steps``).
        stalled: the stall test (``FixedPoint.stall_window``) ended the iteration.
        newton: Newton's statistics (residual history, linear products, line search,
            Picard fallbacks) where the step used it (``FemlipSettings.solver``); else None.
    """

    iterations: Int[Array, ""]
    velocity_change: Float[Array, ""]
    residual: Float[Array, ""]
    stokes_converged: Bool[Array, ""]
    material_converged: Bool[Array, ""]
    converged: Bool[Array, ""]
    reactions: Float[Array, "n_nodes 2"]
    restarts: Int[Array, ""]
    stalled: Bool[Array, ""]
    newton: NewtonStats | None = None

    def raise_if_failed(self) -> "StepDiagnostics":
        """Eager check with the figures in the message (outside ``jit``)."""
        if not bool(self.converged):
            raise RuntimeError(
                f"FEMLIP step did not converge: {int(self.iterations)} iterations"
                f"{' (stopped by the stall test)' if bool(self.stalled) else ''}, velocity "
                f"change {float(self.velocity_change):.3e}, residual {float(self.residual):.3e}, "
                f"Stokes solves converged {bool(self.stokes_converged)}, local material solves "
                f"converged {bool(self.material_converged)}"
            )
        return self
