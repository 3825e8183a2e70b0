"""Bilinear (Q1) shape functions on the reference square and Gauss rules.

Local coordinates ``(xi, eta)`` run over ``[-1, 1]^2``. Local node order is
counter-clockwise from the lower-left corner::

    3 ---- 2
    |      |
    0 ---- 1

Element velocity vectors are ordered ``[u0x, u0y, u1x, u1y, u2x, u2y, u3x, u3y]``.
On the rectangles of a structured mesh the gradient of a Q1 function is linear in the
local coordinates, which ``strain_rate_matrices`` exploits: ``B(xi, eta) = B0 + xi Bxi +
eta Beta`` exactly.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

NODE_XI = np.array([-1.0, 1.0, 1.0, -1.0])
NODE_ETA = np.array([-1.0, -1.0, 1.0, 1.0])

GAUSS_2X2_POINTS = np.array(
    [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]
) / np.sqrt(3.0)
GAUSS_2X2_WEIGHTS = np.ones(4)  # reference-square weights; they sum to 4


def shape_functions(local: Float[Array, "... 2"]) -> Float[Array, "... 4"]:
    """Q1 shape functions ``N_a(xi, eta)`` at local coordinates."""
    xi, eta = local[..., 0:1], local[..., 1:2]
    return 0.25 * (1.0 + NODE_XI * xi) * (1.0 + NODE_ETA * eta)


def shape_gradients(
    local: Float[Array, "... 2"], hx: float, hy: float
) -> Float[Array, "... 4 2"]:
    """Physical gradients ``(dN_a/dx, dN_a/dy)`` on an ``hx`` by ``hy`` rectangle [1/m]."""
    xi, eta = local[..., 0:1], local[..., 1:2]
    dndx = (2.0 / hx) * 0.25 * NODE_XI * (1.0 + NODE_ETA * eta)
    dndy = (2.0 / hy) * 0.25 * NODE_ETA * (1.0 + NODE_XI * xi)
    return jnp.stack([dndx, dndy], axis=-1)


def strain_rate_matrix(local: Float[Array, "... 2"], hx: float, hy: float) -> Float[Array, "... 3 8"]:
    """``B`` with ``[e_xx, e_yy, 2 e_xy] = B @ u_e`` (engineering shear) [1/m]."""
    grad = shape_gradients(local, hx, hy)
    dndx, dndy = grad[..., 0], grad[..., 1]
    zeros = jnp.zeros_like(dndx)
    row_xx = jnp.stack([dndx, zeros], axis=-1).reshape(*dndx.shape[:-1], 8)
    row_yy = jnp.stack([zeros, dndy], axis=-1).reshape(*dndx.shape[:-1], 8)
    row_xy = jnp.stack([dndy, dndx], axis=-1).reshape(*dndx.shape[:-1], 8)
    return jnp.stack([row_xx, row_yy, row_xy], axis=-2)


def strain_rate_matrices(hx: float, hy: float) -> np.ndarray:
    """The three constant matrices ``(B0, Bxi, Beta)`` of ``B = B0 + xi Bxi + eta Beta``.

    Returns a NumPy array of shape ``(3, 3, 8)``; exact because Q1 gradients on a
    rectangle are affine in the local coordinates.
    """
    with jax.ensure_compile_time_eval():  # constants, also when called under jit
        b = np.asarray(strain_rate_matrix(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), hx, hy))
    return np.stack([b[0], b[1] - b[0], b[2] - b[0]])


def divergence_vector(hx: float, hy: float) -> np.ndarray:
    """``g_a = -int_e div(N_a) dA`` for one element (shape ``(8,)``, [m]).

    Exact by 2x2 Gauss (the integrand is affine). With this sign the momentum
    equation reads ``K u + G p = f`` and continuity ``G^T u = ...``.
    """
    with jax.ensure_compile_time_eval():
        b = np.asarray(strain_rate_matrix(GAUSS_2X2_POINTS, hx, hy))
    div_rows = b[:, 0, :] + b[:, 1, :]
    jacobian = hx * hy / 4.0
    return -jacobian * np.einsum("q,qa->a", GAUSS_2X2_WEIGHTS, div_rows)


# Deviatoric plane-strain viscous operator on [e_xx, e_yy, 2 e_xy]: tau = eta * D e,
# tau_xx = 2 eta (e_xx - (e_xx + e_yy)/3). The deviatoric form keeps the bulk response
# entirely in the pressure block, which the compressible (elastic) option needs.
DEVIATORIC = np.array([[4.0 / 3.0, -2.0 / 3.0, 0.0], [-2.0 / 3.0, 4.0 / 3.0, 0.0], [0.0, 0.0, 1.0]])
