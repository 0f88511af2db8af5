"""Figures of the report: the headline figures with their intervals, RFS per cluster as a heat map,
training curves, and per-frame views of the prediction (a bird's-eye plot with the rater trust
regions, the three front cameras with the trajectories projected through the frame's own
calibration, as in the paper's qualitative figure, and the same cameras under the decoder's
attention over the image tokens).

Every function draws into a new matplotlib figure and returns it as PNG bytes. Figures carry no
title where the page gives one, and legends sit outside the axes so that they hide no curve.
"""

from __future__ import annotations

import io

import cv2
import numpy as np
from matplotlib import patheffects
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import MaxNLocator, PercentFormatter

from model.evaluation.metric_set import FIGURE_LABELS
from wod_e2e.camera import project_to_image
from wod_e2e.schema import PANORAMA_CAMERAS, CameraName

HORIZON_LABELS = ("3 s", "5 s")
PREDICTION_COLOR = "tab:blue"
LOG_COLOR = "black"
# One colour per rater, apart from each other and from the prediction's blue and the log's black;
# the score is in the legend.
RATER_COLORS = ("#e66100", "#5d3a9b", "#1a9850")
LOSS_KEYS = ("loss", "regression", "classification")  # as model.train logs them
HEADLINE_CHART_KEYS = {key: FIGURE_LABELS[key] for key in ("ade_5s_top1", "rfs")}
RFS_COLOR_RANGE = (4.0, 10.0)  # 4.0 is the floor outside every trust region
HEATMAP_CMAP = "viridis"
ATTENTION_CMAP = "inferno"
# Opacity of the attention over the image: from the least attended token's to the most attended
# one's, so that what the model ignores stays visible beneath.
ATTENTION_ALPHA = (0.15, 0.7)
# Up to this many tokens (the ViT grids) each cell is labelled with its share; the thumbnail's 256
# cells would be too small for their labels.
LABELLED_TOKENS = 48
DPI = 90


def _png(figure: Figure) -> bytes:
    # Figure objects without pyplot: no global state, no display needed on training machines.
    # No tight bounding box: a figure keeps its size, so that views of different frames line up.
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def _series(rows: list[dict], key: str) -> tuple[list, list]:
    points = [(r["step"], r[key]) for r in rows if key in r]
    return ([s for s, _ in points], [v for _, v in points])


def _plan_view(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (x forward, y left) points as plot coordinates: forward up, left on the left."""
    return -xy[..., 1], xy[..., 0]


def headline_intervals(rows: dict[str, dict]) -> bytes:
    """ADE@5s top-1 and RFS of each named metric set: a dot at the value, a bar over its 95 %
    interval, one line per set in the order given (the table's)."""
    labels = list(rows)
    figure = Figure(figsize=(11, 0.9 + 0.3 * len(labels)), layout="constrained")
    axes = figure.subplots(1, len(HEADLINE_CHART_KEYS), sharey=True)
    positions = np.arange(len(labels))
    for axis, (key, title) in zip(axes, HEADLINE_CHART_KEYS.items()):
        values = np.array([rows[label].get(key, np.nan) for label in labels], dtype=float)  # [runs]
        bounds = np.array([rows[label].get("intervals", {}).get(key, (np.nan, np.nan)) for label in labels],
                          dtype=float)  # [runs, 2]
        errors = np.nan_to_num(np.abs(np.stack([values - bounds[:, 0], bounds[:, 1] - values])))  # [2, runs]
        axis.errorbar(values, positions, xerr=errors, fmt="o", color=PREDICTION_COLOR, ecolor="0.4",
                      capsize=3, ms=4)
        axis.set_xlabel(title)
        axis.grid(axis="x", color="0.9")
    axes[0].set_yticks(positions, labels, fontsize=8)
    axes[0].invert_yaxis()
    return _png(figure)


def rfs_heatmap(rows: dict[str, dict]) -> bytes:
    """RFS per scenario cluster: named metric sets down, clusters across (most rated frames first),
    each cluster's rated frames in its label and each cell's value written in it."""
    sizes: dict[str, int] = {}
    for result in rows.values():
        for cluster, entry in result.get("rfs_by_cluster", {}).items():
            sizes[cluster] = max(sizes.get(cluster, 0), entry["n"])
    clusters = sorted(sizes, key=lambda c: (-sizes[c], c))
    labels = list(rows)
    grid = np.array([[rows[label].get("rfs_by_cluster", {}).get(c, {}).get("rfs", np.nan) for c in clusters]
                     for label in labels])  # [sets, clusters]
    figure = Figure(figsize=(11, 1.6 + 0.3 * len(labels)), layout="constrained")
    axis = figure.subplots()
    image = axis.imshow(grid, cmap=HEATMAP_CMAP, vmin=RFS_COLOR_RANGE[0], vmax=RFS_COLOR_RANGE[1], aspect="auto")
    middle = sum(RFS_COLOR_RANGE) / 2
    for (row, column), value in np.ndenumerate(grid):
        if np.isfinite(value):  # dark text on viridis' light (high) end, white on its dark end
            axis.text(column, row, f"{value:.1f}", ha="center", va="center", fontsize=7,
                      color="black" if value > middle else "white")
    axis.set_xticks(np.arange(len(clusters)), [f"{c} ({sizes[c]})" for c in clusters], fontsize=7,
                    rotation=25, ha="right", rotation_mode="anchor")
    axis.set_yticks(np.arange(len(labels)), labels, fontsize=8)
    axis.set_xlabel("scenario cluster (rated frames)")
    figure.colorbar(image, ax=axis, label="RFS (top-1)", fraction=0.025, pad=0.01)
    return _png(figure)


def training_curves(rows: list[dict]) -> bytes:
    """Losses and holdout ADE against the step, from RUN/metrics.jsonl rows."""
    figure = Figure(figsize=(11, 3.6), layout="constrained")
    loss_axis, ade_axis = figure.subplots(1, 2)
    for key in LOSS_KEYS:
        steps, values = _series(rows, key)
        if any(v > 0 for v in values):  # a single-mode run has no classification loss
            loss_axis.plot(steps, values, label=key)
    loss_axis.set(xlabel="step", ylabel="training loss", yscale="log")
    for key in sorted({k for r in rows for k in r if k.startswith("holdout_ade")}):
        figure_key = key.removeprefix("holdout_")
        ade_axis.plot(*_series(rows, key), marker=".", label=FIGURE_LABELS.get(figure_key, figure_key))
    ade_axis.set(xlabel="step", ylabel="holdout ADE (m)")
    for axis in (loss_axis, ade_axis):
        if axis.get_lines():  # a run without a holdout (--holdout 0, `tune`) has no ADE curve
            axis.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _png(figure)


def birds_eye(trajectories: np.ndarray, probabilities: np.ndarray, future: np.ndarray | None,
              raters: np.ndarray, rater_scores: np.ndarray, centers: np.ndarray, lng_angles: np.ndarray,
              lng_thresholds: np.ndarray, lat_thresholds: np.ndarray) -> bytes:
    """One frame from above, ego frame (+x forward drawn upwards, +y left drawn leftwards).

    trajectories [K, 20, 2] shaded by probabilities [K]; future [20, 2] or None; raters [P, 20, 2]
    with scores [P]; their trust regions: centers [P, 2 horizons, 2], lng_angles [P, 2] radians,
    half-sizes lng/lat_thresholds [2]. Raters and regions may be empty arrays (unrated frame).
    """
    figure = Figure(figsize=(4.4, 5.6), layout="constrained")
    axis = figure.subplots()
    for p in range(len(raters)):
        color = RATER_COLORS[p % len(RATER_COLORS)]
        axis.plot(*_plan_view(raters[p]), color=color, lw=2, label=f"rater {p + 1}: score {rater_scores[p]:.1f}")
        for h in range(len(HORIZON_LABELS)):
            # The trust region: a rectangle along the rater's direction at that horizon.
            angle = lng_angles[p, h]
            along = lng_thresholds[h] * np.array([np.cos(angle), np.sin(angle)])
            across = lat_thresholds[h] * np.array([-np.sin(angle), np.cos(angle)])
            corners = centers[p, h] + np.array([along + across, along - across, -along - across, -along + across])
            axis.add_patch(Polygon(np.stack(_plan_view(corners), axis=1), closed=True, fill=False,
                                   ls="--", lw=0.8, color=color))
    order = np.argsort(probabilities)
    for k in order:
        alpha = 0.15 + 0.85 * float(probabilities[k] / probabilities.max())
        axis.plot(*_plan_view(trajectories[k]), color=PREDICTION_COLOR, alpha=alpha,
                  lw=1.0 + 1.5 * (k == order[-1]), label="top-1 prediction" if k == order[-1] else None)
    if future is not None:
        axis.plot(*_plan_view(future), color=LOG_COLOR, lw=1.5, ls=":", label="logged future")
    axis.plot([0], [0], marker="^", color="k", ms=8)
    axis.set_aspect("equal", adjustable="datalim")
    axis.set(xlabel="y (m), left < > right", ylabel="x (m), forward")
    # Below the plot, where it covers nothing.
    figure.legend(fontsize=7, loc="outside lower center", ncols=2)
    return _png(figure)


def front_cameras(images: dict, calibrations: dict, predicted: np.ndarray, logged: np.ndarray | None) -> bytes:
    """FRONT_LEFT | FRONT | FRONT_RIGHT with the top-1 prediction and the logged future projected,
    each camera's points drawn inside its own panel only.

    images: camera id -> JPEG bytes; calibrations: camera id -> Calibration; predicted [20, 3] and
    logged [20, 3] in the t=0 vehicle frame (x forward, y left, z up).
    """
    figure = Figure(figsize=(11, 4.6), layout="constrained")
    axes = figure.subplots(1, len(PANORAMA_CAMERAS))
    for axis, camera in zip(axes, PANORAMA_CAMERAS):
        image = cv2.imdecode(np.frombuffer(images[camera], np.uint8), cv2.IMREAD_COLOR)
        height, width = image.shape[:2]
        axis.imshow(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
        for points, color, label in ((predicted, PREDICTION_COLOR, "top-1 prediction"),
                                     (logged, LOG_COLOR, "logged future")):
            if points is None:
                continue
            pixels, visible = project_to_image(points, calibrations[camera])
            pixels = np.where(visible[:, None], pixels, np.nan)  # a gap, not a jump, where unseen
            axis.plot(pixels[:, 0], pixels[:, 1], "o-", ms=3, lw=1.2, color=color,
                      label=label if camera == PANORAMA_CAMERAS[0] else None)
        axis.set(xlim=(0, width), ylim=(height, 0))  # the image, not the points, sets the panel
        axis.set_title(CameraName(camera).name, fontsize=9)
        axis.set_axis_off()
    figure.legend(fontsize=8, loc="outside lower center", ncols=2)
    return _png(figure)



def token_cells(layout: dict, widths: list[int], heights: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each camera, the grid row of each of its pixel rows [height] and the grid column of each
    of its pixel columns [width]: the image token over a pixel is the one at that row and column.

    A token covers its row and column of the panorama (features/token_grid.py), whose cameras sit
    side by side in proportion to their widths and span its full height (features/panorama.py); a
    grid not aligned with the cameras (the thumbnail's) has cells that reach into two of them.
    """
    rows, columns = max(layout["row"]) + 1, max(layout["column"]) + 1
    starts = np.cumsum([0, *widths]) / sum(widths)  # each camera's left edge, a fraction of the panorama
    cells = []
    for k, (width, height) in enumerate(zip(widths, heights)):
        # pixel centres as fractions of the panorama's width and height, then the cell they fall in
        across = starts[k] + (np.arange(width) + 0.5) / width * (starts[k + 1] - starts[k])
        down = (np.arange(height) + 0.5) / height
        cells.append((np.minimum((down * rows).astype(int), rows - 1),
                      np.minimum((across * columns).astype(int), columns - 1)))
    return cells


def attention_cameras(images: dict, layout: dict, weights: np.ndarray, label: str, peak: float | None = None) -> bytes:
    """FRONT_LEFT | FRONT | FRONT_RIGHT under a translucent heat map of the attention each image
    token gets (weights [T], in the order of the layout's "row" and "column" lists), over the region
    of the panorama it covers; one colour scale for the three from 0 to `peak` (default the largest
    weight; the report gives all its frames one), labelled `label`, and each cell's share written in
    it where the grid is coarse enough."""
    decoded = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[camera], np.uint8), cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB) for camera in PANORAMA_CAMERAS]
    cells = token_cells(layout, [image.shape[1] for image in decoded], [image.shape[0] for image in decoded])
    grid = np.zeros((max(layout["row"]) + 1, max(layout["column"]) + 1))
    grid[layout["row"], layout["column"]] = weights
    scale = Normalize(0.0, max(float(weights.max() if peak is None else peak), 1e-12))
    low, high = ATTENTION_ALPHA
    outline = [patheffects.withStroke(linewidth=2, foreground="black")]
    # taller than front_cameras' by the colour bar, so that the cameras are drawn as large
    figure = Figure(figsize=(11, 5.0), layout="constrained")
    axes = figure.subplots(1, len(PANORAMA_CAMERAS))
    for axis, camera, image, (pixel_rows, pixel_columns) in zip(axes, PANORAMA_CAMERAS, decoded, cells):
        height, width = image.shape[:2]
        heat = grid[pixel_rows[:, None], pixel_columns[None, :]]  # [height, width]
        axis.imshow(image)
        axis.imshow(heat, cmap=ATTENTION_CMAP, norm=scale, alpha=low + (high - low) * scale(heat),
                    interpolation="nearest")
        if len(weights) <= LABELLED_TOKENS:
            for row, column, weight in zip(layout["row"], layout["column"], weights):
                down, across = np.flatnonzero(pixel_rows == row), np.flatnonzero(pixel_columns == column)
                if len(down) and len(across):  # the token reaches this camera: its share at its centre
                    axis.text(across.mean(), down.mean(), f"{100 * weight:.1f} %", ha="center", va="center",
                              fontsize=8, color="white", path_effects=outline)
        axis.set(xlim=(0, width), ylim=(height, 0))
        axis.set_title(CameraName(camera).name, fontsize=9)
        axis.set_axis_off()
    bar = figure.colorbar(ScalarMappable(scale, ATTENTION_CMAP), ax=axes, orientation="horizontal", fraction=0.05,
                          pad=0.02, label=label, ticks=MaxNLocator(5), format=PercentFormatter(xmax=1.0, symbol=" %"))
    bar.ax.tick_params(labelsize=7)
    return _png(figure)
