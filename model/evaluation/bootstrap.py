"""Confidence intervals by a bootstrap over sequences, for every figure a comparison rests on.

The frames of one sequence share a road, a driver and most of their past: they are not independent
samples, and a bootstrap over frames would make an interval too narrow by about the square root of
the frames per sequence. So a resample draws *sequences* with replacement, and each drawn sequence
brings all its frames, as many times as it was drawn; the statistic is recomputed on every resample,
and the 2.5th and 97.5th percentiles of the recomputed values are the 95 % interval (the percentile
bootstrap).

With strata (the scenario cluster of each sequence) the sequences are drawn within their stratum, as
many as it holds, so that every resample keeps the split's design: each cluster is present with its
number of sequences, which the leaderboard's mean over clusters assumes.

One resampling serves three uses:
- `interval(values)`: a per-frame metric (NaN where a frame has none, such as RFS on an unrated
  frame), aggregated as the mean over frames, or with `clusters` as the mean per cluster and then the
  unweighted mean over clusters (the leaderboard's RFS). `per_cluster` gives each cluster's mean.
- several training seeds: `values` [S, N] holds S runs of one configuration scored on the same frames.
  The point is the mean over seeds; each resample also draws S of the seeds with replacement, so the
  interval covers seed-to-seed noise as well as which sequences happened to be in the split.
- `difference(a, b)`: two models scored on the same frames, resampled with the same sequences (paired),
  so that what is hard for both cancels, as it does in the figure compared.

Shapes: N frames, G sequences, K clusters (1 for a plain mean), S seeds, R resamples.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

RESAMPLES = 1000
SEED = 0
CONFIDENCE = 0.95
# The seed draws of the two sides of an unpaired difference come from these streams of SEED.
_FIRST, _SECOND = 1, 2


@dataclasses.dataclass(frozen=True)
class Interval:
    """A statistic of the data as observed (over seeds: their mean) and its bootstrap interval."""

    value: float
    low: float
    high: float

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0 or self.high < 0

    def as_dict(self) -> dict[str, float]:
        return {"value": self.value, "low": self.low, "high": self.high}


class SequenceBootstrap:
    """Resampled sequence counts for the frames of one split, drawn once and shared by every metric."""

    def __init__(self, sequences, strata=None, resamples: int = RESAMPLES, seed: int = SEED,
                 confidence: float = CONFIDENCE):
        """sequences: [N] the sequence id of each frame; strata: [N] a label that is the same on every
        frame of a sequence (its scenario cluster), or None to draw from all sequences at once."""
        if resamples < 1 or not 0 < confidence < 1:
            raise ValueError(f"need resamples >= 1 and 0 < confidence < 1, got {resamples}, {confidence}")
        self.resamples, self.seed, self.confidence = resamples, seed, confidence
        self.sequence_ids, self.frame_sequence = np.unique(np.asarray(sequences, dtype=str),
                                                           return_inverse=True)  # [G], [N]
        num_sequences = len(self.sequence_ids)
        if num_sequences == 0:
            raise ValueError("no frames to resample")
        if strata is None:
            members = [np.arange(num_sequences)]
        else:
            strata = np.asarray(strata, dtype=str)
            if strata.shape != self.frame_sequence.shape:
                raise ValueError(f"{len(strata)} strata for {len(self.frame_sequence)} frames")
            first_frame = np.unique(self.frame_sequence, return_index=True)[1]  # [G]
            sequence_stratum = strata[first_frame]  # [G]
            if (sequence_stratum[self.frame_sequence] != strata).any():
                raise ValueError("a sequence's frames carry different strata: stratify by a label of "
                                 "the sequence (its scenario cluster), not of the frame")
            members = [np.flatnonzero(sequence_stratum == s) for s in np.unique(sequence_stratum)]
        self.stratified = strata is not None
        rng = np.random.default_rng(seed)
        counts = np.zeros((resamples, num_sequences))  # [R, G] how often each sequence is drawn
        for group in members:  # as many draws as the stratum holds sequences
            draws = rng.integers(0, len(group), size=(resamples, len(group)))  # [R, G_s]
            counts[:, group] = _row_counts(draws, len(group))
        self.counts = counts

    def settings(self) -> dict:
        """What an interval was computed with, for metrics.json."""
        return {"unit": "sequence", "method": "percentile", "resamples": self.resamples, "seed": self.seed,
                "confidence": self.confidence, "stratified_by_cluster": self.stratified,
                "n_sequences": len(self.sequence_ids)}

    # --- the statistics ---------------------------------------------------------------------------

    def distribution(self, values, clusters=None, stream: int = _FIRST) -> tuple[float, np.ndarray]:
        """(observed, [R] resampled) of the mean of values [N] or [S, N] (NaN: no value), over frames
        or, with clusters [N], per cluster and then over clusters; over seeds, their mean."""
        observed, resampled = self._seed_statistics(values, clusters)  # [S], [R, S]
        weights = self._seed_counts(resampled.shape[1], stream)  # [R, S]
        return float(observed.mean()), (weights * resampled).sum(1) / resampled.shape[1]

    def interval(self, values, clusters=None) -> Interval:
        observed, resampled = self.distribution(values, clusters)
        return Interval(observed, *self._percentiles(resampled))

    def difference(self, a, b, clusters=None, relative: bool = False, paired_seeds: bool = False) -> Interval:
        """Model a minus model b (relative: a / b - 1) on the same frames, [N] or [S, N] each.

        Both sides are resampled with the same sequences. Their seeds are drawn independently (runs
        trained apart) unless paired_seeds (seed s of a and of b are one checkpoint, scored twice)."""
        if paired_seeds and np.shape(a) != np.shape(b):
            raise ValueError(f"paired seeds need the same shapes, got {np.shape(a)} and {np.shape(b)}")
        observed_a, resampled_a = self.distribution(a, clusters, _FIRST)
        observed_b, resampled_b = self.distribution(b, clusters, _FIRST if paired_seeds else _SECOND)
        if relative:  # a resample whose b is 0 gives an infinite ratio, and the interval says so
            with np.errstate(divide="ignore", invalid="ignore"):
                return Interval(float(np.divide(observed_a, observed_b) - 1),
                                *self._percentiles(resampled_a / resampled_b - 1))
        return Interval(observed_a - observed_b, *self._percentiles(resampled_a - resampled_b))

    def per_cluster(self, values, clusters) -> dict[str, tuple[Interval, int]]:
        """{cluster: (interval of its mean, frames with a value)} of values [N] or [S, N]."""
        values = _as_seeds(values)
        clusters = np.asarray(clusters, dtype=str)
        result = {}
        for cluster in np.unique(clusters):
            inside = np.where(clusters == cluster, values, np.nan)  # [S, N]
            count = int((~np.isnan(inside[0])).sum())
            if count:
                result[str(cluster)] = (self.interval(inside), count)
        return result

    # --- how ----------------------------------------------------------------------------------------

    def _seed_statistics(self, values, clusters) -> tuple[np.ndarray, np.ndarray]:
        """Each seed's statistic on the data ([S]) and on each resample ([R, S])."""
        values = _as_seeds(values)
        num_seeds, num_frames = values.shape
        if num_frames != len(self.frame_sequence):
            raise ValueError(f"values hold {num_frames} frames, the bootstrap {len(self.frame_sequence)}")
        if clusters is None:
            cluster_codes, num_clusters = np.zeros(num_frames, dtype=np.int64), 1
        else:
            labels, cluster_codes = np.unique(np.asarray(clusters, dtype=str), return_inverse=True)
            num_clusters = len(labels)
        num_sequences = len(self.sequence_ids)
        cell = self.frame_sequence * num_clusters + cluster_codes  # [N] (sequence, cluster)
        sums = np.zeros((num_seeds, num_sequences * num_clusters))
        counts = np.zeros_like(sums)
        for s in range(num_seeds):
            valid = ~np.isnan(values[s])
            if not valid.any():
                raise ValueError("no frame has a value to average")
            sums[s] = np.bincount(cell[valid], weights=values[s, valid], minlength=sums.shape[1])
            counts[s] = np.bincount(cell[valid], minlength=sums.shape[1])
        sums = sums.reshape(num_seeds, num_sequences, num_clusters)  # [S, G, K]
        counts = counts.reshape(num_seeds, num_sequences, num_clusters)
        observed = _mean_over_clusters(sums.sum(1), counts.sum(1))  # [S]
        resampled = _mean_over_clusters(np.einsum("rg,sgk->rsk", self.counts, sums),
                                        np.einsum("rg,sgk->rsk", self.counts, counts))  # [R, S]
        return observed, resampled

    def _seed_counts(self, num_seeds: int, stream: int) -> np.ndarray:
        """[R, S] how often each seed is drawn in each resample (all ones for a single seed)."""
        if num_seeds == 1:
            return np.ones((self.resamples, 1))
        draws = np.random.default_rng((self.seed, stream)).integers(0, num_seeds, size=(self.resamples, num_seeds))
        return _row_counts(draws, num_seeds)

    def _percentiles(self, resampled: np.ndarray) -> tuple[float, float]:
        """The interval of the resamples that have a value: one that drew no frame with a value
        (few rated frames, a partial submission) has no statistic, and is left out."""
        tail = 100 * (1 - self.confidence) / 2
        defined = resampled[np.isfinite(resampled)]
        if not len(defined):
            return math.nan, math.nan
        low, high = np.percentile(defined, [tail, 100 - tail])
        return float(low), float(high)


def _as_seeds(values) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim not in (1, 2):
        raise ValueError(f"values must be [N] or [S seeds, N], got shape {values.shape}")
    return values[None] if values.ndim == 1 else values


def _row_counts(draws: np.ndarray, size: int) -> np.ndarray:
    """[R, size] how often each of 0..size-1 occurs in each row of draws [R, M]."""
    rows = np.arange(len(draws))[:, None] * size
    return np.bincount((draws + rows).ravel(), minlength=len(draws) * size).reshape(len(draws), size)


def _mean_over_clusters(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """[..., K] sums and counts -> [...] the unweighted mean over the clusters that have frames."""
    present = counts > 0
    means = np.divide(sums, counts, out=np.zeros_like(sums), where=present)
    clusters = present.sum(-1)
    return np.divide(means.sum(-1), clusters, out=np.full(clusters.shape, np.nan), where=clusters > 0)


def describe(difference: Interval, unit: str = "", percent: bool = False) -> str:
    """A difference in words: its size and interval, or "no measurable difference" when the interval
    includes zero."""
    scale, suffix = (100.0, " %") if percent else (1.0, unit)
    span = f"95 % interval {scale * difference.low:+.3g} to {scale * difference.high:+.3g}{suffix}"
    if not difference.excludes_zero:
        return f"no measurable difference ({span})"
    return f"{scale * difference.value:+.3g}{suffix} ({span})"
