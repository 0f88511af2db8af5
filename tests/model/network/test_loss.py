"""Winner-takes-all, the training loss."""

from __future__ import annotations

import math

import pytest
import torch

from model.network.loss import winner_takes_all_loss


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
