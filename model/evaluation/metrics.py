"""The task's metrics: Waymo's Rater Feedback Score (RFS) and average displacement error (ADE).

`rater_feedback` computes exactly what the official
`waymo_open_dataset/metrics/python/rater_feedback_utils.get_rater_feedback_score` returns with its
default arguments, vectorised over frames, in float64:

1. Raters are padded or truncated to 20 waypoints (repeating the last point) and to 3 per frame
   (repeating the last trajectory and its score; extra ones are dropped).
2. A rater's longitudinal direction at step t is its displacement from step t-1, from the origin at
   step 0; a zero displacement carries the previous step's direction over, (1, 0) at step 0. The
   lateral direction is the longitudinal one rotated +90 degrees.
3. At 3 s and 5 s (waypoint indices 11 and 19) the prediction's offset from the rater point,
   projected on both directions, is compared with the thresholds: lateral 1.0 m and 1.8 m,
   longitudinal 4x those, all scaled by clip(0.5 + 0.5 (v - 1.4) / (11 - 1.4), 0.5, 1) with v the
   initial speed. normalised = max(lng / lng_threshold, lat / lat_threshold).
4. Per rater and horizon, score = rater_score * 0.1 ** max(normalised - 1, 0); the best rater per
   horizon, averaged over the two horizons. A mode that is not inside one rater's region at both
   horizons is floored at 4.0. The frame's score is the probability-weighted sum over modes.

Only the two checked waypoints are ever projected, so the work is O(B * raters * modes), not times
the 20 waypoints. ADE is the mean L2 distance over the first 12 (3 s) or all 20 (5 s) waypoints.

Shapes: B frames, I predicted modes, T = 20 waypoints, P = 3 raters per frame, H = 2 horizons.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Sequence

import numpy as np

from wod_e2e.schema import (
    FUTURE_STEPS,
    HORIZON_3S_STEPS,
    HORIZON_5S_STEPS,
    MIN_SCORE_OUTSIDE_TRUST_REGION,
    RATERS_PER_FRAME,
    SCORE_DECAY,
    SPEED_SCALE_HIGH_MPS,
    SPEED_SCALE_LOW_MPS,
    SPEED_SCALE_MIN,
    TRUST_REGION_LATERAL_M,
    TRUST_REGION_LONGITUDINAL_RATIO,
)

# --- The official RFS constants (rater_feedback_utils.py, default arguments) ---------------------
RFS_STEP_INDICES = np.array([HORIZON_3S_STEPS, HORIZON_5S_STEPS]) - 1  # (H,) = 11, 19
LAT_THRESHOLDS_M = np.array(TRUST_REGION_LATERAL_M)  # (H,) lateral half-width of the trust region at 3 s, 5 s
LNG_TO_LAT_THRESHOLD = TRUST_REGION_LONGITUDINAL_RATIO  # the longitudinal half-length is 4x the lateral half-width
# --- ADE views ------------------------------------------------------------------------------------
ADE_HORIZONS = {"3s": HORIZON_3S_STEPS, "5s": HORIZON_5S_STEPS}  # name -> waypoints averaged
ADE_TOP_K = (5, 10)


@dataclasses.dataclass(frozen=True)
class RaterFeedback:
    """RFS of a batch of frames, with what a report needs to draw each rater's trust regions.

    score: [B] the frame's RFS (probability-weighted over modes).
    mode_scores: [B, I] each mode's score, after the 4.0 floor.
    is_fully_within_trust_region: [B, I] bool, inside one rater's region at both 3 s and 5 s.
    raters: [B, P, T, 2] and rater_scores: [B, P], the padded raters that were scored.
    centers: [B, P, H, 2] the rater's waypoint at 3 s and 5 s, where its region is centred.
    lng_angles: [B, P, H] radians, counter-clockwise from +x, of the longitudinal direction there.
    lng_thresholds, lat_thresholds: [B, H] half-length along and half-width across that direction.
    lng_normalised, lat_normalised: [B, P, I, H] each mode's distance along and across each rater's
        path in units of the threshold (the score takes the larger of the two).
    """

    score: np.ndarray
    mode_scores: np.ndarray
    is_fully_within_trust_region: np.ndarray
    raters: np.ndarray
    rater_scores: np.ndarray
    centers: np.ndarray
    lng_angles: np.ndarray
    lng_thresholds: np.ndarray
    lat_thresholds: np.ndarray
    lng_normalised: np.ndarray
    lat_normalised: np.ndarray

    def outside_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(across, along), [B, I] bool each, for a mode inside no rater's region: beyond the
        half-width across (and/or the half-length along) the nearest rater's path at 3 s or 5 s, the
        nearest by normalised distance; at least one holds for every such mode. They say why a mode
        is outside and the score does not use them, so they are computed only when asked."""
        normalised = np.maximum(self.lng_normalised, self.lat_normalised)  # [B, P, I, H]
        nearest = normalised.max(axis=3).argmin(axis=1)[:, None, :, None]  # [B, 1, I, 1]: the rater nearest each mode
        outside = ~self.is_fully_within_trust_region  # [B, I]
        across, along = ((np.take_along_axis(component, nearest, axis=1)[:, 0] > 1.0).any(axis=-1) & outside
                         for component in (self.lat_normalised, self.lng_normalised))
        return across, along


def rated_frames(rater_scores: Sequence[Sequence[float]]) -> np.ndarray:
    """[B] bool: the frames that carry at least one rater, the only ones RFS can score."""
    return np.fromiter(map(len, rater_scores), dtype=np.int64, count=len(rater_scores)) > 0


def pad_raters(rater_trajectories: Sequence[Sequence[np.ndarray]],
               rater_scores: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    """The official padding: (raters [B, P, T, 2] float64, scores [B, P] float64).

    `rater_trajectories[b]` holds frame b's raters, each an (n, 2) array of any length n >= 1, with
    `rater_scores[b]` their scores in the same order. Each rater is cut or padded to T = 20 waypoints
    by repeating its last point; each frame to P = 3 raters by repeating its last rater and score.
    Raises ValueError for frames without raters, mismatched counts or placeholder (< 0) scores.
    """
    num_frames = len(rater_trajectories)
    if len(rater_scores) != num_frames:
        raise ValueError(f"{num_frames} frames of rater trajectories but {len(rater_scores)} of scores")
    counts = np.fromiter(map(len, rater_trajectories), dtype=np.int64, count=num_frames)  # [B]
    score_counts = np.fromiter(map(len, rater_scores), dtype=np.int64, count=num_frames)  # [B]
    if (counts != score_counts).any():
        raise ValueError(f"{int((counts != score_counts).sum())} frames have a different number of "
                         "rater trajectories and rater scores")
    if (counts == 0).any():
        raise ValueError(f"{int((counts == 0).sum())} of {num_frames} frames have no rater and "
                         "cannot be scored; keep only rated frames (model.metrics.rated_frames)")

    # The ragged input is flattened once; one fancy index then does all the padding.
    trajectories = list(itertools.chain.from_iterable(rater_trajectories))
    lengths = np.fromiter(map(len, trajectories), dtype=np.int64, count=len(trajectories))
    if (lengths == 0).any():
        raise ValueError(f"{int((lengths == 0).sum())} rater trajectories have no waypoint")
    try:
        points = np.concatenate(trajectories, axis=0).astype(np.float64)  # [N points, 2]
    except ValueError:
        points = None
    if points is None or points.ndim != 2 or points.shape[1] != 2:
        # Only on failure is each trajectory's shape looked at, to name the culprit.
        bad_shapes = [np.shape(t) for t in trajectories if np.ndim(t) != 2 or np.shape(t)[1] != 2]
        raise ValueError(f"{len(bad_shapes)} rater trajectories are not (n, 2) arrays, the first "
                         f"has shape {bad_shapes[0]}")
    scores = np.concatenate(rater_scores).astype(np.float64)  # [N raters]
    bad_scores = ~(scores >= 0)
    if bad_scores.any():
        raise ValueError(f"{int(bad_scores.sum())} rater scores are negative or NaN: drop the "
                         "placeholder raters of unrated frames before scoring")

    frame_first = np.cumsum(counts) - counts  # [B] index of each frame's first rater
    rater = frame_first[:, None] + np.minimum(np.arange(RATERS_PER_FRAME), counts[:, None] - 1)  # [B, P]
    point_first = np.cumsum(lengths) - lengths  # [N raters] index of each rater's first point
    rater_lengths = lengths[rater][..., None]  # [B, P, 1]
    point = point_first[rater][..., None] + np.minimum(np.arange(FUTURE_STEPS), rater_lengths - 1)
    return points[point], scores[rater]  # [B, P, T, 2], [B, P]


def rater_feedback(trajectories: np.ndarray, probabilities: np.ndarray,
                   rater_trajectories: Sequence[Sequence[np.ndarray]],
                   rater_scores: Sequence[Sequence[float]],
                   initial_speed: np.ndarray) -> RaterFeedback:
    """The official RFS of each frame, per-mode scores and the trust regions (see the module doc).

    trajectories: [B, I, T, 2] predicted waypoints, T = 20, in the t=0 ego frame.
    probabilities: [B, I] mode weights, used as given (not renormalised), as the official code does.
    rater_trajectories, rater_scores: ragged, as `pad_raters` takes them; every frame must be rated.
    initial_speed: [B] m/s, the norm of the last past velocity.
    """
    if len(rater_trajectories) != len(trajectories):
        raise ValueError(f"{len(trajectories)} frames of trajectories but {len(rater_trajectories)} of raters")
    raters, scores = pad_raters(rater_trajectories, rater_scores)  # [B, P, T, 2], [B, P]
    return padded_rater_feedback(trajectories, probabilities, raters, scores, initial_speed)


def padded_rater_feedback(trajectories: np.ndarray, probabilities: np.ndarray, raters: np.ndarray,
                          rater_scores: np.ndarray, initial_speed: np.ndarray) -> RaterFeedback:
    """`rater_feedback` of raters already padded: raters [B, P, T, 2] and rater_scores [B, P] for any
    P >= 1 (the official padding, `pad_raters`, gives P = 3; repeating a rater changes nothing, so
    one rater per frame may be given as P = 1). Other arguments as `rater_feedback`."""
    trajectories = np.asarray(trajectories, dtype=np.float64)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    initial_speed = np.asarray(initial_speed, dtype=np.float64)
    if trajectories.ndim != 4 or trajectories.shape[2:] != (FUTURE_STEPS, 2):
        raise ValueError(f"trajectories must be [B, I, {FUTURE_STEPS}, 2], got {trajectories.shape}")
    num_frames, num_modes = trajectories.shape[:2]
    if probabilities.shape != (num_frames, num_modes):
        raise ValueError(f"probabilities must be [B, I] = {(num_frames, num_modes)}, "
                         f"got {probabilities.shape}")
    if initial_speed.shape != (num_frames,):
        raise ValueError(f"initial_speed must be [B] = ({num_frames},), got {initial_speed.shape}")
    raters = np.asarray(raters, dtype=np.float64)
    scores = np.asarray(rater_scores, dtype=np.float64)
    if raters.ndim != 4 or raters.shape[0] != num_frames or raters.shape[2:] != (FUTURE_STEPS, 2) \
            or scores.shape != raters.shape[:2]:
        raise ValueError(f"raters must be [B, P, {FUTURE_STEPS}, 2] with scores [B, P], B = {num_frames}, "
                         f"got {raters.shape} and {scores.shape}")

    # Longitudinal directions at the two checked steps: the last non-zero displacement at or
    # before each one, so that a rater standing still keeps the direction it had when it stopped.
    previous = np.concatenate([np.zeros_like(raters[:, :, :1]), raters[:, :, :-1]], axis=2)
    displacement = raters - previous  # [B, P, T, 2]
    moving = (displacement * displacement).sum(-1) != 0  # [B, P, T]
    last_move = np.maximum.accumulate(np.where(moving, np.arange(FUTURE_STEPS), -1), axis=2)
    last_move = last_move[:, :, RFS_STEP_INDICES]  # [B, P, H], -1 where it has not moved yet
    lng = np.take_along_axis(displacement, np.maximum(last_move, 0)[..., None], axis=2)  # [B, P, H, 2]
    lng = np.where(last_move[..., None] >= 0, lng, np.array([1.0, 0.0]))  # the ego's heading
    lng = lng / np.sqrt((lng * lng).sum(-1, keepdims=True))
    lat = np.stack([-lng[..., 1], lng[..., 0]], axis=-1)  # [B, P, H, 2]

    # Offsets from each rater's point, by component: [B, 1, I, H] - [B, P, 1, H] -> [B, P, I, H].
    centers = raters[:, :, RFS_STEP_INDICES]  # [B, P, H, 2]
    checked = trajectories[:, :, RFS_STEP_INDICES]  # [B, I, H, 2]
    offset_x = checked[:, None, :, :, 0] - centers[:, :, None, :, 0]
    offset_y = checked[:, None, :, :, 1] - centers[:, :, None, :, 1]
    lng_x, lng_y = lng[:, :, None, :, 0], lng[:, :, None, :, 1]  # [B, P, 1, H]
    lat_x, lat_y = lat[:, :, None, :, 0], lat[:, :, None, :, 1]  # [B, P, 1, H]
    lng_distance = np.abs(offset_x * lng_x + offset_y * lng_y)  # [B, P, I, H]
    lat_distance = np.abs(offset_x * lat_x + offset_y * lat_y)  # [B, P, I, H]

    speed_scale = np.clip(SPEED_SCALE_MIN + (1 - SPEED_SCALE_MIN) * (initial_speed - SPEED_SCALE_LOW_MPS)
                          / (SPEED_SCALE_HIGH_MPS - SPEED_SCALE_LOW_MPS), SPEED_SCALE_MIN, 1.0)  # [B]
    lat_thresholds = speed_scale[:, None] * LAT_THRESHOLDS_M  # [B, H]
    lng_thresholds = speed_scale[:, None] * (LNG_TO_LAT_THRESHOLD * LAT_THRESHOLDS_M)  # [B, H]
    lng_normalised = lng_distance / lng_thresholds[:, None, None]  # [B, P, I, H]
    lat_normalised = lat_distance / lat_thresholds[:, None, None]  # [B, P, I, H]
    normalised = np.maximum(lng_normalised, lat_normalised)  # [B, P, I, H]

    inside = (normalised <= 1.0).all(axis=3).any(axis=1)  # [B, I]
    pair_scores = scores[:, :, None, None] * SCORE_DECAY ** np.maximum(normalised - 1.0, 0.0)
    mode_scores = pair_scores.max(axis=1).mean(axis=-1)  # [B, I]: best rater, mean over horizons
    mode_scores = np.where(inside, mode_scores,
                           np.maximum(MIN_SCORE_OUTSIDE_TRUST_REGION, mode_scores))  # [B, I]
    return RaterFeedback(
        score=(mode_scores * probabilities).sum(-1),
        mode_scores=mode_scores,
        is_fully_within_trust_region=inside,
        raters=raters,
        rater_scores=scores,
        centers=centers,
        lng_angles=np.arctan2(lng[..., 1], lng[..., 0]),
        lng_thresholds=lng_thresholds,
        lat_thresholds=lat_thresholds,
        lng_normalised=lng_normalised,
        lat_normalised=lat_normalised)


def rater_feedback_score(trajectories: np.ndarray, probabilities: np.ndarray,
                         rater_trajectories: Sequence[Sequence[np.ndarray]],
                         rater_scores: Sequence[Sequence[float]],
                         initial_speed: np.ndarray) -> np.ndarray:
    """[B] the official RFS of each frame; arguments as `rater_feedback`."""
    return rater_feedback(trajectories, probabilities, rater_trajectories, rater_scores,
                          initial_speed).score


def average_displacement_error(predictions: np.ndarray, target: np.ndarray, steps: int) -> np.ndarray:
    """[...] mean L2 distance over the first `steps` waypoints of [..., T, 2] arrays (broadcast)."""
    predictions = np.asarray(predictions, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if not 1 <= steps <= min(predictions.shape[-2], target.shape[-2]):
        raise ValueError(f"steps must be in 1..{min(predictions.shape[-2], target.shape[-2])}, "
                         f"got {steps}")
    offsets = predictions[..., :steps, :] - target[..., :steps, :]
    return np.sqrt((offsets * offsets).sum(-1)).mean(-1)


def top1(trajectories: np.ndarray, probabilities: np.ndarray, selected: np.ndarray | None = None) -> np.ndarray:
    """[B, T, 2] the top-1 (submitted) mode of trajectories [B, I, T, 2]: mode `selected[b]` of frame b
    where `selected` [B] is given (model.evaluation.select chooses it), else the one with the highest
    of the probabilities [B, I] (the first one on ties)."""
    best = np.argmax(probabilities, axis=1) if selected is None else np.asarray(selected)  # [B]
    return np.asarray(trajectories)[np.arange(len(best)), best]


def top1_rater_feedback(trajectories: np.ndarray, probabilities: np.ndarray,
                        rater_trajectories: Sequence[Sequence[np.ndarray]],
                        rater_scores: Sequence[Sequence[float]],
                        initial_speed: np.ndarray, selected: np.ndarray | None = None) -> RaterFeedback:
    """`rater_feedback` of the top-1 mode alone (`top1`), scored with probability 1: the leaderboard's RFS."""
    submitted = top1(trajectories, probabilities, selected)[:, None]  # [B, 1, T, 2]
    return rater_feedback(submitted, np.ones((len(submitted), 1)), rater_trajectories, rater_scores, initial_speed)


def ade_top1(trajectories: np.ndarray, probabilities: np.ndarray, target: np.ndarray,
             steps: int, selected: np.ndarray | None = None) -> np.ndarray:
    """[B] ADE of the top-1 mode (`top1`). trajectories [B, I, T, 2], probabilities [B, I],
    target [B, T, 2] (the logged future)."""
    return average_displacement_error(top1(trajectories, probabilities, selected), target, steps)


def ade_top_k(trajectories: np.ndarray, probabilities: np.ndarray, target: np.ndarray,
              steps: int, k: int) -> np.ndarray:
    """[B] the smallest ADE among the `k` most probable modes (all of them where k >= I)."""
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    top = np.argsort(-np.asarray(probabilities), axis=1, kind="stable")[:, :k]  # [B, k]
    candidates = np.asarray(trajectories)[np.arange(len(top))[:, None], top]  # [B, k, T, 2]
    return average_displacement_error(candidates, np.asarray(target)[:, None], steps).min(axis=1)


def ade_rater(trajectories: np.ndarray, probabilities: np.ndarray, raters: np.ndarray,
              rater_scores: np.ndarray, steps: int, selected: np.ndarray | None = None) -> np.ndarray:
    """[B] the leaderboard's ADE: the top-1 mode (`top1`) against the highest-rated rater.

    raters [B, P, T, 2] and rater_scores [B, P] as `pad_raters` returns them (the first of equally
    rated raters is taken).
    """
    best = np.argmax(rater_scores, axis=1)  # [B]
    target = np.asarray(raters)[np.arange(len(best)), best]  # [B, T, 2]
    return ade_top1(trajectories, probabilities, target, steps, selected)


def ade_against_log(trajectories: np.ndarray, probabilities: np.ndarray, future: np.ndarray,
                    selected: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """{'ade_3s_top1', 'ade_5s_top1', 'ade_3s_top5', ..., 'ade_5s_top10'} -> [B], against the log.

    trajectories [B, I, T, 2], probabilities [B, I], future [B, T, 2]; top-1 is `top1` (`selected`
    [B] where given), top-k the k most probable modes.
    """
    result = {}
    for horizon, steps in ADE_HORIZONS.items():
        result[f"ade_{horizon}_top1"] = ade_top1(trajectories, probabilities, future, steps, selected)
        for k in ADE_TOP_K:
            result[f"ade_{horizon}_top{k}"] = ade_top_k(trajectories, probabilities, future, steps, k)
    return result


def ade_against_raters(trajectories: np.ndarray, probabilities: np.ndarray, raters: np.ndarray,
                       rater_scores: np.ndarray, selected: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """{'ade_3s_rater', 'ade_5s_rater'} -> [B]; raters and scores padded as `pad_raters` returns,
    top-1 as `top1`."""
    return {f"ade_{horizon}_rater": ade_rater(trajectories, probabilities, raters, rater_scores, steps, selected)
            for horizon, steps in ADE_HORIZONS.items()}
