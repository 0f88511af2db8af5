"""The trajectory decoder: one cross-attention block over the scene context, then the heads.

- `IntentDecoder` (`decoder="intent"`, the paper's): the block's single query is the projected
  decoder query (query.py) and its keys and values are the scene context (context.py); its output
  feeds two linear heads, K x 20 waypoints and K logits.
- `ModeDecoder` (`decoder="modes"`, MTR-style): the block has K queries instead, each a learned
  mode query plus the projected decoder query. Each attends to the scene context on its own (the
  queries do not see each other), and the same two heads turn each one's output into that mode's
  20 waypoints and its logit.

The heads predict normalised waypoints (normalization.py maps them back to metres) and run in
float32 even under autocast. With one mode there is nothing to rank: no logit head, and the logits
are zeros.

Shapes: B frames, d = d_model, e = d_decoder, L context tokens, Q = 1 or K queries, T = 20 waypoints.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from wod_e2e.schema import FUTURE_STEPS

if TYPE_CHECKING:
    from model.network.mtrvp import ModelConfig

DECODER_MLP_RATIO = 4  # hidden width of the decoder block's MLP, as in a standard transformer block


class IntentDecoder(nn.Module):
    """One query, whose output the heads turn into all K modes (module docstring)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        e = config.d_decoder
        self.modes = config.modes
        per_query = self.modes_per_query(config.modes)
        self.query_in = nn.Linear(config.d_intent, e)
        self.context_in = nn.Linear(config.d_model, e)
        self.query_norm, self.context_norm = nn.LayerNorm(e), nn.LayerNorm(e)
        self.cross_attention = nn.MultiheadAttention(e, config.decoder_heads, dropout=config.dropout,
                                                     batch_first=True)
        self.mlp_norm = nn.LayerNorm(e)
        self.mlp = nn.Sequential(nn.Linear(e, DECODER_MLP_RATIO * e), nn.GELU(),
                                 nn.Linear(DECODER_MLP_RATIO * e, e), nn.Dropout(config.dropout))
        self.head_norm = nn.LayerNorm(e)
        self.trajectory_head = nn.Linear(e, per_query * FUTURE_STEPS * 2)
        # With one mode there is nothing to rank: no logit head, whose weights no loss would reach
        # (DDP refuses parameters that get no gradient).
        self.logit_head = nn.Linear(e, per_query) if config.modes > 1 else None

    def modes_per_query(self, modes: int) -> int:
        return modes  # the one query makes all K

    def queries(self, query: torch.Tensor) -> torch.Tensor:
        return self.query_in(query)[:, None]  # [B, d_intent] -> [B, 1, e]

    def outputs(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0]  # [B, 1, e] -> [B, e]: the heads read the one query's output

    def mode_features(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, None].expand(-1, self.modes, -1)  # [B, e] -> [B, K, e]: every mode's is the one output

    def query_attention(self, weights: torch.Tensor, logits: torch.Tensor,
                        modes: torch.Tensor | None) -> torch.Tensor:
        """The attention [B, Q, L] of the query that made the (top-1) mode: [B, L], here the one query's."""
        return weights[:, 0]

    def forward(self, query: torch.Tensor, context: torch.Tensor, need_weights: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """query [B, d_intent] and context [B, L, d] -> (normalised trajectories [B, K, T, 2], logits
        [B, K], what the heads read to make each mode [B, K, e], all float32, and where asked the
        cross-attention [B, Q, L] averaged over heads)."""
        batch = query.shape[0]
        query = self.queries(query)  # [B, Q, e]
        context = self.context_norm(self.context_in(context))  # [B, L, e]
        # each query attends to the context alone; the MLP acts on each by itself
        attended, weights = self.cross_attention(self.query_norm(query), context, context,
                                                 need_weights=need_weights)  # [B, Q, e], [B, Q, L]
        x = query + attended  # [B, Q, e]
        x = x + self.mlp(self.mlp_norm(x))  # [B, Q, e]
        x = self.head_norm(self.outputs(x))  # [B, e] or [B, K, e]

        # The heads run in float32 even under autocast: a bf16 waypoint 50 m out is only good to
        # 0.25 m, coarser than the differences the metrics score.
        with torch.autocast(x.device.type, enabled=False):
            x = x.float()
            # [B, K * T * 2] from the one query or [B, K, T * 2] from the K: either way [B, K, T, 2]
            trajectories = self.trajectory_head(x).view(batch, self.modes, FUTURE_STEPS, 2)
            logits = (self.logit_head(x).view(batch, self.modes) if self.logit_head is not None
                      else x.new_zeros(batch, 1))  # [B, K]
        return trajectories, logits, self.mode_features(x), weights


class ModeDecoder(IntentDecoder):
    """K queries, each a learned mode query plus the decoder query, each making its own mode (module docstring)."""

    def __init__(self, config: ModelConfig):
        super().__init__(config)
        # N(0, 1) as nn.Embedding's (and DETR's object queries): the modes start apart, at the
        # scale of the projected query they are added to. Created last, so that every other
        # parameter is initialised as in the intent decoder.
        self.mode_queries = nn.Parameter(torch.randn(config.modes, config.d_decoder))  # [K, e]

    def modes_per_query(self, modes: int) -> int:
        return 1

    def queries(self, query: torch.Tensor) -> torch.Tensor:
        return super().queries(query) + self.mode_queries  # [B, K, e]

    def outputs(self, x: torch.Tensor) -> torch.Tensor:
        return x  # [B, K, e]: each query's output is its mode's

    def mode_features(self, x: torch.Tensor) -> torch.Tensor:
        return x  # [B, K, e]

    def query_attention(self, weights: torch.Tensor, logits: torch.Tensor,
                        modes: torch.Tensor | None) -> torch.Tensor:
        """The attention of mode `modes` [B] of each frame, else of its most probable one: [B, L]."""
        top1 = logits.argmax(dim=1) if modes is None else modes.to(logits.device)  # [B]
        return weights[torch.arange(len(top1), device=top1.device), top1]
