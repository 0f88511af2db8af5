"""The mode scorer (`train --mode-scorer`): each predicted mode's expected Rater Feedback Score, for
`score --select learned` and `submit --select learned` (model/evaluation/select.py) to submit the
mode it scores highest instead of the most probable one.

It reads, for each of the K modes, what the decoder's heads read to make it (the decoder block's
output, decoder.py: one vector shared by the K modes with the intent decoder, one per mode with the
mode queries), the mode's normalised waypoints and its log-probability, all DETACHED: its loss
(loss.py's `mode_scorer_loss`, the mode's score against the logged future as the frame's one rater
scored 10) reaches no weight of the planner, so the planner trains exactly as without it. It has no
dropout, which would draw from the RNG that the planner's dropout draws from, and MTRVP creates it
after every other part, so that the planner's initial weights are the same too.

Shapes: B frames, K modes, T = 20 waypoints, e = d_decoder.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from wod_e2e.schema import BEST_RATER_SCORE, FUTURE_STEPS

if TYPE_CHECKING:
    from model.network.mtrvp import ModelConfig


class ModeScorer(nn.Module):
    """An MLP over each mode's [decoder features, waypoints, log-probability] -> its score out of 10."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        e = config.d_decoder
        self.mlp = nn.Sequential(nn.Linear(e + FUTURE_STEPS * 2 + 1, e), nn.GELU(), nn.Linear(e, e), nn.GELU(),
                                 nn.Linear(e, 1))

    def forward(self, features: torch.Tensor, trajectories: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """features [B, K, e], normalised trajectories [B, K, T, 2] and logits [B, K], all float32, the
        decoder's -> each mode's predicted score [B, K], out of BEST_RATER_SCORE (the loss's units)."""
        x = torch.cat([features.detach(), trajectories.detach().flatten(2),
                       logits.detach().log_softmax(dim=-1)[..., None]], dim=-1)  # [B, K, e + 2T + 1]
        # float32, as the decoder's heads: its targets differ by less than bf16 resolves near 10
        with torch.autocast(x.device.type, enabled=False):
            return BEST_RATER_SCORE * self.mlp(x.float()).squeeze(-1)
