"""MTR-VP: a state transformer and an intent cross-attention decoder over one cached image embedding.

The three variants of the paper share everything but how the image reaches the decoder:
- `mtrvp`: the scene context is the image token beside the 16 encoded state tokens, [B, 17, d].
- `fusion` (Vision Fusion): each state token attends to the image token(s) by cross-attention,
  with a residual, and the context is the 16 fused tokens, [B, 16, d]. With one image token the
  softmax has a single key, so this adds one learned projection of the image to every state token.
- `clip_dino`: as `mtrvp`, and the decoder's query is a 2-layer MLP over concat(intent embedding,
  CLIP embedding, DINOv2 embedding) instead of the intent embedding alone.

With `image_tokens="grid"` the image is not one embedding but an encoder's cached image tokens
[B, T, C] (patch tokens pooled to a camera-aligned grid, features/token_grid.py), each projected
to the token width plus learned embeddings of its camera, row and column: `mtrvp` puts the T tokens
beside the state tokens and encodes them together, [B, T + 16, d] (appended after the state encoder,
as the single embedding is, the decoder's one query pools them with one value projection for every
cell, which loses what is where: on the demo data that did worse than blank images, README "Image
tokens in the model"); in `fusion` each state token attends over the T tokens, a real choice of
keys; `clip_dino` reads the ViT tokens as `mtrvp` does and its query MLP takes, instead of the CLIP
and DINOv2 embeddings, an attention pooling of each one's tokens with the projected intent as the
query.

With `image_tokens="cells"` the same cached tokens become one image token: flattened, [B, T C], and
projected by one linear map, so each cell has its own weights and what it shows combines with where
it is, the linear map over all of them that the ridge probe fits (README "Image tokens in the
model"). That token then goes where the single embedding goes (`mtrvp`, and the ViT part of
`clip_dino`, whose query MLP pools the CLIP and DINOv2 tokens as with `grid`); `fusion` refuses it:
with one key its attention would again be a constant.

With `image_history` (offsets in seconds, H of them) the image encoder's images of the same
sequence's frames that much earlier join the current one's: each projected as the current image
is (one token, or T grid tokens), a past frame the split lacks replaced by a learned 'missing'
token of its offset, and each offset's tokens plus a learned time embedding. They follow the
current image's tokens wherever those go: `mtrvp` and `clip_dino` (its ViT part) [B, (1 + H) T + 16, d]
in the context, `fusion` among the keys the state tokens attend over. Without it nothing changes.

The intent is embedded by `nn.Embedding`, a learned vector per value (`intent="embedding"`), or as
the paper does by a linear layer on the integer itself (`intent="linear"`), which makes it an
ordinal code: GO_LEFT's query lies between GO_STRAIGHT's and GO_RIGHT's. The decoder is one cross-attention block
whose single query is the (projected) intent and whose keys and values are the scene context; its
output feeds two linear heads, K x 20 waypoints and K logits (`decoder="intent"`, the paper's). With
`decoder="modes"` (MTR-style) the block has K queries instead, each a learned mode query plus the
projected intent: each attends to the scene context on its own (the queries do not see each other),
and the same two heads turn each one's output into that mode's 20 waypoints and its logit.
`context_attention` gives the same prediction with where the decoder's (top-1) query looks: its
attention weights over the context, which only that path asks MultiheadAttention for.

Inputs are raw cache values: past states in metres, float16 embeddings. The training part's
`Normalization` is applied here on the device and the waypoint head predicts normalised waypoints
that are mapped back here, so the model's output is metres in the t=0 ego frame and nothing else
in the project (de)normalises.

Shapes: B frames, d = d_model, P = 16 past steps, K modes, T = 20 future waypoints.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
import torch.nn.functional as F

from wod_e2e.schema import FUTURE_STEPS, PAST_COLUMNS, PAST_STEPS, Intent

VARIANTS = ("mtrvp", "fusion", "clip_dino")
# one cached embedding per encoder, its grid of image tokens, or those tokens as one (module doc)
IMAGE_TOKENS = ("embedding", "grid", "cells")
INTENT_ENCODINGS = ("embedding", "linear")  # how the intent becomes the decoder's query (module doc)
DECODERS = ("intent", "modes")  # the decoder's queries: the intent alone, or K mode queries (module doc)
QUERY_ENCODERS = ("clip", "dino")  # the embeddings clip_dino's decoder query reads, in that order
DECODER_MLP_RATIO = 4  # hidden width of the decoder block's MLP, as in a standard transformer block


@dataclasses.dataclass
class ModelConfig:
    """Network sizes; the defaults are the paper's. `embedding_dims` comes from the cache."""

    variant: str = "mtrvp"  # mtrvp | fusion | clip_dino
    image_encoder: str = "vit"  # the cached embedding that becomes the image token
    embedding_dims: dict[str, int] = dataclasses.field(default_factory=dict)  # encoder -> D
    image_tokens: str = "embedding"  # embedding | grid | cells, see the module docstring
    # encoder -> its tokens' layout as the cache stores it: dimension C, and per token camera, row, column
    token_layouts: dict[str, dict] = dataclasses.field(default_factory=dict)
    d_model: int = 768  # state and image tokens
    n_heads: int = 8  # state encoder and fusion attention heads
    n_layers: int = 4  # state encoder layers
    d_feedforward: int = 2048  # state encoder MLP width (nn.TransformerEncoderLayer's default)
    d_intent: int = 128  # intent embedding, the decoder's query before projection
    d_decoder: int = 512  # decoder width: query, keys and values are projected to it
    decoder_heads: int = 8
    modes: int = 20  # K trajectories with probabilities; 1 is the single-trajectory ablation
    intent: str = "embedding"  # embedding | linear (the paper's), see the module docstring
    decoder: str = "intent"  # intent (the paper's) | modes, see the module docstring
    image_history: tuple[float, ...] = ()  # seconds before the frame of each past frame's images, see the module docstring
    # Dropout in every attention and MLP. The paper does not give one; 0.1 is the transformer
    # default and matters on the demo's ~1.5 k frames, where the model would otherwise memorise.
    dropout: float = 0.1

    @property
    def encoders(self) -> tuple[str, ...]:
        """The cached embeddings this model reads, image token first."""
        query = QUERY_ENCODERS if self.variant == "clip_dino" else ()
        return tuple(dict.fromkeys((self.image_encoder, *query)))

    @property
    def token_encoders(self) -> tuple[str, ...]:
        """The encoders whose cached image tokens this model reads (none with single embeddings)."""
        return self.encoders if self.image_tokens != "embedding" else ()

    @property
    def history_encoder(self) -> str | None:
        """The encoder whose past frames' images this model reads, if it reads any."""
        return self.image_encoder if self.image_history else None


# Named sizes for `--size`. The compact one is small enough for the CPU demo to train all its runs
# in minutes (`python -m bench.train --size paper|compact` measures both).
SIZES = {
    "paper": {},
    "compact": dict(d_model=128, n_heads=4, n_layers=2, d_feedforward=256, d_intent=64,
                    d_decoder=128, decoder_heads=4),
}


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

    def state_dict(self) -> dict:
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    @classmethod
    def from_state_dict(cls, state: dict) -> Normalization:
        return cls(**state)


class InputNormalization(nn.Module):
    """The training part's statistics as (non-persistent) buffers, so they move with the model;
    the checkpoint stores them once, as the `Normalization` they come from."""

    def __init__(self, normalization: Normalization, encoders: tuple[str, ...], token_encoders: tuple[str, ...] = ()):
        super().__init__()
        self.encoders, self.token_encoders = encoders, token_encoders
        for i, name in enumerate(token_encoders):
            self.register_buffer(f"token_mean_{i}", normalization.token_mean[name].clone(), persistent=False)
            self.register_buffer(f"token_std_{i}", normalization.token_std[name].clone(), persistent=False)
        self.register_buffer("past_mean", normalization.past_mean.clone(), persistent=False)
        self.register_buffer("past_std", normalization.past_std.clone(), persistent=False)
        self.register_buffer("future_mean", normalization.future_mean.clone(), persistent=False)
        self.register_buffer("future_std", normalization.future_std.clone(), persistent=False)
        for i, name in enumerate(encoders):
            self.register_buffer(f"embedding_mean_{i}", normalization.embedding_mean[name].clone(),
                                 persistent=False)
            self.register_buffer(f"embedding_std_{i}", normalization.embedding_std[name].clone(),
                                 persistent=False)

    def past(self, past: torch.Tensor) -> torch.Tensor:
        return (past - self.past_mean) / self.past_std  # [B, P, 6]

    def embedding(self, name: str, values: torch.Tensor) -> torch.Tensor:
        i = self.encoders.index(name)
        mean, std = getattr(self, f"embedding_mean_{i}"), getattr(self, f"embedding_std_{i}")
        return (values.float() - mean) / std  # [B, D] float32

    def tokens(self, name: str, values: torch.Tensor) -> torch.Tensor:
        i = self.token_encoders.index(name)
        mean, std = getattr(self, f"token_mean_{i}"), getattr(self, f"token_std_{i}")
        return (values.float() - mean) / std  # [B, T, C] float32

    def future(self, normalised: torch.Tensor) -> torch.Tensor:
        return normalised * self.future_std + self.future_mean  # [..., T, 2] metres


class TokenInput(nn.Module):
    """Normalised image tokens [B, T, C] -> [B, T, width]: a linear projection plus learned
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
        x = self.project(tokens)  # [B, T, width]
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


@dataclasses.dataclass
class ContextAttention:
    """Where the decoder's query looks (`MTRVP.context_attention`), B frames.

    The scene context is the image tokens, then the 16 state tokens (`mtrvp`, `clip_dino`), or the
    16 fused state tokens (`fusion`, whose image reaches the decoder only through them).
    """

    trajectories: torch.Tensor  # [B, K, T, 2] metres, as `forward` gives them
    logits: torch.Tensor  # [B, K]
    context: torch.Tensor  # [B, L] the (top-1) query's cross-attention over the context, mean over heads; sums to 1
    image_tokens: int  # the context's first `image_tokens` positions are image tokens (0 for fusion)
    fusion: torch.Tensor | None  # [B, P, T] fusion: each state token's attention over the image tokens
    frames: int = 1  # the image tokens are the current frame's, then as many of each past frame's

    @property
    def image_share(self) -> torch.Tensor | None:
        """[B] the share of the decoder's attention on image tokens (the rest is on state tokens);
        None for fusion, whose context holds none."""
        return None if self.fusion is not None else self.context[:, :self.image_tokens].sum(-1)

    @property
    def image(self) -> torch.Tensor:
        """[B, T] the attention each of the current frame's image tokens gets: the decoder's on it, or
        for fusion the fusion weights of the state tokens, each weighted by the decoder's attention to
        it (over all image tokens, past frames' too, this sums to 1)."""
        if self.fusion is not None:
            current = self.fusion.shape[-1] // self.frames
            return (self.context[:, :, None] * self.fusion[..., :current]).sum(1)
        return self.context[:, :self.image_tokens // self.frames]


class MTRVP(nn.Module):

    def __init__(self, config: ModelConfig, normalization: Normalization):
        super().__init__()
        if config.variant not in VARIANTS:
            raise ValueError(f"unknown variant {config.variant!r}; expected one of {VARIANTS}")
        missing = [name for name in config.encoders if name not in config.embedding_dims]
        if missing:
            raise ValueError(f"ModelConfig.embedding_dims lacks {missing}")
        self.config = config
        if config.image_tokens not in IMAGE_TOKENS:
            raise ValueError(f"unknown image tokens {config.image_tokens!r}; expected one of {IMAGE_TOKENS}")
        missing = [name for name in config.token_encoders if name not in config.token_layouts]
        if missing:
            raise ValueError(f"ModelConfig.token_layouts lacks {missing}")
        d, dims = config.d_model, config.embedding_dims
        grid = config.image_tokens == "grid"
        if config.image_tokens == "cells" and config.variant == "fusion":
            raise ValueError("image tokens 'cells' make one image token, over which Vision Fusion's attention "
                             "is a constant: use 'grid' with fusion")
        if config.decoder not in DECODERS:
            raise ValueError(f"unknown decoder {config.decoder!r}; expected one of {DECODERS}")
        self.normalization = InputNormalization(normalization, config.encoders, config.token_encoders)

        # State encoder: each past step -> a token, plus a learned embedding of its position.
        self.state_in = nn.Linear(len(PAST_COLUMNS), d)
        self.state_position = nn.Parameter(torch.randn(PAST_STEPS, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, config.n_heads, config.d_feedforward, config.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.state_encoder = nn.TransformerEncoder(layer, config.n_layers, norm=nn.LayerNorm(d),
                                                   enable_nested_tensor=False)
        if grid:
            self.image_in = TokenInput(config.token_layouts[config.image_encoder], d)
        elif config.image_tokens == "cells":
            self.image_in = CellsInput(config.token_layouts[config.image_encoder], d)
        else:
            self.image_in = nn.Linear(dims[config.image_encoder], d)
        if config.variant == "fusion":
            self.fusion_norm = nn.LayerNorm(d)
            if grid:
                self.fusion_key_norm = nn.LayerNorm(d)
            self.fusion = nn.MultiheadAttention(d, config.n_heads, dropout=config.dropout,
                                                batch_first=True)

        # Decoder query: the intent, or for clip_dino an MLP over intent + CLIP + DINOv2.
        if config.intent not in INTENT_ENCODINGS:
            raise ValueError(f"unknown intent encoding {config.intent!r}; expected one of {INTENT_ENCODINGS}")
        self.intent = (nn.Embedding(len(Intent), config.d_intent) if config.intent == "embedding"
                       else nn.Linear(1, config.d_intent))
        if config.variant == "clip_dino" and config.token_encoders:
            # each encoder's tokens pooled by attention, the projected intent as the one query
            self.pool_query = nn.Linear(config.d_intent, config.d_decoder)
            self.pool_tokens = nn.ModuleDict({name: TokenInput(config.token_layouts[name], config.d_decoder)
                                              for name in QUERY_ENCODERS})
            self.pool = nn.ModuleDict({name: nn.MultiheadAttention(config.d_decoder, config.decoder_heads,
                                                                   dropout=config.dropout, batch_first=True)
                                       for name in QUERY_ENCODERS})
        if config.variant == "clip_dino":
            query_in = config.d_intent + (len(QUERY_ENCODERS) * config.d_decoder if config.token_encoders
                                          else sum(dims[name] for name in QUERY_ENCODERS))
            self.query_mlp = nn.Sequential(nn.Linear(query_in, config.d_decoder), nn.GELU(),
                                           nn.Linear(config.d_decoder, config.d_intent))

        # Decoder: one cross-attention block, then the heads: from its one query all K modes, or
        # from each of the K mode queries its own mode.
        e = config.d_decoder
        per_query = 1 if config.decoder == "modes" else config.modes  # modes each query's output makes
        self.query_in = nn.Linear(config.d_intent, e)
        self.context_in = nn.Linear(d, e)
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
        if config.decoder == "modes":
            # N(0, 1) as nn.Embedding's (and DETR's object queries): the modes start apart, at the
            # scale of the projected intent they are added to. Created last, so that every other
            # parameter is initialised as in the intent decoder.
            self.mode_queries = nn.Parameter(torch.randn(config.modes, e))  # [K, e]
        if config.image_history:
            # per offset: its time embedding, and the token standing for a past frame the split lacks
            # (created after everything else, so that the rest initialises as without history)
            self.history_time = nn.Parameter(torch.randn(len(config.image_history), d) * 0.02)  # [H, d]
            self.history_missing = nn.Parameter(torch.randn(len(config.image_history), d) * 0.02)  # [H, d]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def image(self, embeddings: dict[str, torch.Tensor], tokens: dict[str, torch.Tensor] | None) -> torch.Tensor:
        """The image tokens of the scene context: [B, 1, d] from the embedding or the cells, or [B, T, d]
        from the grid."""
        name = self.config.image_encoder
        if self.config.token_encoders:
            return self.image_in(self.normalization.tokens(name, tokens[name]))  # [B, T or 1, d]
        return self.image_in(self.normalization.embedding(name, embeddings[name]))[:, None]  # [B, 1, d]

    def past_images(self, history: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """The past frames' image tokens [B, H t, d] (t = 1 or T per frame) from their embeddings
        [B, H, D] or tokens [B, H, T, C] and which exist [B, H]: projected as the current image,
        a missing frame's replaced by its offset's 'missing' token, each plus its offset's time embedding."""
        name = self.config.image_encoder
        if self.config.token_encoders:
            images = self.image_in(self.normalization.tokens(name, history))  # [B, H, T or 1, d]
        else:
            images = self.image_in(self.normalization.embedding(name, history))[:, :, None]  # [B, H, 1, d]
        images = torch.where(present[:, :, None, None], images, self.history_missing[:, None].to(images.dtype))
        images = images + self.history_time[:, None]  # [B, H, t, d]
        return images.flatten(1, 2)

    def fusion_attention(self, states: torch.Tensor, image: torch.Tensor,
                         need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Vision Fusion: each state token [B, P, d] attends over the image tokens [B, T, d];
        returns (the fused states [B, P, d], and where asked the weights [B, P, T] averaged over heads)."""
        keys = self.fusion_key_norm(image) if self.config.image_tokens == "grid" else image
        fused, weights = self.fusion(self.fusion_norm(states), keys, keys, need_weights=need_weights)
        return states + fused, weights

    def forward(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                tokens: dict[str, torch.Tensor] | None = None, history: torch.Tensor | None = None,
                history_present: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """past [B, 16, 6] metres, intent [B] int64, embeddings encoder -> [B, D] float16, and for a
        grid model tokens encoder -> [B, T, C] float16; with image_history the image encoder's past
        frames [B, H, D] (grid: [B, H, T, C]) float16 and which of them exist [B, H] bool.

        Returns (trajectories [B, K, T, 2] metres in the t=0 ego frame, logits [B, K]).
        """
        trajectories, logits, _ = self._predict(past, intent, embeddings, tokens, history, history_present,
                                                need_weights=False)
        return trajectories, logits

    def context_attention(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                          tokens: dict[str, torch.Tensor] | None = None,
                          modes: torch.Tensor | None = None, history: torch.Tensor | None = None,
                          history_present: torch.Tensor | None = None) -> ContextAttention:
        """Where the decoder looks: `forward`'s prediction and its attention weights, for the query
        of the top-1 mode with `decoder="modes"` (`modes` [B], else the most probable one).

        In eval mode only: in training, dropout drops weights and the rest no longer sum to 1.
        """
        if self.training:
            raise RuntimeError("context_attention reads the attention in eval mode (call .eval()): "
                               "dropout would drop some of its weights")
        trajectories, logits, (decoder, fusion) = self._predict(past, intent, embeddings, tokens, history,
                                                                history_present, need_weights=True)
        if self.config.decoder == "modes":
            top1 = logits.argmax(dim=1) if modes is None else modes.to(logits.device)  # [B]
            decoder = decoder[torch.arange(len(top1), device=top1.device), top1]  # [B, L]
        else:
            decoder = decoder[:, 0]  # [B, L]: the one query
        image_tokens = 0 if self.config.variant == "fusion" else decoder.shape[1] - PAST_STEPS
        return ContextAttention(trajectories, logits, decoder, image_tokens, fusion, 1 + len(self.config.image_history))

    def _predict(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                 tokens: dict[str, torch.Tensor] | None, history: torch.Tensor | None,
                 history_present: torch.Tensor | None, need_weights: bool) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor | None, torch.Tensor | None]]:
        """`forward`, and where asked the attention weights averaged over heads: the decoder's
        [B, Q, L] over the context and Vision Fusion's [B, P, T] (None elsewhere). Without them the
        attention keeps its fast kernels."""
        config, norm = self.config, self.normalization
        batch = past.shape[0]

        states = self.state_in(norm.past(past)) + self.state_position  # [B, P, d]
        image = self.image(embeddings, tokens)  # [B, 1 or T, d]
        if config.image_history:
            image = torch.cat([image, self.past_images(history, history_present)], dim=1)  # [B, (1 + H) t, d]
        fusion_weights = None
        if config.variant == "fusion":
            context, fusion_weights = self.fusion_attention(self.state_encoder(states), image, need_weights)  # [B, P, d]
        elif config.image_tokens == "grid":
            # encoded together: a token's content meets its place and the states before the decoder
            context = self.state_encoder(torch.cat([image, states], dim=1))  # [B, T + P, d]
        else:
            context = torch.cat([image, self.state_encoder(states)], dim=1)  # [B, 1 + P, d]

        if config.intent == "embedding":
            query = self.intent(intent)  # [B, d_intent]
        else:
            query = self.intent(intent[:, None].float())  # [B, d_intent], affine in the integer
        if config.variant == "clip_dino" and config.token_encoders:
            pool_query = self.pool_query(query)[:, None]  # [B, 1, e]
            pooled = []
            for name in QUERY_ENCODERS:
                keys = self.pool_tokens[name](norm.tokens(name, tokens[name]))  # [B, T, e]
                pooled.append(self.pool[name](pool_query, keys, keys, need_weights=False)[0][:, 0])  # [B, e]
            query = self.query_mlp(torch.cat([query, *pooled], dim=1))
        elif config.variant == "clip_dino":
            query = self.query_mlp(torch.cat(
                [query, *(norm.embedding(name, embeddings[name]) for name in QUERY_ENCODERS)], dim=1))
        query = self.query_in(query)[:, None]  # [B, 1, e]
        if config.decoder == "modes":
            query = query + self.mode_queries  # [B, K, e]
        context = self.context_norm(self.context_in(context))  # [B, 1 + P or P, e]
        # Q = 1 or K queries, each attending to the context alone; the MLP acts on each by itself
        attended, decoder_weights = self.cross_attention(self.query_norm(query), context, context,
                                                         need_weights=need_weights)  # [B, Q, e], [B, Q, L]
        x = query + attended  # [B, Q, e]
        x = x + self.mlp(self.mlp_norm(x))  # [B, Q, e]
        x = self.head_norm(x if config.decoder == "modes" else x[:, 0])  # [B, K, e] or [B, e]

        # The heads and the way back to metres run in float32 even under autocast: a bf16 waypoint
        # 50 m out is only good to 0.25 m, coarser than the differences the metrics score.
        with torch.autocast(x.device.type, enabled=False):
            x = x.float()
            # [B, K * T * 2] from the one query or [B, K, T * 2] from the K: either way [B, K, T, 2]
            trajectories = self.trajectory_head(x).view(batch, config.modes, FUTURE_STEPS, 2)
            logits = (self.logit_head(x).view(batch, config.modes) if self.logit_head is not None
                      else x.new_zeros(batch, 1))  # [B, K]
            return norm.future(trajectories), logits, (decoder_weights, fusion_weights)  # metres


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
