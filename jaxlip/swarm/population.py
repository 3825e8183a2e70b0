"""Population control: every element kept between ``n_min`` and ``n_max`` active particles.

A discrete operation (it chooses particles): it carries gradients only through the copied
values.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..mesh import Mesh
from .layout import element_points, subcell_centres
from .swarm import PARTICLE_MASS, Swarm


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
# the slots of a large swarm (256 x 256 x 16: 2M) costs several times a step's particle work
# (docs/performance.md), while the elements that need it are usually a handful. So on meshes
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
    candidates = element_points(mesh, starved, jnp.asarray(subcell_centres(control.per_side)))

    neighbours, neighbour_valid = _neighbourhood(mesh, starved)
    near = jnp.zeros(n_elements + 1, bool).at[jnp.where(neighbour_valid, neighbours, n_elements + 1)].set(True, mode="drop")

    def on_slots(index):
        # After removals an element holds n_max particles, or a few more where a removal found no
        # particle to take its mass: n_max slots list them all, or enough sources.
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
    fields = jax.tree_util.tree_map(lambda leaf: leaf[copy_from], swarm.fields)
    if _has_mass(swarm):
        # A source and its k copies take a (k + 1)-th of its mass each.
        copies = jax.ops.segment_sum(is_new.astype(float), copy_from, num_segments=swarm.capacity)
        fields = {**fields, PARTICLE_MASS: fields[PARTICLE_MASS] / (1.0 + copies[copy_from])}
    filled = Swarm(
        positions=jnp.where(is_new[:, None], candidates[candidate], swarm.positions),
        active=swarm.active | is_new,
        material=swarm.material[copy_from],
        fields=fields,
    )
    return filled, (n_wanted - jnp.sum(is_new)).astype(jnp.int32)


def _has_mass(swarm: Swarm) -> bool:
    return isinstance(swarm.fields, dict) and PARTICLE_MASS in swarm.fields


def _mass_receivers(swarm: Swarm, element, removed) -> tuple[Int[Array, " capacity"], Bool[Array, " capacity"]]:
    """For each particle, the first kept particle (lowest index) of its element and material,
    and whether there is one: where a removed particle's mass goes."""
    material = jnp.where(swarm.active, swarm.material, 0)
    key = element * (jnp.max(material) + 1) + material
    kept = swarm.active & ~removed
    kept_key = jnp.where(kept, key, jnp.iinfo(key.dtype).max)
    order = jnp.argsort(kept_key, stable=True)
    position = jnp.minimum(jnp.searchsorted(kept_key[order], key), swarm.capacity - 1)
    return order[position], kept_key[order][position] == key


def _thinned(swarm: Swarm, element, removed) -> tuple[Swarm, Bool[Array, " capacity"]]:
    """``swarm`` without the ``removed`` particles, and the particles removed. With a mass
    field each removed particle's mass goes to a kept particle of its element and material
    (:func:`_mass_receivers`; within an element, so it moves by less than one element); a
    particle without one stays."""
    if not _has_mass(swarm):
        return eqx.tree_at(lambda s: s.active, swarm, swarm.active & ~removed), removed
    receiver, has_receiver = _mass_receivers(swarm, element, removed)
    removed = removed & has_receiver
    mass = swarm.fields[PARTICLE_MASS]
    given = jax.ops.segment_sum(jnp.where(removed, mass, 0.0), jnp.where(removed, receiver, 0), num_segments=swarm.capacity)
    fields = {**swarm.fields, PARTICLE_MASS: jnp.where(removed, 0.0, mass + given)}
    return Swarm(swarm.positions, swarm.active & ~removed, swarm.material, fields), removed


SMALL_REFILL = 64  # starved elements refilled by the cheaper first branch of _refill


def _refill(mesh: Mesh, control: PopulationControl, swarm: Swarm, element, subcell, n_starved) -> tuple[Swarm, Int[Array, ""]]:
    """Refill the (first ``refill_limit``) starved elements: ``_fill_free_slots`` with the
    ``_refill_candidates``. The candidates' search is dense in its bound on starved
    elements (at 256 x 256 the default bound of 4096 costs more than a step's particle
    work with one element starved; docs/performance.md), so a bound of ``SMALL_REFILL``
    comes first where ``n_starved`` fits it: the same starved elements, in the same order,
    hence the same result."""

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

    Mass is conserved where the fields are a dict with ``PARTICLE_MASS``: a copy and its
    source split the source's mass, and a removed particle's mass goes to a kept particle of
    its element and material (one without such a neighbour is not removed, so its element
    may keep a particle or two above ``n_max`` until the next call).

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
        thinned, removed = _thinned(swarm, element, removed)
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
