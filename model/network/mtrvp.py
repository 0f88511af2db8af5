"""MTR-VP: a state transformer and an intent cross-attention decoder over cached image features.

The three variants of the paper share everything but how the image reaches the decoder:
- `mtrvp`: the scene context is the image token beside the 16 encoded state tokens, [B, 17, d].
- `fusion` (Vision Fusion): each state token attends to the image token(s) by cross-attention,
  with a residual, and the context is the 16 fused tokens, [B, 16, d].
- `clip_dino`: as `mtrvp`, and the decoder's query is a 2-layer MLP over concat(intent embedding,
  CLIP embedding, DINOv2 embedding) instead of the intent embedding alone.

`MTRVP` is the assembly of one part per axis, each chosen by one option of `ModelConfig`:
    normalization.py  the training part's statistics, applied to the inputs and the output
    inputs.py         the state encoder; the image input (`image_tokens`: embedding, grid, cells),
                      the side cameras' tokens (`side_tokens`) and the past frames' images (`image_history`)
    context.py        the scene context (`variant`): image and states side by side, or Vision Fusion
    query.py          the decoder's query (`variant`, `intent`): the intent, or fused with CLIP and DINOv2
    decoder.py        the trajectory decoder (`decoder`): one intent query or K mode queries; the heads
    scorer.py         the mode scorer (`mode_scorer`): each mode's expected score, from the decoder, detached
    loss.py           winner-takes-all, the training loss; the mode scorer's
    legacy.py         the names and order of checkpoints from before this package
The forward pass is theirs in that order: past states -> state tokens; image (and past frames) ->
image tokens; both -> scene context; intent (and CLIP, DINOv2) -> query; query over context ->
K trajectories and their logits, mapped back to metres (the side-camera tokens, where read, join the
image tokens before the past frames' do; and, where asked, the mode scorer's score of each).
`context_attention` gives the same
prediction with where the decoder's (top-1) query looks: its attention weights over the context,
which only that path asks MultiheadAttention for.

Adding a variant: a variant is a scene context and a decoder query. Write the part that is new as
a class taking the ModelConfig (context.py and query.py say what each is called with and returns),
reuse the other, and add one line naming the two to VARIANT_PARTS below: `train --variant NAME`
offers it from then on, and the loss, the training loop, DDP, scoring and the submission need no
change. Options it cannot work with are refused in ModelConfig.check. Its tests go in
tests/model/network/ (test_mtrvp.py runs every variant through shapes, inputs and attention). The
other options choose their parts the same way: a decoder is a class and a line in DECODER_PARTS,
an intent encoding one in INTENT_PARTS.

Shapes: B frames, d = d_model, P = 16 past steps, K modes, T = 20 future waypoints.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import NamedTuple

import torch
import torch.nn as nn

from model.network.context import ImageAndStates, VisionFusion
from model.network.decoder import IntentDecoder, ModeDecoder
from model.network.inputs import PastFrames, StateEncoder, image_input, side_input
from model.network.legacy import legacy_order, rename_legacy_keys
from model.network.normalization import InputNormalization, Normalization
from model.network.query import IntentEmbedding, IntentQuery, LinearIntent, QueryFusion
from model.network.scorer import ModeScorer
from wod_e2e.schema import PAST_STEPS


class Variant(NamedTuple):
    """A variant's two parts, the classes MTRVP builds them from."""

    context: type[nn.Module]  # the scene context (context.py)
    query: type[nn.Module]  # the decoder's query before its projection (query.py)


# Each option's values and the parts they choose: a new value is a new class and one line here.
VARIANT_PARTS = {
    "mtrvp": Variant(ImageAndStates, IntentQuery),
    "fusion": Variant(VisionFusion, IntentQuery),
    "clip_dino": Variant(ImageAndStates, QueryFusion),
}
INTENT_PARTS = {"embedding": IntentEmbedding, "linear": LinearIntent}  # how the intent becomes the query
DECODER_PARTS = {"intent": IntentDecoder, "modes": ModeDecoder}  # the intent alone, or K mode queries
VARIANTS, INTENT_ENCODINGS, DECODERS = tuple(VARIANT_PARTS), tuple(INTENT_PARTS), tuple(DECODER_PARTS)
# one cached embedding per encoder, its grid of image tokens, or those tokens as one (inputs.py)
IMAGE_TOKENS = ("embedding", "grid", "cells")


@dataclasses.dataclass
class ModelConfig:
    """Network sizes; the defaults are the paper's. `embedding_dims` and `token_layouts` come from the cache."""

    variant: str = "mtrvp"  # mtrvp | fusion | clip_dino
    image_encoder: str = "vit"  # the cached embedding that becomes the image token
    embedding_dims: dict[str, int] = dataclasses.field(default_factory=dict)  # encoder -> D
    image_tokens: str = "embedding"  # embedding | grid | cells, see inputs.py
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
    intent: str = "embedding"  # embedding | linear (the paper's), see query.py
    decoder: str = "intent"  # intent (the paper's) | modes, see decoder.py
    image_history: tuple[float, ...] = ()  # seconds before the frame of each past frame's images, see inputs.py
    mode_scorer: bool = False  # a head scoring each mode's expected RFS, beside the planner, see scorer.py
    side_tokens: bool = False  # the image encoder's side-camera tokens too (grid or cells), see inputs.py
    side_token_layouts: dict[str, dict] = dataclasses.field(default_factory=dict)  # encoder -> as token_layouts
    # Dropout in every attention and MLP. The paper does not give one; 0.1 is the transformer
    # default and matters on the demo's ~1.5 k frames, where the model would otherwise memorise.
    dropout: float = 0.1

    @property
    def encoders(self) -> tuple[str, ...]:
        """The cached embeddings this model reads, image token first."""
        return tuple(dict.fromkeys((self.image_encoder, *VARIANT_PARTS[self.variant].query.encoders)))

    @property
    def token_encoders(self) -> tuple[str, ...]:
        """The encoders whose cached image tokens this model reads (none with single embeddings)."""
        return self.encoders if self.image_tokens != "embedding" else ()

    @property
    def side_token_encoders(self) -> tuple[str, ...]:
        """The encoders whose cached side-camera tokens this model reads: the image encoder's, or none."""
        return (self.image_encoder,) if self.side_tokens else ()

    @property
    def history_encoder(self) -> str | None:
        """The encoder whose past frames' images this model reads, if it reads any."""
        return self.image_encoder if self.image_history else None

    def check(self) -> None:
        """Refuse, with one ValueError, options no network is built from. The messages name the
        options as `train` takes them, where a user sets them (it passes them on as they are)."""
        for name, values in (("variant", VARIANTS), ("image_tokens", IMAGE_TOKENS), ("intent", INTENT_ENCODINGS),
                             ("decoder", DECODERS)):
            value = getattr(self, name)
            if value not in values:
                raise ValueError(f"--{name.replace('_', '-')} must be one of {list(values)}, got {value!r}")
        if self.image_tokens == "cells" and self.variant == "fusion":
            raise ValueError("--image-tokens cells makes one image token, over which Vision Fusion's attention "
                             "is a constant: use --image-tokens grid with --variant fusion")
        if self.side_tokens and self.image_tokens == "embedding":
            raise ValueError("--side-tokens reads the side cameras' image tokens beside the front ones: give "
                             "--image-tokens grid or cells (the embedding is of the front panorama only)")

    def check_inputs(self) -> None:
        """Refuse, with one ValueError, a config whose cache-given sizes lack an encoder it reads."""
        missing = [name for name in self.encoders if name not in self.embedding_dims]
        if missing:
            raise ValueError(f"ModelConfig.embedding_dims lacks {missing}")
        missing = [name for name in self.token_encoders if name not in self.token_layouts]
        if missing:
            raise ValueError(f"ModelConfig.token_layouts lacks {missing}")
        missing = [name for name in self.side_token_encoders if name not in self.side_token_layouts]
        if missing:
            raise ValueError(f"ModelConfig.side_token_layouts lacks {missing}")


# Named sizes for `--size`. The compact one is small enough for the CPU demo to train all its runs
# in minutes (`python -m bench.train --size paper|compact` measures both).
SIZES = {
    "paper": {},
    "compact": dict(d_model=128, n_heads=4, n_layers=2, d_feedforward=256, d_intent=64,
                    d_decoder=128, decoder_heads=4),
}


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
    side_tokens: int = 0  # the current frame's are followed by this many of its side cameras' (before the past's)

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
            current = (self.fusion.shape[-1] - self.side_tokens) // self.frames
            return (self.context[:, :, None] * self.fusion[..., :current]).sum(1)
        return self.context[:, :(self.image_tokens - self.side_tokens) // self.frames]


class MTRVP(nn.Module):
    """The network: its parts, one per axis (module docstring), built in the order model/mtrvp.py
    created its layers in, so that a seed draws the same initial weights as it did."""

    def __init__(self, config: ModelConfig, normalization: Normalization):
        super().__init__()
        config.check()
        config.check_inputs()
        self.config = config
        parts = VARIANT_PARTS[config.variant]
        self.normalization = InputNormalization(normalization, config.encoders, config.token_encoders,
                                                config.side_token_encoders)
        self.state = StateEncoder(config)
        self.image = image_input(config)
        self.context = parts.context(config)
        self.query = parts.query(config, INTENT_PARTS[config.intent](config.d_intent))
        self.decoder = DECODER_PARTS[config.decoder](config)
        # created after everything else, so that the rest initialises as without history
        self.past_frames = PastFrames(config.image_history, config.d_model) if config.image_history else None
        self.side = side_input(config)  # after that: the rest initialises as without the side cameras
        # created last: the planner initialises as without the scorer
        self.mode_scorer = ModeScorer(config) if config.mode_scorer else None
        self.register_load_state_dict_pre_hook(rename_legacy_keys)  # checkpoints of model/mtrvp.py load too

    def named_parameters(self, prefix: str = "", recurse: bool = True,
                         remove_duplicate: bool = True) -> Iterator[tuple[str, nn.Parameter]]:
        """nn.Module's, in model/mtrvp.py's order (legacy.py): that of the optimiser state in every
        checkpoint, and of clip_grad_norm_'s sum of the gradients' norms. `parameters()` reads it."""
        return legacy_order(super().named_parameters(prefix, recurse, remove_duplicate), prefix)

    def clipping_groups(self) -> list[list[nn.Parameter]]:
        """The planner's parameters (in `parameters()`' order), then the mode scorer's where it has one:
        the groups whose gradients training clips each to its own norm, so that the scorer's gradient
        never scales the planner's."""
        scorer = list(self.mode_scorer.parameters()) if self.mode_scorer is not None else []
        planner = [p for p in self.parameters() if all(p is not q for q in scorer)]
        return [planner, scorer] if scorer else [planner]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                tokens: dict[str, torch.Tensor] | None = None, history: torch.Tensor | None = None,
                history_present: torch.Tensor | None = None, side_tokens: dict[str, torch.Tensor] | None = None,
                mode_scores: bool = False) -> tuple[torch.Tensor, ...]:
        """past [B, 16, 6] metres, intent [B] int64, embeddings encoder -> [B, D] float16, and for a
        grid model tokens encoder -> [B, T, C] float16; with image_history the image encoder's past
        frames [B, H, D] (grid: [B, H, T, C]) float16 and which of them exist [B, H] bool; with
        side_tokens the image encoder's side-camera tokens encoder -> [B, T', C] float16.

        Returns (trajectories [B, K, T, 2] metres in the t=0 ego frame, logits [B, K]), and with
        `mode_scores` (a model with a mode scorer only) the scorer's [B, K] third.
        """
        trajectories, logits, scores, _ = self._predict(past, intent, embeddings, tokens, history, history_present,
                                                        need_weights=False, side_tokens=side_tokens,
                                                        mode_scores=mode_scores)
        return (trajectories, logits, scores) if mode_scores else (trajectories, logits)

    def context_attention(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                          tokens: dict[str, torch.Tensor] | None = None,
                          modes: torch.Tensor | None = None, history: torch.Tensor | None = None,
                          history_present: torch.Tensor | None = None,
                          side_tokens: dict[str, torch.Tensor] | None = None) -> ContextAttention:
        """Where the decoder looks: `forward`'s prediction and its attention weights, for the query
        of the top-1 mode with `decoder="modes"` (`modes` [B], else the most probable one).

        In eval mode only: in training, dropout drops weights and the rest no longer sum to 1.
        """
        if self.training:
            raise RuntimeError("context_attention reads the attention in eval mode (call .eval()): "
                               "dropout would drop some of its weights")
        trajectories, logits, _, (decoder, fusion) = self._predict(past, intent, embeddings, tokens, history,
                                                                   history_present, need_weights=True,
                                                                   side_tokens=side_tokens)
        decoder = self.decoder.query_attention(decoder, logits, modes)  # [B, L]
        image_tokens = decoder.shape[1] - PAST_STEPS if self.context.holds_image else 0
        return ContextAttention(trajectories, logits, decoder, image_tokens, fusion, 1 + len(self.config.image_history),
                                self.side.added_tokens if self.side is not None else 0)

    def _predict(self, past: torch.Tensor, intent: torch.Tensor, embeddings: dict[str, torch.Tensor],
                 tokens: dict[str, torch.Tensor] | None, history: torch.Tensor | None,
                 history_present: torch.Tensor | None, need_weights: bool,
                 side_tokens: dict[str, torch.Tensor] | None = None, mode_scores: bool = False
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None,
                            tuple[torch.Tensor | None, torch.Tensor | None]]:
        """`forward`'s trajectories, logits and mode scores (None unless asked), and where asked the
        attention weights averaged over heads: the decoder's [B, Q, L] over the context and Vision
        Fusion's [B, P, T] (None elsewhere). Without them the attention keeps its fast kernels."""
        if mode_scores and self.mode_scorer is None:
            raise ValueError("this model has no mode scorer to score its modes (ModelConfig.mode_scorer)")
        config, norm = self.config, self.normalization
        cached = tokens if config.token_encoders else embeddings  # encoder -> what this model reads of its images
        images = {name: norm.image(name, cached[name]) for name in config.encoders}  # [B, T, C] or [B, D]

        states = self.state.embed(norm.past(past))  # [B, P, d]
        image = self.image(images[config.image_encoder])  # [B, 1 or T, d]
        if self.side is not None:
            side = norm.side_tokens(config.image_encoder, side_tokens[config.image_encoder])  # [B, T', C]
            image = self.side(image, side)  # [B, 1 or T + T', d]
        if self.past_frames is not None:
            past_images = self.past_frames(self.image, norm.image(config.image_encoder, history), history_present)
            image = torch.cat([image, past_images], dim=1)  # [B, (1 + H) t, d]
        context, fusion_weights = self.context(states, image, self.state, need_weights)  # [B, L, d]
        query = self.query(intent, images)  # [B, d_intent]
        # [B, K, T, 2], [B, K], [B, K, e]
        trajectories, logits, features, decoder_weights = self.decoder(query, context, need_weights)
        scores = self.mode_scorer(features, trajectories, logits) if mode_scores else None  # [B, K]
        # float32 (the heads'), and elementwise, which autocast leaves as it is
        return norm.future(trajectories), logits, scores, (decoder_weights, fusion_weights)  # metres
