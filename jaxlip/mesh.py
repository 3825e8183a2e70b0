"""Structured rectangular Q1 mesh: numbering, boundary node sets, point location.

Numbering (both x-fastest): node ``(i, j)`` with ``0 <= i <= nx``, ``0 <= j <= ny`` has
index ``j * (nx + 1) + i``; element ``(i, j)`` has index ``j * nx + i`` and local nodes
``(i, j), (i+1, j), (i+1, j+1), (i, j+1)`` (counter-clockwise, as in ``fem``). Nodal
fields are ``(n_nodes, k)`` arrays; internally they are reshaped to the grid
``(ny + 1, nx + 1, k)``, on which element gather and scatter are shifted slices
(XLA's CPU scatter is slow, and on a structured grid shifted adds do the same job).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

BOUNDARY_NAMES = ("left", "right", "bottom", "top")


class Mesh(eqx.Module):
    """A fixed ``nx`` by ``ny`` grid of rectangles covering ``[x0, x0+lx] x [y0, y0+ly]`` [m]."""

    nx: int = eqx.field(static=True, converter=int)
    ny: int = eqx.field(static=True, converter=int)
    lx: float = eqx.field(static=True, default=1.0, converter=float)
    ly: float = eqx.field(static=True, default=1.0, converter=float)
    x0: float = eqx.field(static=True, default=0.0, converter=float)
    y0: float = eqx.field(static=True, default=0.0, converter=float)

    def __check_init__(self):
        for name in ("nx", "ny"):
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"Mesh: {name}={value!r} must be an integer >= 1")
        for name in ("lx", "ly"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"Mesh: {name}={value!r} must be a finite length > 0 [m]")

    @property
    def hx(self) -> float:
        return self.lx / self.nx

    @property
    def hy(self) -> float:
        return self.ly / self.ny

    @property
    def element_area(self) -> float:
        return self.hx * self.hy

    @property
    def n_nodes(self) -> int:
        return (self.nx + 1) * (self.ny + 1)

    @property
    def n_elements(self) -> int:
        return self.nx * self.ny

    def node_index(self, i, j):
        return j * (self.nx + 1) + i

    def node_coordinates(self) -> Float[Array, "n_nodes 2"]:
        x = self.x0 + self.hx * np.arange(self.nx + 1)
        y = self.y0 + self.hy * np.arange(self.ny + 1)
        xx, yy = np.meshgrid(x, y)
        return jnp.asarray(np.stack([xx.ravel(), yy.ravel()], axis=-1))

    def element_centres(self) -> Float[Array, "n_elements 2"]:
        x = self.x0 + self.hx * (np.arange(self.nx) + 0.5)
        y = self.y0 + self.hy * (np.arange(self.ny) + 0.5)
        xx, yy = np.meshgrid(x, y)
        return jnp.asarray(np.stack([xx.ravel(), yy.ravel()], axis=-1))

    def element_nodes(self) -> Int[Array, "n_elements 4"]:
        i, j = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        i, j = i.ravel(), j.ravel()
        corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
        return jnp.asarray(np.stack([self.node_index(a, b) for a, b in corners], axis=-1))

    def boundary_nodes(self, name: str) -> np.ndarray:
        """Node indices of a named wall (``left``, ``right``, ``bottom``, ``top``), corners included."""
        i = np.arange(self.nx + 1)
        j = np.arange(self.ny + 1)
        sets = {
            "left": self.node_index(0, j),
            "right": self.node_index(self.nx, j),
            "bottom": self.node_index(i, 0),
            "top": self.node_index(i, self.ny),
        }
        if name not in sets:
            raise ValueError(f"boundary name {name!r} is not one of {BOUNDARY_NAMES}")
        return sets[name]

    def nodes_in_box(self, xmin: float, xmax: float, ymin: float, ymax: float) -> np.ndarray:
        """Indices of nodes with ``xmin <= x <= xmax`` and ``ymin <= y <= ymax`` (tolerance h/1000)."""
        xy = np.asarray(self.node_coordinates())
        tol = 1e-3 * min(self.hx, self.hy)
        inside = (
            (xy[:, 0] >= xmin - tol) & (xy[:, 0] <= xmax + tol)
            & (xy[:, 1] >= ymin - tol) & (xy[:, 1] <= ymax + tol)
        )
        return np.flatnonzero(inside)

    def coarsen(self) -> "Mesh":
        """The mesh with twice the spacing (each coarse element holds 2 x 2 of these)."""
        if not self.can_coarsen():
            raise ValueError(f"a {self.nx} x {self.ny} mesh cannot be halved (counts must be even)")
        return Mesh(self.nx // 2, self.ny // 2, self.lx, self.ly, self.x0, self.y0)

    def can_coarsen(self) -> bool:
        return self.nx % 2 == 0 and self.ny % 2 == 0 and self.nx >= 2 and self.ny >= 2

    def locate(
        self, points: Float[Array, "n 2"]
    ) -> tuple[Int[Array, " n"], Float[Array, "n 2"], Bool[Array, " n"]]:
        """Element index, local coordinates in ``[-1, 1]^2`` and an ``inside`` flag.

        Points on the outer boundary belong to the adjacent element. For points outside
        the box, the element is clamped to the nearest one and ``inside`` is False; use
        ``locate_or_raise`` where an outside point is an error. The element index comes
        from ``floor`` and carries no gradient; gradients flow through the local coordinates.
        """
        sx = (points[:, 0] - self.x0) / self.hx
        sy = (points[:, 1] - self.y0) / self.hy
        tol = 1e-12 * max(self.nx, self.ny)
        inside = (sx >= -tol) & (sx <= self.nx + tol) & (sy >= -tol) & (sy <= self.ny + tol)
        i = jnp.clip(jnp.floor(jax.lax.stop_gradient(sx)), 0, self.nx - 1).astype(jnp.int32)
        j = jnp.clip(jnp.floor(jax.lax.stop_gradient(sy)), 0, self.ny - 1).astype(jnp.int32)
        local = jnp.stack([2.0 * (sx - i) - 1.0, 2.0 * (sy - j) - 1.0], axis=-1)
        return j * self.nx + i, local, inside

    def to_physical(self, element: Int[Array, " n"], local: Float[Array, "n 2"]) -> Float[Array, "n 2"]:
        """Physical coordinates [m] of points given by element index and local coordinates."""
        i = element % self.nx
        j = element // self.nx
        x = self.x0 + self.hx * (i + 0.5 * (local[:, 0] + 1.0))
        y = self.y0 + self.hy * (j + 0.5 * (local[:, 1] + 1.0))
        return jnp.stack([x, y], axis=-1)

    def locate_or_raise(self, points: Float[Array, "n 2"]):
        """``locate`` that raises (also under ``jit``) naming the first point outside the box."""
        element, local, inside = self.locate(points)
        element = eqx.error_if(
            element,
            ~jnp.all(inside),
            "mesh.locate: a point lies outside the box "
            f"[{self.x0}, {self.x0 + self.lx}] x [{self.y0}, {self.y0 + self.ly}] m",
        )
        return element, local, inside

    # Grid views of nodal and element arrays.

    def to_grid(self, nodal: Float[Array, "n_nodes ..."]) -> Float[Array, "ny1 nx1 ..."]:
        return nodal.reshape(self.ny + 1, self.nx + 1, *nodal.shape[1:])

    def from_grid(self, grid: Float[Array, "ny1 nx1 ..."]) -> Float[Array, "n_nodes ..."]:
        return grid.reshape(self.n_nodes, *grid.shape[2:])


def gather_grid(grid: Float[Array, "ny1 nx1 k"]) -> Float[Array, "ny nx 4 k"]:
    """Per-element copies of the four corner values of a grid nodal field."""
    return jnp.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]], axis=-2)


def scatter_grid(element_values: Float[Array, "ny nx 4 k"]) -> Float[Array, "ny1 nx1 k"]:
    """Sum per-element corner contributions into a grid nodal field (transpose of ``gather_grid``)."""
    pads = [((0, 1), (0, 1)), ((0, 1), (1, 0)), ((1, 0), (1, 0)), ((1, 0), (0, 1))]
    no_pad = ((0, 0),) * (element_values.ndim - 3)
    return sum(
        jnp.pad(element_values[:, :, a], pad + no_pad) for a, pad in enumerate(pads)
    )
