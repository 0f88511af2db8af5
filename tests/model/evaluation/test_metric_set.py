import numpy as np
import pytest

from common.errors import UsageError
from features.kinematics import kinematics_table
from model.evaluation.metric_set import (
    NO_CLUSTER,
    ScoringTargets,
    bootstrap_for,
    compare,
    frame_metrics,
    metric_set,
    summarize,
)
from wod_e2e import schema
from wod_e2e.frames import encode_frame, parse_frame

RNG = np.random.default_rng(3)


def _straight(speed, steps=schema.FUTURE_STEPS, lateral=0.0):
    t = np.arange(1, steps + 1) / schema.STATE_HZ
    return np.stack([speed * t, np.full_like(t, lateral)], axis=1).astype(np.float32)


def _frame(name, intent, speed, future, raters=(), scores=()):
    past = np.zeros((16, 6), np.float32)
    past[:, 2] = speed
    future3 = None if future is None else np.concatenate([future, np.zeros((20, 1), np.float32)], axis=1)
    return parse_frame(encode_frame(name, intent, past, future3, list(raters), list(scores), {}, {}))


def _targets(frames, clusters):
    return ScoringTargets.from_kinematics(kinematics_table(frames, list(range(len(frames))), "val", "val_x", clusters))


def test_perfect_predictions_score_the_raters_and_zero_ade():
    frames = [
        _frame("a-1", schema.Intent.GO_STRAIGHT, 10.0, _straight(10.0), [_straight(10.0)], [9.0]),
        _frame("a-2", schema.Intent.GO_STRAIGHT, 10.0, _straight(10.0)),
        _frame("b-1", schema.Intent.GO_LEFT, 5.0, _straight(5.0), [_straight(5.0), _straight(5.0, lateral=30)], [7.0, 2.0]),
    ]
    targets = _targets(frames, {"a": "Construction", "b": "Cut-ins"})
    future = np.stack([f.future_states[:, :2] for f in frames])[:, None]  # [3, 1, 20, 2]
    result = metric_set(future, np.ones((3, 1)), targets)
    assert result["n_frames"] == 3 and result["n_rated_frames"] == 2
    for key in ("ade_3s_top1", "ade_5s_top1", "ade_5s_top5", "ade_3s_top10", "ade_5s_rater"):
        assert result[key] == pytest.approx(0.0, abs=1e-6)
    # One rated frame per cluster: each cluster's interval is its one value.
    assert result["rfs_by_cluster"] == {"Construction": {"rfs": 9.0, "n": 1, "low": 9.0, "high": 9.0},
                                        "Cut-ins": {"rfs": 7.0, "n": 1, "low": 7.0, "high": 7.0}}
    assert result["rfs"] == pytest.approx(8.0) and result["rfs_frame_mean"] == pytest.approx(8.0)
    assert result["trust_region_rate"] == 1.0
    assert result["by_intent"]["GO_STRAIGHT"]["n"] == 2 and result["by_intent"]["GO_LEFT"]["n"] == 1


def test_a_sequence_rated_twice_or_never_is_counted_and_said():
    rater = _straight(10.0)
    frames = [_frame("a-1", 1, 10.0, rater, [rater], [9.0]), _frame("a-2", 1, 10.0, rater, [rater], [7.0]),
              _frame("b-1", 1, 10.0, rater), _frame("c-1", 1, 10.0, rater, [rater], [8.0])]
    result = metric_set(np.stack([rater] * 4)[:, None], np.ones((4, 1)), _targets(frames, {}))
    assert result["sequences_by_rated_frames"] == {"0": 1, "1": 1, "2": 1}
    assert result["n_rated_frames"] == 3 and result["rfs_frame_mean"] == pytest.approx(8.0)
    assert "3 rated frames in 3 sequences: 1 with 0, 1 with 1, 1 with 2" in result["rated_frames_per_sequence"]
    one_each = metric_set(np.stack([rater] * 2)[:, None], np.ones((2, 1)), _targets([frames[0], frames[3]], {}))
    assert one_each["sequences_by_rated_frames"] == {"1": 2} and "rated_frames_per_sequence" not in one_each


def test_ade_by_intent_averages_each_intents_own_frames():
    truth = _straight(8.0)
    straight, left, right = schema.Intent.GO_STRAIGHT, schema.Intent.GO_LEFT, schema.Intent.GO_RIGHT
    frames = [_frame("a-1", straight, 8.0, truth), _frame("a-2", straight, 8.0, truth),
              _frame("b-1", left, 8.0, truth), _frame("t-1", right, 8.0, None)]
    lateral_error = np.array([1.0, 3.0, 10.0, 50.0])  # metres off at every waypoint; t-1 has no log
    predictions = np.stack([truth + np.array([0.0, e], np.float32) for e in lateral_error])[:, None]
    result = metric_set(predictions, np.ones((4, 1)), _targets(frames, {}))
    assert result["ade_5s_top1"] == pytest.approx((1.0 + 3.0 + 10.0) / 3)
    assert set(result["by_intent"]) == {"GO_STRAIGHT", "GO_LEFT"}  # GO_RIGHT's one frame has no log
    straight_ade, left_ade = result["by_intent"]["GO_STRAIGHT"], result["by_intent"]["GO_LEFT"]
    assert straight_ade.pop("n") == 2 and left_ade.pop("n") == 1
    views = {f"ade_{h}_{k}" for h in ("3s", "5s") for k in ("top1", "top5", "top10")}
    assert set(straight_ade) == set(left_ade) == views
    assert all(value == pytest.approx(2.0) for value in straight_ade.values())  # (1 + 3) / 2
    assert all(value == pytest.approx(10.0) for value in left_ade.values())


def test_rfs_averages_clusters_without_weighting_by_frames():
    rater = _straight(10.0)
    far = _straight(10.0, lateral=50.0)
    frames = [_frame(f"a-{i}", 1, 10.0, rater, [rater], [10.0]) for i in range(3)]
    frames.append(_frame("b-1", 1, 10.0, rater, [rater], [10.0]))
    targets = _targets(frames, {"a": "Construction"})  # b has no cluster in the side file
    predictions = np.stack([rater, rater, rater, far])[:, None]
    result = metric_set(predictions, np.ones((4, 1)), targets)
    # Cluster means 10 (three frames) and 4.0 (the floor, one frame): leaderboard mean 7, frame mean 8.5.
    assert result["rfs_by_cluster"] == {"Construction": {"rfs": 10.0, "n": 3, "low": 10.0, "high": 10.0},
                                        NO_CLUSTER: {"rfs": 4.0, "n": 1, "low": 4.0, "high": 4.0}}
    assert result["rfs"] == pytest.approx(7.0)
    assert result["rfs_frame_mean"] == pytest.approx(8.5)
    assert result["trust_region_rate"] == pytest.approx(0.75)


def _far_and_rated_modes():
    """One frame rated 10 on its logged future, and two modes: 50 m to its side, and on it."""
    rater = _straight(10.0)
    far = _straight(10.0, lateral=50.0)
    targets = _targets([_frame("a-1", 1, 10.0, rater, [rater], [10.0])], {"a": "Construction"})
    return np.stack([far, rater])[None], targets  # [1, 2 modes, 20, 2]


def test_top1_rfs_uses_the_most_probable_mode_and_all_modes_weights_them():
    predictions, targets = _far_and_rated_modes()
    result = metric_set(predictions, np.array([[0.6, 0.4]]), targets)
    assert result["rfs"] == pytest.approx(4.0)  # the 0.6 mode is far away: floored
    assert result["rfs_all_modes"] == pytest.approx(0.6 * 4.0 + 0.4 * 10.0)
    assert result["ade_5s_top1"] == pytest.approx(50.0)
    assert result["ade_5s_top5"] == pytest.approx(0.0)


def test_the_top1_figures_follow_the_selected_mode_and_the_others_the_probabilities():
    predictions, targets = _far_and_rated_modes()
    probabilities = np.array([[0.6, 0.4]])
    values = frame_metrics(predictions, probabilities, targets, selected=np.array([1]))  # the less probable
    assert values["rfs"] == pytest.approx([10.0]) and values["trust_region"] == pytest.approx([1.0])
    assert values["ade_5s_top1"] == pytest.approx([0.0]) and values["ade_5s_rater"] == pytest.approx([0.0])
    assert values["rfs_all_modes"] == pytest.approx([0.6 * 4.0 + 0.4 * 10.0])  # still weighted
    assert frame_metrics(predictions, probabilities, targets, selected=np.array([0]))["ade_5s_top1"] == \
        pytest.approx([50.0])


def test_split_without_labels_says_why():
    frames = [_frame("t-1", 1, 3.0, None)]
    targets = _targets(frames, {})
    result = metric_set(np.zeros((1, 1, 20, 2)), np.ones((1, 1)), targets)
    assert "ade_5s_top1" not in result and "rfs" not in result
    assert "test split" in result["ade_unavailable"] and "only val" in result["rfs_unavailable"]


def test_select_orders_targets_like_the_predictions_and_refuses_strangers():
    frames = [_frame("a-1", 1, 1.0, _straight(1.0)), _frame("a-2", 2, 2.0, _straight(2.0))]
    targets = _targets(frames, {})
    selected = targets.select(["a-2", "a-1"])
    assert selected.frame_names.tolist() == ["a-2", "a-1"] and selected.intent.tolist() == [2, 1]
    np.testing.assert_array_equal(selected.future[0], frames[1].future_states[:, :2])
    with pytest.raises(UsageError, match="1 predicted frames are not in this split, e.g. x-9"):
        targets.select(["a-1", "x-9"])


def test_every_figure_has_an_interval_over_sequences_and_seeds_stack_into_one_row():
    rater = _straight(10.0)
    frames = [_frame(f"{s}-{i}", 1, 10.0, rater, [rater] if i == 0 else [], [10.0] if i == 0 else [])
              for s in "abcd" for i in range(2)]  # four sequences of two frames, the first one rated
    targets = _targets(frames, {s: "Construction" for s in "abcd"})
    offsets = np.array([0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0])  # lateral error, by sequence
    predictions = (rater[None] + offsets[:, None, None] * np.array([0.0, 1.0]))[:, None]  # [8, 1, 20, 2]
    values = frame_metrics(predictions, np.ones((8, 1)), targets)
    assert np.isnan(values["rfs"][1::2]).all() and values["ade_5s_top1"] == pytest.approx(offsets)
    bootstrap = bootstrap_for(targets)
    result = summarize(values, targets, bootstrap)
    assert result == metric_set(predictions, np.ones((8, 1)), targets)
    # Four sequences with mean lateral errors 0..3: the resampled means lie between 0 and 3.
    low, high = result["intervals"]["ade_5s_top1"]
    assert result["ade_5s_top1"] == pytest.approx(1.5) and 0.0 <= low < 1.5 < high <= 3.0
    assert set(result["intervals"]) >= {"ade_3s_top1", "ade_5s_top10", "ade_5s_rater", "rfs", "rfs_frame_mean",
                                        "rfs_all_modes", "trust_region_rate", "outside_across_rate",
                                        "outside_along_rate"}
    # Lateral errors 0, 1, 2, 3 m at speed 10 (half-widths 0.95 / 1.71 m): the last three sequences are
    # outside, across the path only.
    assert result["outside_across_rate"] == pytest.approx(0.75) and result["outside_along_rate"] == 0.0
    assert result["trust_region_rate"] == pytest.approx(0.25)
    assert result["bootstrap"]["n_sequences"] == 4 and result["bootstrap"]["stratified_by_cluster"]
    # Two seeds, the second a metre worse on every frame: the row is their mean.
    shifted = {key: np.stack([v, v + 1.0]) for key, v in values.items()}
    two = summarize(shifted, targets, bootstrap)
    assert two["ade_5s_top1"] == pytest.approx(2.0)
    # The paired difference of a model and itself shifted by one metre is one metre exactly.
    later = {key: v + 1.0 for key, v in values.items()}
    difference = compare(later, values, targets, bootstrap)["ade_5s_top1"]["difference"]
    assert (difference["value"], difference["low"], difference["high"]) == pytest.approx((1.0, 1.0, 1.0))
