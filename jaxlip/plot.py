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
    return save_figure(fig, path)


def save_figure(fig, path) -> pathlib.Path:
    """Write ``fig`` to ``path`` as a PNG and close it."""
    if fig.get_layout_engine() is None:  # a constrained layout is made as the figure is drawn
        fig.tight_layout()
    # Atomic: an interrupted run never leaves half a figure.
    path = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path
