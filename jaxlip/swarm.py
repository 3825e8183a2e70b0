"""Material points (the "particles" of FEMLIP): layout, materials, interpolation, advection
and population control.

A ``Swarm`` has a fixed ``capacity`` and an ``active`` mask, so every array keeps its shape
for a whole run (one compilation of the time step). Inactive slots hold stale copies and are
ignored everywhere; population control reuses them for new particles.

Where each function belongs in a time step (model.md section 2)::

    element, local, weights, _ = integration_points(mesh, swarm)   # quadrature
    ... Stokes solve -> nodal velocity; material update on particles ...
    swarm = advect(mesh, swarm, velocity, dt)                       # RK4, walls checked
    swarm, report = control_population(mesh, swarm, PopulationControl(per_side))

All functions are pure and jit-able (``Mesh`` and ``PopulationControl`` are static).
Advection is differentiable with respect to positions and velocity; population control is
a discrete operation (it chooses particles) and carries gradients only through the copied
values.
"""

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, PyTree

from .fem import shape_functions, shape_gradients
from .mesh import Mesh, gather_grid
from .quadrature import QuadratureReport, particle_weights


class Swarm(eqx.Module):
    """Particles in fixed-capacity arrays.

    ``fields`` is any pytree of per-particle arrays whose leading axis is ``capacity``
    (stress, plastic strain, state flags, ...); population control copies all of them.
    """

    positions: Float[Array, "capacity 2"]  # [m]
    active: Bool[Array, " capacity"]
    material: Int[Array, " capacity"]
    fields: PyTree

    @property
    def capacity(self) -> int:
        return self.positions.shape[0]

    @property
    def n_active(self) -> Int[Array, ""]:
        return jnp.sum(self.active)


def create_swarm(
    positions: Float[Array, "n 2"],
    material: Int[Array, " n"] | None = None,
    fields: PyTree = None,
    capacity_factor: float = 2.0,
) -> Swarm:
    """A swarm of the given particles with room for ``capacity_factor`` times as many.

    ``fields`` leaves have leading axis ``n``. Material defaults to 0 everywhere. The extra
    slots start inactive, filled with copies of the first particles in turn: valid positions,
    so nothing downstream sees garbage, and spread out rather than piled into one element.
    """
    n = positions.shape[0]
    capacity = int(np.ceil(capacity_factor * n))
    if n == 0 or capacity < n:
        raise ValueError(f"create_swarm: need n >= 1 particles and capacity_factor >= 1, got n={n}, factor={capacity_factor}")

    def pad(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.pad(leaf, [(0, capacity - n)] + [(0, 0)] * (leaf.ndim - 1), mode="wrap")

    if material is None:
        material = jnp.zeros(n, dtype=jnp.int32)
    return Swarm(
        positions=pad(positions),
        active=jnp.arange(capacity) < n,
        material=pad(jnp.asarray(material, dtype=jnp.int32)),
        fields=jax.tree_util.tree_map(pad, fields),
    )


# Layouts.


def subcell_centres(per_side: int) -> np.ndarray:
    """Local coordinates ``(per_side**2, 2)`` of the centres of a ``per_side`` x ``per_side``
    split of the reference square, x fastest (sub-cell ``b * per_side + a``)."""
    offsets = -1.0 + (2.0 * np.arange(per_side) + 1.0) / per_side
    xi, eta = np.meshgrid(offsets, offsets)
    return np.stack([xi.ravel(), eta.ravel()], axis=-1)


def _element_points(mesh: Mesh, element: Int[Array, " m"], local: Float[Array, "k 2"]) -> Float[Array, "m k 2"]:
    """Physical positions [m] of local points ``local`` in each listed element."""
    half = jnp.array([mesh.hx, mesh.hy]) / 2.0
    return mesh.element_centres()[element][:, None, :] + local[None, :, :] * half


def regular_layout(mesh: Mesh, per_side: int) -> Float[Array, "n 2"]:
    """``per_side**2`` particles per element at its sub-cell centres, element by element [m]."""
    points = _element_points(mesh, jnp.arange(mesh.n_elements), jnp.asarray(subcell_centres(per_side)))
    return points.reshape(-1, 2)


def jittered_layout(
    mesh: Mesh, per_side: int, key: PRNGKeyArray, amplitude: float = 0.5
) -> Float[Array, "n 2"]:
    """``regular_layout`` with each particle moved uniformly within ``amplitude`` times its
    sub-cell's half size (``0 <= amplitude <= 1`` keeps it in its sub-cell) [m]."""
    if not 0.0 <= amplitude <= 1.0:
        raise ValueError(f"jittered_layout: amplitude={amplitude} must lie in [0, 1]")
    points = regular_layout(mesh, per_side)
    half_subcell = jnp.array([mesh.hx, mesh.hy]) / (2.0 * per_side)
    shift = jax.random.uniform(key, points.shape, minval=-amplitude, maxval=amplitude)
    return points + shift * half_subcell


# Material assignment. A region is any function positions (n, 2) -> (n,) bool.

Region = Callable[[Float[Array, "n 2"]], Bool[Array, " n"]]


def rectangle(xmin: float, xmax: float, ymin: float, ymax: float) -> Region:
    """Points with ``xmin <= x <= xmax`` and ``ymin <= y <= ymax`` [m]."""

    def contains(p):
        return (p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax)

    return contains


def half_plane(point: Sequence[float], normal: Sequence[float]) -> Region:
    """Points on the side of the line through ``point`` that ``normal`` points away from:
    ``(p - point) . normal <= 0``. ``half_plane((0, 0.3), (0, 1))`` is ``y <= 0.3``."""
    point, normal = np.asarray(point, dtype=float), np.asarray(normal, dtype=float)

    def contains(p):
        return (p - point) @ normal <= 0.0

    return contains


def polygon(vertices: Sequence[Sequence[float]]) -> Region:
    """Points inside a simple polygon given by its vertices ``(m, 2)`` [m] in either order.

    Even-odd rule: a ray to +x crosses the boundary an odd number of times. Points exactly
    on an edge may land on either side.
    """
    start = np.asarray(vertices, dtype=float)
    end = np.roll(start, -1, axis=0)
    dy = end[:, 1] - start[:, 1]
    # Horizontal edges never cross the ray; a safe divisor keeps their unused slope finite.
    inverse_slope = (end[:, 0] - start[:, 0]) / np.where(dy == 0.0, 1.0, dy)

    def contains(p):
        x, y = p[:, 0:1], p[:, 1:2]
        straddles = (start[:, 1] > y) != (end[:, 1] > y)
        x_crossing = start[:, 0] + (y - start[:, 1]) * inverse_slope
        return jnp.sum(straddles & (x < x_crossing), axis=1) % 2 == 1

    return contains


def assign_material(
    positions: Float[Array, "n 2"], rules: Sequence[tuple[Region, int]], background: int = 0
) -> Int[Array, " n"]:
    """Material id per particle: ``background``, then each ``(region, id)`` rule in turn
    (later rules override earlier ones)."""
    material = jnp.full(positions.shape[0], background, dtype=jnp.int32)
    for region, material_id in rules:
        material = jnp.where(region(positions), material_id, material)
    return material


# Interpolation of nodal fields at particles.


def _corner_values(mesh: Mesh, nodal: Float[Array, "n_nodes k"], element: Int[Array, " n"]) -> Float[Array, "n 4 k"]:
    return gather_grid(mesh.to_grid(nodal)).reshape(mesh.n_elements, 4, -1)[element]


def interpolate(
    mesh: Mesh, nodal: Float[Array, "n_nodes *k"], element: Int[Array, " n"], local: Float[Array, "n 2"]
) -> Float[Array, "n *k"]:
    """Q1 interpolant of a nodal field (e.g. velocity ``(n_nodes, 2)`` [m/s]) at particles
    given by ``mesh.locate``."""
    flat = nodal.reshape(mesh.n_nodes, -1)
    weights, corners = shape_functions(local), _corner_values(mesh, flat, element)
    # Summed corner by corner: XLA's CPU backend runs the equivalent einsum (a batched
    # product with 4-long axes) about 1.7x slower.
    values = sum(weights[:, a : a + 1] * corners[:, a, :] for a in range(4))
    return values.reshape(element.shape[0], *nodal.shape[1:])


def interpolate_gradient(
    mesh: Mesh, nodal: Float[Array, "n_nodes *k"], element: Int[Array, " n"], local: Float[Array, "n 2"]
) -> Float[Array, "n *k 2"]:
    """Gradient of the Q1 interpolant at particles, last axis ``d/dx, d/dy``: for velocity,
    ``L[p, i, j] = du_i/dx_j`` [1/s]."""
    flat = nodal.reshape(mesh.n_nodes, -1)
    gradients = shape_gradients(local, mesh.hx, mesh.hy)
    values = jnp.einsum("nad,nak->nkd", gradients, _corner_values(mesh, flat, element))
    return values.reshape(element.shape[0], *nodal.shape[1:], 2)


def particle_velocities(mesh: Mesh, swarm: Swarm, velocity: Float[Array, "n_nodes 2"]) -> Float[Array, "capacity 2"]:
    """The nodal ``velocity`` [m/s] interpolated at every slot's position (inactive ones
    included: they hold valid positions)."""
    return _velocity_at(mesh, velocity, swarm.positions)


def _velocity_at(mesh: Mesh, velocity: Float[Array, "n_nodes 2"], points: Float[Array, "n 2"]) -> Float[Array, "n 2"]:
    element, local, _ = mesh.locate(points)
    return interpolate(mesh, velocity, element, local)


def max_speed(velocities: Float[Array, "n 2"], where: Bool[Array, " n"]) -> Float[Array, ""]:
    """Largest ``|v|`` [m/s] of the rows of ``velocities`` selected by ``where`` (0 if none).

    The square root comes after the maximum (XLA's CPU code for ``linalg.norm`` over a
    2-long last axis was 10x slower than the memory traffic at 250k particles) and is
    guarded at 0, so that the derivative stays finite when everything is at rest.
    """
    squared = jnp.max(jnp.where(where, velocities[:, 0] ** 2 + velocities[:, 1] ** 2, 0.0))
    return jnp.where(squared > 0, jnp.sqrt(jnp.where(squared > 0, squared, 1.0)), 0.0)


# Advection.

# Explicit Runge-Kutta tableaus: stage coefficients a (row i uses stages 0..i-1) and weights b.
RUNGE_KUTTA = {
    "rk2": (((), (0.5,)), (0.0, 1.0)),  # midpoint rule, second order
    "rk4": (((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
}

# A particle outside the box by less than this (times the smaller element size) is rounding
# and is put back on the wall; farther out it is an error.
ESCAPE_TOLERANCE = 1e-6


def _weighted_sum(coefficients, stages):
    # Zero tableau entries are skipped rather than multiplied (0 * inf would be NaN).
    return sum(c * k for c, k in zip(coefficients, stages) if c != 0.0)


def _runge_kutta_step(velocity_at, x, dt, method, first_stage=None):
    a, b = RUNGE_KUTTA[method]
    stages = [] if first_stage is None else [first_stage]
    for row in a[len(stages):]:
        stages.append(velocity_at(x + dt * _weighted_sum(row, stages)))
    return x + dt * _weighted_sum(b, stages)


def _box_bounds(mesh: Mesh) -> tuple[Float[Array, "2"], Float[Array, "2"]]:
    lower = jnp.array([mesh.x0, mesh.y0])
    return lower, lower + jnp.array([mesh.lx, mesh.ly])


def escaped_particles(mesh: Mesh, swarm: Swarm, tolerance: float = ESCAPE_TOLERANCE) -> Bool[Array, " capacity"]:
    """Active particles farther than ``tolerance`` element sizes outside the box."""
    lower, upper = _box_bounds(mesh)
    x, y = swarm.positions[:, 0], swarm.positions[:, 1]
    # Column by column: XLA's CPU code for a max over a 2-long last axis is several times slower.
    distance_outside = jnp.maximum(
        jnp.maximum(lower[0] - x, x - upper[0]), jnp.maximum(lower[1] - y, y - upper[1])
    )
    return swarm.active & (distance_outside > tolerance * min(mesh.hx, mesh.hy))


def raise_if_outside(mesh: Mesh, swarm: Swarm, tolerance: float = ESCAPE_TOLERANCE) -> None:
    """Eager check (outside ``jit``): raise ``ValueError`` naming the first escaped particle."""
    escaped = np.flatnonzero(np.asarray(escaped_particles(mesh, swarm, tolerance)))
    if escaped.size:
        index = int(escaped[0])
        x, y = np.asarray(swarm.positions[index])
        raise ValueError(
            f"{escaped.size} particle(s) left the box [{mesh.x0}, {mesh.x0 + mesh.lx}] x "
            f"[{mesh.y0}, {mesh.y0 + mesh.ly}] m; the first is particle {index} at ({x:.6g}, {y:.6g}) m"
        )


def advect(
    mesh: Mesh,
    swarm: Swarm,
    velocity: Float[Array, "n_nodes 2"],
    dt: float | Float[Array, ""],
    method: str = "rk4",
    check: bool = True,
    periodic: tuple[bool, bool] = (False, False),
    start_velocity: Float[Array, "capacity 2"] | None = None,
    leaves_top: Bool[Array, " capacity"] | None = None,
) -> Swarm:
    """Move active particles over ``dt`` [s] through the nodal ``velocity`` [m/s] (held fixed
    over the step) with an explicit Runge-Kutta ``method``: ``"rk4"`` (default) or ``"rk2"``
    (midpoint).

    Walls with zero normal velocity keep particles in (the Q1 interpolant is exactly zero
    there); positions within ``ESCAPE_TOLERANCE`` element sizes outside the box are rounding
    and are clamped onto it. A particle farther out is an error and is left outside: with
    ``check=True`` an ``eqx.error_if`` stops the run (also under ``jit``); its message is
    static, so to name the particle rerun the step eagerly with ``check=False`` and call
    ``raise_if_outside``. Stage positions slightly outside the box are fine: ``locate``
    clamps the element and the bilinear field is extended linearly. Along a ``periodic``
    direction (x, y) a particle leaving one side re-enters at the other.

    ``start_velocity``, the velocity at the current positions (``particle_velocities``), is
    the first Runge-Kutta stage: a caller that has it already (for a Courant bound) saves
    one location and interpolation of every particle by passing it.

    ``leaves_top`` marks the particles that may leave through an open top (the air of
    model.md 2): those that end above it are deactivated instead of being an error or
    clamped back (population control refills the starved elements behind them).
    """

    def velocity_at(x):
        return _velocity_at(mesh, velocity, x)

    moved = _runge_kutta_step(velocity_at, swarm.positions, dt, method, start_velocity)
    moved = jnp.where(swarm.active[:, None], moved, swarm.positions)
    lower, upper = _box_bounds(mesh)
    if any(periodic):
        wrapped = lower + jnp.mod(moved - lower, upper - lower)
        moved = jnp.where(jnp.asarray(periodic), wrapped, moved)
    active = swarm.active
    if leaves_top is not None:
        active = active & ~(leaves_top & (moved[:, 1] > upper[1]))
    escaped = escaped_particles(mesh, eqx.tree_at(lambda s: (s.positions, s.active), swarm, (moved, active)))
    # Escaped particles stay where they went, so that raise_if_outside can find them.
    moved = jnp.where(escaped[:, None], moved, jnp.clip(moved, lower, upper))
    if check:
        moved = eqx.error_if(
            moved,
            jnp.any(escaped),
            "swarm.advect: an active particle left the box (its wall lets material through, or dt "
            "is too large); rerun advect(..., check=False) eagerly and call "
            "swarm.raise_if_outside(mesh, result) to name it",
        )
    return eqx.tree_at(lambda s: (s.positions, s.active), swarm, (moved, active))


# Counting and quadrature.


def _element_of_active(mesh: Mesh, swarm: Swarm) -> Int[Array, " capacity"]:
    """Element of each active particle; inactive ones get the extra index ``n_elements``."""
    element, _, _ = mesh.locate(swarm.positions)
    return jnp.where(swarm.active, element, mesh.n_elements)


def _count(group: Int[Array, " n"], n_groups: int) -> Int[Array, " n_groups"]:
    """Items per group ``0 .. n_groups - 1`` (group ``n_groups`` is the "none" bin, dropped)."""
    return jax.ops.segment_sum(jnp.ones(group.shape, jnp.int32), group, num_segments=n_groups + 1)[:n_groups]


def particles_per_element(mesh: Mesh, swarm: Swarm) -> Int[Array, " n_elements"]:
    """Number of active particles in each element."""
    return _count(_element_of_active(mesh, swarm), mesh.n_elements)


def integration_points(
    mesh: Mesh, swarm: Swarm, min_weight_fraction: float = 0.0
) -> tuple[Int[Array, " capacity"], Float[Array, "capacity 2"], Float[Array, " capacity"], QuadratureReport]:
    """Element, local coordinates and integration weights [m^2] (0 for inactive slots) of
    the swarm's particles: what the element assembly needs, recomputed every step."""
    element, local, _ = mesh.locate(swarm.positions)
    weights, report = particle_weights(mesh, element, local, swarm.active, min_weight_fraction)
    return element, local, weights, report


# Population control.


class PopulationControl(eqx.Module):
    """Bounds on the particles per element and how to keep them (all static).

    Each element is split into ``per_side`` x ``per_side`` sub-cells (one particle each in
    ``regular_layout(mesh, per_side)``). Defaults: ``n_min = ceil(per_side**2 / 2)`` (8 for
    16 particles per element: enough for the quadratic moment fit, which needs 6),
    ``n_max = 3 per_side**2``, ``max_refills = max(64, n_elements // 16)`` (given at call
    time, since it depends on the mesh; ``None`` here).

    ``n_min <= per_side**2`` so that the empty sub-cells of a starved element can always
    lift it to ``n_min``, and ``n_max >= n_min + per_side**2`` so that refilling never
    overfills.
    """

    per_side: int = eqx.field(static=True)
    n_min: int = eqx.field(static=True)
    n_max: int = eqx.field(static=True)
    max_refills: int | None = eqx.field(static=True)

    def __init__(self, per_side: int = 4, n_min: int | None = None, n_max: int | None = None, max_refills: int | None = None):
        self.per_side = per_side
        self.n_min = int(np.ceil(per_side**2 / 2)) if n_min is None else n_min
        self.n_max = 3 * per_side**2 if n_max is None else n_max
        self.max_refills = max_refills
        if not 1 <= self.n_min <= per_side**2:
            raise ValueError(f"PopulationControl: n_min={self.n_min} must lie in [1, per_side**2={per_side**2}]")
        if self.n_max < self.n_min + per_side**2:
            raise ValueError(f"PopulationControl: n_max={self.n_max} must be >= n_min + per_side**2 = {self.n_min + per_side**2}")

    def refill_limit(self, mesh: Mesh) -> int:
        return min(mesh.n_elements, self.max_refills or max(64, mesh.n_elements // 16))


class PopulationReport(eqx.Module):
    """What one call of ``control_population`` found and did (counts of elements or particles)."""

    n_starved: Int[Array, ""]  # elements with fewer than n_min particles on entry
    n_empty: Int[Array, ""]  # of those, elements with none
    n_overfull: Int[Array, ""]  # elements with more than n_max particles on entry
    n_removed: Int[Array, ""]  # particles deactivated
    n_added: Int[Array, ""]  # particles created
    n_capacity_short: Int[Array, ""]  # particles wanted but without a free slot
    n_still_starved: Int[Array, ""]  # elements below n_min on exit


def _rank_within_groups(group: Int[Array, " n"], n_groups: int, *keys: Array) -> Int[Array, " n"]:
    """Position of each item within its group (0 first) when the group is sorted by
    ``keys`` (most significant first), ties by index. Groups run over ``0 .. n_groups``."""
    index = jnp.arange(group.shape[0])
    order = jnp.lexsort((*reversed(keys), group))  # a stable sort: ties keep index order
    count = _count(group, n_groups + 1)
    start = jnp.cumsum(count) - count
    rank_sorted = index - start[group[order]]
    return jnp.zeros(group.shape, rank_sorted.dtype).at[order].set(rank_sorted)


def _subcell_of(control: PopulationControl, element: Int[Array, " n"], local: Float[Array, "n 2"]) -> Int[Array, " n"]:
    """Global sub-cell index ``element * per_side**2 + b * per_side + a``."""
    s = control.per_side
    a, b = (jnp.clip(jnp.floor((local[:, k] + 1.0) * s / 2.0), 0, s - 1).astype(jnp.int32) for k in (0, 1))
    return element * s * s + b * s + a


# Population control sorts particles by element (removals, refill sources). A sort of all
# 2M slots of a 256 x 256 x 16 swarm takes ~0.75 s on the 2-core VM, against a ~0.2 s
# step's particle work, while the elements that need it are usually a handful. So on meshes
# of at least this many elements the sorts run on the slots of those elements alone
# (increasing slot order, so the result is the same), when they fit in a room of
# 1/64 of the capacity; otherwise on all slots.
_ROOM_MIN_ELEMENTS = 1024


def _on_needed_slots(n_elements: int, needed: Bool[Array, " capacity"], on_slots: Callable):
    """``on_slots(index)`` for ``index`` the ``needed`` slots in increasing order, padded
    with ``capacity`` to a room of ``capacity // 64`` where they fit, else all slots."""
    capacity = needed.shape[0]
    everything = jnp.arange(capacity)
    if n_elements < _ROOM_MIN_ELEMENTS:
        return on_slots(everything)
    room = capacity // 64

    def subset(_):
        return on_slots(jnp.nonzero(needed, size=room, fill_value=capacity)[0])

    return jax.lax.cond(jnp.sum(needed) <= room, subset, lambda _: on_slots(everything), None)


def _compacted(values: Array, index: Int[Array, " m"], fill) -> Array:
    """``values[index]``, with ``fill`` where ``index`` is the padding (``len(values)``)."""
    return jnp.where(index < values.shape[0], values[jnp.minimum(index, values.shape[0] - 1)], fill)


def _removals(control: PopulationControl, n_elements: int, element, subcell, active) -> Bool[Array, " capacity"]:
    """Particles to deactivate so that no element keeps more than ``n_max``.

    Crowded spots go first: an over-full element loses its particles of highest rank within
    their sub-cell (the 2nd, 3rd, ... occupant), from the fullest sub-cells first. This
    levels the sub-cell occupancy and never empties a sub-cell.
    """
    n_subcells = n_elements * control.per_side**2
    excess = jnp.maximum(_count(element, n_elements) - control.n_max, 0)

    def on_slots(index):
        # Every particle of an over-full element is among the slots, so the ranks within
        # its sub-cells and the element are those among all slots.
        group, cell = _compacted(element, index, n_elements), _compacted(subcell, index, n_subcells)
        rank_in_subcell = _rank_within_groups(cell, n_subcells)
        subcell_count = jax.ops.segment_sum(jnp.ones(cell.shape, jnp.int32), cell, num_segments=n_subcells + 1)[cell]
        rank_in_element = _rank_within_groups(group, n_elements, -rank_in_subcell, -subcell_count)
        removed = rank_in_element < jnp.append(excess, 0)[group]
        return jnp.zeros_like(active).at[index].set(removed, mode="drop")

    # Inactive slots carry the element and sub-cell n_elements / n_subcells (no group).
    return active & _on_needed_slots(n_elements, jnp.append(excess > 0, False)[element], on_slots)


def _neighbourhood(mesh: Mesh, element: Int[Array, " m"]) -> tuple[Int[Array, "m 9"], Bool[Array, "m 9"]]:
    """The 3 x 3 block of elements around each element (clamped indices, validity mask)."""
    i, j = element % mesh.nx, element // mesh.nx
    di, dj = (d.ravel() for d in np.meshgrid([-1, 0, 1], [-1, 0, 1]))
    ni, nj = i[:, None] + di, j[:, None] + dj
    valid = (ni >= 0) & (ni < mesh.nx) & (nj >= 0) & (nj < mesh.ny)
    return jnp.clip(nj, 0, mesh.ny - 1) * mesh.nx + jnp.clip(ni, 0, mesh.nx - 1), valid


def _members(element: Int[Array, " capacity"], n_elements: int, width: int, which: Int[Array, "..."]) -> tuple[Int[Array, "... width"], Bool[Array, "... width"]]:
    """Indices of the particles in elements ``which`` (the first ``width`` of each), with mask."""
    order = jnp.argsort(element, stable=True)
    count = _count(element, n_elements)
    start = jnp.cumsum(count) - count
    slot = jnp.arange(width)
    members = order[jnp.clip(start[which][..., None] + slot, 0, element.shape[0] - 1)]
    return members, slot < count[which][..., None]


def _refill_candidates(mesh: Mesh, control: PopulationControl, swarm: Swarm, element, subcell, limit: int):
    """New particles for starved elements: one at the centre of each empty sub-cell, with the
    nearest active particle of the element and its 8 neighbours as the source of its values.

    Returns candidate positions ``(m, 2)``, source particle indices ``(m,)`` and a mask of the
    candidates to create (``m = limit * per_side**2``, ``limit`` a static bound on the
    starved elements refilled).
    """
    n_elements, n_sub = mesh.n_elements, control.per_side**2
    count = _count(element, n_elements)
    starved = jnp.nonzero(count < control.n_min, size=limit, fill_value=n_elements)[0]
    is_starved = starved < n_elements
    starved = jnp.minimum(starved, n_elements - 1)
    occupied = _count(subcell, n_elements * n_sub).reshape(n_elements, n_sub)[starved] > 0
    candidates = _element_points(mesh, starved, jnp.asarray(subcell_centres(control.per_side)))

    neighbours, neighbour_valid = _neighbourhood(mesh, starved)
    near = jnp.zeros(n_elements + 1, bool).at[jnp.where(neighbour_valid, neighbours, n_elements + 1)].set(True, mode="drop")

    def on_slots(index):
        # After removals no element holds more than n_max particles, so n_max slots list them all.
        members, valid = _members(_compacted(element, index, n_elements), n_elements, control.n_max, neighbours)
        return jnp.minimum(index[members], element.shape[0] - 1), valid

    members, member_valid = _on_needed_slots(n_elements, near[element], on_slots)
    members = members.reshape(starved.shape[0], -1)
    member_valid = (member_valid & neighbour_valid[..., None]).reshape(starved.shape[0], -1)
    distance = jnp.sum((candidates[:, :, None, :] - swarm.positions[members][:, None, :, :]) ** 2, axis=-1)
    distance = jnp.where(member_valid[:, None, :], distance, jnp.inf)
    nearest = jnp.argmin(distance, axis=-1)
    source = jnp.take_along_axis(members, nearest, axis=-1)
    has_source = jnp.any(member_valid, axis=-1)[:, None]
    wanted = is_starved[:, None] & ~occupied & has_source
    return candidates.reshape(-1, 2), source.reshape(-1), wanted.reshape(-1)


def _fill_free_slots(swarm: Swarm, candidates, source, wanted) -> tuple[Swarm, Int[Array, ""]]:
    """Put the wanted candidates into inactive slots (k-th wanted into k-th free slot),
    copying material and every field from their source particles. Returns the new swarm
    and the number of wanted candidates that found no slot."""
    wanted_index = jnp.nonzero(wanted, size=wanted.shape[0], fill_value=0)[0]
    n_wanted = jnp.sum(wanted)
    free = ~swarm.active
    free_rank = jnp.cumsum(free) - 1
    is_new = free & (free_rank < n_wanted)
    candidate = wanted_index[jnp.clip(free_rank, 0, wanted.shape[0] - 1)]
    copy_from = jnp.where(is_new, source[candidate], jnp.arange(swarm.capacity))
    filled = Swarm(
        positions=jnp.where(is_new[:, None], candidates[candidate], swarm.positions),
        active=swarm.active | is_new,
        material=swarm.material[copy_from],
        fields=jax.tree_util.tree_map(lambda leaf: leaf[copy_from], swarm.fields),
    )
    return filled, (n_wanted - jnp.sum(is_new)).astype(jnp.int32)


SMALL_REFILL = 64  # starved elements refilled by the cheaper first branch of _refill


def _refill(mesh: Mesh, control: PopulationControl, swarm: Swarm, element, subcell, n_starved) -> tuple[Swarm, Int[Array, ""]]:
    """Refill the (first ``refill_limit``) starved elements: ``_fill_free_slots`` with the
    ``_refill_candidates``. The candidates' search is dense in its bound on starved
    elements (at 256 x 256 the default bound of 4096 cost ~0.45 s with one element
    starved), so a bound of ``SMALL_REFILL`` comes first where ``n_starved`` fits it: the
    same starved elements, in the same order, hence the same result."""

    def up_to(limit):
        return lambda swarm: _fill_free_slots(swarm, *_refill_candidates(mesh, control, swarm, element, subcell, limit))

    limit = control.refill_limit(mesh)
    if limit <= SMALL_REFILL:
        return up_to(limit)(swarm)
    return jax.lax.cond(n_starved <= SMALL_REFILL, up_to(SMALL_REFILL), up_to(limit), swarm)


def control_population(
    mesh: Mesh, swarm: Swarm, control: PopulationControl = PopulationControl()
) -> tuple[Swarm, PopulationReport]:
    """Keep every element between ``control.n_min`` and ``control.n_max`` active particles.

    1. Over-full elements are thinned from their most crowded sub-cells (``_removals``).
    2. Elements below ``n_min`` (at most ``refill_limit`` per call, the lowest indices first)
       get a particle at each empty sub-cell centre, copying material and all fields from
       the nearest particle of the element or its 8 neighbours. An element whose whole
       neighbourhood is empty waits until a neighbour has been refilled (next call).

    Elements still below ``n_min`` afterwards (refill limit, no source nearby, or no free
    slot) are counted in the report, never hidden. Recompute the weights afterwards
    (``integration_points``).
    """
    element = _element_of_active(mesh, swarm)
    count = _count(element, mesh.n_elements)
    overfull, starved = count > control.n_max, count < control.n_min

    def adjusted(swarm):
        _, local, _ = mesh.locate(swarm.positions)
        no_subcell = mesh.n_elements * control.per_side**2
        subcell = jnp.where(swarm.active, _subcell_of(control, element, local), no_subcell)
        # Sorting dominates the cost (on CPU above all), so removal and refill each run only
        # when some element asks for it.
        removed = jax.lax.cond(
            jnp.any(overfull),
            lambda: _removals(control, mesh.n_elements, element, subcell, swarm.active),
            lambda: jnp.zeros_like(swarm.active),
        )
        thinned = eqx.tree_at(lambda s: s.active, swarm, swarm.active & ~removed)
        kept_element = jnp.where(removed, mesh.n_elements, element)
        kept_subcell = jnp.where(removed, no_subcell, subcell)

        def refill(swarm):
            return _refill(mesh, control, swarm, kept_element, kept_subcell, jnp.sum(starved))

        # Removal leaves under-full elements as they were, so ``starved`` still tells who is.
        filled, n_capacity_short = jax.lax.cond(
            jnp.any(starved), refill, lambda swarm: (swarm, jnp.zeros((), jnp.int32)), thinned
        )
        n_still_starved = jnp.sum(particles_per_element(mesh, filled) < control.n_min)
        return filled, jnp.sum(removed), n_capacity_short, n_still_starved

    def as_it_is(swarm):
        none = jnp.asarray(0)  # the default integer, as jnp.sum of booleans gives
        return swarm, none, jnp.zeros((), jnp.int32), none  # and no element is starved

    # Most steps need neither removal nor refill: then no sub-cells, no recount.
    filled, n_removed, n_capacity_short, n_still_starved = jax.lax.cond(
        jnp.any(overfull) | jnp.any(starved), adjusted, as_it_is, swarm
    )
    report = PopulationReport(
        n_starved=jnp.sum(starved),
        n_empty=jnp.sum(count == 0),
        n_overfull=jnp.sum(overfull),
        n_removed=n_removed,
        n_added=jnp.sum(filled.active) - jnp.sum(swarm.active) + n_removed,
        n_capacity_short=n_capacity_short,
        n_still_starved=n_still_starved,
    )
    return filled, report
