"""The mudflow pictures (``states.png``, ``flow.gif``) drawn from synthetic maps: what they
show where, not only that they are written."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402
from PIL import Image  # noqa: E402

from jaxlip.materials.state import FLUID, REST, SOLID  # noqa: E402
from jaxlip.mudflow import OBSTACLE, SOIL, MudflowParameters  # noqa: E402
from jaxlip.mudflow.figures import PHASE_COLOURS, StateView, element_states, mudflow_animation, mudflow_states  # noqa: E402

P = MudflowParameters(nx=18, ny=12)
H = P.length / P.nx  # element size [m] (square elements)


def synthetic_map(t: float, x1: float, phase: int, speed: float) -> dict:
    """Soil filling 0 <= x <= x1, 0 <= y <= 0.6 m in state ``phase``, moving down the slope at
    ``speed`` [m/s], and the obstacle, with 4 x 4 particles per element."""
    spacing = H / P.particles_per_side
    x, y = np.meshgrid(np.arange(spacing / 2, P.length, spacing), np.arange(spacing / 2, P.height, spacing))
    points = np.stack([x.ravel(), y.ravel()], axis=1)
    soil = (points[:, 0] < x1) & (points[:, 1] < 0.6)
    obstacle = (points[:, 0] > P.obstacle_x0) & (points[:, 0] < P.obstacle_x1) & (points[:, 1] < P.obstacle_height)
    keep = soil | obstacle
    material = np.where(soil, SOIL, OBSTACLE)[keep]
    velocity = np.where(material[:, None] == SOIL, [speed, 0.0], 0.0)
    xc, yc = np.meshgrid((np.arange(P.nx) + 0.5) * H, (np.arange(P.ny) + 0.5) * H)
    fraction = ((xc < x1) & (yc < 0.6)).astype(float).ravel()
    return {"t": t, "positions": points[keep], "material": material, "phase": np.where(soil, phase, 0)[keep],
            "velocity": velocity, "soil_fraction": fraction}


def pixels_of(image: np.ndarray, colour: str) -> np.ndarray:
    """(row, column) of the pixels of ``image`` (RGB(A) floats) within 2/255 of ``colour``."""
    return np.argwhere(np.all(np.abs(image[..., :3] - to_rgb(colour)) < 2 / 255, axis=-1))


def test_element_states_take_the_majority_state_and_the_soil_velocity():
    snapshot = synthetic_map(0.5, 1.0, FLUID, 0.8)
    # One particle of the first element turns to rest: fluid stays its majority state.
    first = np.flatnonzero(np.all(snapshot["positions"] < H, axis=1))[0]
    snapshot["phase"][first] = REST
    fields = element_states(snapshot, P)
    assert fields["state"][0, 0] == FLUID and fields["state"][0, 5] == -1  # x = 1.1 m: no soil
    assert fields["counts"][FLUID] + fields["counts"][REST] == 5 * 3 * 16 and fields["counts"][REST] == 1
    np.testing.assert_allclose(fields["velocity"][1, 2], [0.8, 0.0])
    assert np.isnan(fields["velocity"][5, 5]).all()
    np.testing.assert_array_equal(fields["fraction"], snapshot["soil_fraction"].reshape(P.ny, P.nx))


def test_arrows_where_the_soil_moves_and_none_at_rest():
    moving, still = synthetic_map(0.5, 1.0, FLUID, 0.8), synthetic_map(2.0, 1.0, REST, 0.0)
    view = StateView([moving, still], P)
    assert view.key_speed == 0.5  # a round speed not above the fastest (0.8 m/s)
    fig, (top, bottom) = plt.subplots(2, 1)
    view.draw(top, moving, "flow: ")
    view.draw(bottom, still, "rest: ")
    (arrows,) = [c for c in top.collections if isinstance(c, Quiver)]
    assert arrows.N == 5 * 3  # one per soil element (1.0 x 0.6 m)
    np.testing.assert_allclose(arrows.U, 0.8)
    assert [c.N for c in bottom.collections if isinstance(c, Quiver)] == [0]
    assert top.get_title(loc="left") == "flow: t = 0.50 s"
    plt.close(fig)


def test_states_png_shows_each_state_where_its_soil_is(tmp_path):
    # Soil only on the left third of the box: solid in the first panel, fluid in the second.
    events = {"initiation": synthetic_map(0.0, 1.0, SOLID, 0.0), "mid-flow": synthetic_map(0.6, 1.2, FLUID, 1.0)}
    path = mudflow_states(tmp_path / "states.png", events, P)
    image = plt.imread(path)
    solid, fluid = pixels_of(image, PHASE_COLOURS[SOLID]), pixels_of(image, PHASE_COLOURS[FLUID])
    # Far more than the legend's patches: the soil is filled.
    legend_patch = len(pixels_of(image, PHASE_COLOURS[REST]))
    assert len(solid) > 20 * legend_patch and len(fluid) > 20 * legend_patch
    # Solid in the upper panel, fluid in the lower, both on the left (percentiles: the
    # legend's patches, below the panels, are a few pixels against thousands).
    assert np.percentile(solid[:, 0], 95) < np.percentile(fluid[:, 0], 5)
    width = image.shape[1]
    assert np.percentile(solid[:, 1], 95) < 0.5 * width and np.percentile(fluid[:, 1], 95) < 0.5 * width
    assert not list(tmp_path.glob(".*"))  # no temporary file left


@pytest.mark.parametrize("n_maps, max_frames, expected", [(6, 150, 6), (20, 4, 4)])
def test_flow_gif_has_one_frame_per_map_up_to_the_cap(tmp_path, n_maps, max_frames, expected):
    # The soil's front advances 0.1 m per map.
    maps = [synthetic_map(0.1 * k, 1.0 + 0.1 * k, FLUID, 1.0 - 0.02 * k) for k in range(n_maps)]
    path = mudflow_animation(tmp_path / "flow.gif", maps, P, max_frames=max_frames)
    fronts = []
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == expected
        for k in (0, gif.n_frames - 1):
            gif.seek(k)
            fluid = pixels_of(np.asarray(gif.convert("RGB")) / 255.0, PHASE_COLOURS[FLUID])
            fronts.append(np.percentile(fluid[:, 1], 99))
    # The first and the last map are shown: the front moved by 0.1 (n_maps - 1) m, at about
    # 160 pixels per metre (the box's 3.6 m in some 580 of the GIF's 640); half of it at least.
    assert fronts[1] - fronts[0] > 0.5 * 0.1 * (n_maps - 1) * 160
    assert path.stat().st_size < 1e6
    assert not list(tmp_path.glob(".*"))
