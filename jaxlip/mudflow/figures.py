"""The mudflow's figures (on their own Agg canvases, ``jaxlip.plot``): state maps, the
animation, time series and the studies' figures."""

import pathlib

import numpy as np

from ..io import atomic_write
from ..plot import figure, save_figure, subplots
from .scenario import OBSTACLE, PHASE_NAMES, SOIL


PHASE_COLOURS = ("#a6761d", "#e6550d", "#6baed6", "#74c476")  # solid, failed, fluid, rest
OBSTACLE_COLOUR = "#7f7f7f"
# Elements whose soil fraction is below this are drawn as partly soil (a lighter tint).
SURFACE_FRACTION = 0.5
PARTLY_SOIL_ALPHA = 0.35


def particle_states(ax, snapshot: dict, parameters, title: str) -> None:
    """Soil particles coloured by state and the obstacle in grey, on one axis."""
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


def element_states(snapshot: dict, parameters) -> dict[str, np.ndarray]:
    """Per element of the run's mesh (``(ny, nx)`` arrays, row ``j`` at height ``(j + 1/2) hy``):
    ``fraction`` (soil fraction, 0..1), ``state`` (majority state of the element's soil
    particles, -1 where none), ``velocity`` (``(ny, nx, 2)`` mean velocity of its soil
    particles [m/s], NaN where none), ``counts`` (soil particles per state, whole map) and
    ``minority`` (indices into the map's particles of the soil ones whose state is not their
    element's)."""
    nx, ny = parameters.nx, parameters.ny
    hx, hy = parameters.length / nx, parameters.height / ny
    positions = np.asarray(snapshot["positions"], dtype=float).reshape(-1, 2)
    soil = np.asarray(snapshot["material"]) == SOIL
    phase = np.asarray(snapshot["phase"])[soil]
    i = np.clip(np.floor(positions[soil, 0] / hx), 0, nx - 1).astype(int)
    j = np.clip(np.floor(positions[soil, 1] / hy), 0, ny - 1).astype(int)
    element = j * nx + i
    per_state = np.zeros((nx * ny, len(PHASE_NAMES)))
    np.add.at(per_state, (element, phase), 1.0)
    n_soil = per_state.sum(axis=1)
    state = np.where(n_soil > 0, per_state.argmax(axis=1), -1)
    minority = np.flatnonzero(soil)[phase != state[element]]
    velocity = np.full((nx * ny, 2), np.nan)
    if "velocity" in snapshot:  # absent from the maps of checkpoints written before they kept it
        total = np.zeros((nx * ny, 2))
        np.add.at(total, element, np.asarray(snapshot["velocity"], dtype=float).reshape(-1, 2)[soil])
        velocity[n_soil > 0] = total[n_soil > 0] / n_soil[n_soil > 0, None]
    if "soil_fraction" in snapshot:
        fraction = np.asarray(snapshot["soil_fraction"], dtype=float)
    else:  # the same older maps: the particle count against a full element's
        fraction = np.minimum(n_soil / parameters.particles_per_side**2, 1.0)
    return {
        "fraction": fraction.reshape(ny, nx),
        "state": state.reshape(ny, nx),
        "velocity": velocity.reshape(ny, nx, 2),
        "counts": per_state.sum(axis=0).astype(int),
        "minority": minority,
    }


def _soil_speeds(snapshots, parameters) -> np.ndarray:
    """Speeds [m/s] of the soil elements (fraction >= SURFACE_FRACTION) of all ``snapshots``."""
    speeds = [np.zeros(0)]
    for snapshot in snapshots:
        fields = element_states(snapshot, parameters)
        soil = fields["fraction"] >= SURFACE_FRACTION
        speeds.append(np.linalg.norm(fields["velocity"][soil], axis=-1))
    speeds = np.concatenate(speeds)
    return speeds[np.isfinite(speeds)]


def _round_down(value: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``value`` (> 0): a round speed for the arrow key."""
    power = 10.0 ** np.floor(np.log10(value))
    return max(m * power for m in (1.0, 2.0, 5.0) if m * power <= value * (1 + 1e-9))


class StateView:
    """How the state panels of one figure or animation are drawn, shared by all its panels:
    the height shown [m] and the arrows' scale, so that panels and frames compare."""

    def __init__(self, snapshots, parameters):
        self.p = parameters
        p = parameters
        self.hx, self.hy = p.length / p.nx, p.height / p.ny
        tops = [np.max(np.asarray(s["positions"], dtype=float).reshape(-1, 2)[:, 1], initial=0.0) for s in snapshots]
        # The highest particle and one element above it, in whole 0.2 m, within the box.
        self.top = min(p.height, 0.2 * np.ceil((max(tops, default=0.0) + self.hy) / 0.2))
        # Arrows: at most about 24 along the box, the fastest soil element's one 1.5 strides long.
        self.stride = max(1, round(p.nx / 24))
        speeds = _soil_speeds(snapshots, parameters)
        self.reference_speed = float(speeds.max()) if speeds.size and speeds.max() > 0 else None
        if self.reference_speed is not None:
            self.arrow_scale = self.reference_speed / (1.5 * self.stride * self.hx)  # (m/s) per m of arrow
            self.key_speed = _round_down(self.reference_speed)
            # Below this the soil is taken as still: no arrow (the run's own rest criterion).
            # and slower than a tenth of the fastest, whose arrows would be too short to read.
            self.min_speed = max(p.rest_speed, 0.1 * self.reference_speed)

    def panel_height(self, width: float) -> float:
        """Height [in] of a panel whose axes are ``width`` [in] wide: the box at equal aspect
        and its titles."""
        return 0.5 + width * self.top / self.p.length

    def draw(self, ax, snapshot: dict, title: str) -> None:
        """One panel: elements coloured by state, partly soil ones lighter, dots for the
        particles in another state than their element's, the free surface, the obstacle's
        particles, soil velocity arrows; ``title`` starts the title at the left."""
        from matplotlib.collections import PolyCollection
        from matplotlib.colors import ListedColormap

        p = self.p
        fields = element_states(snapshot, p)
        fraction, state = fields["fraction"], fields["state"]
        x_edges, y_edges = np.linspace(0, p.length, p.nx + 1), np.linspace(0, p.height, p.ny + 1)
        colours = ListedColormap(PHASE_COLOURS)
        has_soil = state >= 0
        full = np.ma.masked_where(~(has_soil & (fraction >= SURFACE_FRACTION)), state)
        partly = np.ma.masked_where(~(has_soil & (fraction < SURFACE_FRACTION)), state)
        for shown, alpha in ((full, 1.0), (partly, PARTLY_SOIL_ALPHA)):
            ax.pcolormesh(x_edges, y_edges, shown, cmap=colours, vmin=-0.5, vmax=len(PHASE_NAMES) - 0.5,
                          alpha=alpha, edgecolors="none", zorder=1)
        # The states a majority hides, such as the first fluid particles of the initiation.
        positions = np.asarray(snapshot["positions"], dtype=float).reshape(-1, 2)
        minority = fields["minority"]
        ax.scatter(*positions[minority].T, s=7, c=[PHASE_COLOURS[k] for k in np.asarray(snapshot["phase"])[minority]],
                   edgecolors="k", linewidths=0.4, zorder=2.5)
        # The free surface: the SURFACE_FRACTION contour of the soil fraction, given at the
        # element centres and carried to the box's sides so that it meets the base and the wall.
        xc = np.concatenate([[0.0], 0.5 * (x_edges[1:] + x_edges[:-1]), [p.length]])
        yc = np.concatenate([[0.0], 0.5 * (y_edges[1:] + y_edges[:-1]), [p.height]])
        padded = np.pad(fraction, 1, mode="edge")
        if padded.max() >= SURFACE_FRACTION > padded.min():
            ax.contour(xc, yc, padded, levels=[SURFACE_FRACTION], colors="k", linewidths=1.2, zorder=3)
        # The obstacle's particles as the squares of their sub-cells: its true faces (not
        # rounded to elements) and its deflection.
        obstacle = positions[np.asarray(snapshot["material"]) == OBSTACLE]
        if obstacle.size:
            half = 0.5 * np.array([self.hx, self.hy]) / p.particles_per_side
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
            # Edged in their colour, which closes the hairline seams between neighbours.
            ax.add_collection(PolyCollection(obstacle[:, None, :] + corners, facecolors=OBSTACLE_COLOUR,
                                             edgecolors=OBSTACLE_COLOUR, linewidths=0.8, zorder=2))
        if self.reference_speed is not None:
            velocity = fields["velocity"][:: self.stride, :: self.stride]
            speed = np.linalg.norm(velocity, axis=-1)
            moving = (fraction[:: self.stride, :: self.stride] >= SURFACE_FRACTION) & (speed >= self.min_speed)
            centres = np.meshgrid(0.5 * (x_edges[1:] + x_edges[:-1])[:: self.stride],
                                  0.5 * (y_edges[1:] + y_edges[:-1])[:: self.stride])
            arrows = ax.quiver(centres[0][moving], centres[1][moving], velocity[moving, 0], velocity[moving, 1],
                               angles="xy", scale_units="xy", scale=self.arrow_scale, width=0.0025,
                               color="k", zorder=4)
            ax.quiverkey(arrows, 0.9, 1.045, self.key_speed, f"{self.key_speed:g} m/s", labelpos="W",
                         coordinates="axes", fontproperties={"size": 8})
        ax.set_xlim(0, p.length)
        ax.set_ylim(0, self.top)
        ax.set_aspect("equal")
        ax.set_ylabel("y normal to the slope [m]")
        ramp = " (gravity ramp)" if snapshot["t"] < 0 else ""
        ax.set_title(f"{title}t = {snapshot['t']:.2f} s{ramp}", loc="left", fontsize=10)
        counts = ", ".join(f"{name} {n}" for name, n in zip(PHASE_NAMES, fields["counts"]) if n)
        ax.set_title(f"soil particles: {counts}", loc="center", fontsize=8, color="0.3")

    def legend(self, fig) -> None:
        """The states, the obstacle, the free surface and the arrows, below the panels."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = [Patch(facecolor=c, label=name) for c, name in zip(PHASE_COLOURS, PHASE_NAMES)]
        handles += [
            Patch(facecolor=PHASE_COLOURS[2], alpha=PARTLY_SOIL_ALPHA,
                  label=f"lighter: soil fraction < {SURFACE_FRACTION:g}"),
            Line2D([], [], color="w", marker="o", markerfacecolor=PHASE_COLOURS[0], markeredgecolor="k",
                   markeredgewidth=0.4, markersize=4, label="particle in another state than its element"),
            Patch(facecolor=OBSTACLE_COLOUR, label="obstacle"),
            Line2D([], [], color="k", lw=1.2, label=f"free surface (soil fraction {SURFACE_FRACTION:g})"),
        ]
        if self.reference_speed is not None:
            handles.append(Line2D([], [], color="k", lw=0, marker=r"$\rightarrow$", markersize=12,
                                  label="soil velocity (element mean)"))
        fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)


def mudflow_states(path, events: dict, parameters) -> pathlib.Path:
    """State maps of the soil at the run's events (initiation, flow, impact, rest
    or end), one panel each, drawn by :class:`StateView`."""
    view = StateView(list(events.values()), parameters)
    fig, axes = subplots(len(events), 1, figsize=(9, 1.0 + len(events) * view.panel_height(8.0)),
                             squeeze=False, sharex=True, layout="constrained")
    for ax, (name, snapshot) in zip(axes[:, 0], events.items()):
        view.draw(ax, snapshot, f"{name}: ")
    axes[-1, 0].set_xlabel("x down the slope [m]")
    view.legend(fig)
    fig.suptitle(f"mudflow states on the {parameters.slope:g}\N{DEGREE SIGN} slope "
                 f"({parameters.nx} x {parameters.ny} elements)", fontsize=11)
    return save_figure(fig, path)


def mudflow_animation(path, maps: list[dict], parameters, max_frames: int = 150, fps: int = 10,
                      dpi: int = 80) -> pathlib.Path:
    """An animated GIF of the run: one :class:`StateView` panel per map, at most
    ``max_frames`` of them (evenly spaced, first and last kept), ``fps`` frames per second."""
    from matplotlib.animation import PillowWriter

    chosen = [maps[k] for k in np.unique(np.linspace(0, len(maps) - 1, min(len(maps), max_frames)).round().astype(int))]
    view = StateView(chosen, parameters)
    fig, ax = subplots(figsize=(8, 1.3 + view.panel_height(7.0)), layout="constrained")
    view.legend(fig)
    ax.set_xlabel("x down the slope [m]")

    def write(tmp):
        writer = PillowWriter(fps=fps)
        with writer.saving(fig, tmp, dpi):
            for snapshot in chosen:
                ax.clear()
                view.draw(ax, snapshot, "")
                ax.set_xlabel("x down the slope [m]")
                writer.grab_frame()

    # Pillow picks the format by the file's extension: the temporary file keeps ".gif".
    return atomic_write(path, write, suffix=".gif")


def mudflow_timeseries(path, rows: list[dict], parameters) -> pathlib.Path:
    """Force on the obstacle, Dx(P) and J(P') against time (the ramp at t < 0)."""
    t = np.array([r["t"] for r in rows])
    fig, axes = subplots(1, 3, figsize=(13, 3.6))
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
    return save_figure(fig, path)


def study_figure(path, study: str, summaries: list) -> pathlib.Path:
    """The figure of a study: ``summaries`` is a list of ``(name, parameters, run summary)``."""
    if study == "cohesion":
        fig, ax = subplots(figsize=(5.5, 4))
        cf = [p.cf / 1e3 for _, p, _ in summaries]
        for key, marker in (("plastic", "o"), ("failed", "s"), ("fluid", "^")):
            g = [s["initiation"][key]["gravity"] if s["initiation"][key] else np.nan for _, _, s in summaries]
            ax.plot(cf, g, marker + "-", label=f"first {key} point")
        ax.set_xlabel("C_f [kPa]")
        ax.set_ylabel("gravity at first occurrence [m/s^2]")
        ax.legend()
        ax.set_title("initiation against cohesion (no obstacle)")
        return save_figure(fig, path)
    if study == "yield-stress":
        with_maps = [(n, p, s) for n, p, s in summaries if s["maps"]]
        fig = figure(figsize=(13, 4 + 1.6 * len(with_maps)))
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
        return save_figure(fig, path)
    fig, ax = subplots(figsize=(6, 4))
    for name, p, s in summaries:
        ax.plot([r["t"] for r in s["rows"]], [r["force_x"] for r in s["rows"]], label="along the slope")
        ax.plot([r["t"] for r in s["rows"]], [r["force_y"] for r in s["rows"]], label="normal")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force on the obstacle [N/m]")
    ax.legend()
    ax.set_title("pure viscous flow: 7.5 kN/m^3, eta = 50 Pa s, s_o = 0")
    return save_figure(fig, path)
