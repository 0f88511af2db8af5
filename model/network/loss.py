"""The training loss of every variant: winner-takes-all over the K predicted trajectories."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def winner_takes_all_loss(trajectories: torch.Tensor, logits: torch.Tensor,
                          future: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """MTR-style multi-modal loss: (loss, {"regression", "classification"}), all scalars.

    trajectories [B, K, T, 2] and future [B, T, 2] in metres, logits [B, K].

    The winner of each frame is the mode with the smallest ADE to the logged future (mean over the
    T waypoints of the Euclidean distance). The regression term is the winner's ADE itself, i.e.
    the L2 *norm* per waypoint, not its square: it is the quantity the winner is chosen by and the
    metric reported, and unlike squared error a few frames far off (a turn the model cannot yet
    see) do not dominate the gradient. The classification term is the cross-entropy of the logits
    against the winner, which teaches the probabilities to rank the modes; with K = 1 there is
    nothing to rank and the loss is the regression alone.
    """
    ade = torch.linalg.vector_norm(trajectories - future[:, None], dim=-1).mean(-1)  # [B, K]
    winner = ade.argmin(dim=1)  # [B]
    regression = ade.gather(1, winner[:, None]).mean()
    if trajectories.shape[1] == 1:
        classification = torch.zeros((), device=trajectories.device)
    else:
        classification = F.cross_entropy(logits, winner)
    return regression + classification, {"regression": regression.detach(),
                                         "classification": classification.detach()}
