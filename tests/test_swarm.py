import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import swarm as sw
from jaxlip.mesh import Mesh
from jaxlip.swarm import population


def rigid_rotation(mesh: Mesh, centre, angular_velocity):
    """Nodal velocity of a rigid rotation about ``centre`` [rad/s]."""
    r = mesh.node_coordinates() - jnp.asarray(centre)
    return angular_velocity * jnp.stack([-r[:, 1], r[:, 0]], axis=-1)


def cellular_flow(mesh: Mesh):
    """Nodal velocity of the unit-square vortex psi = sin(pi x) sin(pi y) / pi [m/s]: zero
    normal velocity on every wall, strong shear between the centre and the walls."""
    x, y = mesh.node_coordinates().T
    u = jnp.sin(jnp.pi * x) * jnp.cos(jnp.pi * y)
    v = -jnp.cos(jnp.pi * x) * jnp.sin(jnp.pi * y)
    # sin(pi) is 1e-16, not 0: set the wall-normal components exactly, as a Stokes solve does.
    u = u.at[np.concatenate([mesh.boundary_nodes("left"), mesh.boundary_nodes("right")])].set(0.0)
    v = v.at[np.concatenate([mesh.boundary_nodes("bottom"), mesh.boundary_nodes("top")])].set(0.0)
    return jnp.stack([u, v], axis=-1)


def with_active(swarm: sw.Swarm, active) -> sw.Swarm:
    return eqx.tree_at(lambda s: s.active, swarm, jnp.asarray(active))


# Layouts and construction.


@pytest.mark.parametrize("per_side", [1, 3, 4])
def test_regular_layout_puts_one_particle_in_every_subcell(per_side):
    mesh = Mesh(5, 3, lx=2.0, ly=1.5, x0=-1.0, y0=0.5)
    positions = sw.regular_layout(mesh, per_side)
    assert positions.shape == (mesh.n_elements * per_side**2, 2)
    element, local, inside = mesh.locate(positions)
    assert bool(jnp.all(inside))
    subcell = population._subcell_of(sw.PopulationControl(per_side, n_max=4 * per_side**2), element, local)
    assert np.array_equal(np.sort(np.asarray(subcell)), np.arange(mesh.n_elements * per_side**2))


def test_jittered_layout_stays_in_its_subcell_and_follows_the_key():
    mesh = Mesh(4, 4)
    regular = sw.regular_layout(mesh, 4)
    jittered = sw.jittered_layout(mesh, 4, jax.random.PRNGKey(0), amplitude=1.0)
    half_subcell = mesh.hx / 8
    assert float(jnp.max(jnp.abs(jittered - regular))) <= half_subcell
    assert float(jnp.max(jnp.abs(jittered - regular))) > 0.5 * half_subcell
    again = sw.jittered_layout(mesh, 4, jax.random.PRNGKey(0), amplitude=1.0)
    other = sw.jittered_layout(mesh, 4, jax.random.PRNGKey(1), amplitude=1.0)
    assert np.array_equal(jittered, again) and not np.array_equal(jittered, other)
    with pytest.raises(ValueError, match="amplitude"):
        sw.jittered_layout(mesh, 4, jax.random.PRNGKey(0), amplitude=1.5)


def test_create_swarm_pads_to_capacity_with_inactive_slots():
    positions = sw.regular_layout(Mesh(2, 2), 2)
    fields = {"stress": jnp.ones((16, 3)), "flag": jnp.arange(16)}
    swarm = sw.create_swarm(positions, material=jnp.full(16, 2), fields=fields, capacity_factor=1.5)
    assert swarm.capacity == 24 and int(swarm.n_active) == 16
    assert swarm.fields["stress"].shape == (24, 3) and swarm.fields["flag"].shape == (24,)
    assert swarm.material.dtype == jnp.int32 and bool(jnp.all(swarm.material == 2))
    assert not bool(jnp.any(swarm.active[16:]))


# Material assignment.


def test_material_rules_apply_in_order_with_every_region_kind():
    points = jnp.array([[0.1, 0.1], [0.6, 0.2], [0.2, 0.6], [0.9, 0.9], [0.45, 0.45]])
    rules = [
        (sw.half_plane((0.0, 0.5), (0.0, 1.0)), 1),  # y <= 0.5
        (sw.rectangle(0.5, 1.0, 0.0, 0.3), 2),
        (sw.polygon([(0.0, 0.5), (0.5, 0.5), (0.0, 1.0)]), 3),  # triangle above y = 0.5
        (lambda p: jnp.linalg.norm(p - 0.45, axis=1) < 0.01, 4),  # a user function
    ]
    material = sw.assign_material(points, rules, background=7)
    assert material.shape == (5,) and material.dtype == jnp.int32
    assert material.tolist() == [1, 2, 3, 7, 4]


def test_polygon_matches_the_union_of_rectangles_it_outlines():
    # An L-shape: [0, 1] x [0, 0.4] plus [0, 0.3] x [0.4, 1], listed clockwise.
    l_shape = sw.polygon([(0, 0), (0, 1), (0.3, 1), (0.3, 0.4), (1, 0.4), (1, 0)])
    points = jax.random.uniform(jax.random.PRNGKey(3), (4000, 2))
    expected = sw.rectangle(0, 1, 0, 0.4)(points) | sw.rectangle(0, 0.3, 0.4, 1)(points)
    assert np.array_equal(l_shape(points), expected)


# Interpolation.


def test_interpolation_of_a_linear_field_and_its_gradient_is_exact():
    mesh = Mesh(6, 4, lx=3.0, ly=1.0, x0=1.0)
    gradient = jnp.array([[0.3, -1.2], [2.0, 0.7]])  # du_i/dx_j [1/s]
    offset = jnp.array([0.5, -0.25])

    def field(x):
        return offset + x @ gradient.T

    positions = sw.jittered_layout(mesh, 3, jax.random.PRNGKey(0), amplitude=1.0)
    element, local, _ = mesh.locate(positions)
    nodal = field(mesh.node_coordinates())
    np.testing.assert_allclose(sw.interpolate(mesh, nodal, element, local), field(positions), atol=1e-13)
    velocity_gradient = sw.interpolate_gradient(mesh, nodal, element, local)
    assert velocity_gradient.shape == (positions.shape[0], 2, 2)
    np.testing.assert_allclose(velocity_gradient, jnp.broadcast_to(gradient, velocity_gradient.shape), atol=1e-12)
    # A scalar nodal field keeps its shape: (n,) values and (n, 2) gradients.
    assert sw.interpolate(mesh, nodal[:, 0], element, local).shape == (positions.shape[0],)
    assert sw.interpolate_gradient(mesh, nodal[:, 0], element, local).shape == (positions.shape[0], 2)


def test_max_speed_is_the_largest_selected_norm_with_a_finite_derivative_at_rest():
    velocities = jax.random.normal(jax.random.PRNGKey(1), (50, 2))
    where = jnp.arange(50) % 3 != 0
    expected = np.max(np.linalg.norm(np.asarray(velocities), axis=1)[np.asarray(where)])
    np.testing.assert_allclose(sw.max_speed(velocities, where), expected, rtol=1e-14)
    assert float(sw.max_speed(velocities, jnp.zeros(50, dtype=bool))) == 0.0
    # Everything at rest: a plain norm would give NaN here, which a Courant step fed to
    # reverse mode would spread through the whole gradient.
    gradient = jax.grad(lambda v: sw.max_speed(v, where))(jnp.zeros((50, 2)))
    assert np.all(np.isfinite(gradient))
    # Away from rest the derivative is that of the norm of the fastest selected particle.
    gradient = jax.grad(lambda v: sw.max_speed(v, where))(velocities)
    fastest = int(np.argmax(np.where(where, np.linalg.norm(np.asarray(velocities), axis=1), -1.0)))
    np.testing.assert_allclose(gradient[fastest], velocities[fastest] / expected, rtol=1e-12)
    assert np.count_nonzero(np.asarray(gradient)) == 2


# Advection.


def revolution_error(method: str, n_steps: int) -> float:
    """Largest distance [element sizes] of a disc of particles from its start after one
    revolution about the centre of a 32 x 32 unit box in ``n_steps`` steps."""
    mesh = Mesh(32, 32)
    positions = sw.regular_layout(mesh, 4)
    positions = positions[jnp.linalg.norm(positions - 0.5, axis=1) < 0.35]
    start = sw.create_swarm(positions)
    velocity = rigid_rotation(mesh, (0.5, 0.5), 2.0 * jnp.pi)  # one revolution per second

    @jax.jit
    def revolve(swarm):
        return jax.lax.fori_loop(0, n_steps, lambda _, s: sw.advect(mesh, s, velocity, 1.0 / n_steps, method), swarm)

    end = revolve(start)
    return float(jnp.max(jnp.linalg.norm(end.positions - start.positions, axis=1)) / mesh.hx)


def test_rigid_rotation_returns_every_particle_after_one_revolution():
    # Q1 reproduces the linear rotation field exactly, so the error is RK4's alone:
    # measured 5.4e-5 element sizes in 64 steps (Courant number 1.1 at the disc edge).
    assert revolution_error("rk4", 64) < 1e-3


def test_midpoint_rule_converges_at_second_order():
    # RK2 would need about 700 steps for the 1e-3 bound; here only its order is checked.
    ratio = revolution_error("rk2", 50) / revolution_error("rk2", 100)
    assert 3.6 < ratio < 4.4


def test_a_given_start_velocity_is_the_first_stage():
    # The time loop passes the velocity it interpolated for the Courant bound; the move
    # must be the one advect computes itself, and a different start velocity must change it.
    mesh = Mesh(16, 16)
    swarm = sw.create_swarm(sw.jittered_layout(mesh, 3, jax.random.PRNGKey(1)))
    velocity = cellular_flow(mesh)
    start = sw.particle_velocities(mesh, swarm, velocity)
    for method in ("rk2", "rk4"):
        alone = sw.advect(mesh, swarm, velocity, 0.02, method)
        given = sw.advect(mesh, swarm, velocity, 0.02, method, start_velocity=start)
        np.testing.assert_array_equal(given.positions, alone.positions)
        wrong = sw.advect(mesh, swarm, velocity, 0.02, method, start_velocity=2.0 * start)
        assert float(jnp.max(jnp.abs(wrong.positions - alone.positions))) > 1e-4


def test_walls_with_zero_normal_velocity_keep_particles_in():
    mesh = Mesh(16, 16)
    positions = jnp.concatenate([sw.regular_layout(mesh, 3), mesh.node_coordinates()])  # nodes: on walls too
    swarm = sw.create_swarm(positions)
    velocity = cellular_flow(mesh)
    moved = jax.jit(
        lambda s: jax.lax.fori_loop(0, 200, lambda _, s: sw.advect(mesh, s, velocity, 0.05), s)
    )(swarm)
    assert bool(jnp.all(mesh.locate(moved.positions)[2]))
    on_wall = jnp.any((positions == 0.0) | (positions == 1.0), axis=1)
    still_on_wall = jnp.any((moved.positions == 0.0) | (moved.positions == 1.0), axis=1)
    assert bool(jnp.all(still_on_wall[: positions.shape[0]][on_wall]))


def test_rounding_outside_the_box_is_clamped_onto_the_wall():
    mesh = Mesh(4, 4)
    swarm = sw.create_swarm(jnp.array([[1.0 + 1e-12, 0.5], [0.5, -1e-12]]), capacity_factor=1.0)
    moved = sw.advect(mesh, swarm, jnp.zeros((mesh.n_nodes, 2)), 1.0)
    np.testing.assert_array_equal(moved.positions, [[1.0, 0.5], [0.5, 0.0]])


def test_a_particle_leaving_the_box_is_an_error_that_names_it():
    mesh = Mesh(4, 4)
    positions = jnp.array([[0.1, 0.5], [0.5, 0.5], [0.95, 0.3]])
    swarm = sw.create_swarm(positions)
    through_the_wall = jnp.tile(jnp.array([1.0, 0.0]), (mesh.n_nodes, 1))
    with pytest.raises(Exception, match="left the box"):
        jax.block_until_ready(jax.jit(lambda s: sw.advect(mesh, s, through_the_wall, 0.1))(swarm))
    unchecked = sw.advect(mesh, swarm, through_the_wall, 0.1, check=False)
    with pytest.raises(ValueError, match=r"particle 2 at \(1.05, 0.3\)"):
        sw.raise_if_outside(mesh, unchecked)


def test_through_an_open_top_marked_particles_are_removed_and_others_still_raise():
    mesh = Mesh(4, 4)
    # An air particle and a soil particle near the top, one air particle low down.
    positions = jnp.array([[0.3, 0.95], [0.6, 0.95], [0.5, 0.2]])
    swarm = sw.create_swarm(positions, jnp.array([0, 1, 0]), capacity_factor=1.0)
    upwards = jnp.tile(jnp.array([0.0, 1.0]), (mesh.n_nodes, 1))
    air = swarm.active & (swarm.material == 0)
    with pytest.raises(Exception, match="left the box"):
        jax.block_until_ready(jax.jit(lambda s: sw.advect(mesh, s, upwards, 0.1, leaves_top=air))(swarm))
    air_only = eqx.tree_at(lambda s: s.active, swarm, jnp.array([True, False, True]))
    moved = jax.jit(lambda s: sw.advect(mesh, s, upwards, 0.1, leaves_top=air))(air_only)
    np.testing.assert_array_equal(moved.active, [False, False, True])
    np.testing.assert_allclose(moved.positions[2], [0.5, 0.3])
    # Without the mark the same air particle is an escape.
    with pytest.raises(Exception, match="left the box"):
        jax.block_until_ready(jax.jit(lambda s: sw.advect(mesh, s, upwards, 0.1))(air_only))



def test_marked_particles_overshooting_a_wall_are_removed_and_others_still_raise():
    mesh = Mesh(4, 4)
    # Air and soil next to the right wall, one air particle far from it.
    positions = jnp.array([[0.95, 0.3], [0.95, 0.6], [0.2, 0.5]])
    swarm = sw.create_swarm(positions, jnp.array([0, 1, 0]), capacity_factor=1.0)
    through_the_wall = jnp.tile(jnp.array([1.0, 0.0]), (mesh.n_nodes, 1))
    air = swarm.active & (swarm.material == 0)
    advect = jax.jit(lambda s, m: sw.advect(mesh, s, through_the_wall, 0.1, escapes_removed=m))
    with pytest.raises(Exception, match="left the box"):
        jax.block_until_ready(advect(swarm, air))
    air_only = eqx.tree_at(lambda s: s.active, swarm, jnp.array([True, False, True]))
    moved = advect(air_only, air)
    np.testing.assert_array_equal(moved.active, [False, False, True])
    np.testing.assert_allclose(moved.positions[2], [0.3, 0.5])
    # Rounding beyond the wall is still clamped, not removed.
    rounding = sw.advect(mesh, sw.create_swarm(jnp.array([[1.0 + 1e-12, 0.5]]), capacity_factor=1.0),
                         jnp.zeros((mesh.n_nodes, 2)), 1.0, escapes_removed=jnp.array([True]))
    np.testing.assert_array_equal(rounding.active, [True])
    np.testing.assert_array_equal(rounding.positions, [[1.0, 0.5]])

# Population control.


def test_starved_and_empty_elements_are_refilled_from_the_nearest_particle():
    mesh = Mesh(3, 1)
    control = sw.PopulationControl(2)  # n_min 2, n_max 12
    # Element 0: one particle (material 1) low left; element 1: empty; element 2: full (material 2).
    positions = jnp.concatenate([jnp.array([[0.05, 0.1]]), sw.regular_layout(mesh, 2)[8:]])
    material = jnp.array([1, 2, 2, 2, 2])
    swarm = sw.create_swarm(positions, material, fields={"tag": jnp.arange(5.0)}, capacity_factor=4.0)
    refilled, report = jax.jit(sw.control_population, static_argnums=2)(mesh, swarm, control)

    assert (int(report.n_starved), int(report.n_empty), int(report.n_added)) == (2, 1, 3 + 4)
    assert int(report.n_still_starved) == 0 and int(report.n_capacity_short) == 0
    assert sw.particles_per_element(mesh, refilled).tolist() == [4, 4, 4]
    new = np.flatnonzero(np.asarray(refilled.active & ~swarm.active))
    element_of_new = np.asarray(mesh.locate(refilled.positions[new])[0])
    # Element 0 copies its own particle; element 1 copies element 2's left particles (tags 1, 3),
    # which are nearer than element 0's lone particle for all four new points.
    assert set(refilled.fields["tag"][new[element_of_new == 0]].tolist()) == {0.0}
    assert set(refilled.fields["tag"][new[element_of_new == 1]].tolist()) == {1.0, 3.0}
    assert np.array_equal(refilled.material[new], np.where(element_of_new == 0, 1, 2))


def test_overfull_elements_lose_particles_from_their_most_crowded_subcells():
    mesh = Mesh(2, 1)
    control = sw.PopulationControl(2, n_max=6)
    regular = sw.regular_layout(mesh, 2)[:4]  # element 0, one particle per sub-cell
    crowd = regular[0] + 0.01 * jnp.arange(1, 5)[:, None]  # four more in sub-cell 0
    positions = jnp.concatenate([regular, crowd, regular[3:] + 0.01, sw.regular_layout(mesh, 2)[4:]])
    swarm = sw.create_swarm(positions)
    thinned, report = sw.control_population(mesh, swarm, control)
    assert (int(report.n_overfull), int(report.n_removed), int(report.n_added)) == (1, 3, 0)
    assert sw.particles_per_element(mesh, thinned).tolist() == [6, 4]
    # The three removed come from the sub-cell holding five; every sub-cell keeps one.
    removed = np.flatnonzero(np.asarray(swarm.active & ~thinned.active))
    assert set(removed.tolist()) <= {0, 4, 5, 6, 7}
    assert bool(jnp.all(thinned.active[jnp.array([1, 2, 3, 8])]))


def _mass_per_material(swarm: sw.Swarm, n_materials: int = 3) -> np.ndarray:
    mass = np.where(np.asarray(swarm.active), np.asarray(swarm.fields[sw.PARTICLE_MASS]), 0.0)
    return np.bincount(np.asarray(swarm.material), weights=mass, minlength=n_materials)


def test_a_refill_shares_its_sources_mass_with_the_copies():
    mesh = Mesh(3, 1)
    control = sw.PopulationControl(2)
    # As the refill test above: element 0 refills 3 copies of its lone particle, element 1
    # copies 4 of element 2's; the masses are distinct powers of two.
    positions = jnp.concatenate([jnp.array([[0.05, 0.1]]), sw.regular_layout(mesh, 2)[8:]])
    material = jnp.array([1, 2, 2, 2, 2])
    fields = {sw.PARTICLE_MASS: 2.0 ** jnp.arange(5.0), "tag": jnp.arange(5.0)}
    swarm = sw.create_swarm(positions, material, fields=fields, capacity_factor=4.0)
    refilled, report = sw.control_population(mesh, swarm, control)
    assert int(report.n_added) == 7
    np.testing.assert_allclose(_mass_per_material(refilled), _mass_per_material(swarm), rtol=1e-15)
    active = np.asarray(refilled.active)
    tag, mass = np.asarray(refilled.fields["tag"])[active], np.asarray(refilled.fields[sw.PARTICLE_MASS])[active]
    for source in range(5):  # a source and its copies carry equal shares of its mass
        shares = mass[tag == source]
        np.testing.assert_allclose(shares, 2.0**source / shares.size, rtol=1e-15)
    assert sorted(np.bincount(tag.astype(int)).tolist()) == [1, 1, 3, 3, 4]


def test_a_removed_particle_gives_its_mass_to_a_kept_one_of_its_material():
    mesh = Mesh(2, 1)
    control = sw.PopulationControl(2, n_max=6)
    regular = sw.regular_layout(mesh, 2)[:4]
    crowd = regular[0] + 0.01 * jnp.arange(1, 5)[:, None]  # four more in sub-cell 0 of element 0
    positions = jnp.concatenate([regular, crowd, regular[3:] + 0.01, sw.regular_layout(mesh, 2)[4:]])
    # Element 0: materials 1 except one crowding particle of material 2, the element's only one.
    material = jnp.array([1, 1, 1, 1, 1, 1, 1, 2, 1, 0, 0, 0, 0])
    mass = 1.0 + jnp.arange(positions.shape[0], dtype=float)
    swarm = sw.create_swarm(positions, material, fields={sw.PARTICLE_MASS: mass})
    thinned, report = sw.control_population(mesh, swarm, control)
    np.testing.assert_allclose(_mass_per_material(thinned), _mass_per_material(swarm), rtol=1e-15)
    removed = np.flatnonzero(np.asarray(swarm.active & ~thinned.active))
    # The material-2 particle has no kept particle of its material to take its mass: it stays,
    # and its element keeps one particle above n_max until the next call.
    assert 7 not in removed and int(report.n_removed) == len(removed) == 2
    assert sw.particles_per_element(mesh, thinned).tolist() == [7, 4]
    assert np.all(np.asarray(thinned.fields[sw.PARTICLE_MASS])[removed] == 0.0)


def test_population_control_on_few_elements_equals_the_full_search(monkeypatch):
    """On large meshes the sorts run on the slots of the elements that need them and the
    refill on a small bound of starved elements first; the result must be the one of
    sorting every slot with the full bound, array for array (checked to fail when the
    room's slots are mapped back wrongly)."""
    mesh = Mesh(64, 32)  # 2048 elements: rooms on; refill bound 128 > SMALL_REFILL
    control = sw.PopulationControl(2)  # n_min 2, n_max 12
    positions = sw.regular_layout(mesh, 2)
    keep = np.ones(positions.shape[0], bool)
    for element in (5, 700, 1500):  # starved: one particle left
        keep[4 * element + 1 : 4 * element + 4] = False
    crowd = positions[4 * 900] + 1e-4 * jnp.arange(1, 16)[:, None]  # 4 + 15 > 12 in element 900
    positions = jnp.concatenate([positions[keep], crowd])
    swarm = sw.create_swarm(positions, fields={"tag": jnp.arange(positions.shape[0], dtype=float)})

    def population_control(swarm):  # a fresh function each time: a fresh trace
        return jax.jit(lambda s: sw.control_population(mesh, s, control))(swarm)

    fast, fast_report = population_control(swarm)
    monkeypatch.setattr(population, "_ROOM_MIN_ELEMENTS", 10**9)
    monkeypatch.setattr(population, "SMALL_REFILL", 10**9)
    full, full_report = population_control(swarm)
    assert (int(full_report.n_removed), int(full_report.n_added)) == (7, 9)
    for a, b in zip(jax.tree.leaves((fast, fast_report)), jax.tree.leaves((full, full_report))):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_missing_capacity_is_reported_not_hidden():
    mesh = Mesh(2, 1)
    swarm = sw.create_swarm(jnp.array([[0.1, 0.1], [0.9, 0.9]]), capacity_factor=2.0)  # 2 free slots
    _, report = sw.control_population(mesh, swarm, sw.PopulationControl(2))
    assert (int(report.n_added), int(report.n_capacity_short), int(report.n_still_starved)) == (2, 4, 1)


def test_population_control_rejects_bounds_it_cannot_keep():
    with pytest.raises(ValueError, match="n_min"):
        sw.PopulationControl(2, n_min=5)
    with pytest.raises(ValueError, match="n_max"):
        sw.PopulationControl(4, n_min=8, n_max=20)


def test_integration_weights_cover_every_element():
    mesh = Mesh(4, 3, lx=2.0)
    swarm = sw.create_swarm(sw.jittered_layout(mesh, 3, jax.random.PRNGKey(2)))
    element, _, weights, report = jax.jit(sw.integration_points)(mesh, swarm)
    area = jax.ops.segment_sum(weights, element, num_segments=mesh.n_elements)
    np.testing.assert_allclose(area, mesh.element_area, rtol=1e-12)
    assert int(report.n_empty) == 0 and bool(jnp.all(weights[~swarm.active] == 0.0))


@eqx.filter_jit
def material_fractions(mesh: Mesh, swarm: sw.Swarm, material_id: int, weighted: bool = True):
    """Fraction [-] of each element's area that the particles give ``material_id``: by their
    integration weights (what the assembly sees), or by counting them (for a dense swarm)."""
    if weighted:
        element, _, weights, _ = sw.integration_points(mesh, swarm)
    else:
        element, weights = mesh.locate(swarm.positions)[0], swarm.active.astype(float)
    share = jax.ops.segment_sum(jnp.where(swarm.material == material_id, weights, 0.0), element, mesh.n_elements)
    return share / jax.ops.segment_sum(weights, element, mesh.n_elements)


@pytest.mark.slow
def test_population_control_keeps_bounds_and_material_under_strong_shear():
    """Slow: its time is the run, not the compilation (81 s of which 19 s compiling at the
    default suite's XLA level 0, 2026-12-24); the default suite keeps the small population
    control cases above. 100 RK4 steps of dt = 0.04 s in the cellular flow (max speed 1 m/s, Courant 1.3 on
    32 x 32): the lower half-plane y <= 0.4 winds into a spiral. The metric is the mean over
    elements of |area fraction of material 1| error, fractions from the integration weights,
    against 64 particles per element without control. Measured: bounds 8..48 held in every
    element at every step (without control: min 0, max 61; 1368 added, 70 removed in 17 of
    the 100 steps); error 0.016 over all elements, 0.057 over the 287 interface elements
    (uncontrolled 16 per element: 0.016 and 0.056)."""
    mesh = Mesh(32, 32)
    velocity = cellular_flow(mesh)
    rules = [(sw.half_plane((0.0, 0.4), (0.0, 1.0)), 1)]
    control = sw.PopulationControl(4)

    def start(per_side):
        positions = sw.regular_layout(mesh, per_side)
        return sw.create_swarm(positions, sw.assign_material(positions, rules), {"tag": jnp.arange(positions.shape[0])})

    @eqx.filter_jit
    def run(swarm, controlled):
        def step(swarm, _):
            swarm = sw.advect(mesh, swarm, velocity, 0.04)
            added = 0
            if controlled:
                swarm, report = sw.control_population(mesh, swarm, control)
                added = report.n_added
            count = sw.particles_per_element(mesh, swarm)
            return swarm, (count.min(), count.max(), added)

        return jax.lax.scan(step, swarm, length=100)

    controlled, (lowest, highest, added) = run(start(4), True)
    uncontrolled, (lowest_free, _, _) = run(start(4), False)
    reference, _ = run(start(8), False)  # 64 particles per element, none lost or crowded

    assert int(lowest.min()) >= control.n_min and int(highest.max()) <= control.n_max
    assert int(added.sum()) > 0 and int(lowest_free.min()) < control.n_min  # control was needed
    # Every particle still carries its own tag or a copy of an existing one.
    assert bool(jnp.all(jnp.isin(controlled.fields["tag"], jnp.arange(16 * mesh.n_elements))))

    fraction = material_fractions(mesh, reference, 1)
    error = jnp.abs(material_fractions(mesh, controlled, 1) - fraction)
    error_free = jnp.abs(material_fractions(mesh, uncontrolled, 1) - fraction)
    interface = (fraction > 0.0) & (fraction < 1.0)
    assert float(error.mean()) < 0.05
    assert float(error[interface].mean()) < 0.07
    assert float(error[interface].mean()) <= float(error_free[interface].mean()) + 0.01
