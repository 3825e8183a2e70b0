import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxlip import quadrature
from jaxlip.mesh import Mesh


# One compiled program per case instead of many small eager operations.
_particle_weights = eqx.filter_jit(quadrature.particle_weights)


def _moments(mesh, element, local, weights):
    phi = quadrature.monomials(local)
    return jax.ops.segment_sum(weights[:, None] * phi, element, num_segments=mesh.n_elements) / mesh.element_area


def test_orders_by_particle_count_and_exactness():
    mesh = Mesh(5, 1, lx=5.0)
    rng = np.random.default_rng(0)
    counts = np.array([0, 2, 3, 16, 16])
    element = np.repeat(np.arange(5), counts)
    local = rng.uniform(-1, 1, size=(element.size, 2))
    local[counts[:3].sum() - 3 :][:3] = [[-0.5, -0.5], [0.6, -0.4], [0.0, 0.7]]  # 3 non-collinear
    element, local = jnp.asarray(element), jnp.asarray(local)
    weights, report = _particle_weights(mesh, element, local)
    order = np.asarray(report.order)
    assert order[0] == quadrature.EMPTY and int(report.n_empty) == 1
    assert order[1] == quadrature.CONSTANT
    assert order[2] >= quadrature.LINEAR
    moments = np.asarray(_moments(mesh, element, local, weights))
    np.testing.assert_allclose(moments[1:, 0], 1.0, rtol=1e-13)  # areas
    np.testing.assert_allclose(moments[2:, 1:3], 0.0, atol=1e-13)  # linear moments exact
    quadratic = order == quadrature.QUADRATIC
    assert quadratic.sum() >= 1
    np.testing.assert_allclose(moments[quadratic][:, 3:], [[1 / 3, 0, 1 / 3]] * quadratic.sum(), atol=1e-13)
    assert float(weights.min()) >= 0.0


def test_collinear_particles_fall_back_to_constant():
    mesh = Mesh(1, 1)
    local = jnp.asarray([[-0.8, -0.8], [0.0, 0.0], [0.5, 0.5], [0.9, 0.9]])
    weights, report = _particle_weights(mesh, jnp.zeros(4, int), local)
    assert int(report.order[0]) == quadrature.CONSTANT
    np.testing.assert_allclose(weights, 0.25)


def test_inactive_particles_get_no_weight():
    mesh = Mesh(2, 1, lx=2.0)
    element = jnp.asarray([0, 0, 0, 0, 1, 1, 1])
    local = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, size=(7, 2)))
    active = jnp.asarray([True, True, False, True, True, True, True])
    weights, _ = _particle_weights(mesh, element, local, active)
    assert float(weights[2]) == 0.0
    np.testing.assert_allclose(jax.ops.segment_sum(weights, element, 2), 1.0, rtol=1e-13)


def test_weights_are_differentiable_in_the_local_coordinates():
    """Gradients flow from the weights to the local coordinates (random cloud of 3-13
    particles per element: quadratic and linear elements) and match central differences
    (the orders do not change under the small perturbation)."""
    mesh = Mesh(4, 4)
    rng = np.random.default_rng(5)
    counts = rng.integers(3, 14, mesh.n_elements)
    element = jnp.asarray(np.repeat(np.arange(mesh.n_elements), counts))
    local = jnp.asarray(rng.uniform(-0.95, 0.95, size=(element.shape[0], 2)))
    probe = jnp.asarray(rng.normal(size=element.shape[0]))

    def functional(local):
        weights, _ = _particle_weights(mesh, element, local)
        return jnp.sum(probe * weights)

    _, report = _particle_weights(mesh, element, local)
    assert int(report.n_linear) >= 1 and int(report.n_quadratic) >= 1
    gradient = eqx.filter_jit(jax.grad(functional))(local)
    direction = jnp.asarray(rng.normal(size=local.shape))
    eps = 1e-6
    difference = (functional(local + eps * direction) - functional(local - eps * direction)) / (2 * eps)
    assert float(jnp.max(jnp.abs(gradient))) > 0.0
    np.testing.assert_allclose(float(jnp.vdot(gradient, direction)), float(difference), rtol=1e-6)
    _, perturbed = _particle_weights(mesh, element, local + eps * direction)
    assert bool(jnp.all(perturbed.order == report.order))


@pytest.mark.parametrize("n_disturbed", [12, 200, 700])
def test_weights_do_not_depend_on_how_many_elements_need_repair(n_disturbed):
    """Weights are element-local. On a 32 x 32 mesh of regular 4 x 4 layouts, ``n_disturbed``
    elements (half random clouds, half eight particles on two lines, which no quadratic
    fit takes) fail the first fit: between 6 and 700, so the repair runs in the small room
    (12), the large one (200) and on all particles (700). Reference: the same disturbed
    elements with every other element on two lines, so that the repair runs on all
    particles."""
    mesh = Mesh(32, 32)
    rng = np.random.default_rng(11)
    regular = np.stack(np.meshgrid([-0.75, -0.25, 0.25, 0.75], [-0.75, -0.25, 0.25, 0.75]), -1).reshape(16, 2)
    two_lines = np.concatenate([regular[4:8] * [1, 2], regular[8:12] * [1, 2]])  # eta = -0.5, 0.5
    disturbed = rng.choice(mesh.n_elements, n_disturbed, replace=False)
    clouds, lines = disturbed[: n_disturbed // 2], disturbed[n_disturbed // 2 :]
    element_mask = lambda which: np.isin(np.arange(mesh.n_elements), which)  # noqa: E731

    def layout(lined):
        local = np.tile(regular, (mesh.n_elements, 1, 1))
        local[lined, :8] = two_lines
        local[clouds] = np.random.default_rng(12).uniform(-1, 1, size=(clouds.size, 16, 2))
        active = np.ones((mesh.n_elements, 16), bool)
        active[lined, 8:] = False
        return jnp.asarray(local.reshape(-1, 2)), jnp.asarray(active.reshape(-1))

    weights_of = jax.jit(quadrature.particle_weights, static_argnums=0)
    element = jnp.repeat(jnp.arange(mesh.n_elements), 16)
    weights, report = weights_of(mesh, element, *layout(element_mask(lines)))
    reference, reference_report = weights_of(mesh, element, *layout(element_mask(lines) | ~element_mask(clouds)))
    assert int(report.n_linear) >= lines.size  # the two-line elements did need the repair
    np.testing.assert_array_equal(report.order[disturbed], reference_report.order[disturbed])
    compared = np.isin(np.asarray(element), disturbed)
    np.testing.assert_allclose(weights[compared], reference[compared], rtol=1e-12, atol=1e-12 * mesh.element_area)
