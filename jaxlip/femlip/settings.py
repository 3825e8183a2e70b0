"""The records of a FEMLIP step: the laws per particle (``Materials``), the settings of
the step (``FemlipSettings``) and of Newton's method (``Newton``), and the diagnostics
(``StepDiagnostics``, ``NewtonStats``)."""

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PyTree

from ..materials.state import MaterialInfo, MaterialState
from ..stokes import StokesSettings

LINEARISATIONS = ("secant", "tangent")
ACCELERATIONS = ("auto", "none", "anderson")

# Law signature of jaxlip.materials: update(params, state, strain_increment, dt, rotation).
Law = Callable[..., tuple[MaterialState, MaterialInfo]]


class Newton(eqx.Module):
    """Settings of Newton's method for the FEMLIP step (``newton`` module docstring).

    Attributes:
        rtol: relative residual to stop at [-] (norm and scale: ``newton`` module docstring).
        max_iterations: Newton iterations at most (static).
        forcing_initial: GMRES relative tolerance of the first iteration, ``eta_0`` [-].
        forcing_max: largest forcing term ``eta_max`` [-], in ``(0, 1)``.
        forcing_gamma: ``gamma`` of Eisenstat-Walker choice 2, ``eta_k = gamma
            (|R_k| / |R_k-1|)^alpha``, in ``(0, 1]`` [-].
        forcing_exponent: ``alpha`` of that choice, in ``(1, 2]`` [-] (2: quadratic).
        gmres_restart: Krylov vectors per GMRES cycle (static).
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
    gmres_restart: int = eqx.field(static=True, default=60)
    gmres_max_steps: int = eqx.field(static=True, default=300)
    max_backtracks: int = eqx.field(static=True, default=6)
    sufficient_decrease: float = 1e-4

    def __check_init__(self):
        for name in ("rtol", "forcing_initial", "forcing_max", "sufficient_decrease"):
            value = getattr(self, name)
            if isinstance(value, float) and not 0.0 < value < 1.0:
                raise ValueError(f"Newton: {name}={value} must lie in (0, 1)")
        if isinstance(self.forcing_gamma, float) and not 0.0 < self.forcing_gamma <= 1.0:
            raise ValueError(f"Newton: forcing_gamma={self.forcing_gamma} must lie in (0, 1]")
        if isinstance(self.forcing_exponent, float) and not 1.0 < self.forcing_exponent <= 2.0:
            raise ValueError(f"Newton: forcing_exponent={self.forcing_exponent} must lie in (1, 2]")
        for name in ("max_iterations", "gmres_restart", "gmres_max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"Newton: {name}={getattr(self, name)} must be >= 1")
        if self.max_backtracks < 0:
            raise ValueError(f"Newton: max_backtracks={self.max_backtracks} must be >= 0")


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
    """Tolerances and options of the nonlinear step.

    Attributes:
        rtol: relative velocity change ``|u_k+1 - u_k| / |u_k+1|`` to stop at [-].
        atol: absolute velocity change [m/s] (2-norm over the nodal velocities) that also
            counts as converged: the test is ``|u_k+1 - u_k| < max(rtol |u_k+1|, atol)``.
            At rest the velocity is round-off and its relative change never falls below
            ``rtol``; 0 (default) keeps the purely relative test.
        residual_rtol: relative nonlinear momentum residual to stop at [-]: the residual
            of the new velocity and pressure with the element data of the new velocity,
            over ``max(|f|, |K u|)`` on the free dofs.
        max_iterations: Picard iterations at most (static).
        linearisation: ``"secant"`` or ``"tangent"`` (``assembly`` module docstring; static).
        acceleration: ``"anderson"`` (type-II Anderson mixing of the fixed-point map, with
            restarts; ``fixed_point`` module docstring), ``"none"`` (plain Picard
            ``u_k+1 = T(u_k)``) or ``"auto"``: Anderson for the secant linearisation, none
            for the tangent one (static; ``FemlipSettings.accelerated`` says which applies).
        anderson_memory: previous iterates the Anderson step combines, ``m`` (static).
        anderson_mixing: damping ``beta`` in ``(0, 1]`` of the Anderson step (1: undamped).
        anderson_regularisation: Tikhonov term added to the unit-diagonal normal equations
            of the Anderson least squares [-].
        anderson_max_condition: restart (drop the memory, take a Picard step) when the
            condition number of those normal equations exceeds this [-].
        anderson_restart_growth: restart from the last accepted iterate with a Picard step
            when the fixed-point residual ``|T(u) - u|`` grows by more than this factor [-].
        anderson_iterations: accelerated iterations at most; a step not converged by then
            goes on with plain Picard iterations up to ``max_iterations`` (static).
        stall_window: plain iterations per window of the stall test (static; 0: off). When
            a window closes, its least distance to the tolerances (``max(change / rtol,
            residual / residual_rtol)``) is compared with the previous window's; the step
            stops as not converged (``StepDiagnostics.stalled``) if it did not fall, or if
            at that rate it would not reach the tolerances by ``max_iterations``. A step
            caught in a limit cycle (points switching state from one iterate to the next)
            then fails after ``anderson_iterations + 2 stall_window`` iterations or so
            instead of ``max_iterations``, each of them a Stokes solve.
        plastic_secant: with the secant linearisation, give plastic points (those with a
            plastic correction) their secant viscosity (``assembly._plastic_secant_split``;
            same fixed point) instead of the elastic one (static).
        plastic_secant_floor: lower bound of that secant over the elastic viscosity [-].
        on_failure: ``"raise"`` (``eqx.error_if``, also under jit) or ``"flag"`` (static).
        remove_pressure_mean: project out constant pressures; set it for a closed box filled
            with incompressible material only (static).
        stokes: settings of every Stokes solve (their failures are collected, not raised).
        adjoint_rtol: relative residual of the implicit-function-theorem solve [-].
        adjoint_max_steps: products with the linearised map at most in that solve (static;
            each one linearised Stokes solve, ``stokes.krylov.RelativeGMRES``; with
            ``newton``, one Jacobian product and one preconditioner application).
        newton: ``Newton(...)`` solves the step by Newton's method (``newton``;
            its own tolerance ``Newton.rtol`` replaces ``rtol``, ``atol``,
            ``residual_rtol``, ``max_iterations``, the acceleration and the stall test;
            ``linearisation`` and ``plastic_secant`` shape its preconditioner only). None
            (default): the fixed-point iteration.
    """

    rtol: float = 1e-7
    atol: float = 0.0
    residual_rtol: float = 1e-6
    max_iterations: int = eqx.field(static=True, default=200)
    linearisation: str = eqx.field(static=True, default="secant")
    acceleration: str = eqx.field(static=True, default="auto")
    anderson_memory: int = eqx.field(static=True, default=5)
    anderson_mixing: float = 1.0
    anderson_regularisation: float = 1e-12
    anderson_max_condition: float = 1e10
    anderson_restart_growth: float = 10.0
    anderson_iterations: int = eqx.field(static=True, default=100)
    stall_window: int = eqx.field(static=True, default=25)
    plastic_secant: bool = eqx.field(static=True, default=True)
    plastic_secant_floor: float = 1e-3
    on_failure: str = eqx.field(static=True, default="raise")
    remove_pressure_mean: bool = eqx.field(static=True, default=False)
    stokes: StokesSettings = StokesSettings()
    # Every product in the adjoint GMRES is a Stokes solve accurate to about its own rtol
    # (1e-8): asking the adjoint for much less than that makes it stagnate on solver noise.
    adjoint_rtol: float = 1e-6
    adjoint_max_steps: int = eqx.field(static=True, default=400)
    newton: Newton | None = None

    @property
    def accelerated(self) -> bool:
        """Whether the step uses Anderson acceleration (``"auto"``: with the secant map)."""
        if self.acceleration == "auto":
            return self.linearisation == "secant"
        return self.acceleration == "anderson"

    def __check_init__(self):
        if self.linearisation not in LINEARISATIONS:
            raise ValueError(f"FemlipSettings: linearisation={self.linearisation!r} is not one of {LINEARISATIONS}")
        if self.acceleration not in ACCELERATIONS:
            raise ValueError(f"FemlipSettings: acceleration={self.acceleration!r} is not one of {ACCELERATIONS}")
        if self.anderson_memory < 1:
            raise ValueError(f"FemlipSettings: anderson_memory={self.anderson_memory} must be >= 1")
        if self.anderson_iterations < 1:
            raise ValueError(f"FemlipSettings: anderson_iterations={self.anderson_iterations} must be >= 1")
        if isinstance(self.anderson_mixing, float) and not 0.0 < self.anderson_mixing <= 1.0:
            raise ValueError(f"FemlipSettings: anderson_mixing={self.anderson_mixing} must lie in (0, 1]")
        if isinstance(self.anderson_restart_growth, float) and not self.anderson_restart_growth > 1.0:
            raise ValueError(
                f"FemlipSettings: anderson_restart_growth={self.anderson_restart_growth} must be > 1"
            )
        if isinstance(self.plastic_secant_floor, float) and not 0.0 < self.plastic_secant_floor <= 1.0:
            raise ValueError(
                f"FemlipSettings: plastic_secant_floor={self.plastic_secant_floor} must lie in (0, 1]"
            )
        if self.on_failure not in ("raise", "flag"):
            raise ValueError(f"FemlipSettings: on_failure={self.on_failure!r} must be 'raise' or 'flag'")
        for name in ("rtol", "residual_rtol", "adjoint_rtol"):
            value = getattr(self, name)
            if isinstance(value, float) and not 0.0 < value < 1.0:
                raise ValueError(f"FemlipSettings: {name}={value} must lie in (0, 1)")
        if isinstance(self.atol, float) and not self.atol >= 0.0:
            raise ValueError(f"FemlipSettings: atol={self.atol} [m/s] must be >= 0")
        if self.max_iterations < 1:
            raise ValueError(f"FemlipSettings: max_iterations={self.max_iterations} must be >= 1")
        if self.stall_window < 0:
            raise ValueError(f"FemlipSettings: stall_window={self.stall_window} must be >= 0 (0: no stall test)")
        if self.newton is not None and not isinstance(self.newton, Newton):
            raise ValueError(f"FemlipSettings: newton={self.newton!r} must be a jaxlip.femlip.Newton or None")


class StepDiagnostics(eqx.Module):
    """How the nonlinear step went.

    Attributes:
        iterations: Picard iterations (Stokes solves inside the loop).
        velocity_change: relative velocity change of the last iteration [-].
        residual: relative nonlinear momentum residual of the last iterate [-].
        stokes_converged: every Stokes solve inside the loop met its tolerances.
        material_converged: every particle's local solve (return map) converged.
        converged: all of the above within tolerance and iteration limit.
        reactions: nodal reaction forces [N/m] at the fixed dofs (0 elsewhere): the force
            the supports exert on the material, ``boundary.reaction_forces``.
        restarts: Anderson restarts (memory dropped; always 0 without acceleration).
        stalled: the stall test (``FemlipSettings.stall_window``) ended the iteration.
        newton: Newton's statistics (residual history, linear products, line search,
            Picard fallbacks) where the step used it (``FemlipSettings.newton``); else None.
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
