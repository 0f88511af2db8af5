"""Winner-takes-all, the training loss: over ADE, and over the score's trust regions; the mode scorer's
target and loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.evaluation.metrics import padded_rater_feedback
from model.network.loss import (
    log_rater_feedback,
    mode_scorer_loss,
    trust_region_distances,
    trust_region_loss,
    winner_takes_all_loss,
)
from tests.support.rfs_reference import random_rater


def test_winner_takes_all_picks_the_closest_mode_by_ade():
    steps = torch.arange(1, 21, dtype=torch.float32)
    future = torch.stack([steps, torch.zeros(20)], dim=-1)[None].repeat(2, 1, 1)  # [2, 20, 2]
    offsets = torch.tensor([[0.0, 3.0], [0.6, 0.8], [2.0, 0.0]])  # per mode: ADE 3, 1, 2
    trajectories = future[:, None] + offsets[None, :, None, :]  # [2, 3, 20, 2]
    trajectories[1, 2] = future[1]  # frame 1: mode 2 is exact (ADE 0) and wins
    logits = torch.tensor([[0.0, math.log(2.0), 0.0], [0.0, 0.0, 0.0]])
    loss, parts = winner_takes_all_loss(trajectories, logits, future)
    # Frame 0: winner mode 1, ADE 1, p = 2/4; frame 1: winner mode 2, ADE 0, p = 1/3.
    assert parts["regression"].item() == pytest.approx((1.0 + 0.0) / 2)
    assert parts["classification"].item() == pytest.approx((math.log(2.0) + math.log(3.0)) / 2)
    assert loss.item() == pytest.approx(0.5 + (math.log(2.0) + math.log(3.0)) / 2)


def test_single_mode_loss_is_regression_only():
    future = torch.zeros(2, 20, 2)
    trajectories = torch.zeros(2, 1, 20, 2)
    trajectories[:, 0, :, 1] = 1.5  # 1.5 m off at every waypoint
    loss, parts = winner_takes_all_loss(trajectories, torch.randn(2, 1), future)
    assert loss.item() == pytest.approx(1.5) and parts["classification"].item() == 0.0


def test_only_the_winner_is_regressed():
    future = torch.zeros(1, 20, 2)
    trajectories = torch.stack([torch.full((20, 2), 1.0), torch.full((20, 2), 5.0)])[None].requires_grad_()
    loss, _ = winner_takes_all_loss(trajectories, torch.zeros(1, 2), future)
    loss.backward()
    assert trajectories.grad[0, 0].abs().sum() > 0
    assert trajectories.grad[0, 1].abs().sum() == 0


def _straight_future(speed: float, heading: float = 0.0) -> torch.Tensor:
    """[1, 20, 2] a log driving at `speed` m/s along `heading` radians."""
    seconds = torch.arange(1, 21, dtype=torch.float64) / 4
    direction = torch.tensor([math.cos(heading), math.sin(heading)], dtype=torch.float64)
    return (speed * seconds[:, None] * direction)[None]


def test_trust_region_distances_are_the_offsets_over_the_scores_tolerances_by_hand():
    future = _straight_future(10.0, heading=math.pi / 2)  # driving along +y: lateral is -x
    across = future[:, None] + torch.tensor([-1.0, 0.0], dtype=torch.float64)  # 1 m to its left
    along = future[:, None] + torch.tensor([0.0, 1.0], dtype=torch.float64)  # 1 m ahead
    speed = torch.tensor([10.0], dtype=torch.float64)
    scale = 0.5 + 0.5 * (10.0 - 1.4) / (11.0 - 1.4)  # the score's speed scaling at 10 m/s
    seconds = torch.arange(1, 21, dtype=torch.float64) / 4
    lateral = torch.where(seconds <= 3, 1.0, 1.0 + 0.8 * (seconds - 3) / 2) * scale  # 1.0 m to 3 s, 1.8 m at 5 s
    torch.testing.assert_close(trust_region_distances(across, future, speed)[0, 0], 1.0 / lateral)
    torch.testing.assert_close(trust_region_distances(along, future, speed)[0, 0], 1.0 / (4 * lateral))
    both = future[:, None] + torch.tensor([-3.0, 4.0], dtype=torch.float64)
    torch.testing.assert_close(trust_region_distances(both, future, speed)[0, 0],
                               torch.sqrt((4.0 / (4 * lateral)) ** 2 + (3.0 / lateral) ** 2))


def test_a_log_standing_still_is_headed_along_x_and_slow_speeds_shrink_the_tolerances():
    still = torch.zeros(1, 20, 2, dtype=torch.float64)
    sideways = still[:, None] + torch.tensor([0.0, 1.0], dtype=torch.float64)
    slow, fast = (trust_region_distances(sideways, still, torch.tensor([speed], dtype=torch.float64))
                  for speed in (0.0, 20.0))
    torch.testing.assert_close(slow, 2 * fast)  # half the tolerance below 1.4 m/s, full above 11
    torch.testing.assert_close(fast[0, 0, :12], torch.ones(12, dtype=torch.float64))  # 1 m over 1.0 m


def test_the_trust_region_winner_is_the_mode_the_score_prefers_where_ade_prefers_another():
    future = _straight_future(10.0)
    modes = torch.cat([future[:, None] + torch.tensor([2.0, 0.0], dtype=torch.float64),  # 2 m ahead
                       future[:, None] + torch.tensor([0.0, 0.8], dtype=torch.float64)], dim=1)  # 0.8 m aside
    logits = torch.zeros(1, 2, dtype=torch.float64)
    ade_loss, _ = winner_takes_all_loss(modes, logits, future)
    trust_loss, parts = trust_region_loss(modes, logits, future, torch.tensor([10.0], dtype=torch.float64))
    assert ade_loss.item() == pytest.approx(0.8 + math.log(2))  # ADE's winner: the one aside
    distances = trust_region_distances(modes, future, torch.tensor([10.0], dtype=torch.float64)).mean(-1)
    assert distances[0, 0] < distances[0, 1]  # the score's: the one ahead
    assert parts["regression"].item() == pytest.approx(distances[0, 0].item())


def _metric_mode_scores(trajectories: torch.Tensor, future: torch.Tensor, speed: torch.Tensor) -> np.ndarray:
    """[B, K] the metric's per-mode scores with the log as the one rater, scored 10 (numpy, float64)."""
    log_as_rater = np.full((len(future), 1), 10.0)
    return padded_rater_feedback(trajectories.numpy(), np.ones(trajectories.shape[:2]), future[:, None].numpy(),
                                 log_as_rater, speed.numpy()).mode_scores


def test_the_scorers_target_is_the_metrics_per_mode_score_on_hand_built_frames():
    future = _straight_future(10.0, heading=math.pi / 2)  # along +y at 10 m/s: lateral is -x
    scale = 0.5 + 0.5 * (10.0 - 1.4) / (11.0 - 1.4)  # the tolerances' speed scaling, lateral 1.0 / 1.8 m times it
    offsets = torch.tensor([[0.0, 0.0],  # on the log: inside both regions, 10
                            [-0.5 * scale, 0.0],  # half a 3 s tolerance aside: inside both, 10
                            [-1.5 * scale, 0.0],  # 1.5 at 3 s, 1.5 / 1.8 at 5 s: the 3 s score decays
                            [0.0, 16.0 * scale],  # 4 tolerances ahead at 3 s (16 / 4), 16 / 7.2 at 5 s: floored
                            [-40.0, 0.0]], dtype=torch.float64)  # far off: floored at 4
    modes = future[:, None] + offsets[None, :, None, :]  # [1, 5, 20, 2]
    speed = torch.tensor([10.0], dtype=torch.float64)
    expected = [10.0, 10.0, (10.0 * 0.1 ** 0.5 + 10.0) / 2,
                max(4.0, (10.0 * 0.1 ** 3.0 + 10.0 * 0.1 ** (16.0 / 7.2 - 1.0)) / 2), 4.0]
    torch.testing.assert_close(log_rater_feedback(modes, future, speed)[0], torch.tensor(expected, dtype=torch.float64))
    np.testing.assert_allclose(_metric_mode_scores(modes, future, speed)[0], expected, rtol=1e-12)
    # A log that stands still is headed along +x, and below 1.4 m/s the tolerances halve.
    still = torch.zeros(1, 20, 2, dtype=torch.float64)
    aside = still[:, None] + torch.tensor([[0.0, 0.75], [0.75, 0.0]], dtype=torch.float64)[None, :, None, :]
    slow = log_rater_feedback(aside, still, torch.tensor([0.0], dtype=torch.float64))[0]
    # 0.75 m across is 1.5 tolerances at 3 s (0.5 m there) and 0.75 / 0.9 at 5 s; 0.75 m along is inside both
    torch.testing.assert_close(slow, torch.tensor([(10.0 * 0.1 ** 0.5 + 10.0) / 2, 10.0], dtype=torch.float64))
    np.testing.assert_allclose(_metric_mode_scores(aside, still, torch.zeros(1, dtype=torch.float64))[0],
                               slow.numpy(), rtol=1e-12)


def test_the_scorers_target_is_pinned_to_the_metric_on_random_frames():
    rng = np.random.default_rng(11)
    frames, modes = 64, 6
    # logs moving, standing still, stopping or starting midway (20 points, as the log always has)
    future = torch.from_numpy(np.stack([random_rater(rng, 20) for _ in range(frames)]))  # [B, 20, 2]
    spread = torch.from_numpy(rng.choice([0.1, 0.5, 1.0, 3.0], size=(frames, modes, 1, 1)))
    trajectories = future[:, None] + torch.from_numpy(rng.normal(0, 1, (frames, modes, 20, 2))) * spread
    speed = torch.from_numpy(rng.uniform(0, 16, frames))
    speed[:4] = torch.tensor([0.0, 1.4, 11.0, 25.0], dtype=torch.float64)
    expected = _metric_mode_scores(trajectories, future, speed)
    assert (expected == 10.0).any() and (expected == 4.0).any() and ((expected > 4) & (expected < 10)).any()
    np.testing.assert_allclose(log_rater_feedback(trajectories, future, speed).numpy(), expected, rtol=1e-9)
    # in float32, as training computes it: the same up to float32 rounding
    single = log_rater_feedback(trajectories.float(), future.float(), speed.float()).numpy()
    np.testing.assert_allclose(single, expected, rtol=0, atol=1e-3)


def test_the_scorers_loss_is_its_squared_error_in_tenths_and_reaches_no_trajectory():
    future = _straight_future(10.0).float()
    trajectories = (future[:, None] + torch.tensor([[0.0, 0.0], [0.0, 40.0]])[None, :, None, :]).requires_grad_()
    past = torch.zeros(1, 16, 6)
    past[:, -1, 2] = 10.0  # vx: the initial speed
    scores = torch.tensor([[9.0, 6.0]], requires_grad=True)  # targets 10 and 4
    loss = mode_scorer_loss(scores, trajectories, future, past)
    assert loss.item() == pytest.approx((0.1 ** 2 + 0.2 ** 2) / 2)
    loss.backward()
    assert trajectories.grad is None and scores.grad.abs().sum() > 0
