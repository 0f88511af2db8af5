"""The network's inputs as tokens of width d: the past states, the frame's image and its past frames' images.

The 16 past states become 16 state tokens, each step through one linear map plus a learned
embedding of its position, and the state encoder is a transformer over tokens (over the state
tokens alone, or with the image tokens too: the scene context decides, context.py).

What of the image the model reads is `image_tokens`:
- `embedding` (the paper's): the image encoder's one cached embedding [B, D], projected to one
  image token [B, 1, d].
- `grid`: the encoder's cached image tokens [B, T, C] (patch tokens pooled to a camera-aligned grid,
  features/token_grid.py), each projected to the token width plus learned embeddings of its camera,
  row and column, [B, T, d]: the cached values say what is there, the embeddings where.
- `cells`: the same cached tokens as one image token: flattened, [B, T C], and projected by one
  linear map, so each cell has its own weights and what it shows combines with where it is, the
  linear map over all of them that the ridge probe fits (README "Image tokens in the model"). That
  token then goes where the single embedding goes.

With `side_tokens` (`train --side-tokens`) the image encoder's tokens of the side panorama
(SIDE_LEFT | SIDE_RIGHT, [B, T', C], `preprocess --side-cameras`) join the frame's own, through
parts of their own (`side_input`): with `grid` a TokenInput of their own (projection, camera, row
and column embeddings) makes T' more image tokens after the front ones, [B, T + T', d]; with
`cells` a linear map of their own (no bias) is added to the one cells token, so that the token is
one linear map over the front and side cells together, as the ridge probe fits them, and the
context keeps its one image token. They are the current frame's only: past frames stay front-only.

With `image_history` (offsets in seconds, H of them) the image encoder's images of the same
sequence's frames that much earlier join the current one's: each projected as the current image
is (one token, or T grid tokens), a past frame the split lacks replaced by a learned 'missing'
token of its offset, and each offset's tokens plus a learned time embedding. They follow the
current image's tokens wherever those go (context.py). Without it nothing changes.

Shapes: B frames, d = d_model, P = 16 past steps, T image tokens of C values, T' side-camera tokens,
H past frames.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from wod_e2e.schema import PAST_COLUMNS, PAST_STEPS

if TYPE_CHECKING:
    from model.network.mtrvp import ModelConfig


class StateEncoder(nn.Module):
    """The past states as tokens (`embed`), and the transformer that encodes tokens (`forward`)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        d = config.d_model
        self.input = nn.Linear(len(PAST_COLUMNS), d)
        self.position = nn.Parameter(torch.randn(PAST_STEPS, d) * 0.02)  # [P, d]
        layer = nn.TransformerEncoderLayer(d, config.n_heads, config.d_feedforward, config.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, config.n_layers, norm=nn.LayerNorm(d),
                                             enable_nested_tensor=False)

    def embed(self, past: torch.Tensor) -> torch.Tensor:
        """Normalised past states [B, P, 6] -> the state tokens [B, P, d], not yet encoded."""
        return self.input(past) + self.position

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.encoder(tokens)  # [B, L, d] -> [B, L, d]


class EmbeddingInput(nn.Linear):
    """A normalised embedding [..., D] -> one image token [..., 1, width]: one linear projection."""

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return super().forward(embedding)[..., None, :]  # [..., 1, width]


class TokenInput(nn.Module):
    """Normalised image tokens [..., T, C] -> [..., T, width]: a linear projection plus learned
    embeddings of each token's camera, row and column (its place in the grid: the cached values
    say what is there, these where)."""

    def __init__(self, layout: dict, width: int):
        super().__init__()
        self.project = nn.Linear(layout["dimension"], width)
        self.places = ("camera", "row", "column")
        for place in self.places:
            index = torch.tensor(layout[place], dtype=torch.long)  # [T]
            self.register_buffer(f"{place}_index", index, persistent=False)
            table = nn.Embedding(int(index.max()) + 1, width)
            nn.init.normal_(table.weight, std=0.02)
            self.add_module(f"{place}_position", table)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        x = self.project(tokens)  # [..., T, width]
        for place in self.places:
            x = x + getattr(self, f"{place}_position")(getattr(self, f"{place}_index"))  # + [T, width]
        return x


class CellsInput(nn.Module):
    """Normalised image tokens [..., T, C] -> one token [..., 1, width]: every cell's values through
    one linear map, each cell with its own weights (module docstring). It keeps the token axis, so
    that the cells read like a grid of one token wherever tokens are read."""

    def __init__(self, layout: dict, width: int):
        super().__init__()
        self.project = nn.Linear(len(layout["camera"]) * layout["dimension"], width)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.project(tokens.flatten(-2))[..., None, :]  # [..., T C] -> [..., 1, width]


def image_input(config: ModelConfig) -> nn.Module:
    """The image encoder's normalised cached values [..., D] or [..., T, C] -> the frame's image tokens
    [..., t, d]: t = 1 from the embedding or the cells, T from the grid (`image_tokens`)."""
    name, d = config.image_encoder, config.d_model
    if config.image_tokens == "grid":
        return TokenInput(config.token_layouts[name], d)
    if config.image_tokens == "cells":
        return CellsInput(config.token_layouts[name], d)
    return EmbeddingInput(config.embedding_dims[name], d)


class SideGrid(nn.Module):
    """The side cameras' normalised tokens [B, T', C] as T' more image tokens after the frame's own
    [B, t, d]: a TokenInput of their own."""

    def __init__(self, layout: dict, width: int):
        super().__init__()
        self.tokens = TokenInput(layout, width)
        self.added_tokens = len(layout["camera"])  # T'

    def forward(self, image: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return torch.cat([image, self.tokens(side)], dim=1)  # [B, t + T', d]


class SideCells(nn.Module):
    """The side cameras' normalised tokens [B, T', C] added to the one cells token [B, 1, d] by a
    linear map of their own, without a bias: with CellsInput's, one linear map over every cell."""

    added_tokens = 0

    def __init__(self, layout: dict, width: int):
        super().__init__()
        self.project = nn.Linear(len(layout["camera"]) * layout["dimension"], width, bias=False)

    def forward(self, image: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        return image + self.project(side.flatten(-2))[:, None, :]  # [B, 1, d]


def side_input(config: ModelConfig) -> nn.Module | None:
    """The part that joins the side-camera tokens to the frame's image tokens, None without them:
    called as part(image [B, t, d], side tokens [B, T', C]) -> image tokens [B, t + added_tokens, d]."""
    if not config.side_tokens:
        return None
    part = SideGrid if config.image_tokens == "grid" else SideCells
    return part(config.side_token_layouts[config.image_encoder], config.d_model)


class PastFrames(nn.Module):
    """The past frames' image tokens, each offset's projected as the current image is (module docstring)."""

    def __init__(self, offsets: tuple[float, ...], width: int):
        super().__init__()
        # per offset: its time embedding, and the token standing for a past frame the split lacks
        self.time = nn.Parameter(torch.randn(len(offsets), width) * 0.02)  # [H, d]
        self.missing = nn.Parameter(torch.randn(len(offsets), width) * 0.02)  # [H, d]

    def forward(self, image: nn.Module, history: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """The past frames' image tokens [B, H t, d] (t = 1 or T per frame) from their normalised
        embeddings [B, H, D] or tokens [B, H, T, C] through the current image's input `image`, and
        which of them exist [B, H]."""
        images = image(history)  # [B, H, t, d]
        images = torch.where(present[:, :, None, None], images, self.missing[:, None].to(images.dtype))
        images = images + self.time[:, None]  # [B, H, t, d]
        return images.flatten(1, 2)
