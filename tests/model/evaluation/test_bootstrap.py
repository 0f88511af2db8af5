import itertools
import warnings

import numpy as np
import pytest

from model.evaluation.bootstrap import Interval, SequenceBootstrap, describe


def test_two_sequences_give_the_three_means_of_their_resamples_in_the_hand_computed_proportions():
    # Sequence a: three frames scored 0; sequence b: one frame scored 1. Drawing two sequences with
    # replacement: {a, a} mean 0 (p 1/4), {a, b} the pooled mean of 4 frames, 1/4 (p 1/2), {b, b} 1 (p 1/4).
    bootstrap = SequenceBootstrap(["a", "a", "a", "b"], resamples=4000)
    observed, resampled = bootstrap.distribution([0.0, 0.0, 0.0, 1.0])
    assert observed == pytest.approx(0.25)
    values, counts = np.unique(np.round(resampled, 12), return_counts=True)
    assert values.tolist() == [0.0, 0.25, 1.0]
    assert counts / counts.sum() == pytest.approx([0.25, 0.5, 0.25], abs=0.03)
    interval = bootstrap.interval([0.0, 0.0, 0.0, 1.0])
    assert (interval.value, interval.low, interval.high) == (pytest.approx(0.25), 0.0, 1.0)


def test_the_resampled_distribution_matches_an_enumeration_of_every_draw():
    # An independent computation: all 3^3 equally likely ordered draws of three sequences, each
    # draw's frames pooled. The bootstrap's frequencies must match the exact probabilities.
    frames = {"x": [1.0, 2.0], "y": [6.0], "z": [3.0, 5.0, 10.0]}
    names = [s for s, values in frames.items() for _ in values]
    values = [v for vs in frames.values() for v in vs]
    exact = {}
    for draw in itertools.product(frames, repeat=3):
        pooled = [v for s in draw for v in frames[s]]
        key = round(float(np.mean(pooled)), 9)
        exact[key] = exact.get(key, 0) + 1 / 27
    _, resampled = SequenceBootstrap(names, resamples=20000, seed=3).distribution(values)
    seen, counts = np.unique(np.round(resampled, 9), return_counts=True)
    assert set(seen.tolist()) <= set(exact)
    for key, probability in exact.items():
        frequency = counts[seen == key].sum() / len(resampled)
        assert frequency == pytest.approx(probability, abs=0.012)


def test_repeating_every_frame_leaves_the_interval_unchanged_unlike_a_bootstrap_over_frames():
    rng = np.random.default_rng(0)
    sequences = np.repeat([f"s{i}" for i in range(40)], 3)
    values = rng.normal(size=40).repeat(3) + 0.1 * rng.normal(size=120)
    once = SequenceBootstrap(sequences).interval(values)
    # Each frame four times over: four times as many frames, but not one more independent sequence.
    repeated = SequenceBootstrap(np.repeat(sequences, 4)).interval(np.repeat(values, 4))
    assert (repeated.low, repeated.high) == pytest.approx((once.low, once.high))
    # Treating each frame as its own sequence (a frame bootstrap) narrows it about twofold.
    by_frame = SequenceBootstrap(np.arange(480)).interval(np.repeat(values, 4))
    assert by_frame.high - by_frame.low < 0.6 * (once.high - once.low)


def test_the_cluster_mean_keeps_every_cluster_when_stratified():
    # Cluster A: one sequence of two frames scored 4 (always drawn, as the stratum's only member);
    # cluster B: sequences scored 6 and 8, so B's mean is 6, 7 or 8 (p 1/4, 1/2, 1/4) and the
    # mean over the two clusters is 5, 5.5 or 6.
    sequences = ["a", "a", "b", "c"]
    clusters = ["A", "A", "B", "B"]
    values = [4.0, 4.0, 6.0, 8.0]
    bootstrap = SequenceBootstrap(sequences, strata=clusters, resamples=4000)
    observed, resampled = bootstrap.distribution(values, clusters)
    assert observed == 5.5
    seen, counts = np.unique(resampled, return_counts=True)
    assert seen.tolist() == [5.0, 5.5, 6.0]
    assert counts / counts.sum() == pytest.approx([0.25, 0.5, 0.25], abs=0.03)
    assert bootstrap.interval(values).value == pytest.approx(5.5)  # the frame mean: 22 / 4
    by_cluster = bootstrap.per_cluster(values, clusters)
    assert by_cluster["A"] == (Interval(4.0, 4.0, 4.0), 2)
    assert (by_cluster["B"][0].low, by_cluster["B"][0].high, by_cluster["B"][1]) == (6.0, 8.0, 2)


def test_frames_without_a_value_are_left_out_of_every_mean():
    bootstrap = SequenceBootstrap(["a", "a", "b", "b"])
    interval = bootstrap.interval([1.0, np.nan, 3.0, np.nan])
    assert (interval.value, interval.low, interval.high) == (2.0, 1.0, 3.0)


def test_a_resample_that_draws_no_frame_with_a_value_has_no_statistic_and_is_left_out():
    # Only sequence a has a value: drawing {b, b} (p 1/4) gives no mean at all, not a 0 or a warning.
    bootstrap = SequenceBootstrap(["a", "b"], resamples=4000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, resampled = bootstrap.distribution([5.0, np.nan])
        interval = bootstrap.interval([5.0, np.nan])
    assert np.isnan(resampled).mean() == pytest.approx(0.25, abs=0.03)
    assert set(resampled[~np.isnan(resampled)].tolist()) == {5.0}
    assert (interval.value, interval.low, interval.high) == (5.0, 5.0, 5.0)


def test_a_paired_difference_cancels_what_both_models_share():
    rng = np.random.default_rng(1)
    sequences = np.repeat(np.arange(30), 2)
    a = rng.gamma(2.0, size=60)
    bootstrap = SequenceBootstrap(sequences)
    same = bootstrap.difference(a, a)
    assert (same.value, same.low, same.high) == (0.0, 0.0, 0.0)
    shifted = bootstrap.difference(a + 0.25, a)  # paired: exactly the shift, however noisy a is
    assert (shifted.value, shifted.low, shifted.high) == pytest.approx((0.25, 0.25, 0.25))
    assert shifted.excludes_zero and not same.excludes_zero
    relative = bootstrap.difference(2 * a, a, relative=True)
    assert (relative.value, relative.low, relative.high) == pytest.approx((1.0, 1.0, 1.0))


def test_seeds_combine_as_their_mean_with_the_seed_to_seed_spread_in_the_interval():
    # Three seeds that differ by a constant and agree on every frame's ranking: the sequences add
    # nothing, and the mean of three seeds drawn from {0, 1, 2} with replacement reaches 0 and 2
    # with probability 1/27 each, more than the 2.5 % tails: the interval is [0, 2] around 1.
    sequences = np.repeat(np.arange(10), 3)
    seeds = np.stack([np.full(30, float(s)) for s in range(3)])  # [S, N]
    bootstrap = SequenceBootstrap(sequences, resamples=4000)
    interval = bootstrap.interval(seeds)
    assert (interval.value, interval.low, interval.high) == (1.0, 0.0, 2.0)
    # Identical seeds are one run: the same interval as a single seed.
    values = np.random.default_rng(2).normal(size=30)
    assert bootstrap.interval(np.stack([values] * 3)) == bootstrap.interval(values)


def test_paired_seeds_score_one_checkpoint_twice():
    sequences = np.repeat(np.arange(10), 2)
    seeds = np.stack([np.full(20, float(s)) for s in range(3)])
    bootstrap = SequenceBootstrap(sequences)
    paired = bootstrap.difference(seeds + 1, seeds, paired_seeds=True)
    assert (paired.low, paired.high) == pytest.approx((1.0, 1.0))
    unpaired = bootstrap.difference(seeds + 1, seeds)  # independent draws of the two sides' seeds
    assert unpaired.low < 1.0 < unpaired.high


def test_the_same_seed_gives_the_same_interval_and_settings_say_how_it_was_made():
    sequences = np.repeat(np.arange(20), 2)
    values = np.random.default_rng(4).normal(size=40)
    first = SequenceBootstrap(sequences, resamples=200, seed=7)
    assert first.interval(values) == SequenceBootstrap(sequences, resamples=200, seed=7).interval(values)
    assert first.settings() == {"unit": "sequence", "method": "percentile", "resamples": 200, "seed": 7,
                                "confidence": 0.95, "stratified_by_cluster": False, "n_sequences": 20}


def test_strata_must_belong_to_the_sequence():
    with pytest.raises(ValueError, match="different strata"):
        SequenceBootstrap(["a", "a", "b"], strata=["A", "B", "B"])


def test_describe_says_no_measurable_difference_when_the_interval_includes_zero():
    assert describe(Interval(0.1, -0.05, 0.2), " m") == (
        "no measurable difference (95 % interval -0.05 to +0.2 m)")
    assert describe(Interval(-0.288, -0.31, -0.26), percent=True) == (
        "-28.8 % (95 % interval -31 to -26 %)")
