"""The training part's statistics, which the network applies to its inputs and its output.

Inputs are raw cache values: past states in metres, float16 embeddings and image tokens. The
training part's `Normalization` is applied inside the network, on the device, and the waypoint head
predicts normalised waypoints that are mapped back there too, so the model's output is metres in
the t=0 ego frame and nothing else in the project (de)normalises.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn


@dataclasses.dataclass
class Normalization:
    """Per-feature means and standard deviations of the training part, which the model applies.

    The model sees (x - mean) / std for the past states and each embedding, and predicts future
    waypoints in those units for the future; a std too small to divide by is stored as 1.
    """

    past_mean: torch.Tensor  # [6] over all frames and steps: x, y, vx, vy, ax, ay
    past_std: torch.Tensor  # [6]
    future_mean: torch.Tensor  # [20, 2] per waypoint: late waypoints spread far more than early ones
    future_std: torch.Tensor  # [20, 2]
    embedding_mean: dict[str, torch.Tensor]  # encoder -> [D] per dimension
    embedding_std: dict[str, torch.Tensor]  # encoder -> [D]
    # encoder -> [T, C] per token and dimension: a token's place in the grid sets its statistics
    token_mean: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    token_std: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    # encoder -> [T', C] the same, of its side-camera tokens (`train --side-tokens`)
    side_token_mean: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)
    side_token_std: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)

    def state_dict(self) -> dict:
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    @classmethod
    def from_state_dict(cls, state: dict) -> Normalization:
        return cls(**state)


class InputNormalization(nn.Module):
    """The training part's statistics as (non-persistent) buffers, so they move with the model;
    the checkpoint stores them once, as the `Normalization` they come from."""

    def __init__(self, normalization: Normalization, encoders: tuple[str, ...], token_encoders: tuple[str, ...] = (),
                 side_token_encoders: tuple[str, ...] = ()):
        super().__init__()
        self.encoders, self.token_encoders, self.side_token_encoders = encoders, token_encoders, side_token_encoders
        for key in ("past_mean", "past_std", "future_mean", "future_std"):
            self.register_buffer(key, getattr(normalization, key).clone(), persistent=False)
        for kind, names in self._per_encoder().items():  # buffers KIND_mean_I, KIND_std_I: the I-th encoder's
            for i, name in enumerate(names):
                mean, std = getattr(normalization, f"{kind}_mean")[name], getattr(normalization, f"{kind}_std")[name]
                self.register_buffer(f"{kind}_mean_{i}", mean.clone(), persistent=False)
                self.register_buffer(f"{kind}_std_{i}", std.clone(), persistent=False)

    def _per_encoder(self) -> dict[str, tuple[str, ...]]:
        """Each kind of per-encoder input (as Normalization's fields name it) and its encoders."""
        return {"embedding": self.encoders, "token": self.token_encoders, "side_token": self.side_token_encoders}

    def _normalised(self, kind: str, name: str, values: torch.Tensor) -> torch.Tensor:
        i = self._per_encoder()[kind].index(name)
        return (values.float() - getattr(self, f"{kind}_mean_{i}")) / getattr(self, f"{kind}_std_{i}")

    def past(self, past: torch.Tensor) -> torch.Tensor:
        return (past - self.past_mean) / self.past_std  # [B, P, 6]

    def embedding(self, name: str, values: torch.Tensor) -> torch.Tensor:
        return self._normalised("embedding", name, values)  # [B, D] float32

    def tokens(self, name: str, values: torch.Tensor) -> torch.Tensor:
        return self._normalised("token", name, values)  # [B, T, C] float32

    def side_tokens(self, name: str, values: torch.Tensor) -> torch.Tensor:
        """An encoder's side-camera tokens [..., T', C], float32."""
        return self._normalised("side_token", name, values)

    def image(self, name: str, values: torch.Tensor) -> torch.Tensor:
        """An encoder's cached values as this model reads them: its image tokens [..., T, C] in a model
        that reads tokens (then it reads every encoder's), else its embedding [..., D]; float32."""
        return self.tokens(name, values) if self.token_encoders else self.embedding(name, values)

    def future(self, normalised: torch.Tensor) -> torch.Tensor:
        return normalised * self.future_std + self.future_mean  # [..., T, 2] metres
