"""Which of a frame's K predicted modes is submitted: the leaderboard scores one trajectory per frame.

    argmax  the most probable mode (the paper's choice, the default)
    mbr     minimum Bayes risk: the mode whose expected RFS under the predicted distribution is highest

For `mbr` each of the K modes j is, with probability p_j, taken as the frame's one rater trajectory,
scored 10 (the best a rater gives); every candidate mode k is scored against it by the official RFS
(`metrics.padded_rater_feedback`: the same trust regions, speed scaling, decay and 4.0 floor), and

    expected[k] = sum_j p_j * RFS(mode k | rater = mode j)

is the score mode k would get if the truth were drawn from the model's own distribution. A mode
that the bulk of the probability agrees with wins over a more probable outlier. The frame's initial
speed scales the trust regions as it does for the real raters.

Shapes: B frames, K modes, T = 20 waypoints.
"""

from __future__ import annotations

import numpy as np

from model.evaluation.metrics import padded_rater_feedback

MBR_RATER_SCORE = 10.0  # each mode stands for a rater who would give it the best score
# Expected scores this close (out of 10) are ties, so that summing the same terms in another order
# cannot change the choice; a tie goes to the more probable mode, then to the first.
TIE_TOLERANCE = 1e-9


def expected_rater_feedback(trajectories: np.ndarray, probabilities: np.ndarray,
                            initial_speed: np.ndarray) -> np.ndarray:
    """[B, K] float64: each mode's probability-weighted RFS against the K modes as raters scored 10.

    trajectories: [B, K, T, 2] predicted waypoints in the t=0 ego frame; probabilities: [B, K], used as
    given (scaling a frame's probabilities does not change its choice); initial_speed: [B] m/s.
    """
    trajectories = np.asarray(trajectories, dtype=np.float64)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    if trajectories.ndim != 4:
        raise ValueError(f"trajectories must be [B, K, T, 2], got {trajectories.shape}")
    num_frames, num_modes = trajectories.shape[:2]
    rater_scores = np.full((num_frames, 1), MBR_RATER_SCORE)  # [B, 1]
    expected = np.zeros((num_frames, num_modes))
    for rater in range(num_modes):  # one call per rater mode, every frame and candidate at once
        feedback = padded_rater_feedback(trajectories, probabilities, trajectories[:, rater:rater + 1],
                                         rater_scores, initial_speed)
        expected += probabilities[:, rater:rater + 1] * feedback.mode_scores  # [B, 1] * [B, K]
    return expected


def most_probable_modes(trajectories: np.ndarray, probabilities: np.ndarray,
                        initial_speed: np.ndarray) -> np.ndarray:
    """[B] int64 the mode with the highest of the probabilities [B, K] (the first on ties)."""
    return np.argmax(np.asarray(probabilities), axis=1)


def mbr_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray) -> np.ndarray:
    """[B] int64 the mode with the highest `expected_rater_feedback`; ties (within TIE_TOLERANCE) go to
    the more probable mode, then to the first. Arguments as `expected_rater_feedback`."""
    expected = expected_rater_feedback(trajectories, probabilities, initial_speed)  # [B, K]
    tied = expected >= expected.max(axis=1, keepdims=True) - TIE_TOLERANCE  # [B, K]
    return np.argmax(np.where(tied, np.asarray(probabilities, dtype=np.float64), -np.inf), axis=1)


SELECTIONS = {"argmax": most_probable_modes, "mbr": mbr_modes}  # name -> (trajectories, probabilities, speed) -> [B]


def select_modes(trajectories: np.ndarray, probabilities: np.ndarray, initial_speed: np.ndarray,
                 selection: str) -> np.ndarray:
    """[B] int64 the index of each frame's submitted mode by the named selection (SELECTIONS)."""
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}: one of {', '.join(SELECTIONS)}")
    return SELECTIONS[selection](trajectories, probabilities, initial_speed)
