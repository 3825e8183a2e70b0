"""Figures drawn on their own Agg canvas.

The figures never go through ``pyplot``: importing this module leaves the user's backend
(a notebook's inline one, say) as it is, and a figure written to a file is not kept open
by a figure manager.
"""

import pathlib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .io import atomic_write
from .mesh import Mesh


def figure(**kwargs) -> Figure:
    """A ``matplotlib.figure.Figure(**kwargs)`` on an Agg canvas of its own."""
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def subplots(*args, figsize=None, layout=None, **kwargs):
    """``(figure, axes)`` as ``pyplot.subplots`` gives them, without ``pyplot``."""
    fig = figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(*args, **kwargs)


def stokes_fields_and_convergence(
    path: pathlib.Path, mesh: Mesh, velocity, pressure, table: list[dict], title: str
) -> pathlib.Path:
    """Speed and pressure maps of one solution beside an error-convergence plot."""
    fig, axes = subplots(1, 3, figsize=(14, 4.2))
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


def save_figure(fig, path, dpi: int = 110) -> pathlib.Path:
    """Write ``fig`` to ``path`` as a PNG at ``dpi`` dots per inch."""
    if fig.get_layout_engine() is None:  # a constrained layout is made as the figure is drawn
        fig.tight_layout()
    # Atomic: an interrupted run never leaves half a figure.
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
