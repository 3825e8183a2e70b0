"""One nonlinear FEMLIP step on a fixed particle set: Stokes solve <-> material update.

Data flow of one iteration (design.md), for a nodal velocity ``u``:

    u -> velocity gradient at the particles -> strain increment ``D dt`` and spin ``W dt``
      -> law update (every particle, from the OLD state of the step) -> MaterialInfo
      -> element data (viscosity moments, compressibility, forces) -> Stokes solve -> u'

The step is the fixed point ``u = T(u)`` of this map (Picard iterations). A law update
costs half a Stokes solve or more on the mudflow, so an iteration does one: the
response to the image ``u'``, which gives its nonlinear residual, is taken only when that
residual is needed and then serves as the next iteration's element data (``_picard_map``).
Each law splits
its new stress as (``materials.state.MaterialInfo``)

    sigma = 2 eta_eff dev(d) + tr(d) / c * I + H - P,      c = inverse_bulk_viscosity

so the assembly puts ``eta_eff`` in the viscous operator, ``c`` in the continuity block and
``S = H - P`` (history minus plastic correction) on the right-hand side. ``S`` splits in
turn: its deviator becomes the nodal force ``-int B^T dev(S)`` (``operators.stress_force``:
the weak form of ``+div dev(S)``, i.e. ``-div(tau_trial - tau_returned)`` for the plastic
part), and its mean ``-p_ref = tr(S) / 3`` enters continuity: for a compressible point the
law's pressure is ``p = p_ref - tr(d) / c`` (model.md section 1, ``p_ref = p_old`` for
elasticity), whose element form is ``G^T u + C p = h`` with ``C = -area c_e`` and
``h = -sum_p w_p c_p p_ref,p``. The pressure of incompressible points (``c = 0``) is the
solve's element pressure; the stored stress of such a point gets that pressure.

Two linearisations (``FemlipSettings.linearisation``), both with the same fixed point:

- ``"secant"``: ``eta_eff`` as the law gives it (plain Picard). Robust; for Bingham the
  contraction factor at a point is ``s_o / J``, so points near the yield surface converge
  slowly.
- ``"tangent"``: per particle, ``eta_eff`` is replaced by the law's tangent viscosity along
  the current deviatoric strain rate ``n``, ``eta_t = (dsigma/dd . n) : n / (2 n : n)``
  (``jax.jvp`` of the law), and ``H`` absorbs the difference so that ``sigma(d)`` is
  unchanged. For a flow whose strain-rate direction does not change (1-D shear) this is
  Newton's method (inclined Bingham layer: 3 iterations where the secant one needs ~470).
  Where the direction turns, the isotropic tangent under-estimates the stiffness across
  the flow direction (``s_o / (2 e_II)`` for Bingham) and the iteration can fail: a 16 x 16
  Bingham lid-driven cavity (``s_o = 2``, ``eta = 1``, lid speed 1) does not converge in
  300 tangent iterations and converges in 95 secant ones. Use it for 1-D flows only.

Acceleration (``FemlipSettings.acceleration``), applied to either linearisation's map:

- ``"anderson"``: type-II Anderson mixing over the last ``anderson_memory``
  iterates (``_Anderson``): the next iterate combines the last ``m`` images ``T(u_i)``
  with the weights that minimise the linearised residual ``|T(u) - u|`` (a tiny least
  squares, normal equations with a Tikhonov term). It restarts (drops its memory, takes a
  Picard step) when those equations become ill-conditioned, and goes back to the previous
  iterate when an accelerated one raises the residual ``anderson_restart_growth``-fold.
  The stopping test is the plain iteration's, and the value returned is the last image
  ``T(u_k)`` (the iterate whose residual was measured), so the fixed point is the same.
  Measured (``benchmarks/laws.py``): 16 x 16 Bingham cavity 23 secant iterations instead
  of 95; 72 x 48 inclined layer 138 instead of 467. Not yet robust: on the 4 x 32 layer
  of the tests it does not converge in 300 iterations (docs/notes.md).
  On the tangent map it hurts: the 72 x 48 layer (3 plain tangent iterations) took ~140
  with it, the accelerated first iterates from rest overshooting.
- ``"none"``: plain Picard ``u_k+1 = T(u_k)``.
- ``"auto"`` (default): ``"anderson"`` with the secant map, ``"none"`` with the tangent.

Newton's method (``FemlipSettings(newton=newton.Newton())``, opt-in; ``jaxlip.newton``)
solves the same discrete step, ``R(u, p) = 0`` for the Stokes residual with the element
data at ``u`` (the fixed point of the map above), by exact Jacobians through the laws,
GMRES preconditioned by the Stokes solve's blocks, and a line search with a Picard
fallback.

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

import dataclasses
from typing import TYPE_CHECKING, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Bool, Float, Int, PyTree

from . import fem, operators
from .boundary import BoundaryConditions, reaction_forces
from .materials.state import MaterialInfo, MaterialState
from .materials.tensors import (
    VOIGT_IDENTITY,
    deviator,
    mean_pressure,
    strain_increment_and_rotation,
    strain_inner,
    stress_norm,
)
from .mesh import Mesh
from .stokes import StokesSettings, StokesSolution, residual_forces, solve_stokes
from .stokes.krylov import RelativeGMRES, norm

if TYPE_CHECKING:  # newton builds on this module
    from .newton import Newton, NewtonStats

LINEARISATIONS = ("secant", "tangent")
ACCELERATIONS = ("auto", "none", "anderson")

# Law signature of jaxlip.materials: update(params, state, strain_increment, dt, rotation).
Law = Callable[..., tuple[MaterialState, MaterialInfo]]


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
        linearisation: ``"secant"`` or ``"tangent"`` (module docstring; static).
        acceleration: ``"anderson"`` (type-II Anderson mixing of the fixed-point map, with
            restarts; module docstring), ``"none"`` (plain Picard ``u_k+1 = T(u_k)``) or
            ``"auto"``: Anderson for the secant linearisation, none for the tangent one
            (static; ``FemlipSettings.accelerated`` says which applies).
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
            plastic correction) their secant viscosity (``_plastic_secant_split``; same
            fixed point) instead of the elastic one (static).
        plastic_secant_floor: lower bound of that secant over the elastic viscosity [-].
        on_failure: ``"raise"`` (``eqx.error_if``, also under jit) or ``"flag"`` (static).
        remove_pressure_mean: project out constant pressures; set it for a closed box filled
            with incompressible material only (static).
        stokes: settings of every Stokes solve (their failures are collected, not raised).
        adjoint_rtol: relative residual of the implicit-function-theorem solve [-].
        adjoint_max_steps: products with the linearised map at most in that solve (static;
            each one linearised Stokes solve, ``stokes.krylov.RelativeGMRES``; with
            ``newton``, one Jacobian product and one preconditioner application).
        newton: ``newton.Newton(...)`` solves the step by Newton's method (``jaxlip.newton``;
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
    newton: "Newton | None" = None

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
        if self.newton is not None:
            from .newton import Newton  # it builds on this module

            if not isinstance(self.newton, Newton):
                raise ValueError(f"FemlipSettings: newton={self.newton!r} must be a jaxlip.newton.Newton or None")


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
    newton: "NewtonStats | None" = None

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


class _Problem(eqx.Module):
    """The dynamic data of a step (everything gradients may flow through)."""

    bc: BoundaryConditions
    element: Int[Array, " n"]
    local: Float[Array, "n 2"]
    weights: Float[Array, " n"]
    materials: Materials
    states: MaterialState
    body_force_density: Float[Array, "n 2"]
    dt: Float[Array, ""]
    inertia: Float[Array, "n_elements 4"] | None


class _System(eqx.Module):
    """Element data of one Stokes solve, assembled from the particles' MaterialInfo."""

    moments: Float[Array, "n_elements 6"]
    force: Float[Array, "n_nodes 2"]
    compressibility: Float[Array, " n_elements"]
    continuity_rhs: Float[Array, " n_elements"]
    inertia: Float[Array, "n_elements 4"] | None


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
    system: PyTree  # _System at ``velocity`` where ``known``; stale otherwise
    known: Float[Array, ""]
    wants_residual: Float[Array, ""]  # measure the image's residual even if it moved
    # [Pa] of the last solve: with ``velocity``, the next solve's initial guess (MINRES)
    pressure: Float[Array, " n_elements"]


def velocity_gradient(
    mesh: Mesh, element: Int[Array, " n"], local: Float[Array, "n 2"], velocity: Float[Array, "n_nodes 2"]
) -> Float[Array, "n 2 2"]:
    """``L[i, j] = d v_i / d x_j`` [1/s] of the Q1 velocity at particles."""
    corner_velocity = velocity[mesh.element_nodes()[element]]  # (n, 4, 2)
    gradients = fem.shape_gradients(local, mesh.hx, mesh.hy)  # (n, 4, 2)
    return jnp.einsum("nai,naj->nij", corner_velocity, gradients)


def _with_viscosity(infos: MaterialInfo, eta, deviatoric_rate) -> MaterialInfo:
    """``infos`` with the viscosity ``eta`` and the history term shifted by
    ``2 (eta_eff - eta) dev(d)``, so that the stress at the rate ``d`` is unchanged."""
    shift = 2.0 * (infos.effective_viscosity - eta)[:, None] * deviatoric_rate * jnp.array([1.0, 1.0, 1.0, 0.5])
    return eqx.tree_at(
        lambda i: (i.effective_viscosity, i.history_stress), infos, (eta, infos.history_stress + shift)
    )


def _tangent_split(materials, states, strain_increment, dt, rotation, infos: MaterialInfo) -> MaterialInfo:
    """Replace the secant viscosity by the tangent one along ``dev(d)``, keeping ``sigma(d)``."""
    rate = strain_increment / dt
    direction = jax.vmap(deviator)(rate)
    size = jax.vmap(strain_inner)(direction, direction)
    defined = size > 0.0  # no direction at zero deviatoric rate: keep the secant

    def stress(increment):
        return materials.update(states, increment, dt, rotation)[0].stress

    _, d_stress = jax.jvp(stress, (strain_increment,), (direction * dt,))
    work = jnp.sum(d_stress * direction, axis=-1)  # (dsigma/dd . n) : n
    tangent = work / (2.0 * jnp.where(defined, size, 1.0))
    # Softening (negative tangent) would make the Stokes operator indefinite.
    eta = jnp.where(defined, jnp.maximum(tangent, 1e-6 * infos.effective_viscosity), infos.effective_viscosity)
    return _with_viscosity(infos, eta, direction)


def _plastic_secant_split(infos: MaterialInfo, strain_increment, dt, floor) -> MaterialInfo:
    """Soften the viscosity of plastic points to their secant, keeping ``sigma(d)``.

    A returned point's deviatoric stress is ``|dev(sigma)| / |dev(trial)|`` of its elastic
    trial's (0 at the apex of the cone); the elastic ``eta_eff`` with the plastic
    correction as a force (model.md 4) makes the iteration a slow initial-stress method
    where large zones sit on the surface. The secant viscosity ``ratio * eta_eff``
    (floored at ``floor * eta_eff``), with the difference moved into the history term,
    has the same fixed point and a linearisation much closer to the points' response.
    """
    rate = strain_increment / dt
    returned = jax.vmap(MaterialInfo.stress_at)(infos, rate)
    trial = returned + infos.plastic_correction
    deviator_size = jax.vmap(lambda s: stress_norm(deviator(s)))  # differentiable at 0 (the apex)
    size_trial, size_returned = deviator_size(trial), deviator_size(returned)
    plastic = jnp.any(infos.plastic_correction != 0.0, axis=-1) & (size_trial > 0.0)
    ratio = jnp.clip(size_returned / jnp.where(plastic, size_trial, 1.0), floor, 1.0)
    eta = jnp.where(plastic, ratio * infos.effective_viscosity, infos.effective_viscosity)
    return _with_viscosity(infos, eta, jax.vmap(deviator)(rate))


# Jitted so that its trace is cached: a step calls it from the Picard map (which the
# fixed-point solver traces several times), the residual and the final update, and a retry
# loop traces the step twice; with equal argument shapes the return maps (the costliest
# part of tracing a step) are traced once instead of about ten times.
@eqx.filter_jit
def _material_responses(mesh: Mesh, settings: FemlipSettings, problem: _Problem, velocity):
    """New states for a nodal velocity (from the step's old states), their MaterialInfo as
    the laws split the stress, and the split of the step's linearisation (same stresses)."""
    gradient = velocity_gradient(mesh, problem.element, problem.local, velocity)
    strain_increment, rotation = jax.vmap(strain_increment_and_rotation, in_axes=(0, None))(
        gradient, problem.dt
    )
    states, infos = problem.materials.update(problem.states, strain_increment, problem.dt, rotation)
    if settings.linearisation == "tangent":
        linearised = _tangent_split(problem.materials, problem.states, strain_increment, problem.dt, rotation, infos)
    elif settings.plastic_secant:
        linearised = _plastic_secant_split(infos, strain_increment, problem.dt, settings.plastic_secant_floor)
    else:
        linearised = infos
    return states, infos, linearised


def _material_response(mesh: Mesh, settings: FemlipSettings, problem: _Problem, velocity):
    """New states and the MaterialInfo of the step's linearisation for a nodal velocity."""
    states, _, infos = _material_responses(mesh, settings, problem, velocity)
    return states, infos


def _assemble(mesh: Mesh, problem: _Problem, infos: MaterialInfo) -> _System:
    """Element data of the Stokes solve from the particles' split of their stress."""
    element, local, weights = problem.element, problem.local, problem.weights
    known = infos.history_stress - infos.plastic_correction  # S = H - P
    c = infos.inverse_bulk_viscosity
    force = operators.body_force(mesh, element, local, weights, problem.body_force_density)
    force = force + operators.stress_force(mesh, element, local, weights, jax.vmap(deviator)(known)[:, (0, 1, 3)])
    reference_pressure = jax.vmap(mean_pressure)(known)
    return _System(
        moments=operators.viscous_moments(mesh, element, local, weights, infos.effective_viscosity),
        force=force,
        compressibility=operators.element_compressibility(mesh, element, weights, c),
        continuity_rhs=-jax.ops.segment_sum(weights * c * reference_pressure, element, num_segments=mesh.n_elements),
        inertia=problem.inertia,
    )


def _stokes(mesh: Mesh, settings: FemlipSettings, problem: _Problem, system: _System, initial=None) -> StokesSolution:
    """The Stokes solve of ``system``. ``initial`` (velocity, pressure) is a first guess for
    MINRES, which starts from it where it is nearer than zero (the loop passes its previous
    solution; the tolerance stays relative to the right-hand side). Zeros stand in for a
    missing guess, so that every call has the same argument types (one trace)."""
    if settings.stokes.method != "minres":
        initial = None
    elif initial is None:
        initial = (jnp.zeros((mesh.n_nodes, 2)), jnp.zeros(mesh.n_elements))
    return _solve_stokes(mesh, settings, problem, system, initial)


@eqx.filter_jit  # traced once per step, as _material_response
def _solve_stokes(mesh: Mesh, settings: FemlipSettings, problem: _Problem, system: _System, initial) -> StokesSolution:
    return solve_stokes(
        mesh,
        problem.bc,
        system.moments,
        system.force,
        system.compressibility,
        system.continuity_rhs,
        settings=dataclasses.replace(settings.stokes, on_failure="flag"),
        remove_pressure_mean=settings.remove_pressure_mean,
        inertia=system.inertia,
        initial=initial,
    )


def _momentum_residual(
    mesh: Mesh, bc: BoundaryConditions, system: _System, velocity, pressure
) -> Float[Array, ""]:
    """Relative momentum residual ``|K u + G p - f| / max(|f|, |K u|)`` on the free dofs."""
    free = ~bc.fixed
    zero = jnp.zeros(())

    def residual(force, p):
        state = StokesSolution(velocity, p, zero, zero, zero, zero, jnp.asarray(True))
        return jnp.where(free, residual_forces(mesh, bc, system.moments, force, state, system.inertia), 0.0)

    full = residual(system.force, pressure)
    ku = residual(jnp.zeros_like(system.force), jnp.zeros_like(pressure))
    scale = jnp.maximum(norm(jnp.where(free, system.force, 0.0)), norm(ku))
    return norm(full) / jnp.where(scale > 0, scale, 1.0)


def _relative_change(difference, image, rtol, atol) -> Float[Array, ""]:
    """``|difference| / max(|image|, atol / rtol)``: below ``rtol`` exactly when
    ``|difference| < max(rtol |image|, atol)``."""
    scale = jnp.maximum(norm(image), atol / rtol)
    return norm(difference) / jnp.where(scale > 0, scale, 1.0)


class _Progress(eqx.Module):
    """Bookkeeping of the stall test (``FemlipSettings.stall_window``).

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
    """What the step's fixed-point solvers share: their tolerances, the stopping test on the
    relative change AND the nonlinear residual, and the stall test (``_Progress``)."""

    rtol: float
    residual_rtol: float
    atol: float = 0.0  # [m/s] absolute floor of the change test (FemlipSettings.atol)
    stall_window: int = eqx.field(static=True, default=0)
    max_iterations: int = eqx.field(static=True, default=10**9)
    norm: Callable = optx.two_norm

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
    Safeguards: when those equations are worse conditioned than ``max_condition`` the
    memory is dropped and the step is a (damped) Picard step; when an accelerated iterate
    has a residual ``restart_growth`` times that of the previous one, the memory is
    dropped and the iteration goes back to the previous iterate and takes a Picard step
    from it. After ``picard_after`` iterations without convergence it gives up the
    acceleration and takes plain Picard steps (a stagnating Anderson iteration is not
    rescued by more of the same; the plain one, slower, can still converge). Stops on the
    same test as ``_Picard``, and then returns ``T(x_k)`` (whose residual was measured),
    so the fixed point is the plain iteration's. The stall test (``_Progress``) watches
    the plain iterations only: the accelerated ones are erratic by nature.
    """

    memory: int = eqx.field(static=True, default=5)
    mixing: float = 1.0
    regularisation: float = 1e-12
    max_condition: float = 1e10
    restart_growth: float = 10.0
    picard_after: int = eqx.field(static=True, default=10**9)

    def plain(self, iteration) -> Bool[Array, ""]:
        return jnp.asarray(iteration >= self.picard_after)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        n, dtype = y.velocity.size, y.velocity.dtype
        history = jnp.zeros((self.memory, n), dtype)
        return _AndersonState(
            change=jnp.asarray(jnp.inf),
            residual=jnp.asarray(jnp.inf),
            stokes_converged=jnp.asarray(True),
            previous_x=jnp.zeros(n, dtype),
            previous_f=jnp.zeros(n, dtype),
            has_previous=jnp.asarray(False),
            dx=history,
            df=history,
            valid=jnp.zeros(self.memory, bool),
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
        grew = ~plain & jnp.any(state.valid) & (norm(f) > self.restart_growth * norm(state.previous_f))
        add = state.has_previous & ~grew
        dx = jnp.where(add, state.dx.at[state.head].set(x - state.previous_x), state.dx)
        df = jnp.where(add, state.df.at[state.head].set(f - state.previous_f), state.df)
        valid = jnp.where(add, state.valid.at[state.head].set(True), state.valid)
        head = jnp.where(add, (state.head + 1) % self.memory, state.head)
        # min |f - dF gamma| through unit-diagonal normal equations.
        scale = jnp.sqrt(jnp.sum(df * df, axis=1))
        usable = valid & (scale > 0)
        safe = jnp.where(usable, scale, 1.0)
        columns = jnp.where(usable[:, None], df / safe[:, None], 0.0)
        eye = jnp.eye(self.memory, dtype=f.dtype)
        gram = jnp.where(usable[:, None] & usable[None, :], columns @ columns.T, eye)
        rhs = jnp.where(usable, columns @ f, 0.0)
        eigenvalues = jnp.linalg.eigvalsh(gram)
        condition = eigenvalues[-1] / jnp.maximum(eigenvalues[0], jnp.finfo(f.dtype).tiny)
        ill = jnp.any(usable) & ~(condition <= self.max_condition)  # NaN counts as ill
        gamma = jnp.linalg.solve(gram + self.regularisation * eye, rhs) / safe
        gamma = jnp.where(usable & ~ill, gamma, 0.0)
        beta = self.mixing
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


def _system_at(mesh: Mesh, settings: FemlipSettings, problem: _Problem, velocity) -> _System:
    """The Stokes solve's element data at the material response to ``velocity``."""
    _, infos = _material_response(mesh, settings, problem, velocity)
    return _assemble(mesh, problem, infos)


def _image(mesh: Mesh, settings: FemlipSettings):
    """``T(u)``, the velocity of the Stokes solve at the material response to ``u``."""

    def fn(velocity, problem: _Problem):
        return _stokes(mesh, settings, problem, _system_at(mesh, settings, problem, velocity)).velocity

    return fn


def _picard_map(mesh: Mesh, settings: FemlipSettings):
    """``T`` on ``_Iterate``, with its aux.

    A material update costs half a Stokes solve to ten of them on the mudflow (72 x 48,
    measured: 44 against 89 ms where the soil fails; 161 against 13 ms at full gravity from
    rest before the return map's Newton iterations were compacted), and measuring the
    image's nonlinear residual takes one: the material response to the image. It is taken
    only where it is needed: when the change is below ``rtol`` (the residual then decides
    convergence) or the solver asks (the stall test's plain iterations, the last
    iteration). It is also the element data of the next
    iteration when that iterate is the image (plain steps), so it is passed on, not
    recomputed. Either way the iterates are those of the map without these shortcuts.
    """
    def fn(iterate: _Iterate, problem: _Problem):
        system = jax.lax.cond(
            iterate.known > 0, lambda: iterate.system, lambda: _system_at(mesh, settings, problem, iterate.velocity)
        )
        solution = _stokes(mesh, settings, problem, system, initial=(iterate.velocity, iterate.pressure))
        velocity = solution.velocity
        change = _relative_change(velocity - iterate.velocity, velocity, settings.rtol, settings.atol)
        measure = (iterate.wants_residual > 0) | (change < settings.rtol)

        def measured():
            new_system = _system_at(mesh, settings, problem, velocity)
            return new_system, _momentum_residual(mesh, problem.bc, new_system, velocity, solution.pressure)

        new_system, residual = jax.lax.cond(measure, measured, lambda: (system, jnp.asarray(jnp.inf)))
        return (
            _Iterate(velocity, new_system, _flag(measure), iterate.wants_residual, solution.pressure),
            _IterationInfo(residual, change, solution.converged),
        )

    return fn


def _with_pressure(solution: StokesSolution, states: MaterialState, infos: MaterialInfo, element):
    """Incompressible points take the solve's element pressure (their law carried the old one)."""
    incompressible = infos.inverse_bulk_viscosity <= 0.0
    solved = -solution.pressure[element][:, None] * VOIGT_IDENTITY
    stress = jnp.where(incompressible[:, None], jax.vmap(deviator)(states.stress) + solved, states.stress)
    return eqx.tree_at(
        lambda s: (s.stress, s.stress_increment),
        states,
        (stress, states.stress_increment + stress - states.stress),
    )


# The name under which ``femlip_step`` tags the converged velocity and the loop's statistics
# (``jax.checkpoint_policies.save_only_these_names``).
FIXED_POINT = "femlip_fixed_point"


def _given_root(inputs):
    """``implicit_jvp``'s primal: the root was found beforehand, without derivatives."""
    return inputs[0], None


def _fixed_point_rewrite(root, _, inputs):
    """``T(u) - u``: its Jacobian in ``u`` and the parameters gives the root's tangent."""
    _, image, problem, *_ = inputs
    return image(root, problem) - root


def femlip_step(
    mesh: Mesh,
    bc: BoundaryConditions,
    element: Int[Array, " n"],
    local: Float[Array, "n 2"],
    weights: Float[Array, " n"],
    materials: Materials,
    states: MaterialState,
    body_force_density: Float[Array, "n 2"],
    dt: float | Float[Array, ""],
    settings: FemlipSettings = FemlipSettings(),
    initial_velocity: Float[Array, "n_nodes 2"] | None = None,
    inertia: Float[Array, "n_elements 4"] | None = None,
) -> tuple[MaterialState, StokesSolution, StepDiagnostics]:
    """One nonlinear FEMLIP step over ``dt`` with the particles held where they are.

    Args:
        mesh, bc: the mesh and its velocity boundary conditions.
        element, local, weights: the particles as integration points (``mesh.locate``,
            ``quadrature.particle_weights``); inactive particles need weight 0 and finite data.
        materials: laws and parameters per particle.
        states: batched ``MaterialState`` at the start of the step (leading axis ``n``).
        body_force_density: ``rho g`` per particle [N/m^3], ``(n, 2)``.
        dt: the step [s].
        settings: tolerances and options.
        initial_velocity: first Picard iterate [m/s] (e.g. the previous step's velocity);
            zero by default.
        inertia: lumped mass over ``dt`` per element corner [kg/(m s)]
            (``operators.lumped_mass`` / dt) for a dynamic step (``solve_stokes``); the old
            momentum ``rho u_old / dt`` then belongs in ``body_force_density``. None:
            quasi-static (model.md section 1).

    Returns:
        The particles' new states (stress with the solved pressure where incompressible),
        the Stokes solution at the converged material data, and the diagnostics. Pure and
        jit-able (``eqx.filter_jit``); differentiable by the implicit function theorem.
    """
    problem = _Problem(
        bc, element, local, weights, materials, states, body_force_density, jnp.asarray(dt, dtype=float), inertia
    )
    u0 = jnp.zeros((mesh.n_nodes, 2)) if initial_velocity is None else initial_velocity
    if settings.newton is not None:
        return _newton_step(mesh, settings, problem, u0)
    adjoint = optx.ImplicitAdjoint(
        linear_solver=RelativeGMRES(rtol=settings.adjoint_rtol, max_steps=settings.adjoint_max_steps)
    )
    tests = dict(
        rtol=settings.rtol,
        residual_rtol=settings.residual_rtol,
        atol=settings.atol,
        stall_window=settings.stall_window,
        max_iterations=settings.max_iterations,
    )
    if settings.accelerated:
        solver = _Anderson(
            memory=settings.anderson_memory,
            mixing=settings.anderson_mixing,
            regularisation=settings.anderson_regularisation,
            max_condition=settings.anderson_max_condition,
            restart_growth=settings.anderson_restart_growth,
            picard_after=settings.anderson_iterations,
            **tests,
        )
    else:
        solver = _Picard(**tests)
    # The iteration runs without derivatives; they enter through the implicit function
    # theorem at its converged value (below), so reverse mode never replays the loop.
    loop_problem = jax.lax.stop_gradient(problem)
    loop_u0 = jax.lax.stop_gradient(u0)
    y0 = solver.next_iterate(
        _Iterate(
            loop_u0, _system_at(mesh, settings, loop_problem, loop_u0), _flag(True), _flag(False),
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
        max_steps=settings.max_iterations,
        throw=False,
    )
    # Named so that a checkpointed caller (``simulate``) stores them instead of recomputing
    # the whole iteration on the way back: one velocity field and a few scalars per step.
    converged_velocity, loop = jax.tree.map(
        lambda x: checkpoint_name(x, FIXED_POINT),
        (fixed.value.velocity, (fixed.result, fixed.stats["num_steps"], fixed.state.change, fixed.state.residual,
                       fixed.state.stokes_converged, getattr(fixed.state, "restarts", jnp.asarray(0)))),
    )
    loop_result, loop_iterations, loop_change, loop_residual, loop_stokes_converged, loop_restarts = loop
    velocity, _ = adjoint.apply(
        _given_root, _fixed_point_rewrite, (converged_velocity, eqx.filter_closure_convert(_image(mesh, settings), u0, problem), problem), frozenset()
    )
    # Recompute from the converged velocity with derivatives (the loop's aux carries none).
    new_states, infos = _material_response(mesh, settings, problem, velocity)
    system = _assemble(mesh, problem, infos)
    solution = _stokes(mesh, settings, problem, system)
    return _step_result(
        mesh, settings, problem, new_states, infos, system, solution,
        iterations=loop_iterations,
        velocity_change=loop_change,
        residual=loop_residual,
        loop_converged=loop_result == optx.RESULTS.successful,
        stokes_converged=loop_stokes_converged & solution.converged,
        restarts=loop_restarts,
        stalled=loop_result == optx.RESULTS.nonlinear_divergence,
    )


def _newton_step(mesh: Mesh, settings: FemlipSettings, problem: _Problem, u0):
    """``femlip_step`` by Newton's method (``jaxlip.newton``)."""
    from . import newton  # it builds on this module

    velocity, pressure, found, residual, change, iterations, stokes_converged, stats = newton.solve(
        mesh, settings, problem, u0
    )
    new_states, infos = _material_response(mesh, settings, problem, velocity)
    system = _assemble(mesh, problem, infos)
    # Newton's (u, p) is the solution of the converged element data: no further Stokes solve.
    # Its residuals are Newton's (momentum and weighted continuity together).
    solution = StokesSolution(velocity, pressure, stats.linear_products, jnp.asarray(1.0), residual, residual, found)
    return _step_result(
        mesh, settings, problem, new_states, infos, system, solution,
        iterations=iterations,
        velocity_change=change,
        residual=residual,
        loop_converged=found,
        stokes_converged=stokes_converged,
        restarts=stats.picard_steps,
        stalled=jnp.asarray(False),
        newton=stats,
    )


def _step_result(
    mesh: Mesh, settings: FemlipSettings, problem: _Problem, new_states, infos, system, solution, *,
    iterations, velocity_change, residual, loop_converged, stokes_converged, restarts, stalled, newton=None,
) -> tuple[MaterialState, StokesSolution, StepDiagnostics]:
    """``femlip_step``'s outputs from the converged states, element data and solution."""
    new_states = _with_pressure(solution, new_states, infos, problem.element)
    diagnostics = StepDiagnostics(
        iterations=iterations,
        velocity_change=velocity_change,
        residual=residual,
        stokes_converged=stokes_converged,
        material_converged=jnp.all(infos.converged),
        converged=loop_converged & stokes_converged & jnp.all(infos.converged),
        reactions=reaction_forces(
            mesh, problem.bc, residual_forces(mesh, problem.bc, system.moments, system.force, solution, system.inertia)
        ),
        restarts=restarts,
        stalled=stalled,
        newton=newton,
    )
    if settings.on_failure == "raise":
        new_states = eqx.error_if(
            new_states,
            ~diagnostics.converged,
            "FEMLIP step did not converge (nonlinear iteration limit, a Stokes solve or a local "
            "material solve failed); re-run with FemlipSettings(on_failure='flag') and inspect "
            "StepDiagnostics.raise_if_failed() for iterations and residuals",
        )
    return new_states, solution, diagnostics
