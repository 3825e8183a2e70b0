"""Figures (matplotlib, non-interactive backend)."""

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .io import atomic_write  # noqa: E402
from .mesh import Mesh  # noqa: E402


def stokes_fields_and_convergence(
    path: pathlib.Path, mesh: Mesh, velocity, pressure, table: list[dict], title: str
) -> pathlib.Path:
    """Speed and pressure maps of one solution beside an error-convergence plot."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    speed = np.linalg.norm(np.asarray(velocity), axis=-1).reshape(mesh.ny + 1, mesh.nx + 1)
    extent = (mesh.x0, mesh.x0 + mesh.lx, mesh.y0, mesh.y0 + mesh.ly)
    im = axes[0].imshow(speed, origin="lower", extent=extent)
    fig.colorbar(im, ax=axes[0], label="|u|")
    axes[0].set_title(f"speed, {mesh.nx} x {mesh.ny}")
    im = axes[1].imshow(np.asarray(pressure).reshape(mesh.ny, mesh.nx), origin="lower", extent=extent, cmap="RdBu_r")
    fig.colorbar(im, ax=axes[1], label="p")
    axes[1].set_title("pressure (P0)")
    h = np.array([1.0 / row["n"] for row in table])
    for key, label in (("velocity_l2", "velocity L2"), ("pressure_l2", "pressure L2")):
        axes[2].loglog(h, [row[key] for row in table], "o-", label=label)
    axes[2].loglog(h, h**2 * table[0]["velocity_l2"] / h[0] ** 2, "k--", lw=0.8, label="h^2")
    axes[2].loglog(h, h * table[0]["pressure_l2"] / h[0], "k:", lw=0.8, label="h")
    axes[2].set_xlabel("h")
    axes[2].legend()
    axes[2].set_title("error vs element size")
    fig.suptitle(title)
    return _save(fig, path)


def _save(fig, path) -> pathlib.Path:
    fig.tight_layout()
    # Atomic: an interrupted run never leaves half a figure.
    path = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


PHASE_COLOURS = ("#8c6d31", "#d62728", "#1f77b4", "#2ca02c")  # solid, failed, fluid, rest
OBSTACLE_COLOUR = "#7f7f7f"


def particle_states(ax, snapshot: dict, parameters, title: str) -> None:
    """Soil particles coloured by state and the obstacle in grey, on one axis."""
    from .scenarios.mudflow import OBSTACLE, PHASE_NAMES, SOIL

    positions, material, phase = (np.asarray(snapshot[k]) for k in ("positions", "material", "phase"))
    obstacle = material == OBSTACLE
    ax.scatter(*positions[obstacle].T, s=0.5, c=OBSTACLE_COLOUR, lw=0)
    for k, name in enumerate(PHASE_NAMES):
        chosen = (material == SOIL) & (phase == k)
        if chosen.any():
            ax.scatter(*positions[chosen].T, s=0.5, c=PHASE_COLOURS[k], lw=0, label=f"{name} ({chosen.sum()})")
    ax.set_xlim(0, parameters.length)
    ax.set_ylim(0, parameters.height / 2)
    ax.set_aspect("equal")
    ax.set_title(f"{title}, t = {snapshot['t']:.3f} s", fontsize=9)
    ax.legend(loc="upper right", fontsize=6, markerscale=8)


def mudflow_states(path, events: dict, parameters) -> pathlib.Path:
    """State maps of the soil at the run's events (initiation, mid-flow, first contact, arrest)."""
    fig, axes = plt.subplots(len(events), 1, figsize=(8, 2.1 * len(events)), squeeze=False)
    for ax, (name, snapshot) in zip(axes[:, 0], events.items()):
        particle_states(ax, snapshot, parameters, name)
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x along the slope [m]")
    return _save(fig, path)


def mudflow_timeseries(path, rows: list[dict], parameters) -> pathlib.Path:
    """Force on the obstacle, Dx(P) and J(P') against time (the ramp at t < 0)."""
    t = np.array([r["t"] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(t, [r["force_x"] for r in rows], label="along the slope (x)")
    axes[0].plot(t, [r["force_y"] for r in rows], label="normal (y)")
    axes[0].set_ylabel("force on the obstacle [N/m]")
    axes[0].legend(fontsize=8)
    axes[1].plot(t, 1e3 * np.array([r["dx_P"] for r in rows]))
    axes[1].set_ylabel("Dx(P) [mm]")
    axes[2].plot(t, 1e-3 * np.array([r["j_Pprime"] for r in rows]))
    axes[2].set_ylabel("J(P') [kPa]")
    for ax in axes:
        ax.axvline(0.0, color="k", lw=0.5, ls=":")
        ax.set_xlabel("t [s] (gravity ramp at t < 0)")
    fig.suptitle(f"mudflow: C_f = {parameters.cf / 1e3:g} kPa, s_o = {parameters.so / 1e3:g} kPa, eta = {parameters.eta:g} Pa s")
    return _save(fig, path)


def study_figure(path, study: str, summaries: list) -> pathlib.Path:
    """The figure of a study: ``summaries`` is a list of ``(name, parameters, run summary)``."""
    if study == "cohesion":
        fig, ax = plt.subplots(figsize=(5.5, 4))
        cf = [p.cf / 1e3 for _, p, _ in summaries]
        for key, marker in (("plastic", "o"), ("failed", "s"), ("fluid", "^")):
            g = [s["initiation"][key]["gravity"] if s["initiation"][key] else np.nan for _, _, s in summaries]
            ax.plot(cf, g, marker + "-", label=f"first {key} point")
        ax.set_xlabel("C_f [kPa]")
        ax.set_ylabel("gravity at first occurrence [m/s^2]")
        ax.legend()
        ax.set_title("initiation against cohesion (no obstacle)")
        return _save(fig, path)
    if study == "yield-stress":
        with_maps = [(n, p, s) for n, p, s in summaries if s["maps"]]
        fig = plt.figure(figsize=(13, 4 + 1.6 * len(with_maps)))
        grid = fig.add_gridspec(1 + len(with_maps), 2, height_ratios=[2.5] + [1] * len(with_maps))
        dx, jp = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
        for name, p, s in summaries:
            t = [r["t"] for r in s["rows"]]
            dx.plot(t, [1e3 * r["dx_P"] for r in s["rows"]], label=f"s_o = {p.so / 1e3:g} kPa")
            jp.plot(t, [1e-3 * r["j_Pprime"] for r in s["rows"]], label=f"s_o = {p.so / 1e3:g} kPa")
        dx.set_ylabel("Dx(P) [mm]")
        jp.set_ylabel("J(P') [kPa]")
        for ax in (dx, jp):
            ax.set_xlabel("t [s]")
            ax.legend(fontsize=7)
        for k, (name, p, s) in enumerate(with_maps):
            ax = fig.add_subplot(grid[1 + k, :])
            snapshot = next(iter(s["maps"].values()))
            particle_states(ax, snapshot, p, f"s_o = {p.so / 1e3:g} kPa")
        return _save(fig, path)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, p, s in summaries:
        ax.plot([r["t"] for r in s["rows"]], [r["force_x"] for r in s["rows"]], label="along the slope")
        ax.plot([r["t"] for r in s["rows"]], [r["force_y"] for r in s["rows"]], label="normal")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force on the obstacle [N/m]")
    ax.legend()
    ax.set_title("pure viscous flow: 7.5 kN/m^3, eta = 50 Pa s, s_o = 0")
    return _save(fig, path)
