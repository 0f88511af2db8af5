"""The decoder's query before its projection, [B, d_intent]: the intent, or the intent fused with CLIP and DINOv2.

The intent is embedded by a learned vector per value (`intent="embedding"`, `IntentEmbedding`), or
as the paper does by a linear layer on the integer itself (`intent="linear"`, `LinearIntent`),
which makes it an ordinal code: GO_LEFT's query lies between GO_STRAIGHT's and GO_RIGHT's.

- `IntentQuery` (`mtrvp`, `fusion`): the embedded intent is the query.
- `QueryFusion` (`clip_dino`): a 2-layer MLP over concat(intent embedding, CLIP embedding, DINOv2
  embedding). With image tokens (`grid` or `cells`) the MLP takes, instead of the two embeddings,
  an attention pooling of each one's tokens with the projected intent as the query (`TokenPooling`).

A query is called as query(intent [B] int64, images) with `images` encoder -> its normalised cached
values ([B, D] embeddings, or [B, T, C] tokens in a model that reads tokens); `encoders` names those
it reads besides the image encoder's (ModelConfig.encoders).

Shapes: B frames, T image tokens of C values, e = d_decoder.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from model.network.inputs import TokenInput
from wod_e2e.schema import Intent

if TYPE_CHECKING:
    from model.network.mtrvp import ModelConfig

QUERY_ENCODERS = ("clip", "dino")  # the embeddings QueryFusion reads, in that order


class IntentEmbedding(nn.Embedding):
    """intent [B] -> [B, width]: a learned vector per value, the values categories."""

    def __init__(self, width: int):
        super().__init__(len(Intent), width)


class LinearIntent(nn.Linear):
    """intent [B] -> [B, width], affine in the integer (the paper's): an ordinal code."""

    def __init__(self, width: int):
        super().__init__(1, width)

    def forward(self, intent: torch.Tensor) -> torch.Tensor:
        return super().forward(intent[:, None].float())  # [B, width]


class IntentQuery(nn.Module):
    """The embedded intent alone."""

    encoders: tuple[str, ...] = ()

    def __init__(self, config: ModelConfig, intent: nn.Module):
        super().__init__()
        self.intent = intent  # IntentEmbedding or LinearIntent (`intent`)

    def forward(self, intent: torch.Tensor, images: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.intent(intent)  # [B, d_intent]


class TokenPooling(nn.Module):
    """Each of QUERY_ENCODERS' normalised tokens [B, T, C] pooled by attention to one vector [B, e],
    the projected intent [B, d_intent] as the one query."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        e = config.d_decoder
        self.query = nn.Linear(config.d_intent, e)
        self.tokens = nn.ModuleDict({name: TokenInput(config.token_layouts[name], e) for name in QUERY_ENCODERS})
        self.attention = nn.ModuleDict({name: nn.MultiheadAttention(e, config.decoder_heads, dropout=config.dropout,
                                                                    batch_first=True)
                                        for name in QUERY_ENCODERS})

    def forward(self, intent: torch.Tensor, images: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        query = self.query(intent)[:, None]  # [B, 1, e]
        pooled = []
        for name in QUERY_ENCODERS:
            keys = self.tokens[name](images[name])  # [B, T, e]
            pooled.append(self.attention[name](query, keys, keys, need_weights=False)[0][:, 0])  # [B, e]
        return pooled


class QueryFusion(IntentQuery):
    """clip_dino's query: an MLP over the embedded intent and what CLIP and DINOv2 see (module docstring)."""

    encoders = QUERY_ENCODERS

    def __init__(self, config: ModelConfig, intent: nn.Module):
        super().__init__(config, intent)
        self.pooling = TokenPooling(config) if config.token_encoders else None
        width = config.d_intent + (len(QUERY_ENCODERS) * config.d_decoder if self.pooling is not None
                                   else sum(config.embedding_dims[name] for name in QUERY_ENCODERS))
        self.mlp = nn.Sequential(nn.Linear(width, config.d_decoder), nn.GELU(),
                                 nn.Linear(config.d_decoder, config.d_intent))

    def forward(self, intent: torch.Tensor, images: dict[str, torch.Tensor]) -> torch.Tensor:
        query = self.intent(intent)  # [B, d_intent]
        seen = (self.pooling(query, images) if self.pooling is not None
                else [images[name] for name in QUERY_ENCODERS])  # each [B, e] pooled, or [B, D]
        return self.mlp(torch.cat([query, *seen], dim=1))  # [B, d_intent]
