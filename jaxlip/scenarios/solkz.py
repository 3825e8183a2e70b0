"""SolKz: Stokes flow with viscosity growing exponentially upward, exact to round-off (NumPy, float64).

Problem (dimensionless, unit square ``0 <= x, y <= 1``)::

    div(2 eta D(u)) - grad(p) + f = 0,   div(u) = 0,
    eta = exp(2 B y),
    f   = (0, sigma sin(km y) cos(kn x)),   kn = n pi,

with free slip on all four walls (``u.n = 0``, zero tangential traction). The stress
is ``sigma = -p I + 2 eta D(u)``, so ``p`` is positive in compression; the pressure has
zero mean over the square. The defaults ``sigma = 1``, ``km = 2`` (a plain number, not a
multiple of pi), ``n = 3`` and ``B = ln(1e6) / 2`` (viscosity 1 at the bottom, 1e6 at
the top) are those of the published benchmark (Duretz et al. 2011; ASPECT
``benchmarks/solkz``, density ``rho = -sin(2 y) cos(3 pi x)`` under gravity ``(0, -1)``;
Underworld's ``SolKz``), i.e. ``f = rho g = (0, -rho)``: the same mapping from density
to force as in SolCx.

Derivation (own; no published code used). With a stream function ``psi``,
``u = dpsi/dy``, ``v = -dpsi/dx``, the curl of the momentum equation is

    4 d2/dxdy (eta psi_xy) + (d2/dy2 - d2/dx2) (eta (psi_yy - psi_xx)) = dfy/dx - dfx/dy.

``psi = sin(kn x) F(y)`` satisfies free slip on ``x = 0, 1`` and separates it into

    (eta G)'' + kn^2 eta G - 4 kn^2 (eta F')' = -kn sigma sin(km y),   G = F'' + kn^2 F.

For ``eta = exp(2 B y)``, ``F = exp(lambda y)`` turns the left side into
``P(lambda) exp((lambda + 2 B) y)`` with the quartic
``P(lambda) = (lambda^2 + kn^2) ((lambda + 2 B)^2 + kn^2) - 4 kn^2 lambda (lambda + 2 B)``:
its four (complex) roots give the homogeneous solutions, and
``F_p = Im(C exp(lambda_p y))``, ``lambda_p = -2 B + i km``, ``C = -kn sigma / P(lambda_p)``
is a particular one (``exp(-2 B y)`` times sines and cosines of ``km y``). Free slip on
``y = 0, 1`` (``F = F'' = 0``) fixes the four homogeneous coefficients. The x-momentum
equation then gives ``p = -cos(kn x) eta (F''' + 2 B F'' - kn^2 F' + 2 B kn^2 F) / kn``; an
added constant is zero because ``cos(kn x)`` already has zero mean over ``0 <= x <= 1``.
"""

import numpy as np

B_DEFAULT = 0.5 * np.log(1e6)


def viscosity(x, y, B=B_DEFAULT):
    """Viscosity ``exp(2 B y)``; broadcast shape of ``x`` and ``y``."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    return np.exp(2.0 * B * y)


def density(x, y, sigma=1.0, km=2.0, n=3):
    """Density ``rho = -sigma sin(km y) cos(n pi x)``, so that ``f = rho (0, -1)`` is the SolKz force."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return -sigma * np.sin(km * y) * np.cos(n * np.pi * x)


def _profile(y, sigma, km, kn, B):
    """``F`` and its first three y-derivatives at ``y``; shape (4, *y.shape), float64."""
    quartic = np.polysub(
        np.polymul([1.0, 0.0, kn**2], [1.0, 4.0 * B, 4.0 * B**2 + kn**2]),
        4.0 * kn**2 * np.array([1.0, 2.0 * B, 0.0]),
    )
    roots = np.roots(quartic)
    # anchor each exponential where it is largest so that every basis function is <= 1 in size
    anchor = np.where(roots.real > 0, 1.0, 0.0)
    lam_p = complex(-2.0 * B, km)
    amplitude = -kn * sigma / np.polyval(quartic, lam_p)

    def homogeneous(y, order):  # (4, *y.shape): order-th derivative of exp(lambda (y - anchor))
        shape = (4,) + (1,) * np.ndim(y)
        lam, y0 = roots.reshape(shape), anchor.reshape(shape)
        return lam**order * np.exp(lam * (y - y0))

    def particular(y, order):
        return (amplitude * lam_p**order * np.exp(lam_p * y)).imag

    # free slip on y = 0 and y = 1: F = F'' = 0 (a real system posed in complex arithmetic)
    walls = np.array([0.0, 1.0])
    matrix = np.concatenate([homogeneous(walls, 0).T, homogeneous(walls, 2).T])
    rhs = -np.concatenate([particular(walls, 0), particular(walls, 2)])
    coeffs = np.linalg.solve(matrix, rhs).reshape((4,) + (1,) * np.ndim(y))
    # roots come in conjugate pairs with conjugate coefficients: the imaginary part is round-off
    return np.stack(
        [np.sum(coeffs * homogeneous(y, order), axis=0).real + particular(y, order) for order in range(4)]
    )


def analytic_solution(x, y, sigma=1.0, km=2.0, n=3, B=B_DEFAULT):
    """Exact SolKz fields at points ``(x, y)``.

    Parameters: ``x``, ``y`` arrays of one shape (broadcastable), coordinates in the unit
    square; ``sigma`` forcing amplitude; ``km`` vertical wavenumber of the forcing (rad per
    unit length, any nonzero real); ``n`` integer horizontal wavenumber in units of pi;
    ``B`` viscosity exponent, ``eta = exp(2 B y)`` (nonzero).

    Returns a dict of float64 arrays of the broadcast shape: ``vx``, ``vy`` (velocity),
    ``p`` (pressure, positive in compression, zero mean over the square), ``eta``,
    ``fx``, ``fy`` (body force per unit volume). All quantities are dimensionless.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    kn = n * np.pi
    F0, F1, F2, F3 = _profile(y, sigma, km, kn, B)
    eta = np.exp(2.0 * B * y)
    sin_x, cos_x = np.sin(kn * x), np.cos(kn * x)
    return {
        "vx": sin_x * F1,
        "vy": -kn * cos_x * F0,
        "p": -cos_x * eta * (F3 + 2.0 * B * F2 - kn**2 * F1 + 2.0 * B * kn**2 * F0) / kn,
        "eta": eta,
        "fx": np.zeros_like(x),
        "fy": sigma * np.sin(km * y) * cos_x,
    }
