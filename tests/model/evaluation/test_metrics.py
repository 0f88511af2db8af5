from __future__ import annotations

import numpy as np
import pytest

from model.evaluation.metrics import (
    ade_against_log,
    ade_against_raters,
    ade_rater,
    ade_top1,
    ade_top_k,
    average_displacement_error,
    pad_raters,
    rated_frames,
    rater_feedback,
    rater_feedback_score,
)
from tests.support.rfs_reference import TIMES, random_frames, random_rater, reference_rfs


@pytest.mark.parametrize("num_modes", [1, 3, 6])
def test_rfs_matches_the_scalar_reference_on_random_frames(num_modes):
    rng = np.random.default_rng(num_modes)
    predictions, probabilities, raters, scores, speeds = random_frames(rng, 150, num_modes)
    result = rater_feedback_score(predictions, probabilities, raters, scores, speeds)
    expected = [reference_rfs(predictions[b], probabilities[b], raters[b], scores[b], speeds[b])
                for b in range(len(speeds))]
    np.testing.assert_allclose(result, expected, rtol=0, atol=1e-6)
    # The cases cover both sides of the floor and of the trust region.
    inside = rater_feedback(predictions, probabilities, raters, scores, speeds).is_fully_within_trust_region
    assert 0.1 < inside.mean() < 0.9


# --- Hand-computed cases ---------------------------------------------------------------------------
def straight_rater(speed, heading=0.0):
    """(20, 2) a rater at constant speed along `heading`."""
    return speed * TIMES[:, None] * np.array([np.cos(heading), np.sin(heading)])


def score_one(prediction, raters, scores, speed):
    return rater_feedback_score(prediction[None, None], np.ones((1, 1)), [raters], [scores],
                                np.array([speed]))[0]


def test_a_rater_scored_as_the_prediction_returns_its_own_score():
    raters = [straight_rater(8.0), straight_rater(8.0, 0.4), straight_rater(8.0, -0.4)]
    for k, score in enumerate([7.0, 3.0, 9.5]):
        scores = [7.0, 3.0, 9.5]
        # Not floored at 4.0 even for a low score: the prediction is inside its own region.
        assert score_one(raters[k], raters, scores, 8.0) == score


def test_overlapping_raters_give_the_best_score():
    rater = straight_rater(8.0)
    nearby = rater + np.array([0.0, 0.3])  # inside the other's region at both horizons
    assert score_one(rater, [rater, nearby], [5.0, 8.0], 8.0) == 8.0


def test_far_away_is_exactly_four():
    raters = [straight_rater(8.0), straight_rater(6.0, 0.3)]
    far = straight_rater(8.0, np.pi)
    assert score_one(far, raters, [9.0, 10.0], 8.0) == 4.0


@pytest.mark.parametrize("speed, scale", [(0.0, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (30.0, 1.0)])
def test_thresholds_scale_with_the_initial_speed(speed, scale):
    rater = straight_rater(5.0, 0.3)  # a heading other than +x, so the axes matter
    lng = np.array([np.cos(0.3), np.sin(0.3)])
    lat = np.array([-np.sin(0.3), np.cos(0.3)])
    lat_3s, lat_5s = 1.0 * scale, 1.8 * scale
    lng_3s, lng_5s = 4.0 * scale, 7.2 * scale

    def shifted(offset_3s, offset_5s):
        prediction = rater.copy()
        prediction[11] += offset_3s
        prediction[19] += offset_5s
        return prediction

    # Just inside the region at both horizons: the full score.
    assert score_one(shifted(0.999 * lat_3s * lat, 0.999 * lng_5s * lng), [rater], [3.0], speed) == 3.0
    assert score_one(shifted(0.999 * lng_3s * lng, 0.999 * lat_5s * lat), [rater], [3.0], speed) == 3.0
    assert score_one(shifted(1.001 * lng_3s * lng, 0.999 * lat_5s * lat), [rater], [3.0], speed) == 4.0
    # 1.5x the lateral threshold at 3 s, half of it at 5 s: decayed at 3 s only, no floor needed.
    expected = 9.0 * (0.1 ** 0.5 + 1.0) / 2
    result = score_one(shifted(1.5 * lat_3s * lat, 0.5 * lat_5s * lat), [rater], [9.0], speed)
    assert result == pytest.approx(expected, abs=1e-9)
    # The same along the direction of travel at 5 s, where the threshold is 4x longer.
    result = score_one(shifted(0.2 * lat_3s * lat, -1.5 * lng_5s * lng), [rater], [9.0], speed)
    assert result == pytest.approx(expected, abs=1e-9)
    # Just outside at 3 s: barely decayed, but floored at 4.0 for a low rater score.
    result = score_one(shifted(1.001 * lat_3s * lat, 0.0 * lat), [rater], [9.0], speed)
    assert result == pytest.approx(9.0 * (0.1 ** 0.001 + 1.0) / 2, abs=1e-9)
    assert score_one(shifted(1.001 * lat_3s * lat, 0.0 * lat), [rater], [3.0], speed) == 4.0
    assert score_one(shifted(0.999 * lat_3s * lat, 0.0 * lat), [rater], [3.0], speed) == 3.0


def test_the_boundary_belongs_to_the_trust_region():
    rater = straight_rater(5.0)  # along +x, so the offsets below project exactly
    prediction = rater.copy()
    prediction[11, 1] += 1.0  # exactly the lateral threshold at 3 s at full scale
    prediction[19, 1] -= 1.8  # and at 5 s, on the other side
    assert score_one(prediction, [rater], [3.0], 11.0) == 3.0


def test_a_standing_rater_looks_along_plus_x():
    # Speed 0: thresholds lat 0.5 / 0.9, lng 2.0 / 3.6.
    standing = np.zeros((20, 2))
    along_x = np.tile([3.0, 0.0], (20, 1))  # 1.5x the longitudinal threshold at 3 s, inside at 5 s
    along_y = np.tile([0.0, 0.75], (20, 1))  # 1.5x the lateral threshold at 3 s, inside at 5 s
    expected = 8.0 * (0.1 ** 0.5 + 1.0) / 2
    assert score_one(along_x, [standing], [8.0], 0.0) == pytest.approx(expected, abs=1e-9)
    assert score_one(along_y, [standing], [8.0], 0.0) == pytest.approx(expected, abs=1e-9)


def test_a_rater_that_stops_keeps_its_last_direction():
    diagonal = np.array([1.0, 1.0]) / np.sqrt(2)
    stopping = np.minimum(TIMES, 1.5)[:, None] * 4.0 * diagonal  # stops at 1.5 s, 6 m along
    lateral = np.array([-1.0, 1.0]) / np.sqrt(2)
    # Speed 20: full thresholds. 1.5x and 1.2x lateral, if "lateral" is across the diagonal.
    prediction = stopping.copy()
    prediction[11] += 1.5 * 1.0 * lateral
    prediction[19] += 1.2 * 1.8 * lateral
    expected = 10.0 * (0.1 ** 0.5 + 0.1 ** 0.2) / 2
    assert score_one(prediction, [stopping], [10.0], 20.0) == pytest.approx(expected, abs=1e-9)
    geometry = rater_feedback(prediction[None, None], np.ones((1, 1)), [[stopping]], [[10.0]],
                              np.array([20.0]))
    np.testing.assert_allclose(geometry.lng_angles, np.pi / 4, atol=1e-12)


def test_fewer_raters_repeat_the_last_and_extra_raters_are_dropped():
    raters = [straight_rater(8.0, angle) for angle in (0.0, 0.5, -0.5, 1.0)]
    padded, scores = pad_raters([raters[:1], raters[:2], raters], [[6.0], [6.0, 7.0], [1, 2, 3, 9.0]])
    np.testing.assert_array_equal(padded[0], [raters[0]] * 3)
    np.testing.assert_array_equal(scores, [[6, 6, 6], [6, 7, 7], [1, 2, 3]])
    np.testing.assert_array_equal(padded[2], raters[:3])
    # The second rater, repeated to fill the frame, still scores as itself.
    assert score_one(raters[1], raters[:2], [6.0, 7.0], 8.0) == 7.0
    # A fourth rater counts for nothing, even where the prediction is that rater.
    assert score_one(raters[3], raters, [1.0, 2.0, 3.0, 9.0], 8.0) == 4.0


def test_short_raters_repeat_their_last_point_and_long_ones_are_cut():
    rng = np.random.default_rng(7)
    short = random_rater(rng, 7)
    long = random_rater(rng, 25)
    padded, _ = pad_raters([[short, long]], [[8.0, 6.0]])
    np.testing.assert_array_equal(padded[0, 0], np.concatenate([short, np.repeat(short[-1:], 13, 0)]))
    np.testing.assert_array_equal(padded[0, 1], long[:20])
    np.testing.assert_array_equal(padded[0, 2], long[:20])
    # A 7-point rater scores every prediction as its padded 20-point version does.
    predictions = padded[0, 0] + rng.normal(0, 1.0, (50, 1, 20, 2))
    as_short = rater_feedback_score(predictions, np.ones((50, 1)), [[short]] * 50, [[8.0]] * 50,
                                    np.full(50, 5.0))
    as_padded = rater_feedback_score(predictions, np.ones((50, 1)), [[padded[0, 0]]] * 50,
                                     [[8.0]] * 50, np.full(50, 5.0))
    np.testing.assert_array_equal(as_short, as_padded)
    assert len(np.unique(as_short)) > 10


def test_modes_are_weighted_by_their_probabilities():
    rater = straight_rater(8.0)
    modes = np.stack([rater, straight_rater(8.0, np.pi)])[None]  # own score, then 4.0
    result = rater_feedback(modes, np.array([[0.7, 0.2]]), [[rater]], [[9.0]], np.array([8.0]))
    np.testing.assert_array_equal(result.mode_scores, [[9.0, 4.0]])
    np.testing.assert_array_equal(result.is_fully_within_trust_region, [[True, False]])
    assert result.score[0] == pytest.approx(0.7 * 9.0 + 0.2 * 4.0, abs=1e-12)


def test_trust_region_geometry():
    rater = straight_rater(2.0, np.pi / 2)
    result = rater_feedback(rater[None, None], np.ones((1, 1)), [[rater]], [[9.0]], np.array([6.2]))
    assert result.centers.shape == (1, 3, 2, 2)
    np.testing.assert_allclose(result.centers[0, 0], [[0.0, 6.0], [0.0, 10.0]], atol=1e-12)
    np.testing.assert_allclose(result.lng_angles, np.pi / 2, atol=1e-12)
    np.testing.assert_allclose(result.lat_thresholds, [[0.75, 1.35]])
    np.testing.assert_allclose(result.lng_thresholds, [[3.0, 5.4]])


def test_a_mode_outside_is_said_to_be_across_or_along_the_nearest_raters_path():
    # Speed 11: full thresholds, lat 1.0 / 1.8 m and lng 4.0 / 7.2 m. Two raters 10 m apart sideways.
    rater, beside = straight_rater(8.0), straight_rater(8.0) + np.array([0.0, 10.0])
    inside, across, along, both = (rater.copy() for _ in range(4))
    inside[19, 1] += 1.7
    across[11, 1] += 1.5  # 1.5x the half-width at 3 s; the rater beside is 8.5 m across
    along[19, 0] += 8.0  # 1.1x the half-length at 5 s
    both[11] += [5.0, 1.2]
    modes = np.stack([inside, across, along, both])[None]  # [1, 4, 20, 2]
    result = rater_feedback(modes, np.full((1, 4), 0.25), [[rater, beside]], [[9.0, 7.0]], np.array([11.0]))
    np.testing.assert_array_equal(result.is_fully_within_trust_region, [[True, False, False, False]])
    across, along = result.outside_directions()
    np.testing.assert_array_equal(across, [[False, True, False, True]])
    np.testing.assert_array_equal(along, [[False, False, True, True]])
    # Beyond the rater beside along its path only, it is "along": 10 m across the first one does not count.
    ahead_of_beside = beside.copy()
    ahead_of_beside[19, 0] += 8.0
    result = rater_feedback(ahead_of_beside[None, None], np.ones((1, 1)), [[rater, beside]], [[9.0, 7.0]],
                            np.array([11.0]))
    across, along = result.outside_directions()
    assert along[0, 0] and not across[0, 0]


def test_unscoreable_input_is_refused():
    rater = straight_rater(8.0)
    with pytest.raises(ValueError, match="2 of 3 frames have no rater"):
        rater_feedback_score(np.zeros((3, 1, 20, 2)), np.ones((3, 1)), [[rater], [], []],
                             [[9.0], [], []], np.zeros(3))
    with pytest.raises(ValueError, match=r"\[B, I, 20, 2\]"):
        rater_feedback_score(np.zeros((1, 1, 21, 2)), np.ones((1, 1)), [[rater]], [[9.0]], np.zeros(1))
    with pytest.raises(ValueError, match="placeholder"):
        pad_raters([[rater]], [[-1.0]])
    with pytest.raises(ValueError, match="different number"):
        pad_raters([[rater, rater]], [[9.0]])
    with pytest.raises(ValueError, match=r"not \(n, 2\) arrays, the first has shape \(40,\)"):
        pad_raters([[rater, rater.reshape(-1)]], [[9.0, 8.0]])  # flattened as Parquet stores it
    np.testing.assert_array_equal(rated_frames([[9.0], [], [1.0, 2.0]]), [True, False, True])


# --- ADE ------------------------------------------------------------------------------------------
def test_a_constant_offset_of_one_metre_is_an_ade_of_one():
    target = np.cumsum(np.random.default_rng(0).normal(size=(4, 20, 2)), axis=1)
    offset = target + np.array([0.6, 0.8])
    np.testing.assert_allclose(average_displacement_error(offset, target, 12), 1.0)
    np.testing.assert_allclose(average_displacement_error(offset, target, 20), 1.0)


def test_ade_averages_only_the_horizon():
    target = np.zeros((1, 20, 2))
    prediction = np.zeros((1, 20, 2))
    prediction[0, 12:, 0] = 8.0  # off only after 3 s
    assert average_displacement_error(prediction, target, 12)[0] == 0.0
    assert average_displacement_error(prediction, target, 20)[0] == pytest.approx(8.0 * 8 / 20)
    with pytest.raises(ValueError):
        average_displacement_error(prediction, target, 21)


def test_the_3s_and_5s_views_average_the_first_12_and_all_20_waypoints():
    # Waypoint t (1..20, at t / 4 s) is t metres off: ADE@3s = mean(1..12) = 6.5, ADE@5s = 10.5.
    target = np.zeros((1, 20, 2))
    prediction = np.zeros((1, 1, 20, 2))
    prediction[0, 0, :, 1] = np.arange(1, 21)
    log = ade_against_log(prediction, np.ones((1, 1)), target)
    for k in ("top1", "top5", "top10"):
        assert (log[f"ade_3s_{k}"][0], log[f"ade_5s_{k}"][0]) == (6.5, 10.5)
    rater = ade_against_raters(prediction, np.ones((1, 1)), np.zeros((1, 3, 20, 2)), np.full((1, 3), 5.0))
    assert (rater["ade_3s_rater"][0], rater["ade_5s_rater"][0]) == (6.5, 10.5)


def test_top1_and_top_k_pick_the_right_modes():
    target = np.zeros((1, 20, 2))
    offsets = np.array([5.0, 1.0, 3.0, 0.5, 2.0, 4.0])  # mode i is offsets[i] m off everywhere
    modes = np.zeros((1, 6, 20, 2))
    modes[0, :, :, 1] = offsets[:, None]
    probabilities = np.array([[0.3, 0.05, 0.25, 0.02, 0.2, 0.18]])  # order 0, 2, 4, 5, 1, 3
    assert ade_top1(modes, probabilities, target, 20)[0] == 5.0
    assert ade_top_k(modes, probabilities, target, 20, 3)[0] == 2.0  # best of modes 0, 2, 4
    assert ade_top_k(modes, probabilities, target, 20, 5)[0] == 1.0  # mode 3 is not in the top 5
    assert ade_top_k(modes, probabilities, target, 20, 10)[0] == 0.5  # K > I: all modes
    with pytest.raises(ValueError, match="k must be at least 1"):
        ade_top_k(modes, probabilities, target, 20, 0)
    table = ade_against_log(modes, probabilities, target)
    assert set(table) == {f"ade_{h}_{v}" for h in ("3s", "5s") for v in ("top1", "top5", "top10")}
    assert (table["ade_3s_top1"], table["ade_5s_top5"], table["ade_5s_top10"]) == (5.0, 1.0, 0.5)


def test_rater_ade_uses_the_highest_rated_rater():
    raters = [straight_rater(8.0, 0.2), straight_rater(8.0), straight_rater(8.0, -0.2)]
    prediction = straight_rater(8.0) + np.array([0.0, 1.0])
    modes = np.stack([prediction, straight_rater(8.0, np.pi)])[None]
    padded, scores = pad_raters([raters[:2] + [raters[2][:7]]], [[4.0, 9.0, 6.0]])
    assert ade_rater(modes, np.array([[0.9, 0.1]]), padded, scores, 20)[0] == pytest.approx(1.0)
    table = ade_against_raters(modes, np.array([[0.9, 0.1]]), padded, scores)
    assert table["ade_3s_rater"][0] == pytest.approx(1.0)
    assert table["ade_5s_rater"][0] == pytest.approx(1.0)
