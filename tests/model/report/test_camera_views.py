"""The report's front-camera views: trajectories projected into each camera where they are."""

import cv2
import numpy as np
import pytest

from features.token_grid import TokenGrid
from model.evaluation.metric_set import ScoringTargets
from model.network.mtrvp import ContextAttention
from model.report import html, plots
from wod_e2e.frames import Calibration, parse_frame
from wod_e2e.schema import CameraName
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import read_record_at

WIDTH, HEIGHT, FOCAL, CENTRE = 100, 80, 100.0, (50.0, 40.0)
MOUNT = np.array([1.5, 0.0, 2.0])  # every camera 1.5 m ahead of the rear axle, 2 m up


def _camera(yaw_degrees: float) -> Calibration:
    """A pinhole camera (no distortion) at MOUNT, turned left by `yaw_degrees` from straight ahead."""
    yaw = np.radians(yaw_degrees)
    extrinsic = np.eye(4)  # camera to vehicle; Waymo camera axes: x forward, y left, z up
    extrinsic[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    extrinsic[:3, 3] = MOUNT
    return Calibration(np.array([FOCAL, FOCAL, *CENTRE, 0, 0, 0, 0, 0]), extrinsic, WIDTH, HEIGHT)


def _lines(figure, camera_index: int) -> dict[str, np.ndarray]:
    """The points drawn in one camera's panel, the top-1 curve first and then the logged future's
    (only the first panel carries legend labels); points out of view are gaps (NaN) in a curve."""
    curves = [line.get_xydata() for line in figure.axes[camera_index].lines]
    return dict(zip(("top-1", "logged"), (xy[~np.isnan(xy).any(axis=1)] for xy in curves)))


def test_each_camera_shows_the_points_in_its_view_at_the_pinhole_pixels(monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    cameras = {CameraName.FRONT_LEFT: _camera(90.0), CameraName.FRONT: _camera(0.0),
               CameraName.FRONT_RIGHT: _camera(-90.0)}
    black = cv2.imencode(".jpg", np.zeros((HEIGHT, WIDTH, 3), np.uint8))[1].tobytes()
    # Hand projection for the FRONT camera: u = c_u - f * y / x, v = c_v - f * z / x, camera frame.
    predicted = MOUNT + np.array([[10.0, 2.0, -2.0],  # ahead, left, below: u 30, v 60
                                  [5.0, 0.0, 0.0],  # straight ahead: the centre
                                  [-3.0, 0.0, 0.0]])  # behind FRONT, level with the side cameras: unseen
    logged = MOUNT + np.array([[4.0, -1.0, 1.0],  # FRONT: u 75, v 15
                               [0.0, 10.0, 0.0],  # FRONT_LEFT's axis: its centre
                               [1.0, -5.0, 1.0]])  # FRONT_RIGHT: 5 m out, 1 m to its left (ahead), 1 m up
    plots.front_cameras({camera: black for camera in cameras}, cameras, predicted, logged)
    (figure,) = figures
    assert [axis.get_title() for axis in figure.axes] == ["FRONT_LEFT", "FRONT", "FRONT_RIGHT"]
    front = _lines(figure, 1)
    np.testing.assert_allclose(front["top-1"], [[30.0, 60.0], [50.0, 40.0]], atol=1e-6)
    np.testing.assert_allclose(front["logged"], [[75.0, 15.0]], atol=1e-6)
    left = _lines(figure, 0)
    np.testing.assert_allclose(left["logged"], [[50.0, 40.0]], atol=1e-6)
    assert len(left["top-1"]) == 0
    right = _lines(figure, 2)
    np.testing.assert_allclose(right["logged"], [[50.0 - FOCAL * 1.0 / 5.0, 40.0 - FOCAL * 1.0 / 5.0]], atol=1e-6)
    assert len(right["top-1"]) == 0


def _on_a_hill(payload):
    """The frame as parsed, its road climbing 0.1 m per waypoint: the synthetic roads are flat, and
    on a flat road the logged heights and z = 0 cannot be told apart."""
    frame = parse_frame(payload)
    if frame.future_states is not None:
        frame.future_states = frame.future_states.copy()
        frame.future_states[:, 2] = 0.1 * np.arange(1, len(frame.future_states) + 1)
    return frame


def test_the_report_draws_the_top1_at_the_logged_heights_and_the_logged_future(synthetic_cache, synthetic_data,
                                                                              monkeypatch):
    drawn = []  # (predicted, logged) as handed to each frame's figure
    monkeypatch.setattr(html, "parse_frame", _on_a_hill)

    def record(images, calibrations, predicted, logged):
        drawn.append((predicted, logged))
        return b""

    monkeypatch.setattr(plots, "front_cameras", record)
    monkeypatch.setattr(plots, "birds_eye", lambda *args, **kwargs: b"")  # not what this test looks at
    targets = ScoringTargets.read(synthetic_cache, "val")
    trajectories = np.random.default_rng(0).normal(0, 5, (len(targets.frame_names), 3, 20, 2))
    probabilities = np.tile([0.2, 0.7, 0.1], (len(targets.frame_names), 1))  # mode 1 is the top-1
    html.frame_figures(synthetic_cache, targets, trajectories, probabilities, count=len(targets.frame_names))
    assert len(drawn) == len(targets.frame_names)
    shards = {shard.name: shard.path for shard in find_shards(synthetic_data, ("val",))}
    frames = [_on_a_hill(read_record_at(shards[targets.source_file[i]], int(targets.record_offset[i])))
              for i in range(len(targets.frame_names))]
    drawn_frames = set()
    for predicted, logged in drawn:  # the report picks its own order: find each figure's frame
        [i] = [i for i, frame in enumerate(frames)
               if np.array_equal(logged, frame.future_states) and np.array_equal(predicted[:, :2], trajectories[i, 1])]
        np.testing.assert_array_equal(predicted[:, 2], frames[i].future_states[:, 2])  # on the road under the car
        drawn_frames.add(i)
    assert len(drawn_frames) == len(frames)


@pytest.mark.parametrize("yaw", [0.0, 90.0])
def test_a_camera_never_shows_what_is_behind_it(yaw, monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    camera = _camera(yaw)
    behind = MOUNT - 5.0 * np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw)), 0.0])
    black = cv2.imencode(".jpg", np.zeros((HEIGHT, WIDTH, 3), np.uint8))[1].tobytes()
    cameras = {CameraName.FRONT_LEFT: camera, CameraName.FRONT: camera, CameraName.FRONT_RIGHT: camera}
    plots.front_cameras({c: black for c in cameras}, cameras, behind[None], None)
    assert all(len(_lines(figures[0], k)["top-1"]) == 0 for k in range(3))



# Where the decoder looks: the attention over the image tokens on the cameras.

def _attention_figure(monkeypatch, layout: dict, weights: np.ndarray, peak: float | None = None):
    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    black = cv2.imencode(".jpg", np.zeros((HEIGHT, WIDTH, 3), np.uint8))[1].tobytes()
    cameras = (CameraName.FRONT_LEFT, CameraName.FRONT, CameraName.FRONT_RIGHT)
    plots.attention_cameras({camera: black for camera in cameras}, layout, weights, "share", peak)
    (figure,) = figures
    panels = [axis for axis in figure.axes if axis.get_title()]  # the cameras, not the colour bar
    assert [axis.get_title() for axis in panels] == ["FRONT_LEFT", "FRONT", "FRONT_RIGHT"]
    return panels


def test_the_heat_map_is_hottest_over_the_most_attended_token_and_holds_each_tokens_weight(monkeypatch):
    layout = TokenGrid.parse("6x2").layout()  # each camera 2 columns by 2 rows
    weights = np.linspace(0.01, 0.05, 12)
    weights[9] = 0.4  # row 1, column 3: FRONT's bottom right quarter
    panels = _attention_figure(monkeypatch, layout, weights)
    heats = [np.asarray(axis.images[1].get_array()) for axis in panels]  # [HEIGHT, WIDTH] over the camera image
    assert all(heat.shape == (HEIGHT, WIDTH) for heat in heats)
    camera, row, column = np.unravel_index(np.argmax(np.stack(heats)), (3, HEIGHT, WIDTH))
    assert camera == 1 and row >= HEIGHT / 2 and column >= WIDTH / 2
    for token, weight in enumerate(weights):  # every token fills exactly its quarter of its camera
        k, r, c = layout["camera"][token], layout["row"][token], layout["column"][token] % 2
        quarter = heats[k][r * HEIGHT // 2:(r + 1) * HEIGHT // 2, c * WIDTH // 2:(c + 1) * WIDTH // 2]
        np.testing.assert_array_equal(quarter, np.full_like(quarter, weight))
    alpha = np.asarray(panels[1].images[1].get_alpha())  # the most attended token the least see-through
    assert alpha[HEIGHT - 1, WIDTH - 1] == alpha.max() > alpha[0, 0]
    labels = {text.get_text(): text.get_position() for text in panels[1].texts}
    np.testing.assert_allclose(labels["40.0 %"], (0.75 * WIDTH - 0.5, 0.75 * HEIGHT - 0.5))  # its cell's centre


def test_a_token_of_a_grid_across_the_cameras_reaches_into_both(monkeypatch):
    # 4 columns over 3 cameras: column 1 covers a quarter to a half of the panorama, the right
    # quarter of FRONT_LEFT and the left half of FRONT.
    layout = {"row": [0, 0, 0, 0], "column": [0, 1, 2, 3]}
    weights = np.array([0.1, 0.6, 0.2, 0.1])
    panels = _attention_figure(monkeypatch, layout, weights, peak=0.8)
    left, front = (np.asarray(axis.images[1].get_array()) for axis in panels[:2])
    np.testing.assert_array_equal(left[:, :75], 0.1)
    np.testing.assert_array_equal(left[:, 75:], 0.6)
    np.testing.assert_array_equal(front[:, :50], 0.6)
    np.testing.assert_array_equal(front[:, 50:], 0.2)
    assert panels[0].images[1].norm.vmax == 0.8  # the colour scale the caller gives


def test_the_report_draws_each_frames_attention_over_its_tokens_and_says_the_image_share(synthetic_cache,
                                                                                       monkeypatch):
    drawn = []
    monkeypatch.setattr(plots, "attention_cameras",
                        lambda images, layout, weights, label, peak: drawn.append((weights, peak)) or b"")
    targets = ScoringTargets.read(synthetic_cache, "val")
    n = len(targets.frame_names)
    trajectories = np.random.default_rng(0).normal(0, 5, (n, 3, 20, 2))
    probabilities = np.tile([0.2, 0.7, 0.1], (n, 1))
    asked = []
    context = np.random.default_rng(1).dirichlet(np.ones(2 + 16), size=n)  # 2 image tokens, 16 state tokens

    def of_rows(rows):
        asked.append(list(rows))
        return ContextAttention(None, None, context[rows], 2, None)

    layout = {"row": [0, 0], "column": [0, 1]}
    for source_layout in (layout, None):
        drawn.clear()
        source = html.AttentionSource(of_rows, source_layout, mode_queries=False, blank_images=False)
        page = html.frame_figures(synthetic_cache, targets, trajectories, probabilities, count=3, attention=source)
        rows = asked[-1]
        assert len(rows) == 3 and page.count("<section") == 3
        for row in rows:
            assert f"{100 * context[row, :2].sum():.1f} % of its attention on" in page
        if source_layout is None:
            assert drawn == [] and "on the image token," in page
        else:
            np.testing.assert_array_equal(np.stack([weights for weights, _ in drawn]), context[rows, :2])
            assert all(peak == context[rows, :2].max() for _, peak in drawn)  # one scale for all frames
