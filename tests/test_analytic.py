"""Checks of the SolCx and SolKz reference solutions that do not trust their derivation.

Each solution is tested against the PDE itself (momentum and continuity residuals by
central finite differences), against the free-slip conditions on the four walls, and
SolCx against Underworld's values in the shared reference data.
"""

import functools

import numpy as np
import pytest

from jaxlip.scenarios import solcx, solkz


def _d(fields, x, y, axis, h):
    """Fourth-order central differences along ``axis`` (0: x, 1: y) of every array in ``fields(x, y)``."""
    dx, dy = (h, 0.0) if axis == 0 else (0.0, h)
    f = [fields(x + m * dx, y + m * dy) for m in (-2, -1, 1, 2)]
    return {k: (f[0][k] - 8 * f[1][k] + 8 * f[2][k] - f[3][k]) / (12 * h) for k in f[0]}


def _stress(solution, h):
    """Total stress ``{sxx, syy, sxy}`` of ``solution`` as a function of (x, y), by differences."""

    def stress(x, y):
        s, d_x, d_y = solution(x, y), _d(solution, x, y, 0, h), _d(solution, x, y, 1, h)
        return {
            "sxx": -s["p"] + 2 * s["eta"] * d_x["vx"],
            "syy": -s["p"] + 2 * s["eta"] * d_y["vy"],
            "sxy": s["eta"] * (d_y["vx"] + d_x["vy"]),
        }

    return stress


def _residuals(solution, x, y, h=3e-4):
    """Momentum residual ``div(sigma) + f`` (2, ...), divergence of velocity, and the fields at (x, y)."""
    stress = _stress(solution, h)
    s, ds_x, ds_y = solution(x, y), _d(stress, x, y, 0, h), _d(stress, x, y, 1, h)
    res_x = ds_x["sxx"] + ds_y["sxy"] + s["fx"]
    res_y = ds_x["sxy"] + ds_y["syy"] + s["fy"]
    div = _d(solution, x, y, 0, h)["vx"] + _d(solution, x, y, 1, h)["vy"]
    return np.stack([res_x, res_y]), div, s


def _flipped(solution):
    """The same fields paired with the opposite body force."""

    def flipped(x, y):
        s = solution(x, y)
        return {**s, "fx": -s["fx"], "fy": -s["fy"]}

    return flipped


def _check_pde(solution, x, y):
    res, div, s = _residuals(solution, x, y)
    f_max = np.abs(s["fy"]).max()
    grad_scale = np.abs(_d(solution, x, y, 0, 3e-4)["vx"]).max()
    assert np.abs(res).max() < 1e-7 * f_max
    assert np.abs(div).max() < 1e-8 * grad_scale
    # the check bites: the opposite forcing sign leaves a residual of about 2 |f|
    res_flipped, _, _ = _residuals(_flipped(solution), x, y)
    assert np.abs(res_flipped).max() > 1.0 * f_max


def _check_free_slip(solution, n=41, h=1e-4):
    """Normal velocity and shear stress on all four walls, relative to their interior sizes."""
    t = np.linspace(0.0, 1.0, n)
    zero, one = np.zeros(n), np.ones(n)
    inner = np.linspace(0.05, 0.95, n)
    xi, yi = np.meshgrid(inner, inner)
    s = solution(xi, yi)
    v_scale = np.hypot(s["vx"], s["vy"]).max()
    stress = _stress(solution, h)
    tau_scale = np.abs(stress(xi, yi)["sxy"]).max()
    for x, y, normal in ((zero, t, "vx"), (one, t, "vx"), (t, zero, "vy"), (t, one, "vy")):
        assert np.abs(solution(x, y)[normal]).max() < 1e-10 * v_scale
        # differences reach across the wall into the smooth continuation of the formulas
        assert np.abs(stress(x, y)["sxy"]).max() < 1e-10 * tau_scale


# --- SolCx -------------------------------------------------------------------------


def test_solcx_matches_underworld(shared_data):
    data = np.load(shared_data / "solcx_underworld2_513.npz")
    x, y = np.meshgrid(data["x"], data["y"])
    ours = solcx.analytic_solution(x, y)
    v_max = np.hypot(data["vx"], data["vy"]).max()
    for key in ("vx", "vy"):
        assert np.abs(ours[key] - data[key]).max() < 1e-12 * v_max
    for key in ("fx", "fy"):
        assert np.abs(ours[key] - data[key]).max() < 1e-14
    # both have zero mean pressure, so no constant is removed; eta and p jump at x = x_c,
    # where the file holds the right-side (eta_B) values and we the left-side ones
    off_jump = data["x"] != 0.5
    p_max = np.abs(data["p"]).max()
    assert np.abs(ours["p"] - data["p"])[:, off_jump].max() < 1e-12 * p_max
    assert np.array_equal(ours["eta"][:, off_jump], data["eta"][:, off_jump])
    right_of_jump = solcx.analytic_solution(np.nextafter(0.5, 1.0), data["y"])
    assert np.abs(right_of_jump["p"] - data["p"][:, ~off_jump][:, 0]).max() < 1e-12 * p_max


SOLCX_CASES = {
    "published": {},
    "other": dict(eta_A=3.0, eta_B=50.0, x_c=0.3, n_z=2),
}


@pytest.mark.parametrize("side", ["eta_A", "eta_B"])
@pytest.mark.parametrize("case", SOLCX_CASES)
def test_solcx_satisfies_stokes(case, side):
    params = SOLCX_CASES[case]
    x_c = params.get("x_c", 0.5)
    # nested stencils reach 4h = 1.2e-3 from each point: stay clear of the jump at x_c
    x_range = (0.0, x_c - 0.02) if side == "eta_A" else (x_c + 0.02, 1.0)
    x, y = np.meshgrid(np.linspace(*x_range, 23), np.linspace(0.0, 1.0, 21))
    _check_pde(functools.partial(solcx.analytic_solution, **params), x, y)


@pytest.mark.parametrize("case", SOLCX_CASES)
def test_solcx_free_slip(case):
    _check_free_slip(functools.partial(solcx.analytic_solution, **SOLCX_CASES[case]))


def test_solcx_interface_continuity():
    # velocity and the traction on x = x_c (sxx, sxy) agree from both sides of the jump
    y = np.linspace(0.0, 1.0, 21)
    left, right = np.full_like(y, 0.5), np.full_like(y, np.nextafter(0.5, 1.0))
    a, b = solcx.analytic_solution(left, y), solcx.analytic_solution(right, y)
    x, yy = np.meshgrid(np.linspace(0.0, 1.0, 21), y)
    v_max = np.abs(solcx.analytic_solution(x, yy)["vx"]).max()
    assert np.abs(a["vx"] - b["vx"]).max() < 1e-12 * v_max
    assert np.abs(a["vy"] - b["vy"]).max() < 1e-12 * v_max
    assert np.abs(a["p"] - b["p"]).max() > 0.1 * np.abs(a["p"]).max()  # the pressure does jump
    # traction from each side: stencils kept within one half, extrapolated quadratically to x_c
    stress = _stress(solcx.analytic_solution, 1e-4)
    delta = 1e-3
    traction = []
    for side in (-1.0, 1.0):
        t1, t2, t3 = (stress(np.full_like(y, 0.5 + side * m * delta), y) for m in (1, 2, 3))
        traction.append(np.stack([3 * t1[k] - 3 * t2[k] + t3[k] for k in ("sxx", "sxy")]))
    scale = np.abs(traction[0]).max()
    assert np.abs(traction[0] - traction[1]).max() < 1e-6 * scale


def test_solcx_zero_mean_pressure_and_shapes():
    x, y = np.meshgrid((np.arange(400) + 0.5) / 400, (np.arange(400) + 0.5) / 400)
    s = solcx.analytic_solution(x, y)
    assert abs(s["p"].mean()) < 1e-12 * np.abs(s["p"]).max()
    assert solcx.analytic_solution(np.zeros((2, 3, 4)), 0.3)["vy"].shape == (2, 3, 4)
    assert np.array_equal(solcx.viscosity(x, y), s["eta"])
    assert np.allclose(solcx.density(x, y) * -1.0, s["fy"])


# --- SolKz -------------------------------------------------------------------------


SOLKZ_CASES = {
    "published": {},
    "other": dict(sigma=2.0, km=np.pi, n=1, B=-1.5),
}


@pytest.mark.parametrize("case", SOLKZ_CASES)
def test_solkz_satisfies_stokes(case):
    x, y = np.meshgrid(np.linspace(0.0, 1.0, 23), np.linspace(0.0, 1.0, 21))
    _check_pde(functools.partial(solkz.analytic_solution, **SOLKZ_CASES[case]), x, y)


@pytest.mark.parametrize("case", SOLKZ_CASES)
def test_solkz_free_slip(case):
    _check_free_slip(functools.partial(solkz.analytic_solution, **SOLKZ_CASES[case]))


def test_solkz_zero_mean_pressure_and_published_forcing():
    x, y = np.meshgrid((np.arange(400) + 0.5) / 400, (np.arange(400) + 0.5) / 400)
    s = solkz.analytic_solution(x, y)
    assert abs(s["p"].mean()) < 1e-12 * np.abs(s["p"]).max()
    # ASPECT's benchmark: rho = -sin(2 y) cos(3 pi x) under gravity (0, -1), eta = exp(2 B y)
    assert np.allclose(s["fy"], np.sin(2 * y) * np.cos(3 * np.pi * x), rtol=0, atol=1e-15)
    assert np.allclose(solkz.density(x, y), -s["fy"], rtol=0, atol=1e-15)
    assert np.allclose(s["eta"], 1e6**y, rtol=1e-13)
    assert np.array_equal(solkz.viscosity(x, y), s["eta"])
