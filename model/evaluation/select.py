"""Which of a frame's K predicted modes is submitted: the leaderboard scores one trajectory per frame.

    argmax      the most probable mode (the paper's choice, the default)
    mbr         minimum Bayes risk: the mode whose expected RFS under the predicted distribution is highest
    consensus   the mode the most probability agrees with: inside whose trust regions the most lies
    calibrated  the most probable mode once each run's probabilities are calibrated (`fit_temperature`)
    learned     the mode the run's mode scorer (`train --mode-scorer`, model/network/scorer.py) scores
                highest: its prediction of each mode's RFS, learned on the training split against the
                logged future as a rater scored 10

The K modes may be one run's or an ensemble's, all its members' modes pooled (model/ensemble.py).

For `mbr` each of the K modes j is, with probability p_j, taken as the frame's one rater trajectory,
scored 10 (the best a rater gives); every candidate mode k is scored against it by the official RFS
(`metrics.padded_rater_feedback`: the same trust regions, speed scaling, decay and 4.0 floor), and

    expected[k] = sum_j p_j * RFS(mode k | rater = mode j)

is the score mode k would get if the truth were drawn from the model's own distribution. A mode
that the bulk of the probability agrees with wins over a more probable outlier. The frame's initial
speed scales the trust regions as it does for the real raters.

`consensus` asks only the trust region's yes or no of the same geometry: with each mode k standing
as the rater, the modes j fully inside its regions at both 3 s and 5 s
(`is_fully_within_trust_region`) are near it, and

    support[k] = sum_j p_j * [mode j inside mode k's trust regions]

counts the probability that agrees with mode k (its own included); the highest wins.

`calibrated` is the argmax of probabilities softmax(logits / T), T fitted per run on its own holdout
frames as the cross-entropy of the mode its training loss makes the winner (`fit_temperature`), so
that the pooled probabilities of an ensemble's members are comparable. The calibration happens where
the members predict (model/ensemble.py, `CALIBRATED_SELECTIONS`); the choice is then an argmax.

Every selection is called with the frame's trajectories, probabilities, initial speed and the mode
scorer's scores (None for a run without one), and reads those it needs.

Shapes: B frames, K modes, T = 20 waypoints.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from common.errors import UsageError
from model.evaluation.metrics import padded_rater_feedback
from wod_e2e.schema import BEST_RATER_SCORE

# Expected scores this close (out of 10) are ties, so that summing the same terms in another order
# cannot change the choice; a tie goes to the more probable mode, then to the first.
TIE_TOLERANCE = 1e-9


def _modes_as_raters(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray):
    """Yields (k, RaterFeedback of every mode with mode k as the frame's one rater, scored 10) for each
    of the K modes, every frame and candidate at once; arguments as `expected_rater_feedback`."""
    trajectories = np.asarray(trajectories, dtype=np.float64)
    if trajectories.ndim != 4:
        raise ValueError(f"trajectories must be [B, K, T, 2], got {trajectories.shape}")
    num_frames, num_modes = trajectories.shape[:2]
    rater_scores = np.full((num_frames, 1), BEST_RATER_SCORE)  # [B, 1]: each mode a rater giving it the best score
    for rater in range(num_modes):
        yield rater, padded_rater_feedback(trajectories, probabilities, trajectories[:, rater:rater + 1],
                                           rater_scores, initial_speed)


def expected_rater_feedback(trajectories: np.ndarray, probabilities: np.ndarray,
                            initial_speed: np.ndarray) -> np.ndarray:
    """[B, K] float64: each mode's probability-weighted RFS against the K modes as raters scored 10.

    trajectories: [B, K, T, 2] predicted waypoints in the t=0 ego frame; probabilities: [B, K], used as
    given (scaling a frame's probabilities does not change its choice); initial_speed: [B] m/s.
    """
    probabilities = np.asarray(probabilities, dtype=np.float64)
    expected = np.zeros(probabilities.shape)
    for rater, feedback in _modes_as_raters(trajectories, probabilities, initial_speed):
        expected += probabilities[:, rater:rater + 1] * feedback.mode_scores  # [B, 1] * [B, K]
    return expected


def consensus_support(trajectories: np.ndarray, probabilities: np.ndarray,
                      initial_speed: np.ndarray) -> np.ndarray:
    """[B, K] float64: each mode k's support, the summed probability of the modes fully inside its
    trust regions at 3 s and 5 s when it stands as the rater (itself included). Arguments as
    `expected_rater_feedback`."""
    probabilities = np.asarray(probabilities, dtype=np.float64)
    support = np.zeros(probabilities.shape)
    for rater, feedback in _modes_as_raters(trajectories, probabilities, initial_speed):
        support[:, rater] = (probabilities * feedback.is_fully_within_trust_region).sum(axis=1)  # [B]
    return support


def most_probable_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
                        mode_scores: np.ndarray | None = None) -> np.ndarray:
    """[B] int64 the mode with the highest of the probabilities [B, K] (the first on ties)."""
    return np.argmax(np.asarray(probabilities), axis=1)


def _highest(values: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
    """[B] int64 the mode with the highest of values [B, K]; ties (within TIE_TOLERANCE) go to the more
    probable mode, then to the first."""
    tied = values >= values.max(axis=1, keepdims=True) - TIE_TOLERANCE  # [B, K]
    return np.argmax(np.where(tied, np.asarray(probabilities, dtype=np.float64), -np.inf), axis=1)


def mbr_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
              mode_scores: np.ndarray | None = None) -> np.ndarray:
    """[B] int64 the mode with the highest `expected_rater_feedback`; ties (within TIE_TOLERANCE) go to
    the more probable mode, then to the first. Arguments as `expected_rater_feedback`."""
    return _highest(expected_rater_feedback(trajectories, probabilities, initial_speed), probabilities)


def consensus_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
                    mode_scores: np.ndarray | None = None) -> np.ndarray:
    """[B] int64 the mode with the highest `consensus_support`; ties as `mbr_modes`."""
    return _highest(consensus_support(trajectories, probabilities, initial_speed), probabilities)


def learned_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
                  mode_scores: np.ndarray | None = None) -> np.ndarray:
    """[B] int64 the mode with the highest of the mode scorer's scores [B, K], ties as `mbr_modes`'."""
    if mode_scores is None:
        raise ValueError("the learned selection ranks the modes by a mode scorer's scores, and none were given")
    return _highest(np.asarray(mode_scores, dtype=np.float64), probabilities)


# name -> (trajectories, probabilities, speed, mode scores) -> [B]; "calibrated" is the argmax of
# calibrated probabilities (CALIBRATED_SELECTIONS: whoever predicts calibrates them first).
SELECTIONS = {"argmax": most_probable_modes, "mbr": mbr_modes, "consensus": consensus_modes,
              "calibrated": most_probable_modes, "learned": learned_modes}
CALIBRATED_SELECTIONS = ("calibrated",)  # the selections whose probabilities are softmax(logits / T)
SCORED_SELECTIONS = ("learned",)  # those that need the run's mode scorer (`train --mode-scorer`)


def check_selection(selection: str, runs: Iterable) -> None:
    """Refuse in one line (UsageError) a selection that needs a mode scorer when one of the trained
    `runs` that would predict (model.predict.TrainedRun: its has_mode_scorer and checkpoint) has none:
    `score` and `submit` ask before they predict anything."""
    lacking = [run.checkpoint for run in runs if not run.has_mode_scorer]
    if selection in SCORED_SELECTIONS and lacking:
        raise UsageError(f"--select {selection} submits the mode a mode scorer scores highest, and {lacking[0]} has "
                         "none: train the run with --mode-scorer")


def select_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
                 selection: str, mode_scores: np.ndarray | None = None) -> np.ndarray:
    """[B] int64 the index of each frame's submitted mode by the named selection (SELECTIONS); mode_scores
    [B, K] the mode scorer's, where the run has one."""
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}: one of {', '.join(SELECTIONS)}")
    return SELECTIONS[selection](trajectories, probabilities, initial_speed, mode_scores)


# The temperatures `fit_temperature` searches: far beyond any a trained run needs, so that a bound
# is reached only where the cross-entropy keeps falling (a holdout whose winner is always the most
# probable mode: the sharper, the better, without end).
TEMPERATURE_RANGE = (1e-2, 1e2)
TEMPERATURE_BISECTIONS = 60  # halvings of log(1/T)'s interval: far below any difference that counts


def fit_temperature(logits: np.ndarray, winners: np.ndarray) -> float:
    """The temperature T minimising the mean cross-entropy of softmax(logits / T) [N, K] against the
    winner modes [N] (int): 1.0 with one mode (nothing to calibrate), within TEMPERATURE_RANGE.

    With beta = 1 / T the cross-entropy, mean over n of logsumexp(beta * z_n) - beta * z_n[w_n], is
    convex in beta, and its derivative, the mean of E_softmax(beta z_n)[z_n] - z_n[w_n], increases
    with it: the minimum is where the derivative crosses zero, found by bisection on log(beta).
    """
    logits = np.asarray(logits, dtype=np.float64)
    winners = np.asarray(winners, dtype=np.int64)
    if logits.ndim != 2 or winners.shape != logits.shape[:1] or not len(logits):
        raise ValueError(f"need logits [N, K] and winners [N], N > 0, got {logits.shape} and {winners.shape}")
    if logits.shape[1] == 1:
        return 1.0
    logits = logits - logits.max(axis=1, keepdims=True)  # [N, K]: the same softmax at every beta
    winning = logits[np.arange(len(logits)), winners]  # [N]

    def slope(log_beta: float) -> float:
        weights = np.exp(np.exp(log_beta) * logits)  # [N, K], the largest 1 in every row
        expected = (weights * logits).sum(axis=1) / weights.sum(axis=1)  # [N]
        return float((expected - winning).mean())

    low, high = np.log(1 / TEMPERATURE_RANGE[1]), np.log(1 / TEMPERATURE_RANGE[0])
    if slope(high) <= 0:  # still falling at the sharpest: the bound
        return TEMPERATURE_RANGE[0]
    if slope(low) >= 0:
        return TEMPERATURE_RANGE[1]
    for _ in range(TEMPERATURE_BISECTIONS):
        middle = (low + high) / 2
        low, high = (middle, high) if slope(middle) < 0 else (low, middle)
    return float(1 / np.exp((low + high) / 2))
