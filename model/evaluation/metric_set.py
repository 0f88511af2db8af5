"""The metric set of one set of predictions on one split, as `metrics.json` reports it.

Whatever made the predictions (the model, the model with blank images, a kinematic baseline, a
submission file), they are scored by this one function, so the numbers are comparable:

    n_frames, n_rated_frames
    ade_{3s,5s}_{top1,top5,top10}   against the logged future (frames that have one)
    ade_{3s,5s}_rater               top-1 against the highest-rated rater trajectory (rated frames)
    rfs                             top-1 with probability 1; mean per cluster, then the unweighted
                                    mean over clusters, as the leaderboard
    rfs_frame_mean                  the same scores averaged over frames
    rfs_all_modes                   probability-weighted over all modes, leaderboard-averaged
    rfs_by_cluster                  {cluster: {"rfs", "n", "low", "high"}} (top-1)
    rfs_clusters_missing            present when rated frames lack a scenario cluster: how many
    sequences_by_rated_frames       {count: sequences}: how many sequences have 0, 1, 2 ... rated frames
    rated_frames_per_sequence       present when some have other than one: what that does to RFS
    trust_region_rate               share of rated frames whose top-1 is inside a trust region
    outside_{across,along}_rate     share of rated frames whose top-1 is outside every one, beyond the
                                    nearest rater's region across its path / along it (both may hold)
    by_intent                       {intent: {"n", ade keys}} against the log
    intervals                       {key: [low, high]}: the 95 % interval of each figure above
    bootstrap                       how the intervals were drawn (model.evaluation.bootstrap)

The figures are means of per-frame values (`frame_metrics`), so several training seeds of one
configuration combine by stacking theirs ([S, N]): each figure is then the mean over seeds, and its
interval covers seeds and sequences. `compare` gives the difference of two models on the same
frames with its interval.
"""

from __future__ import annotations

import collections
import dataclasses
import os

import numpy as np
import pyarrow as pa

from common.errors import UsageError
from features.kinematics import read_kinematics
from model.evaluation import metrics
from model.evaluation.bootstrap import RESAMPLES, SEED, Interval, SequenceBootstrap
from wod_e2e import schema
from wod_e2e.frames import frame_key

NO_CLUSTER = "(no cluster)"
# The figures `compare` gives a difference for: the leaderboard's and the paper's headline figures.
COMPARED_KEYS = ("ade_3s_top1", "ade_5s_top1", "ade_5s_top5", "ade_5s_top10", "rfs")
# Each figure in words, with its unit: the reports' column headers and curve labels.
FIGURE_LABELS = {
    "ade_3s_top1": "ADE@3s top-1 (m)", "ade_5s_top1": "ADE@5s top-1 (m)",
    "ade_3s_top5": "ADE@3s best of top-5 (m)", "ade_5s_top5": "ADE@5s best of top-5 (m)",
    "ade_3s_top10": "ADE@3s best of top-10 (m)", "ade_5s_top10": "ADE@5s best of top-10 (m)",
    "ade_3s_rater": "ADE@3s top-1 vs best rater (m)", "ade_5s_rater": "ADE@5s top-1 vs best rater (m)",
    "rfs": "RFS, cluster mean (0‑10)", "rfs_frame_mean": "RFS, frame mean (0‑10)",
    "rfs_all_modes": "RFS, all modes weighted (0‑10)", "trust_region_rate": "top-1 in a trust region (share)",
    "outside_across_rate": "top-1 outside, across the path (share)",
    "outside_along_rate": "top-1 outside, along the path (share)",
}
# The kinematics columns the targets are made of (not the past states: predictions are already made).
TARGET_COLUMNS = ["frame_name", "sequence_id", "future_xy", "initial_speed", "intent", "scenario_cluster",
                  "rater_trajectories", "rater_scores", "source_file", "record_offset"]


@dataclasses.dataclass
class ScoringTargets:
    """What a split's frames are scored against, in kinematics-table order (N frames)."""

    frame_names: np.ndarray  # [N] object
    sequence_id: np.ndarray  # [N] object: the unit of the bootstrap
    future: np.ndarray  # [N, 20, 2] float32, NaN where the frame has no logged future
    has_future: np.ndarray  # [N] bool
    initial_speed: np.ndarray  # [N] float32
    intent: np.ndarray  # [N] int
    cluster: np.ndarray  # [N] object, NO_CLUSTER where the side file has none
    rater_trajectories: list[list[np.ndarray]]  # N lists of (n, 2)
    rater_scores: list[np.ndarray]  # N arrays (P,)
    source_file: np.ndarray  # [N] object: the shard each frame was read from ...
    record_offset: np.ndarray  # [N] int64: ... and where in it, to read its images back

    @classmethod
    def read(cls, cache: str | os.PathLike, split: str) -> "ScoringTargets":
        """The targets of a split of the cache, read from its kinematics."""
        return cls.from_kinematics(read_kinematics(cache, split, columns=TARGET_COLUMNS))

    @classmethod
    def from_kinematics(cls, table: pa.Table) -> "ScoringTargets":
        n = table.num_rows
        future_column = table.column("future_xy").combine_chunks()
        has_future = ~np.asarray(future_column.is_null().to_numpy(zero_copy_only=False))
        future = np.full((n, schema.FUTURE_STEPS, 2), np.nan, dtype=np.float32)
        if has_future.any():
            values = future_column.filter(pa.array(has_future)).flatten().to_numpy()
            future[has_future] = values.reshape(-1, schema.FUTURE_STEPS, 2)
        raters = [[np.asarray(t, dtype=np.float32).reshape(-1, 2) for t in frame]
                  for frame in table.column("rater_trajectories").to_pylist()]
        clusters = [c if c is not None else NO_CLUSTER for c in table.column("scenario_cluster").to_pylist()]
        return cls(
            frame_names=np.asarray(table.column("frame_name").to_pylist(), dtype=object),
            sequence_id=np.asarray(table.column("sequence_id").to_pylist(), dtype=object),
            future=future, has_future=has_future,
            initial_speed=table.column("initial_speed").to_numpy().astype(np.float32),
            intent=table.column("intent").to_numpy().astype(np.int64),
            cluster=np.asarray(clusters, dtype=object),
            rater_trajectories=raters,
            rater_scores=[np.asarray(s, dtype=np.float32) for s in table.column("rater_scores").to_pylist()],
            source_file=np.asarray(table.column("source_file").to_pylist(), dtype=object),
            record_offset=table.column("record_offset").to_numpy().astype(np.int64))

    def select(self, frame_names) -> "ScoringTargets":
        """The targets of `frame_names`, in that order (the order of the predictions). Frames are
        matched by (sequence id, frame index), so a name's spelling of the index does not matter."""
        position = {frame_key(name): i for i, name in enumerate(self.frame_names)}
        keys = [frame_key(name) for name in frame_names]
        unknown = [name for name, key in zip(frame_names, keys) if key not in position]
        if unknown:
            raise UsageError(f"{len(unknown)} predicted frames are not in this split, e.g. {unknown[0]}")
        index = np.fromiter((position[key] for key in keys), dtype=np.int64, count=len(frame_names))
        return ScoringTargets(
            frame_names=self.frame_names[index], sequence_id=self.sequence_id[index], future=self.future[index],
            has_future=self.has_future[index],
            initial_speed=self.initial_speed[index], intent=self.intent[index], cluster=self.cluster[index],
            rater_trajectories=[self.rater_trajectories[i] for i in index],
            rater_scores=[self.rater_scores[i] for i in index],
            source_file=self.source_file[index], record_offset=self.record_offset[index])


def frame_metrics(trajectories: np.ndarray, probabilities: np.ndarray, targets: ScoringTargets,
                  selected: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Each frame's value of every averaged metric, {key: [N] float64}, NaN where a frame has none
    (ADE without a logged future, RFS on an unrated frame): the ADE keys, "rfs" (top-1),
    "rfs_all_modes", "trust_region" (1.0 when the top-1 is inside one, else 0.0) and
    "outside_across" / "outside_along" (1.0 when it is outside them all, beyond the nearest one across
    / along its path; `metrics.RaterFeedback.outside_directions`).

    The top-1 is mode `selected[n]` of frame n where `selected` [N] is given
    (model.evaluation.select), else the most probable; top-k and all-modes figures use the
    probabilities either way."""
    num_frames = len(targets.frame_names)
    values = {}

    def spread(index: np.ndarray, frame_values: np.ndarray) -> np.ndarray:
        full = np.full(num_frames, np.nan)
        full[index] = frame_values
        return full

    logged = np.flatnonzero(targets.has_future)
    if len(logged):
        ades = metrics.ade_against_log(trajectories[logged], probabilities[logged], targets.future[logged],
                                       None if selected is None else selected[logged])
        values.update({key: spread(logged, ade) for key, ade in ades.items()})
    rated = np.flatnonzero(metrics.rated_frames(targets.rater_scores))
    if len(rated):
        raters = [targets.rater_trajectories[i] for i in rated]
        scores = [targets.rater_scores[i] for i in rated]
        speed = targets.initial_speed[rated]
        chosen = None if selected is None else selected[rated]
        feedback = metrics.top1_rater_feedback(trajectories[rated], probabilities[rated], raters, scores, speed,
                                               chosen)
        values.update({key: spread(rated, ade) for key, ade in metrics.ade_against_raters(
            trajectories[rated], probabilities[rated], feedback.raters, feedback.rater_scores, chosen).items()})
        values["rfs"] = spread(rated, feedback.score)
        values["rfs_all_modes"] = spread(rated, metrics.rater_feedback_score(
            trajectories[rated], probabilities[rated], raters, scores, speed))
        values["trust_region"] = spread(rated, feedback.is_fully_within_trust_region[:, 0])
        across, along = feedback.outside_directions()
        values["outside_across"], values["outside_along"] = spread(rated, across[:, 0]), spread(rated, along[:, 0])
    return values


def bootstrap_for(targets: ScoringTargets, resamples: int = RESAMPLES, seed: int = SEED) -> SequenceBootstrap:
    """The split's sequence bootstrap, stratified by scenario cluster: the same resamples for every
    set of predictions of these frames, so that their intervals and differences are comparable."""
    return SequenceBootstrap(targets.sequence_id, strata=targets.cluster, resamples=resamples, seed=seed)


def summarize(values: dict[str, np.ndarray], targets: ScoringTargets, bootstrap: SequenceBootstrap) -> dict:
    """The metric set (module docstring) of per-frame values, {key: [N] or [S seeds, N]} as
    `frame_metrics` returns them (stacked over seeds): each figure with its 95 % interval."""
    result = {"n_frames": len(targets.frame_names), "bootstrap": bootstrap.settings()}
    intervals = {}

    def put(key: str, interval: Interval) -> None:
        result[key] = interval.value
        intervals[key] = [interval.low, interval.high]

    ade_keys = [key for key in values if key.startswith("ade_") and not key.endswith("_rater")]
    if ade_keys:
        for key in ade_keys:
            put(key, bootstrap.interval(values[key]))
        logged = targets.has_future
        intents = targets.intent
        result["by_intent"] = {
            schema.Intent(intent).name: {
                "n": int((logged & (intents == intent)).sum()),
                **{key: float(np.nanmean(np.where(intents == intent, values[key], np.nan))) for key in ade_keys}}
            for intent in sorted(set(intents[logged].tolist()))}
    else:
        result["ade_unavailable"] = "no frame of this split has a logged future (the test split has none)"

    rated = metrics.rated_frames(targets.rater_scores)
    result["n_rated_frames"] = int(rated.sum())
    if "rfs" not in values:
        result["rfs_unavailable"] = ("no frame of this split carries rater trajectories: only val has "
                                     "them (one frame per sequence)")
    else:
        for key in ("ade_3s_rater", "ade_5s_rater"):
            put(key, bootstrap.interval(values[key]))
        put("rfs", bootstrap.interval(values["rfs"], targets.cluster))
        put("rfs_frame_mean", bootstrap.interval(values["rfs"]))
        put("rfs_all_modes", bootstrap.interval(values["rfs_all_modes"], targets.cluster))
        put("trust_region_rate", bootstrap.interval(values["trust_region"]))
        for direction in ("across", "along"):
            put(f"outside_{direction}_rate", bootstrap.interval(values[f"outside_{direction}"]))
        result["rfs_by_cluster"] = {
            cluster: {"rfs": interval.value, "n": count, "low": interval.low, "high": interval.high}
            for cluster, (interval, count) in bootstrap.per_cluster(values["rfs"], targets.cluster).items()}
        per_sequence = collections.Counter(collections.Counter(targets.sequence_id[rated]).values())
        per_sequence[0] = len(set(targets.sequence_id)) - len(set(targets.sequence_id[rated]))
        result["sequences_by_rated_frames"] = {str(count): per_sequence[count] for count in sorted(per_sequence)
                                               if per_sequence[count]}
        if set(result["sequences_by_rated_frames"]) != {"1"}:
            # the release has such sequences: one without a rated frame, one with two (WOD-E2E.md)
            result["rated_frames_per_sequence"] = (
                f"{result['n_rated_frames']} rated frames in {len(set(targets.sequence_id))} sequences: "
                + ", ".join(f"{n} with {count}" for count, n in result["sequences_by_rated_frames"].items())
                + "; RFS averages rated frames (a sequence rated twice counts twice, one rated never only "
                  "in ADE), and the bootstrap resamples sequences with all their frames")
        unclustered = int((rated & (targets.cluster == NO_CLUSTER)).sum())
        if unclustered:
            result["rfs_clusters_missing"] = (
                f"{unclustered} of {result['n_rated_frames']} rated frames have no scenario cluster (the cache was "
                f"made without {schema.CLUSTER_FILE} beside the val shards): rfs counts them as one cluster "
                f"'{NO_CLUSTER}', so it is not the leaderboard's mean over clusters")
    result["intervals"] = intervals
    return result


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray], targets: ScoringTargets,
            bootstrap: SequenceBootstrap, paired_seeds: bool = False) -> dict[str, dict]:
    """Model a against model b on the same frames, for the headline figures:
    {key: {"difference": {value, low, high}, "relative": {...}}}, a minus b and a / b - 1."""
    result = {}
    for key in COMPARED_KEYS:
        if key not in a or key not in b:
            continue
        clusters = targets.cluster if key == "rfs" else None  # the leaderboard's mean over clusters
        result[key] = {kind: bootstrap.difference(a[key], b[key], clusters, relative=relative,
                                                  paired_seeds=paired_seeds).as_dict()
                       for kind, relative in (("difference", False), ("relative", True))}
    return result


def metric_set(trajectories: np.ndarray, probabilities: np.ndarray, targets: ScoringTargets) -> dict:
    """The metric set (module docstring) of predictions [N, K, 20, 2] / [N, K] aligned with targets."""
    return summarize(frame_metrics(trajectories, probabilities, targets), targets, bootstrap_for(targets))
