"""Frozen image encoders: a batch of front panoramas in, one embedding per frame out.

    name       model                          embedding                        default checkpoint
    vit        ViTModel                       pooler output (768)              google/vit-base-patch16-384
    clip       CLIPVisionModelWithProjection  image_embeds (512)               openai/clip-vit-base-patch32
    dino       Dinov2Model                    CLS after the final layernorm    facebook/dinov2-base
    thumbnail  (no weights)                   16x16 area thumbnail, per-frame standardised (768)

Besides its embedding, each encoder offers image tokens [B, T, D_tokens] (`encode_tokens`, and
`EncoderBatches` from the very forward pass that gives the embedding): a Hugging Face model's patch
tokens (`last_hidden_state` without its CLS) average-pooled to a camera-aligned grid
(features/token_grid.py), the thumbnail its 16x16 cells, 3 values each. ViT and CLIP see the whole
panorama, so their grid cells are the panorama's; DINOv2's centre crop (224 of 256) leaves out 6 %
on each side, so its outer columns are a little narrower in the panorama. With `preprocess
--side-cameras` the side panoramas (SIDE_LEFT | SIDE_RIGHT) join the front ones in the same forward
batches, and give tokens only, pooled to the grid of as many cells per camera (4x2 beside 6x2).

`load_encoder` builds one from a SPEC: its weights come from a Hub name, a checkpoint directory or
`tiny` (features/weights.py), and it sees the panorama through its checkpoint's own preprocessing,
applied in torch on the device (features/preprocessing.py). `EncoderBatches` runs them over the
panoramas of a stage, each batch copied to the device once for every encoder.
"""

from __future__ import annotations

import abc
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from common.device import native_precision, precision_dtype
from common.errors import UsageError
from features.encoder_names import ENCODERS, THUMBNAIL_GRID
from features.panorama import PANORAMA_SIZE
from features.preprocessing import Preprocessing, check_panoramas, upload
from features.thumbnail import thumbnail_embeddings
from features.token_grid import TokenGrid, cell_layout
from features.weights import ARCHITECTURES, architecture_config, load_weights, weights_digest


class ImageEncoder(abc.ABC):
    """A frozen encoder: `encode` maps uint8 RGB panoramas [B, S, S, 3] to float32 [B, dim].

    `metadata` is a JSON-able description (encoder, checkpoint, revision, dimension, pretrained,
    preprocessing, dtype); `identity` is a short hash of everything that changes the embeddings.
    """

    name: str
    dim: int
    metadata: dict
    identity: str

    @abc.abstractmethod
    def encode(self, panoramas: np.ndarray) -> np.ndarray:
        """[B, S, S, 3] uint8 RGB -> [B, dim] float32."""

    def blank_embedding(self) -> np.ndarray:
        """[dim] float32: the embedding of an all-black panorama, for the blank-image ablation."""
        return self.encode(_black_panorama())[0]

    @abc.abstractmethod
    def token_layout(self, grid: TokenGrid) -> dict:
        """{"grid", "dimension", "camera", "row", "column"} of the tokens `encode_tokens` gives."""

    @abc.abstractmethod
    def encode_tokens(self, panoramas: np.ndarray, grid: TokenGrid) -> np.ndarray:
        """[B, S, S, 3] uint8 RGB -> [B, T, D_tokens] float32, in `token_layout` order."""

    def blank_tokens(self, grid: TokenGrid) -> np.ndarray:
        """[T, D_tokens] float32: the tokens of an all-black panorama."""
        return self.encode_tokens(_black_panorama(), grid)[0]


def _black_panorama() -> np.ndarray:
    return np.zeros((1, PANORAMA_SIZE, PANORAMA_SIZE, 3), dtype=np.uint8)


def _identity(name: str, fields: dict) -> str:
    text = json.dumps(fields, sort_keys=True, default=str)
    return f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"


class ThumbnailEncoder(ImageEncoder):
    """The weight-free thumbnail feature (features/thumbnail.py) of a grid x grid RGB image; in
    preprocessing the decode workers compute it, on this encoder's grid."""

    def __init__(self, grid: int = THUMBNAIL_GRID):
        if grid < 1:
            raise UsageError(f"thumbnail grid must be at least 1, got {grid}")
        self.grid = grid
        self.name = "thumbnail"
        self.dim = grid * grid * 3
        self.metadata = {
            "encoder": self.name, "checkpoint": None, "revision": None, "dimension": self.dim,
            "parameters": 0, "pretrained": False, "dtype": "float32", "grid": grid,
            "preprocessing": {"size": [grid, grid], "crop": None, "mean": None, "std": None, "resample": "area"},
        }
        self.identity = _identity(self.name, self.metadata)

    def encode(self, panoramas: np.ndarray) -> np.ndarray:
        check_panoramas(panoramas)
        return thumbnail_embeddings(panoramas, self.grid)

    def token_layout(self, grid: TokenGrid) -> dict:
        """Its own grid's cells, whatever grid the HF encoders pool to (over a panorama of the grid's
        cameras): each cell is already a token."""
        return {"grid": f"{self.grid}x{self.grid}", "dimension": 3, **cell_layout(self.grid, self.grid, grid.cameras)}

    def encode_tokens(self, panoramas: np.ndarray, grid: TokenGrid) -> np.ndarray:
        return self.cells(self.encode(panoramas))

    def cells(self, embeddings: np.ndarray) -> np.ndarray:
        """[B, grid * grid * 3] thumbnail embeddings -> their cells as tokens [B, grid * grid, 3]."""
        return embeddings.reshape(len(embeddings), self.grid * self.grid, 3)


class PretrainedEncoder(ImageEncoder):
    """A Hugging Face vision model, frozen, in eval mode, on one device; autocast on CUDA (bf16, or
    fp16 on GPUs older than compute capability 8.0), float32 elsewhere."""

    def __init__(self, name: str, model: torch.nn.Module, preprocessing: Preprocessing, metadata: dict,
                 device: torch.device, autocast_dtype: torch.dtype | None):
        self.name = name
        self.model = model
        self.preprocessing = preprocessing
        self.metadata = metadata
        self.dim = metadata["dimension"]
        self.device = device
        self.autocast_dtype = autocast_dtype
        self.identity = _identity(name, {
            "encoder": name, "config": architecture_config(model.config), "weights": weights_digest(model),
            "preprocessing": metadata["preprocessing"], "dtype": metadata["dtype"]})
        self._embedding = ARCHITECTURES[name].embedding

    def encode(self, panoramas: np.ndarray) -> np.ndarray:
        check_panoramas(panoramas)
        return self.embed(upload(panoramas, self.device))[0].cpu().numpy()

    def encode_tokens(self, panoramas: np.ndarray, grid: TokenGrid) -> np.ndarray:
        check_panoramas(panoramas)
        return self.embed(upload(panoramas, self.device), grid)[1].cpu().numpy()

    def token_layout(self, grid: TokenGrid) -> dict:
        return {"grid": grid.spec, "dimension": self.model.config.hidden_size, **grid.layout()}

    def embed(self, panoramas: torch.Tensor, grid: TokenGrid | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """uint8 RGB [B, S, S, 3] on the device -> (float32 embeddings [B, dim], and with a grid its
        float32 tokens [B, T, hidden], else None) on the device, from one forward pass, queued there:
        nothing waits for the result until it is copied out."""
        embeddings, hidden = self.forward_pass(panoramas)
        with torch.inference_mode():
            tokens = None if grid is None else pool_patches(hidden.float(), grid)
        return embeddings.float(), tokens

    def forward_pass(self, panoramas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 RGB [B, S, S, 3] on the device -> (embeddings [B, dim], the last hidden state
        [B, 1 + h * w, hidden]) in the autocast dtype, queued on the device."""
        with torch.inference_mode():
            pixels = self.preprocessing(panoramas)  # [B, 3, H, W]
            with torch.autocast(self.device.type, dtype=self.autocast_dtype,
                                enabled=self.autocast_dtype is not None):
                output = self.model(pixel_values=pixels)
                embeddings = self._embedding(output)  # [B, D]
        return embeddings, output.last_hidden_state


def pool_patches(hidden: torch.Tensor, grid: TokenGrid) -> torch.Tensor:
    """[B, 1 + h * w, C] (CLS first, then the square patch grid row-major) -> [B, rows * columns, C],
    each token the mean of the patches in its grid cell (adaptive pooling: cells share a patch
    where h is not a multiple of the grid)."""
    patches = hidden[:, 1:]  # [B, h * w, C]
    side = math.isqrt(patches.shape[1])
    if side * side != patches.shape[1]:
        raise UsageError(f"{patches.shape[1]} patch tokens are not a square grid")
    image = patches.transpose(1, 2).reshape(len(hidden), -1, side, side)  # [B, C, h, w]
    pooled = F.adaptive_avg_pool2d(image, (grid.rows, grid.columns))  # [B, C, rows, columns]
    return pooled.flatten(2).transpose(1, 2)  # [B, rows * columns, C]


class EncoderBatches:
    """Panoramas in, in any number at a time; embeddings out, per encoder, from full batches, and the
    tokens of the encoders given a grid, from the same forward pass.

    `add` copies the panoramas into the batch being filled, host memory that is pinned for a GPU
    (its caller's array may be reused as soon as it returns). A full batch goes to the device once,
    for every encoder, without the host waiting for it; the outputs stay there until `results`, the
    one place that waits for the device, so that the host goes on filling the next batch while the
    device computes this one. Tokens are kept there as float16, the cache's type.

    With side grids, a batch also holds its frames' side panoramas (those that have them): an
    encoder given a side grid runs once over its front and side panoramas together, or over the
    side ones alone where its front outputs are not wanted (`front`), and keeps their pooled tokens.
    Where no encoder runs over the front panoramas, they are only counted into batches, not copied.
    """

    def __init__(self, encoders: dict[str, PretrainedEncoder], batch_size: int, device: torch.device,
                 grids: dict[str, TokenGrid] | None = None, side_grids: dict[str, TokenGrid] | None = None,
                 front: set[str] | None = None):
        self.encoders, self.batch_size, self.device = encoders, batch_size, device
        self.grids = grids or {}  # encoder -> the grid of its tokens, for those whose tokens are wanted
        self.side_grids = side_grids or {}  # encoder -> the grid of its side tokens, for those whose are wanted
        self.front = set(encoders) if front is None else front  # the encoders whose front outputs are wanted
        # Whether any encoder runs over the front panoramas: not where each wants its side tokens alone.
        self.front_runs = any(name in self.front or name not in self.side_grids for name in encoders)
        self.filling: torch.Tensor | None = None  # [batch_size, S, S, 3] uint8 on the host
        self.filled = 0  # panoramas in it
        self.filling_sides: torch.Tensor | None = None  # [batch_size, S, S, 3] uint8: their side panoramas
        self.sides_filled = 0
        self.embeddings: dict[str, list[torch.Tensor]] = {name: [] for name in encoders if name in self.front}
        self.tokens: dict[str, list[torch.Tensor]] = {name: [] for name in self.grids}  # [B, T, C] each
        self.side_tokens: dict[str, list[torch.Tensor]] = {name: [] for name in self.side_grids}  # [m, T', C]

    def add(self, panoramas: np.ndarray, sides: np.ndarray | None = None, with_sides: np.ndarray | None = None) -> None:
        """[n, S, S, 3] uint8 RGB, copied (only counted where no encoder runs over them); with side
        grids, `sides` [m, S, S, 3] the side panoramas of those frames where `with_sides` [n] bool is
        True (m of them), in the same order."""
        check_panoramas(panoramas)
        ends = None if sides is None else np.cumsum(with_sides)  # [n] side panoramas up to each frame
        taken = 0
        while taken < len(panoramas):
            if not self.filled:
                # On a GPU a new pinned buffer each batch: torch's pinned allocator gives back one whose
                # copy to the device has finished, so no batch is overwritten while it travels.
                shape, pinned = (self.batch_size, *panoramas.shape[1:]), self.device.type == "cuda"
                if self.front_runs:
                    self.filling = torch.empty(shape, dtype=torch.uint8, pin_memory=pinned)
                if self.side_grids:
                    self.filling_sides = torch.empty(shape, dtype=torch.uint8, pin_memory=pinned)
            part = panoramas[taken:taken + self.batch_size - self.filled]
            if self.filling is not None:
                self.filling.numpy()[self.filled:self.filled + len(part)] = part
            if ends is not None:
                own = sides[ends[taken - 1] if taken else 0:ends[taken + len(part) - 1]]  # those frames' sides
                self.filling_sides.numpy()[self.sides_filled:self.sides_filled + len(own)] = own
                self.sides_filled += len(own)
            self.filled += len(part)
            taken += len(part)
            if self.filled == self.batch_size:
                self.flush()

    def flush(self) -> None:
        """Send the batch being filled, whole or not, to the encoders."""
        if self.filled:
            batch = None if self.filling is None else self.filling[:self.filled]
            sides = None if self.filling_sides is None else self.filling_sides[:self.sides_filled]
            self.filling, self.filled = None, 0
            self.filling_sides, self.sides_filled = None, 0
            self._run(self._to_device(batch), self._to_device(sides))

    def _to_device(self, batch: torch.Tensor | None) -> torch.Tensor | None:
        return batch.to(self.device, non_blocking=True) if batch is not None and self.device.type == "cuda" else batch

    def results(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(encoder -> [N, D] float32 embeddings, encoder -> [N, T, C] float16 tokens for those given
        a grid, encoder -> [M, T', C] float16 side tokens for those given a side grid, M the frames
        that had side panoramas) of every panorama added and flushed, in order; waits for the device,
        and lets go of its copies of them."""
        embeddings = {name: (torch.cat(batches).cpu().numpy() if batches
                             else np.zeros((0, self.encoders[name].dim), np.float32))
                      for name, batches in self.embeddings.items()}
        tokens = self._gathered(self.tokens, self.grids)
        side_tokens = self._gathered(self.side_tokens, self.side_grids)
        self.embeddings = {name: [] for name in self.embeddings}
        self.tokens = {name: [] for name in self.grids}
        self.side_tokens = {name: [] for name in self.side_grids}
        return embeddings, tokens, side_tokens

    def _gathered(self, kept: dict[str, list[torch.Tensor]], grids: dict[str, TokenGrid]) -> dict[str, np.ndarray]:
        """encoder -> its batches' tokens [N, T, C] float16, one array (none: [0, T, C])."""
        gathered = {}
        for name, batches in kept.items():
            layout = self.encoders[name].token_layout(grids[name])
            gathered[name] = (torch.cat(batches).cpu().numpy() if batches else
                              np.zeros((0, len(layout["camera"]), layout["dimension"]), np.float16))
        return gathered

    def _run(self, batch: torch.Tensor | None, sides: torch.Tensor | None) -> None:
        """[B, S, S, 3] uint8 on the device (None where no encoder runs over them), and their frames'
        side panoramas [m, S, S, 3] where side tokens are wanted, through every encoder, queued there."""
        for name, encoder in self.encoders.items():
            if name not in self.side_grids:
                embeddings, tokens = encoder.embed(batch, self.grids.get(name))
            else:
                embeddings, tokens = self._run_with_sides(name, encoder, batch, sides)
            if name in self.front:
                self.embeddings[name].append(embeddings)  # [B, D] float32
            if tokens is not None:
                self.tokens[name].append(tokens.half())  # [B, T, C] float16

    def _run_with_sides(self, name: str, encoder: PretrainedEncoder, batch: torch.Tensor | None, sides: torch.Tensor
                        ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """One forward pass over the front panoramas [B] (where `front` wants them) and the side ones
        [m]: keeps the side tokens [m, T', C]; returns the front's (embeddings, tokens), None where
        not wanted."""
        front = name in self.front
        images = torch.cat([batch, sides]) if front else sides  # [B + m or m, S, S, 3]
        if not len(images):
            return None, None
        embeddings, hidden = encoder.forward_pass(images)
        with torch.inference_mode():
            first = len(batch) if front else 0  # the side panoramas' first row
            if len(sides):
                self.side_tokens[name].append(pool_patches(hidden[first:].float(), self.side_grids[name]).half())
            if not front:
                return None, None
            grid = self.grids.get(name)
            return embeddings[:first].float(), None if grid is None else pool_patches(hidden[:first].float(), grid)


def _thumbnail_grid(spec: str | None) -> int:
    if spec is None:
        return THUMBNAIL_GRID
    if not str(spec).isdigit():
        raise UsageError(f"the thumbnail SPEC is its grid size, a positive integer; got {spec!r}")
    return int(spec)


def load_encoder(name: str, spec: str | None = None, device: str = "cpu",
                 backbones_dir: str | Path | None = None, precision: str | None = None) -> ImageEncoder:
    """The encoder `name` (one of ENCODERS) with the weights `spec`: None for the default checkpoint,
    a Hub name, a checkpoint directory or `tiny` (saved under `backbones_dir`); for `thumbnail`, the
    grid size. It computes in `precision` (common/device.py's PRECISIONS; None: the device's own).
    Raises `UsageError` with what to do when the weights are not available."""
    if name not in ENCODERS:
        raise UsageError(f"unknown encoder {name!r}; choose from {', '.join(ENCODERS)}")
    if name == "thumbnail":
        return ThumbnailEncoder(_thumbnail_grid(spec))
    torch_device = torch.device(device)
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"device {device!r} asked for, but CUDA is not available here")
    precision = precision or native_precision(torch_device)
    dtype = precision_dtype(precision, torch_device)  # refused before loading
    weights = load_weights(name, spec, torch_device, backbones_dir)
    preprocessing = Preprocessing.from_processor(weights.processor, weights.source)
    metadata = {
        "encoder": name, "checkpoint": weights.checkpoint, "revision": weights.revision,
        "dimension": ARCHITECTURES[name].dimension(weights.model.config),
        "parameters": sum(p.numel() for p in weights.model.parameters()),  # for the submission's model size
        "pretrained": weights.pretrained,
        "preprocessing": preprocessing.describe(),
        "dtype": precision,
    }
    if name == "vit":
        metadata["pooler_pretrained"] = metadata["pretrained"] and not weights.pooler_seeded
    return PretrainedEncoder(name, weights.model, preprocessing, metadata, torch_device, dtype)
