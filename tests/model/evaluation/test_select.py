from types import SimpleNamespace

import numpy as np
import pytest

from common.errors import UsageError
from model.evaluation.select import (
    SELECTIONS,
    TEMPERATURE_RANGE,
    check_selection,
    consensus_modes,
    consensus_support,
    expected_rater_feedback,
    fit_temperature,
    mbr_modes,
    select_modes,
)
from tests.support.rfs_reference import TIMES, random_frames, reference_rfs


def _straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    """[20, 2] driving along +x at `speed`, `lateral` metres to the left."""
    return np.stack([speed * TIMES, np.full_like(TIMES, lateral)], axis=1)


def _reference_expected(modes, probabilities, speed):
    """One frame, by the metric tests' scalar reference: each mode against every mode as a rater scored 10."""
    return [sum(p * reference_rfs([candidate], [1.0], [rater], [10.0], speed)
                for rater, p in zip(modes, probabilities)) for candidate in modes]


def test_the_expected_score_is_the_official_rfs_against_each_mode_as_a_rater():
    rng = np.random.default_rng(5)
    predictions, probabilities, _, _, speeds = random_frames(rng, 24, 5)  # speeds include 0, 1.4, 11, 25
    expected = expected_rater_feedback(predictions, probabilities, speeds)
    assert expected.shape == (24, 5)
    for b in range(24):
        np.testing.assert_allclose(expected[b], _reference_expected(predictions[b], probabilities[b], speeds[b]),
                                   rtol=1e-9)
    # The choice is the best of the reference's expectations, frame by frame, the more probable of equals.
    best = []
    for b in range(24):
        reference = np.array(_reference_expected(predictions[b], probabilities[b], speeds[b]))
        best.append(max(np.flatnonzero(reference > reference.max() - 1e-9), key=lambda k: probabilities[b, k]))
    np.testing.assert_array_equal(mbr_modes(predictions, probabilities, speeds), best)


def test_the_bulk_of_the_probability_beats_a_more_probable_outlier():
    outlier = _straight(10.0, lateral=20.0)
    # The middle mode is inside both neighbours' regions (0.95 m wide at 3 s at this speed); they,
    # 1.3 m apart, are not inside each other's.
    bulk = [_straight(10.0, lateral=offset) for offset in (-0.7, 0.0, 0.6)]
    modes = np.stack([outlier, *bulk])[None]  # [1, 4, 20, 2]
    probabilities = np.array([[0.4, 0.2, 0.2, 0.2]])
    speed = np.array([10.0])
    assert select_modes(modes, probabilities, speed, "argmax").tolist() == [0]
    # The outlier expects 0.4 * 10 + 0.6 * 4.0 (floored against the bulk); the middle of the bulk
    # scores 10 against itself and its two neighbours and 4.0 against the outlier.
    assert select_modes(modes, probabilities, speed, "mbr").tolist() == [2]
    expected = expected_rater_feedback(modes, probabilities, speed)[0]
    assert expected[0] == pytest.approx(0.4 * 10.0 + 0.6 * 4.0)
    assert expected[2] == pytest.approx(0.6 * 10.0 + 0.4 * 4.0)
    assert expected[2] > expected[1] > expected[0] and expected[2] > expected[3] > expected[0]


def test_the_initial_speed_scales_the_trust_regions():
    # Two modes 0.8 m apart: at 11 m/s the lateral half-widths (1.0 m at 3 s, 1.8 m at 5 s) cover the
    # offset; standing still they halve, and at 3 s it is 1.6 half-widths away: 10 * 0.1 ** 0.6 there.
    modes = np.stack([_straight(10.0, 0.0), _straight(10.0, 0.8)])[None]
    probabilities = np.array([[0.5, 0.5]])
    fast = expected_rater_feedback(modes, probabilities, np.array([11.0]))[0]
    slow = expected_rater_feedback(modes, probabilities, np.array([0.0]))[0]
    assert fast[0] == pytest.approx(0.5 * 10.0 + 0.5 * 10.0)  # 0.8 m inside 1.0 m and 1.8 m
    assert slow[0] == pytest.approx(0.5 * 10.0 + 0.5 * (10.0 * 0.1 ** 0.6 + 10.0) / 2)


def test_ties_go_to_the_more_probable_mode_then_to_the_first():
    same = np.stack([_straight(10.0)] * 3)  # three identical modes: equal expected scores
    frames = np.stack([same, same])  # [2, 3, 20, 2]
    probabilities = np.array([[0.2, 0.5, 0.3], [1 / 3, 1 / 3, 1 / 3]])
    expected = expected_rater_feedback(frames, probabilities, np.array([10.0, 10.0]))
    np.testing.assert_allclose(expected, 10.0)
    assert mbr_modes(frames, probabilities, np.array([10.0, 10.0])).tolist() == [1, 0]
    # Symmetric camps: the two outer modes tie exactly; the first of them is taken, every time.
    camps = np.stack([_straight(10.0, -30.0), _straight(10.0, 30.0)])[None]
    choices = {int(mbr_modes(camps, np.array([[0.5, 0.5]]), np.array([10.0]))[0]) for _ in range(3)}
    assert choices == {0}


def test_frames_are_chosen_independently_of_each_other():
    rng = np.random.default_rng(8)
    predictions, probabilities, _, _, speeds = random_frames(rng, 12, 4)
    together = mbr_modes(predictions, probabilities, speeds)
    alone = [int(mbr_modes(predictions[b:b + 1], probabilities[b:b + 1], speeds[b:b + 1])[0]) for b in range(12)]
    assert together.tolist() == alone


def test_an_unknown_selection_is_refused():
    with pytest.raises(ValueError, match="unknown selection 'median': one of argmax, mbr"):
        select_modes(np.zeros((1, 1, 20, 2)), np.ones((1, 1)), np.zeros(1), "median")


def _reference_support(modes, probabilities, speed):
    """One frame, by the metric tests' scalar reference: a mode is inside rater k's trust regions at
    both horizons exactly where it scores the full 10 against k alone."""
    inside = [[reference_rfs([mode], [1.0], [rater], [10.0], speed) > 10.0 - 1e-12 for mode in modes]
              for rater in modes]
    return [sum(p for p, near in zip(probabilities, row) if near) for row in inside]


def test_consensus_support_is_the_probability_inside_each_modes_trust_regions():
    rng = np.random.default_rng(6)
    predictions, probabilities, _, _, speeds = random_frames(rng, 24, 5)
    # Near copies of mode 0 in half the frames, so that some modes are inside others' regions.
    predictions[::2, 1:3] = predictions[::2, :1] + rng.normal(0, 0.3, size=(12, 2, 20, 2))
    support = consensus_support(predictions, probabilities, speeds)
    reference = np.array([_reference_support(predictions[b], probabilities[b], speeds[b]) for b in range(24)])
    np.testing.assert_allclose(support, reference, rtol=1e-12)
    assert (support > probabilities + 1e-6).any()  # some modes have company, or nothing was tested
    assert (support >= probabilities - 1e-12).all()  # a mode is always inside its own regions


def test_consensus_takes_the_mode_most_of_the_probability_agrees_with_over_a_more_probable_outlier():
    outlier = _straight(10.0, lateral=20.0)
    bulk = [_straight(10.0, lateral=offset) for offset in (-0.7, 0.0, 0.6)]  # as in the MBR test above
    modes = np.stack([outlier, *bulk])[None]  # [1, 4, 20, 2]
    probabilities = np.array([[0.4, 0.2, 0.2, 0.2]])
    speed = np.array([10.0])
    # The middle mode's regions hold the whole bulk (0.6); each neighbour's itself and the middle (0.4),
    # as do the outlier's only itself (0.4).
    np.testing.assert_allclose(consensus_support(modes, probabilities, speed), [[0.4, 0.4, 0.6, 0.4]])
    assert select_modes(modes, probabilities, speed, "consensus").tolist() == [2]
    assert select_modes(modes, probabilities, speed, "argmax").tolist() == [0]
    # Without the middle mode nothing agrees with anything: each mode's support is its own
    # probability, and the most probable (the outlier) wins.
    alone = modes[:, [0, 1, 3]]
    assert select_modes(alone, np.array([[0.4, 0.3, 0.3]]), speed, "consensus").tolist() == [0]


def test_consensus_ties_go_to_the_more_probable_mode_then_to_the_first():
    same = np.stack([_straight(10.0)] * 3)  # three identical modes: each holds all the probability
    probabilities = np.array([[0.2, 0.5, 0.3], [1 / 3, 1 / 3, 1 / 3]])
    assert consensus_modes(np.stack([same, same]), probabilities, np.array([10.0, 10.0])).tolist() == [1, 0]


def test_one_mode_is_the_only_choice_of_every_selection():
    modes = np.stack([_straight(3.0, 1.0), _straight(8.0)])[:, None]  # two frames of one mode
    for selection in SELECTIONS:
        assert select_modes(modes, np.ones((2, 1)), np.array([3.0, 8.0]), selection, np.ones((2, 1))).tolist() == [0, 0]


def _sampled_winners(rng, logits: np.ndarray, temperature: float) -> np.ndarray:
    """[N] winners drawn from softmax(logits / temperature): a run whose probabilities are that."""
    scaled = logits / temperature
    probabilities = np.exp(scaled - scaled.max(axis=1, keepdims=True))
    probabilities /= probabilities.sum(axis=1, keepdims=True)
    return (probabilities.cumsum(axis=1) > rng.random((len(logits), 1))).argmax(axis=1)


@pytest.mark.parametrize("temperature", [0.5, 1.0, 2.5])
def test_calibration_recovers_the_temperature_the_winners_were_drawn_with(temperature):
    rng = np.random.default_rng(3)
    logits = rng.normal(0.0, 3.0, size=(20_000, 6))
    winners = _sampled_winners(rng, logits, temperature)
    fitted = fit_temperature(logits, winners)
    assert fitted == pytest.approx(temperature, rel=0.05)

    def cross_entropy(t: float) -> float:  # of the winners under softmax(logits / t)
        scaled = logits / t
        top = scaled.max(axis=1)
        log_sum = top + np.log(np.exp(scaled - top[:, None]).sum(axis=1))
        return float((log_sum - scaled[np.arange(len(logits)), winners]).mean())

    # The fit minimises the winners' cross-entropy: a little sharper or flatter is worse.
    assert cross_entropy(fitted) < min(cross_entropy(fitted * 1.02), cross_entropy(fitted / 1.02))


def test_calibration_of_one_mode_or_of_always_right_logits():
    assert fit_temperature(np.zeros((4, 1)), np.zeros(4, dtype=int)) == 1.0  # nothing to rank
    logits = np.random.default_rng(4).normal(size=(50, 3))
    # Winners always the most probable: the sharper, the better, down to the bound.
    assert fit_temperature(logits, logits.argmax(axis=1)) == TEMPERATURE_RANGE[0]
    with pytest.raises(ValueError, match="need logits"):
        fit_temperature(np.zeros((0, 3)), np.zeros(0, dtype=int))


def test_learned_submits_the_mode_the_scorer_scores_highest_whatever_the_probabilities():
    rng = np.random.default_rng(3)
    predictions, probabilities, _, _, speeds = random_frames(rng, 12, 5)
    scores = rng.uniform(4, 10, (12, 5)).astype(np.float32)  # as the scorer gives them
    chosen = select_modes(predictions, probabilities, speeds, "learned", scores)
    np.testing.assert_array_equal(chosen, scores.argmax(1))
    assert (chosen != probabilities.argmax(1)).any()  # so the scores, not the probabilities, chose
    # the scores alone: moving the modes or their probabilities changes nothing
    np.testing.assert_array_equal(select_modes(-predictions, probabilities[:, ::-1], speeds, "learned", scores), chosen)
    # equal scores go to the more probable mode, then to the first
    tied = np.array([[7.0, 9.0, 9.0, 9.0]] * 2)
    assert select_modes(predictions[:2, :4], np.array([[0.1, 0.2, 0.4, 0.3], [0.25] * 4]), speeds[:2], "learned",
                        tied).tolist() == [2, 1]


def test_learned_is_refused_without_a_mode_scorer_and_the_others_need_none():
    plain = SimpleNamespace(has_mode_scorer=False, checkpoint="runs/plain/checkpoints/best.pt")
    scored = SimpleNamespace(has_mode_scorer=True, checkpoint="runs/scored/checkpoints/best.pt")
    with pytest.raises(UsageError, match=r"^--select learned .* runs/plain/checkpoints/best.pt has none: train the run "
                                         r"with --mode-scorer$"):
        check_selection("learned", [scored, plain])  # an ensemble: every member needs one
    check_selection("learned", [scored, scored])
    for selection in ("argmax", "mbr"):
        check_selection(selection, [plain])
    with pytest.raises(ValueError, match="mode scorer's scores"):
        select_modes(np.zeros((1, 2, 20, 2)), np.full((1, 2), 0.5), np.zeros(1), "learned")
