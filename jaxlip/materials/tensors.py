"""Voigt algebra, stress invariants and kinematics shared by every law.

Conventions (plane strain, tension positive):

- stress vectors ``[xx, yy, zz, xy]`` [Pa];
- strain vectors ``[xx, yy, zz, 2 xy]`` (engineering shear) [-];
- velocity gradient ``L[i, j] = d v_i / d x_j`` [1/s], in-plane (2, 2).

With these orders the work ``sigma : eps`` is the plain dot product of a stress vector and
a strain vector, and the gradient of a scalar function of the stress vector is directly
an engineering strain vector.

Square roots go through :func:`safe_sqrt`, so invariants have finite values *and*
gradients at zero stress.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

StressVector = Float[Array, "4"]
StrainVector = Float[Array, "4"]
Scalar = Float[Array, ""]

VOIGT_IDENTITY = jnp.array([1.0, 1.0, 1.0, 0.0])
_TINY = 1e-300  # below any physical square of a stress or strain in float64


def safe_sqrt(x: Scalar) -> Scalar:
    """``sqrt(x)`` with value 0 and gradient 0 at ``x = 0`` (double-``where``)."""
    positive = x > _TINY
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def trace(v: Float[Array, "4"]) -> Scalar:
    """Sum of the normal components (stress or strain vector)."""
    return v[0] + v[1] + v[2]


def deviator(v: Float[Array, "4"]) -> Float[Array, "4"]:
    """Deviatoric part of a stress or strain vector (the shear entry is unchanged)."""
    return v - trace(v) / 3.0 * VOIGT_IDENTITY


def stress_inner(a: StressVector, b: StressVector) -> Scalar:
    """Tensor contraction ``a : b`` of two stress vectors [Pa^2]."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + 2.0 * a[3] * b[3]


def strain_inner(a: StrainVector, b: StrainVector) -> Scalar:
    """Tensor contraction ``a : b`` of two engineering strain vectors."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + 0.5 * a[3] * b[3]


def stress_norm(s: StressVector) -> Scalar:
    """Frobenius norm ``sqrt(s : s)`` of a stress vector [Pa]."""
    return safe_sqrt(stress_inner(s, s))


def strain_norm(e: StrainVector) -> Scalar:
    """Frobenius norm ``sqrt(e : e)`` of an engineering strain vector."""
    return safe_sqrt(strain_inner(e, e))


def second_invariant(stress: StressVector) -> Scalar:
    """``II = sqrt(s : s / 2)`` of the deviator ``s`` [Pa] (also the Bingham norm ``J``)."""
    s = deviator(stress)
    return safe_sqrt(0.5 * stress_inner(s, s))


def third_invariant(stress: StressVector) -> Scalar:
    """``III = tr(s s s) / 3 = det(s)`` of the deviator, signed [Pa^3]."""
    s = deviator(stress)
    return s[2] * (s[0] * s[1] - s[3] ** 2)


def lode_sine(stress: StressVector) -> Scalar:
    """``sin(3 beta) = -(3 sqrt(3) / 2) III / II^3``, in [-1, 1].

    With tension positive this is +1 on the triaxial compression meridian and -1 on the
    extension meridian. At zero deviator the angle is undefined; 0 is returned there with
    a zero gradient.
    """
    ii_cubed = second_invariant(stress) ** 3
    defined = ii_cubed > _TINY
    ratio = third_invariant(stress) / jnp.where(defined, ii_cubed, 1.0)
    value = jnp.clip(-1.5 * jnp.sqrt(3.0) * ratio, -1.0, 1.0)
    return jnp.where(defined, value, 0.0)


def mean_pressure(stress: StressVector) -> Scalar:
    """``p = -tr(sigma) / 3`` [Pa], positive in compression."""
    return -trace(stress) / 3.0


def deviatoric_stress_measure(stress: StressVector) -> Scalar:
    """Von Mises ``q = sqrt(3) II`` [Pa]; in a triaxial test ``q = |sigma_a - sigma_r|``."""
    return jnp.sqrt(3.0) * second_invariant(stress)


def rotate_stress(stress: StressVector, angle: Scalar) -> StressVector:
    """``R sigma R^T`` with the in-plane rotation ``R = exp(W dt)`` of ``angle = W_xy dt``.

    This is the exact (objective) form of the Jaumann update
    ``sigma + dt (W sigma - sigma W)``; it keeps every invariant unchanged.
    """
    c, s = jnp.cos(angle), jnp.sin(angle)
    rotation = jnp.array([[c, s], [-s, c]])
    in_plane = jnp.array([[stress[0], stress[3]], [stress[3], stress[1]]])
    turned = rotation @ in_plane @ rotation.T
    return jnp.array([turned[0, 0], turned[1, 1], stress[2], turned[0, 1]])


def strain_increment_and_rotation(
    velocity_gradient: Float[Array, "2 2"], dt: Scalar
) -> tuple[StrainVector, Scalar]:
    """Split ``L dt`` into the strain increment (zz = 0) and the spin angle ``W_xy dt``."""
    strain_rate = jnp.array(
        [
            velocity_gradient[0, 0],
            velocity_gradient[1, 1],
            0.0,
            velocity_gradient[0, 1] + velocity_gradient[1, 0],
        ]
    )
    spin = 0.5 * (velocity_gradient[0, 1] - velocity_gradient[1, 0])
    return strain_rate * dt, spin * dt


def invariants_and_gradients(
    stress: StressVector,
) -> tuple[Scalar, Scalar, StrainVector, StrainVector]:
    """``(II, sin 3beta, dII/dsigma, d sin3beta/dsigma)`` in closed form.

    Same values as :func:`second_invariant` and :func:`lode_sine`, and the gradients
    (engineering strain vectors) that autodiff gives of them, guards included: 0 where
    ``II = 0`` or the Lode angle is undefined, and the clip's derivative (1 inside, 1/2 on
    the bound, 0 beyond). One pass, no autodiff: the local Newton of Plasol calls it at
    every iterate.
    """
    s = deviator(stress)
    j2 = 0.5 * stress_inner(s, s)
    positive = j2 > _TINY
    ii = jnp.where(positive, jnp.sqrt(jnp.where(positive, j2, 1.0)), 0.0)
    half_inverse = jnp.where(positive, 0.5 / jnp.where(positive, ii, 1.0), 0.0)
    d_ii = jnp.stack([s[0], s[1], s[2], 2.0 * s[3]]) * half_inverse
    ii_squared = ii * ii
    ii_cubed = ii**3
    defined = ii_cubed > _TINY
    iii = s[2] * (s[0] * s[1] - s[3] ** 2)
    denominator = jnp.where(defined, ii_cubed, 1.0)
    ratio = iii / denominator
    unclipped = -1.5 * jnp.sqrt(3.0) * ratio
    value = jnp.where(defined, jnp.clip(unclipped, -1.0, 1.0), 0.0)
    # d III / d s, then through the deviator (shear unchanged)
    t0, t1, t2 = s[1] * s[2], s[0] * s[2], s[0] * s[1] - s[3] ** 2
    mean = (t0 + t1 + t2) / 3.0
    d_iii = jnp.stack([t0 - mean, t1 - mean, t2 - mean, -2.0 * s[2] * s[3]])
    inside = jnp.abs(unclipped) < 1.0
    clip_slope = jnp.where(inside, 1.0, jnp.where(jnp.abs(unclipped) == 1.0, 0.5, 0.0))
    d_ratio = (d_iii - ratio * 3.0 * ii_squared * d_ii) / denominator
    d_value = jnp.where(defined, -1.5 * jnp.sqrt(3.0) * clip_slope, 0.0) * d_ratio
    return ii, value, d_ii, d_value
