"""Winner-takes-all, the training loss: over ADE, and over the score's trust regions."""

from __future__ import annotations

import math

import pytest
import torch

from model.network.loss import trust_region_distances, trust_region_loss, winner_takes_all_loss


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
