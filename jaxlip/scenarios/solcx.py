"""SolCx: Stokes flow with a viscosity jump, exact to round-off (NumPy, float64).

Problem (dimensionless, unit square ``0 <= x, y <= 1``)::

    div(2 eta D(u)) - grad(p) + f = 0,   div(u) = 0,
    eta = eta_A for x <= x_c,  eta_B for x > x_c,
    f   = (0, sin(n_z pi y) cos(pi x)),

with free slip on all four walls (``u.n = 0``, zero tangential traction). The
stress is ``sigma = -p I + 2 eta D(u)``, so ``p`` is positive in compression; the
pressure here has zero mean over the square. This is the sign convention of
Underworld's ``SolCx`` (Zhong 1996) and of ``shared/data/solcx_underworld2_513.npz``;
as a density, ``f = rho g`` with ``g = (0, -1)`` and ``rho = -sin(n_z pi y) cos(pi x)``.

Derivation (own; no published code used). With a stream function ``psi``,
``u = dpsi/dy``, ``v = -dpsi/dx``, the curl of the momentum equation in a region of
constant ``eta`` is ``eta lap^2 psi = dfy/dx - dfx/dy = -pi sin(k y) sin(pi x)`` with
``k = n_z pi``. It separates as ``psi = sin(k y) F(x)`` (this already gives free slip
on ``y = 0, 1``), with

    eta (F'''' - 2 k^2 F'' + k^4 F) = -pi sin(pi x),

whose solution in each half is ``F = A sin(pi x) + (a + b s) cosh(k s) + (c + d s) sinh(k s)``,
``s = x - x_c``, ``A = -pi / (eta (pi^2 + k^2)^2)``: the forcing is trigonometric and
the homogeneous part hyperbolic, so there is no resonance even for ``n_z = 1``.
The eight coefficients follow from free slip at ``x = 0`` and ``x = 1`` (``F = F'' = 0``)
and continuity at ``x = x_c`` of ``vx``, ``vy``, ``sigma_xy`` and ``sigma_xx``, i.e. of
``F``, ``F'``, ``eta (F'' + k^2 F)`` and ``eta (F''' - 3 k^2 F')``. The y-momentum equation
then gives ``p = cos(k y) [eta (F''' - k^2 F') - cos(pi x)] / k``; any added constant
would have to be the same in both halves (continuity of ``sigma_xx``), and
``cos(k y)`` already has zero mean over ``0 <= y <= 1``, so the constant is zero.
"""

import numpy as np


def viscosity(x, y, eta_A=1.0, eta_B=1e6, x_c=0.5):
    """Viscosity ``eta_A`` where ``x <= x_c`` and ``eta_B`` elsewhere; broadcast shape of ``x``, ``y``."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    return np.where(x <= x_c, eta_A, eta_B)


def density(x, y, n_z=1):
    """Density ``rho = -sin(n_z pi y) cos(pi x)``, so that ``f = rho (0, -1)`` is the SolCx force."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return -np.sin(n_z * np.pi * y) * np.cos(np.pi * x)


def _homogeneous(s, k, order):
    """``order``-th derivative of [cosh(ks), sinh(ks), s cosh(ks), s sinh(ks)]; shape (4, *s.shape)."""
    ch, sh = np.cosh(k * s), np.sinh(k * s)

    def dcosh(n):  # d^n/ds^n cosh(ks): k^n cosh for even n, k^n sinh for odd n
        return k**n * (ch if n % 2 == 0 else sh)

    def dsinh(n):
        return k**n * (sh if n % 2 == 0 else ch)

    def times_s(dg):  # Leibniz: d^n (s g) = s g^(n) + n g^(n-1)
        return s * dg(order) + (order * dg(order - 1) if order else 0.0)

    return np.stack([dcosh(order), dsinh(order), times_s(dcosh), times_s(dsinh)])


def _particular(x, k, eta, order):
    """``order``-th derivative of ``A sin(pi x)``, the particular solution for viscosity ``eta``."""
    amplitude = -np.pi / (eta * (np.pi**2 + k**2) ** 2)
    return amplitude * np.pi**order * np.sin(np.pi * x + order * np.pi / 2)


def _coefficients(eta_A, eta_B, x_c, k):
    """Homogeneous coefficients (2, 4): row 0 for ``x <= x_c``, row 1 for ``x > x_c``."""
    def hom(x, n):
        return _homogeneous(np.float64(x - x_c), k, n)

    def part(x, eta, n):
        return _particular(np.float64(x), k, eta, n)

    # Each condition is linear in F: (terms of the homogeneous basis, term of the particular part).
    def derivative(n):
        return lambda x, eta: (hom(x, n), part(x, eta, n))

    def shear(x, eta):  # eta (F'' + k^2 F) = -sigma_xy / sin(k y)
        return eta * (hom(x, 2) + k**2 * hom(x, 0)), eta * (part(x, eta, 2) + k**2 * part(x, eta, 0))

    def normal(x, eta):  # eta (F''' - 3 k^2 F'): k sigma_xx / cos(k y) less the continuous -cos(pi x)
        return eta * (hom(x, 3) - 3 * k**2 * hom(x, 1)), eta * (part(x, eta, 3) - 3 * k**2 * part(x, eta, 1))

    zero = np.zeros(4)
    rows, rhs = [], []
    # free slip on x = 0 (left half) and x = 1 (right half): F = F'' = 0
    for n in (0, 2):
        (h_A, p_A), (h_B, p_B) = derivative(n)(0.0, eta_A), derivative(n)(1.0, eta_B)
        rows += [np.concatenate([h_A, zero]), np.concatenate([zero, h_B])]
        rhs += [-p_A, -p_B]
    # continuity at x = x_c of vx, vy (i.e. F, F'), the shear stress and the normal stress
    for condition in (derivative(0), derivative(1), shear, normal):
        (h_A, p_A), (h_B, p_B) = condition(x_c, eta_A), condition(x_c, eta_B)
        rows.append(np.concatenate([h_A, -h_B]))
        rhs.append(p_B - p_A)
    matrix, rhs = np.array(rows), np.array(rhs)
    # eta_B / eta_A = 1e6 makes the columns differ by orders of magnitude: equilibrate them
    scale = 1.0 / np.abs(matrix).max(axis=0)
    return (np.linalg.solve(matrix * scale, rhs) * scale).reshape(2, 4)


def analytic_solution(x, y, eta_A=1.0, eta_B=1e6, x_c=0.5, n_z=1):
    """Exact SolCx fields at points ``(x, y)``.

    Parameters: ``x``, ``y`` arrays of one shape (broadcastable), coordinates in the unit
    square; ``eta_A`` viscosity for ``x <= x_c``, ``eta_B`` for ``x > x_c``; ``x_c`` position
    of the jump; ``n_z`` integer vertical wavenumber of the forcing (in units of pi).

    Returns a dict of float64 arrays of the broadcast shape: ``vx``, ``vy`` (velocity),
    ``p`` (pressure, positive in compression, zero mean over the square), ``eta``,
    ``fx``, ``fy`` (body force per unit volume). Points on ``x = x_c`` take the left-side
    (``eta_A``) values of ``eta`` and ``p``, which jump there; the Underworld reference
    file takes the right-side values on that line.
    All quantities are dimensionless.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    k = n_z * np.pi
    coeffs = _coefficients(eta_A, eta_B, x_c, k)
    left = x <= x_c
    eta = np.where(left, eta_A, eta_B)
    per_point = (4,) + (1,) * x.ndim
    c = np.where(left, coeffs[0].reshape(per_point), coeffs[1].reshape(per_point))

    def F(n):  # n-th x-derivative of F on each point's own side of the jump
        return np.sum(c * _homogeneous(x - x_c, k, n), axis=0) + _particular(x, k, eta, n)

    F0, F1, F3 = F(0), F(1), F(3)
    sin_ky, cos_ky = np.sin(k * y), np.cos(k * y)
    return {
        "vx": k * cos_ky * F0,
        "vy": -sin_ky * F1,
        "p": cos_ky * (eta * (F3 - k**2 * F1) - np.cos(np.pi * x)) / k,
        "eta": eta,
        "fx": np.zeros_like(x),
        "fy": sin_ky * np.cos(np.pi * x),
    }
