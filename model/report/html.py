"""`report.html`: one self-contained page (figures embedded as PNG data) that reads offline.

The pieces a report is assembled from: tables whose headers say what and in which unit and whose
cells carry each figure's 95 % interval, the headline chart and the per-cluster heat map (plots),
and for a sample of frames (rated ones first, worst RFS first) one section each: a title, then the
frame's views side by side in fixed places (a bird's-eye view with the rater trust regions; the
three front cameras with the trajectories projected through the frame's own calibration, and below
them, where the run's attention is given, where the decoder looks: over grid tokens a heat map of
each token's attention on the cameras, over one embedding a line with its share). Camera images are
read back from the source shard at the record offset the kinematics table stores.
Tables fit the page: wide ones are for the heat map, not for more columns.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.atomic import atomic_file
from common.errors import BadInput
from features import manifest
from model.evaluation import metrics
from model.evaluation.bootstrap import Interval, describe
from model.evaluation.metric_set import COMPARED_KEYS, FIGURE_LABELS, ScoringTargets
from model.report import plots
from wod_e2e.frames import parse_frame
from wod_e2e.schema import RATERS_PER_FRAME
from wod_e2e.tfrecord import read_record_at

TABLE_KEYS = ("ade_3s_top1", "ade_5s_top1", "ade_3s_top5", "ade_5s_top5", "ade_3s_top10", "ade_5s_top10",
              "ade_5s_rater", "rfs", "rfs_frame_mean", "trust_region_rate", "outside_across_rate",
              "outside_along_rate")
SAMPLE_FRAMES = 6

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.85em; width: 100%; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.45em; text-align: right; vertical-align: top; }
th { background: #f3f3f3; font-weight: 600; }
th:first-child, td:first-child { text-align: left; }
.interval { display: block; color: #666; font-size: 0.85em; white-space: nowrap; }
.note { background: #fff6d5; border: 1px solid #e6d38a; padding: 0.6em 1em; }
img { max-width: 100%; }
.frame { border-top: 1px solid #ddd; margin-top: 1.5em; }
.frame-views { display: grid; grid-template-columns: 4fr 11fr; gap: 0.5em; align-items: start; }
.frame-views img { width: 100%; }
.caption { font-size: 0.85em; color: #444; margin: 0.2em 0 0.8em; }
"""


def image_html(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _cell(result: dict, key: str) -> str:
    if key not in result:
        return "<td>-</td>"
    low_high = result.get("intervals", {}).get(key)
    interval = f'<span class="interval">{low_high[0]:.3f}&ndash;{low_high[1]:.3f}</span>' if low_high else ""
    return f"<td>{result[key]:.3f}{interval}</td>"


def metrics_table(rows: dict[str, dict], keys: tuple[str, ...] = TABLE_KEYS) -> str:
    """An HTML table: one row per named metric set, one column per key present in any of them, each
    value over its 95 % interval where the set has one."""
    keys = [k for k in keys if any(k in r for r in rows.values())]
    head = "".join(f"<th>{html.escape(FIGURE_LABELS.get(k, k))}</th>" for k in keys)
    body = "".join(f"<tr><td>{html.escape(label)}</td>{''.join(_cell(result, k) for k in keys)}</tr>"
                   for label, result in rows.items())
    caption = "<caption>Each figure over its 95 % interval (a bootstrap over sequences).</caption>"
    return f"<table>{caption}<tr><th></th>{head}</tr>{body}</table>"


def results_sections(rows: dict[str, dict], keys: tuple[str, ...] = TABLE_KEYS) -> list[tuple[str, str]]:
    """The sections a report of scored metric sets opens with: the table, ADE@5s and RFS with their
    intervals as a chart, and RFS per scenario cluster as a heat map (where there are clusters)."""
    sections = [("Results", metrics_table(rows, keys)),
                ("ADE@5s top-1 and RFS with their 95 % intervals",
                 image_html(plots.headline_intervals(rows), "ADE@5s and RFS with intervals"))]
    if any("rfs_by_cluster" in result for result in rows.values()):
        sections.append(("RFS by scenario cluster (rated frames in brackets)",
                         image_html(plots.rfs_heatmap(rows), "RFS by cluster")))
    return sections


def comparisons_table(comparisons: dict[str, dict]) -> str:
    """One row per comparison ({label: model.evaluation.metric_set.compare(a, b)}): a's change from
    b in each headline figure with its 95 % interval, or "no measurable difference" where the
    interval includes zero."""
    keys = [k for k in COMPARED_KEYS if any(k in c for c in comparisons.values())]
    head = "".join(f"<th>{html.escape(FIGURE_LABELS[k])}</th>" for k in keys)
    body = []
    for label, comparison in comparisons.items():
        cells = []
        for key in keys:
            if key not in comparison:
                cells.append("<td>-</td>")
                continue
            relative = describe(Interval(**comparison[key]["relative"]), percent=True)
            absolute = Interval(**comparison[key]["difference"])
            cells.append(f"<td>{html.escape(relative)}<span class='interval'>{absolute.value:+.3f}</span></td>")
        body.append(f"<tr><td>{html.escape(label)}</td>{''.join(cells)}</tr>")
    caption = ("<caption>The change of the first from the second, relative (and absolute, below), with its 95 % "
               "interval (a paired bootstrap over sequences).</caption>")
    return f"<table>{caption}<tr><th></th>{head}</tr>{''.join(body)}</table>"


def _sample(scores: np.ndarray | None, rated: np.ndarray, ade: np.ndarray, count: int) -> list[int]:
    """Rated frames first, worst RFS first, then the unrated ones with the largest ADE."""
    rated_index = np.flatnonzero(rated)
    first = rated_index[np.argsort(scores, kind="stable")] if scores is not None else rated_index
    rest = np.flatnonzero(~rated)
    rest = rest[np.argsort(-np.nan_to_num(ade[rest], nan=-1.0), kind="stable")]
    return [int(i) for i in np.concatenate([first, rest])[:count]]


@dataclasses.dataclass
class AttentionSource:
    """What the frame views need to draw where a run's decoder looks."""

    of_rows: Callable  # rows [M] -> model.network.mtrvp.ContextAttention of those frames (TrainedRun.attention)
    layout: dict | None  # the image tokens' (their "row" and "column" lists), None for one embedding
    mode_queries: bool  # --decoder modes: the attention is the top-1 mode's query's
    blank_images: bool  # the run sees blank images whatever the cameras show


def frame_figures(cache: str | Path, targets: ScoringTargets, trajectories: np.ndarray,
                  probabilities: np.ndarray, count: int = SAMPLE_FRAMES, selected: np.ndarray | None = None,
                  attention: AttentionSource | None = None) -> str:
    """HTML of the per-frame views of predictions [N, K, 20, 2] / [N, K] aligned with `targets`, the
    top-1 being mode `selected[n]` (model.evaluation.select) where given, else the most probable;
    with `attention`, where the decoder looks in each."""
    rated = metrics.rated_frames(targets.rater_scores)
    feedback = None
    if rated.any():
        index = np.flatnonzero(rated)
        feedback = metrics.top1_rater_feedback(trajectories[index], probabilities[index],
                                               [targets.rater_trajectories[i] for i in index],
                                               [targets.rater_scores[i] for i in index], targets.initial_speed[index],
                                               None if selected is None else selected[index])
    top1_all = metrics.top1(trajectories, probabilities, selected)  # [N, T, 2]
    ade = np.where(targets.has_future, metrics.average_displacement_error(
        top1_all, np.nan_to_num(targets.future), trajectories.shape[2]), np.nan)
    parts = []
    rated_position = {int(i): k for k, i in enumerate(np.flatnonzero(rated))}
    sample = _sample(None if feedback is None else feedback.score, rated, ade, count)
    looks = attention.of_rows(sample) if attention is not None and sample else None
    peak = float(looks.image.max()) if looks is not None else None  # one colour scale for every frame
    for position, i in enumerate(sample):
        name = targets.frame_names[i]
        future = targets.future[i] if targets.has_future[i] else None
        if i in rated_position:
            k = rated_position[i]
            shown = min(len(targets.rater_scores[i]), RATERS_PER_FRAME)  # padding repeats the last
            title = f"{name}: RFS {feedback.score[k]:.2f} ({targets.cluster[i]})"
            geometry = (feedback.raters[k, :shown], feedback.rater_scores[k, :shown], feedback.centers[k, :shown],
                        feedback.lng_angles[k, :shown], feedback.lng_thresholds[k], feedback.lat_thresholds[k])
        else:
            title = f"{name}: ADE@5s {ade[i]:.2f} m" if future is not None else name
            geometry = (np.zeros((0, 20, 2)), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 2)),
                        np.zeros(2), np.zeros(2))
        frame = _read_frame(cache, targets.source_file[i], int(targets.record_offset[i]))
        cameras = _camera_view(frame, top1_all[i], future)
        if looks is not None:
            cameras += _attention_view(frame, attention, looks, position, peak)
        views = [image_html(plots.birds_eye(trajectories[i], probabilities[i], future, *geometry), "birds-eye view"),
                 cameras]
        parts.append(frame_section(title, views))
    return "\n".join(parts)


def frame_section(title: str, views: list[str]) -> str:
    """One frame: its title once, then its views (HTML) side by side, each always in the same column."""
    cells = "".join(f"<div>{view}</div>" for view in views)
    return f'<section class="frame"><h3>{html.escape(title)}</h3><div class="frame-views">{cells}</div></section>'


def _read_frame(cache, source_file: str, offset: int):
    """The frame as its source shard holds it, or a paragraph saying why its images are unavailable."""
    path = manifest.input_path(cache, source_file)
    if path is None or not path.is_file():
        return f"<p>Camera images unavailable: the source shard {html.escape(source_file)} is not where " \
               f"preprocessing read it ({html.escape(str(path))}).</p>"
    try:
        return parse_frame(read_record_at(path, offset))
    except BadInput as error:
        return f"<p>Camera images unavailable: {html.escape(str(error))}</p>"


def _camera_view(frame, predicted_xy: np.ndarray, logged_xy: np.ndarray | None) -> str:
    if isinstance(frame, str):
        return frame
    # Predictions are (x, y); they are drawn at the height of the logged future where there is one
    # (the road under the car), else at z = 0.
    heights = frame.future_states[:, 2] if frame.future_states is not None else np.zeros(len(predicted_xy))
    predicted = np.column_stack([predicted_xy, heights])
    logged = None if logged_xy is None else frame.future_states
    png = plots.front_cameras(frame.images, frame.calibrations, predicted, logged)
    return image_html(png, "front cameras")


def _percent(share: float) -> str:
    return f"{100 * share:.1f} %"


def _attention_view(frame, source: AttentionSource, looks, position: int, peak: float) -> str:
    """Where the decoder looks in one frame (row `position` of `looks`, a ContextAttention): the heat
    map over grid tokens (colours from 0 to `peak`) with its caption, or for one embedding a line."""
    context = np.asarray(looks.context[position])  # [L]
    image = np.asarray(looks.image[position])  # [T]
    states = len(context) - looks.image_tokens
    query = "the top-1 mode's query" if source.mode_queries else "the decoder's query"
    fusion = looks.fusion is not None
    if fusion and source.layout is None:
        text = (f"Vision Fusion over one image token: {query} attends only to the {states} fused state tokens, "
                "each holding the same projection of the image; there is no attention over the image to draw.")
    elif fusion:
        text = (f"Vision Fusion: {query} attends only to the {states} fused state tokens; drawn is each image "
                f"token's weight in their attention over the {len(image)} image tokens, each state token's weighted "
                "by the decoder's attention to it (100 % over the image tokens).")
    else:
        share = float(looks.image_share[position])
        tokens = "the image token" if source.layout is None else f"the {len(image)} image tokens"
        drawn = ("." if source.layout is None else
                 "; each token's share drawn over the part of the cameras it covers, on one colour scale for "
                 "all frames.")
        text = (f"Where {query} looks: {_percent(share)} of its attention on {tokens}, {_percent(1 - share)} on "
                f"the {states} state tokens{drawn}")
    if source.blank_images:
        text += " This run saw only blank images; the cameras are the frame's own."
    caption = f'<p class="caption">{html.escape(text)}</p>'
    if source.layout is None or isinstance(frame, str):
        return caption
    label = "share of the image attention" if fusion else "share of the decoder's attention"
    heat_map = plots.attention_cameras(frame.images, source.layout, image, label, peak)
    return image_html(heat_map, "decoder attention") + caption


def write_report(path: str | Path, title: str, notes: list[str], sections: list[tuple[str, str]]) -> Path:
    """Assemble and write (atomically) a report from (heading, HTML body) sections."""
    note_html = "".join(f'<p class="note">{html.escape(n)}</p>' for n in notes)
    body = "".join(f"<h2>{html.escape(heading)}</h2>\n{content}\n" for heading, content in sections)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>{note_html}{body}</body></html>")
    with atomic_file(path) as tmp:
        Path(tmp).write_text(page)
    return Path(path)


def read_training_log(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
