"""The scene context, what the decoder attends to: how the image tokens meet the state tokens.

Each variant of the paper has one of these (mtrvp.py's VARIANT_PARTS says which):
- `ImageAndStates` (`mtrvp`, and `clip_dino`): the image tokens beside the 16 state tokens. One
  image token (the embedding, or the cells) joins after the state encoder, [B, 1 + 16, d]. Grid
  tokens are encoded together with the states instead, [B, T + 16, d]: a token's content meets its
  place and the states before the decoder (appended after the encoder, as the single embedding is,
  the decoder's one query pools them with one value projection for every cell, which loses what is
  where: on the demo data that did worse than blank images, README "Image tokens in the model").
- `VisionFusion` (`fusion`): each encoded state token attends to the image token(s) by
  cross-attention, with a residual, and the context is the 16 fused tokens, [B, 16, d]: the image
  reaches the decoder only through them. With one image token the softmax has a single key, so
  this adds one learned projection of the image to every state token (the paper's); over the T
  grid tokens it is a real choice of keys. The cells are refused (ModelConfig.check): with one key
  their attention would again be a constant.

With image history the past frames' tokens follow the current image's: in the context beside the
states, [B, (1 + H) t + 16, d], or among the keys the state tokens attend over.

A scene context is called as context(states [B, P, d], image [B, I, d], encoder, need_weights) with
`encoder` the state encoder (inputs.StateEncoder), and returns (the context [B, L, d], and for
Vision Fusion where asked its attention weights [B, P, I], else None); `holds_image` says whether
the context's first L - 16 positions are the image tokens.

Shapes: B frames, d = d_model, P = 16 past steps, I image tokens (those of every frame read).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

if TYPE_CHECKING:
    from model.network.mtrvp import ModelConfig


class ImageAndStates(nn.Module):
    """The image tokens, then the state tokens (module docstring); no parameters of its own."""

    holds_image = True

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.jointly = config.image_tokens == "grid"  # grid tokens go through the state encoder too

    def forward(self, states: torch.Tensor, image: torch.Tensor, encoder: nn.Module,
                need_weights: bool = False) -> tuple[torch.Tensor, None]:
        if self.jointly:
            return encoder(torch.cat([image, states], dim=1)), None  # [B, I + P, d]
        return torch.cat([image, encoder(states)], dim=1), None  # [B, I + P, d]


class VisionFusion(nn.Module):
    """Vision Fusion: each encoded state token attends over the image tokens (module docstring)."""

    holds_image = False

    def __init__(self, config: ModelConfig):
        super().__init__()
        d = config.d_model
        self.norm = nn.LayerNorm(d)
        # the grid's keys are normalised as the queries are; the paper's one embedding goes in as it is
        self.key_norm = nn.LayerNorm(d) if config.image_tokens == "grid" else None
        self.attention = nn.MultiheadAttention(d, config.n_heads, dropout=config.dropout, batch_first=True)

    def forward(self, states: torch.Tensor, image: torch.Tensor, encoder: nn.Module,
                need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.attend(encoder(states), image, need_weights)

    def attend(self, states: torch.Tensor, image: torch.Tensor,
               need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The encoded state tokens [B, P, d] attend over the image tokens [B, I, d]; returns (the
        fused states [B, P, d], and where asked the weights [B, P, I] averaged over heads)."""
        keys = self.key_norm(image) if self.key_norm is not None else image
        fused, weights = self.attention(self.norm(states), keys, keys, need_weights=need_weights)
        return states + fused, weights
