"""The training losses of every variant: winner-takes-all over the K predicted trajectories, the
error measured as ADE (the paper's) or in the Rater Feedback Score's trust regions (`train --loss`);
and the mode scorer's (`train --mode-scorer`, scorer.py): each mode's score against the logged
future as the one rater (`log_rater_feedback`, the metric's per-mode score in torch)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from wod_e2e.schema import (
    BEST_RATER_SCORE,
    HORIZON_3S_STEPS,
    HORIZON_5S_STEPS,
    MIN_SCORE_OUTSIDE_TRUST_REGION,
    PAST_COLUMNS,
    SCORE_DECAY,
    SPEED_SCALE_HIGH_MPS,
    SPEED_SCALE_LOW_MPS,
    SPEED_SCALE_MIN,
    STATE_HZ,
    TRUST_REGION_LATERAL_M,
    TRUST_REGION_LONGITUDINAL_RATIO,
)

RFS_STEPS = (HORIZON_3S_STEPS - 1, HORIZON_5S_STEPS - 1)  # the waypoints the score checks: 3 s and 5 s


def winner_takes_all_loss(trajectories: torch.Tensor, logits: torch.Tensor,
                          future: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """MTR-style multi-modal loss: (loss, {"regression", "classification", "winner"}), the loss and the
    first two scalars, "winner" [B] the index of each frame's winner mode.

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
    return _winner_takes_all(ade, logits)


def _winner_takes_all(errors: torch.Tensor, logits: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(loss, parts) from each mode's error [B, K]: the winner's error, plus the cross-entropy of the
    logits [B, K] against the winner where there is more than one mode; parts holds both terms and
    the winners [B] (what a run's probabilities are calibrated against, model/ensemble.py)."""
    winner = errors.argmin(dim=1)  # [B]
    regression = errors.gather(1, winner[:, None]).mean()
    if errors.shape[1] == 1:
        classification = torch.zeros((), device=errors.device)
    else:
        classification = F.cross_entropy(logits, winner)
    return regression + classification, {"regression": regression.detach(),
                                         "classification": classification.detach(), "winner": winner}

def trust_region_distances(trajectories: torch.Tensor, future: torch.Tensor,
                           initial_speed: torch.Tensor) -> torch.Tensor:
    """[B, K, T] how far each predicted waypoint is from the logged future's, in the Rater Feedback
    Score's own units: sqrt((lng / lng_tolerance)^2 + (lat / lat_tolerance)^2) of
    `trust_region_offsets`. So a metre sideways costs four along the path, as it does in the score.
    Arguments as `trust_region_offsets`."""
    along, across = trust_region_offsets(trajectories, future, initial_speed)
    return torch.sqrt(along.square() + across.square())


def log_rater_feedback(trajectories: torch.Tensor, future: torch.Tensor, initial_speed: torch.Tensor) -> torch.Tensor:
    """[B, K] each mode's Rater Feedback Score with the logged future as the frame's one rater, scored
    BEST_RATER_SCORE: the per-mode score of model.evaluation.metrics.padded_rater_feedback (its tests
    pin the two together), in torch, so that it runs where the network does. At the two waypoints the
    score checks, `trust_region_offsets`' tolerances are its thresholds: the normalised distance is
    the larger of the two offsets, the score decays SCORE_DECAY per tolerance beyond 1, the horizons
    are averaged, and a mode outside the region at either is floored at
    MIN_SCORE_OUTSIDE_TRUST_REGION. Arguments as `trust_region_offsets`."""
    along, across = trust_region_offsets(trajectories, future, initial_speed)
    checked = list(RFS_STEPS)
    normalised = torch.maximum(along[..., checked].abs(), across[..., checked].abs())  # [B, K, H]
    score = (BEST_RATER_SCORE * SCORE_DECAY ** (normalised - 1.0).clamp(min=0.0)).mean(-1)  # [B, K]
    inside = (normalised <= 1.0).all(-1)  # [B, K]: inside the log's region at both horizons
    return torch.where(inside, score, score.clamp(min=MIN_SCORE_OUTSIDE_TRUST_REGION))


def trust_region_offsets(trajectories: torch.Tensor, future: torch.Tensor,
                         initial_speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """([B, K, T], [B, K, T]) each predicted waypoint's offset from the logged future's, along and
    across the log's heading there, each over the Rater Feedback Score's tolerance at that time
    (signed: lng / lng_tolerance, lat / lat_tolerance).

    trajectories [B, K, T, 2] and future [B, T, 2] metres, initial_speed [B] m/s (the norm of the
    last past velocity). The heading at waypoint t is the log's displacement from t - 1 (from the
    origin at t = 0); where it does not move it keeps the last one, (1, 0) before any, as the score
    takes a rater's. The lateral tolerance is the score's 3 s one (1.0 m) up to 3 s, then linear to
    its 5 s one (1.8 m) at 5 s; the longitudinal one 4x that; both scaled by the initial speed as
    the score scales them.
    """
    steps = future.shape[1]
    previous = torch.cat([torch.zeros_like(future[:, :1]), future[:, :-1]], dim=1)
    displacement = future - previous  # [B, T, 2]
    moving = displacement.square().sum(-1) > 0  # [B, T]
    index = torch.arange(steps, device=future.device).expand_as(moving)
    last_move = torch.where(moving, index, -1).cummax(dim=1).values  # [B, T]: -1 before the first move
    heading = displacement.gather(1, last_move.clamp(min=0)[..., None].expand(-1, -1, 2))  # [B, T, 2]
    heading = torch.where(last_move[..., None] >= 0, heading, heading.new_tensor([1.0, 0.0]))
    lng = heading / heading.norm(dim=-1, keepdim=True)  # [B, T, 2]
    lat = torch.stack([-lng[..., 1], lng[..., 0]], dim=-1)  # [B, T, 2]: +90 degrees

    offset = trajectories - future[:, None]  # [B, K, T, 2]
    along = (offset * lng[:, None]).sum(-1)  # [B, K, T]
    across = (offset * lat[:, None]).sum(-1)
    seconds = torch.arange(1, steps + 1, device=future.device, dtype=future.dtype) / STATE_HZ  # [T]
    three, five = TRUST_REGION_LATERAL_M
    lateral = three + (five - three) * ((seconds - 3.0) / 2.0).clamp(0.0, 1.0)  # [T] m
    speed_scale = (SPEED_SCALE_MIN + (1 - SPEED_SCALE_MIN) * (initial_speed - SPEED_SCALE_LOW_MPS)
                   / (SPEED_SCALE_HIGH_MPS - SPEED_SCALE_LOW_MPS)).clamp(SPEED_SCALE_MIN, 1.0)  # [B]
    lat_tolerance = speed_scale[:, None, None] * lateral  # [B, 1, T]
    lng_tolerance = TRUST_REGION_LONGITUDINAL_RATIO * lat_tolerance
    return along / lng_tolerance, across / lat_tolerance


def trust_region_loss(trajectories: torch.Tensor, logits: torch.Tensor, future: torch.Tensor,
                      initial_speed: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """`winner_takes_all_loss` measured as the score measures: each mode's mean over the waypoints of
    `trust_region_distances`, the winner the mode lowest in it, the regression term the winner's,
    and the same cross-entropy of the logits against it. Arguments as `trust_region_distances`."""
    distance = trust_region_distances(trajectories, future, initial_speed).mean(-1)  # [B, K]
    return _winner_takes_all(distance, logits)


LOSSES = ("ade", "trust-region")  # `train --loss`


def training_loss(name: str, trajectories: torch.Tensor, logits: torch.Tensor, future: torch.Tensor,
                  past: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss `name` (LOSSES) of a batch: trajectories [B, K, T, 2], logits [B, K], future [B, T, 2]
    metres, past [B, 16, 6] (its last velocity is the initial speed the trust regions scale with)."""
    if name == "ade":
        return winner_takes_all_loss(trajectories, logits, future)
    return trust_region_loss(trajectories, logits, future, initial_speed(past))


def mode_scorer_loss(scores: torch.Tensor, trajectories: torch.Tensor, future: torch.Tensor,
                     past: torch.Tensor) -> torch.Tensor:
    """The mode scorer's loss, a scalar: the mean squared error, in units of BEST_RATER_SCORE, of its
    scores [B, K] against each mode's `log_rater_feedback`. trajectories [B, K, T, 2] (the planner's,
    detached here: the target teaches the planner nothing), future [B, T, 2] metres, past [B, 16, 6]."""
    target = log_rater_feedback(trajectories.detach(), future, initial_speed(past))  # [B, K]
    return ((scores - target) / BEST_RATER_SCORE).square().mean()


def initial_speed(past: torch.Tensor) -> torch.Tensor:
    """[B] m/s: the norm of the last past velocity of past [B, 16, 6], which the trust regions scale with."""
    velocity = past[:, -1, PAST_COLUMNS.index("vx"):PAST_COLUMNS.index("vy") + 1]  # [B, 2]
    return velocity.norm(dim=-1)
