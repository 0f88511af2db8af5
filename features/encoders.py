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
on each side, so its outer columns are a little narrower in the panorama.

A SPEC names the weights: a Hub name (read from the local Hugging Face cache first; only if it is
not there, one short probe of the Hub, then the download; never online when HF_HUB_OFFLINE /
TRANSFORMERS_OFFLINE say so), a checkpoint directory, or `tiny`, a small randomly
initialised model of the same architecture built from a fixed seed and saved under `backbones_dir`,
then loaded from there exactly like a downloaded checkpoint (for tests and smoke runs).

Each model sees the panorama through its own checkpoint's preprocessing (resize, center crop,
rescale, normalise), read from the checkpoint's image processor and applied here in torch, batched
on the device: on a GPU the model takes a few milliseconds a frame, less than the processors' PIL
path on a CPU core. The resize runs as PIL does, horizontal pass then vertical, each rounded to
uint8, which reproduces the PIL processor to one grey level: on a CPU by torch's uint8 kernel (a
port of Pillow-SIMD's), elsewhere by two float passes, each rounded.

`google/vit-base-patch16-384` is an ImageNet classification checkpoint (`ViTForImageClassification`,
which has no pooler), so it holds no `pooler.dense` weights and `ViTModel.from_pretrained` would
initialise the pooler at random, differently on every run. The pooler is then initialised from
`POOLER_SEED`, with a warning, and the metadata says `pooler_pretrained: false`.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Callable, Sequence

import huggingface_hub
import numpy as np
import torch
import torch.nn.functional as F
import transformers
from huggingface_hub import try_to_load_from_cache
from transformers.image_utils import PILImageResampling
from transformers.utils import CONFIG_NAME, IMAGE_PROCESSOR_NAME

from common.device import autocast_dtype
from common.errors import UsageError
from features.encoder_names import DEFAULT_CHECKPOINTS, ENCODERS, THUMBNAIL_GRID, TINY
from features.panorama import PANORAMA_SIZE
from features.thumbnail import thumbnail_embeddings
from features.token_grid import TokenGrid, cell_layout

TINY_SEED = 0
POOLER_SEED = 0  # initialises a ViT pooler that the checkpoint lacks
RANDOM_INIT_FILE = "random_init.json"  # in a checkpoint directory: its weights are random, from a seed
HUB_PROBE_S = 3.0  # the one reachability check before a download: an unreachable Hub costs this, not retries
_OFFLINE_VARIABLES = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
_TRUE = {"1", "ON", "YES", "TRUE"}  # how huggingface_hub reads a boolean environment variable
_RESAMPLE_MODES = {PILImageResampling.BILINEAR: "bilinear", PILImageResampling.BICUBIC: "bicubic"}
# Config entries that record where a model came from, not what it computes.
_PROVENANCE_KEYS = {"architectures", "dtype", "torch_dtype", "transformers_version"}


@dataclasses.dataclass(frozen=True)
class _Architecture:
    """What differs between the three Hugging Face encoders."""

    # Class names, resolved on use: importing the model code costs seconds that `--help` should not.
    model_class_name: str
    config_class_name: str
    embedding: Callable  # model output -> [B, D]
    dimension: Callable  # config -> D
    processor: dict  # preprocessor_config.json as the default checkpoint ships it
    sizes: dict  # "tiny" / "base" -> config arguments of a random checkpoint

    @property
    def model_class(self) -> type:
        return getattr(transformers, self.model_class_name)

    @property
    def config_class(self) -> type:
        return getattr(transformers, self.config_class_name)


_IMAGENET_MEAN, _IMAGENET_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
_CLIP_MEAN, _CLIP_STD = [0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]
# Tiny models keep the real input and patch sizes (the token count, hence the attention pattern) and
# shrink the width and depth, so that a test builds and runs one in well under a second on a CPU;
# "base" is the default checkpoint's architecture (ViT-B/16-384, CLIP ViT-B/32, DINOv2-B/14).
_TINY = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2)
_BASE = dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12)

_ARCHITECTURES = {
    "vit": _Architecture(
        model_class_name="ViTModel", config_class_name="ViTConfig",
        embedding=lambda output: output.pooler_output,
        dimension=lambda config: config.pooler_output_size or config.hidden_size,
        processor={"feature_extractor_type": "ViTFeatureExtractor", "do_resize": True, "size": 384,
                   "resample": 2, "do_normalize": True, "image_mean": [0.5] * 3, "image_std": [0.5] * 3},
        sizes={"tiny": dict(_TINY, intermediate_size=64, image_size=384, patch_size=16),
               "base": dict(_BASE, intermediate_size=3072, image_size=384, patch_size=16)}),
    "clip": _Architecture(
        model_class_name="CLIPVisionModelWithProjection", config_class_name="CLIPVisionConfig",
        embedding=lambda output: output.image_embeds,
        dimension=lambda config: config.projection_dim,
        processor={"feature_extractor_type": "CLIPFeatureExtractor", "do_resize": True, "size": 224,
                   "resample": 3, "do_center_crop": True, "crop_size": 224, "do_normalize": True,
                   "image_mean": _CLIP_MEAN, "image_std": _CLIP_STD},
        sizes={"tiny": dict(_TINY, intermediate_size=64, image_size=224, patch_size=32, projection_dim=32),
               "base": dict(_BASE, intermediate_size=3072, image_size=224, patch_size=32, projection_dim=512)}),
    "dino": _Architecture(
        model_class_name="Dinov2Model", config_class_name="Dinov2Config",
        embedding=lambda output: output.pooler_output,  # last_hidden_state[:, 0] after the layernorm
        dimension=lambda config: config.hidden_size,
        processor={"image_processor_type": "BitImageProcessor", "do_resize": True, "size": {"shortest_edge": 256},
                   "resample": 3, "do_center_crop": True, "crop_size": {"height": 224, "width": 224},
                   "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True,
                   "image_mean": _IMAGENET_MEAN, "image_std": _IMAGENET_STD, "do_convert_rgb": True},
        sizes={"tiny": dict(_TINY, mlp_ratio=2, image_size=518, patch_size=14),
               "base": dict(_BASE, mlp_ratio=4, image_size=518, patch_size=14)}),
}


def _check_panoramas(panoramas: np.ndarray) -> None:
    if not (isinstance(panoramas, np.ndarray) and panoramas.dtype == np.uint8 and panoramas.ndim == 4
            and panoramas.shape[3] == 3 and panoramas.shape[1] == panoramas.shape[2]):
        shape = getattr(panoramas, "shape", None)
        raise UsageError(f"encoders take uint8 RGB panoramas [B, S, S, 3], got {type(panoramas).__name__} "
                         f"{getattr(panoramas, 'dtype', '')} {shape}")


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
        _check_panoramas(panoramas)
        return thumbnail_embeddings(panoramas, self.grid)

    def token_layout(self, grid: TokenGrid) -> dict:
        """Its own grid's cells, whatever grid the HF encoders pool to: each cell is already a token."""
        return {"grid": f"{self.grid}x{self.grid}", "dimension": 3, **cell_layout(self.grid, self.grid)}

    def encode_tokens(self, panoramas: np.ndarray, grid: TokenGrid) -> np.ndarray:
        return self.cells(self.encode(panoramas))

    def cells(self, embeddings: np.ndarray) -> np.ndarray:
        """[B, grid * grid * 3] thumbnail embeddings -> their cells as tokens [B, grid * grid, 3]."""
        return embeddings.reshape(len(embeddings), self.grid * self.grid, 3)


@dataclasses.dataclass(frozen=True)
class Preprocessing:
    """A checkpoint's image preprocessing, as its image processor defines it, applied in torch.

    resize: {"height": h, "width": w} or {"shortest_edge": s}, or None for no resize.
    crop: (height, width) of the center crop after the resize, or None.
    """

    resize: dict | None
    resample: str | None
    crop: tuple[int, int] | None
    rescale: float | None
    mean: tuple[float, ...] | None
    std: tuple[float, ...] | None

    @classmethod
    def from_processor(cls, processor, source: str) -> "Preprocessing":
        resize = None
        if processor.do_resize:
            size = processor.size
            if size.height and size.width:
                resize = {"height": size.height, "width": size.width}
            elif size.shortest_edge and not size.longest_edge:
                resize = {"shortest_edge": size.shortest_edge}
            else:
                raise UsageError(f"{source}: image processor size {size} is not supported")
        resample = _RESAMPLE_MODES.get(processor.resample)
        if resize is not None and resample is None:
            raise UsageError(f"{source}: image processor resample {processor.resample} is not supported "
                             f"(only bilinear and bicubic)")
        crop = (processor.crop_size.height, processor.crop_size.width) if processor.do_center_crop else None
        return cls(resize=resize, resample=resample if resize is not None else None, crop=crop,
                   rescale=processor.rescale_factor if processor.do_rescale else None,
                   mean=tuple(processor.image_mean) if processor.do_normalize else None,
                   std=tuple(processor.image_std) if processor.do_normalize else None)

    def describe(self) -> dict:
        """The JSON-able form that goes into an encoder's metadata."""
        return {"size": self.resize, "crop": list(self.crop) if self.crop else None,
                "rescale": self.rescale, "mean": list(self.mean) if self.mean else None,
                "std": list(self.std) if self.std else None, "resample": self.resample}

    def resized_shape(self, height: int, width: int) -> tuple[int, int]:
        """(height, width) after the resize, by the Hugging Face processors' rule."""
        if self.resize is None:
            return height, width
        if "shortest_edge" in self.resize:
            short, long = sorted((height, width))
            edge = self.resize["shortest_edge"]
            scaled = int(edge * long / short)  # truncated, as the processors do
            return (edge, scaled) if height <= width else (scaled, edge)
        return self.resize["height"], self.resize["width"]

    def uint8_resize(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """uint8 [B, 3, S, S] on the CPU -> float32 [B, 3, height, width]: torch's uint8 kernel (a
        port of Pillow-SIMD's, CPU only) does PIL's two rounded passes, many times faster than
        `float_resize` (`python -m bench.encoders` measures both)."""
        return F.interpolate(x, size=(height, width), mode=self.resample, antialias=True).float()

    def float_resize(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """float32 [B, 3, S, S] 0..255 -> [B, 3, height, width]: PIL's resize in float, a horizontal
        pass, then a vertical one, each rounded to uint8 as PIL rounds them."""
        if width != x.shape[3]:
            x = F.interpolate(x, size=(x.shape[2], width), mode=self.resample, antialias=True)
            x = x.clamp_(0, 255).round_()
        if height != x.shape[2]:
            x = F.interpolate(x, size=(height, width), mode=self.resample, antialias=True)
            x = x.clamp_(0, 255).round_()
        return x

    def __call__(self, panoramas: torch.Tensor) -> torch.Tensor:
        """uint8 [B, S, S, 3] on the device -> float32 pixel values [B, 3, H, W]."""
        x = panoramas.permute(0, 3, 1, 2)  # [B, 3, S, S] uint8, channels last in memory
        height, width = self.resized_shape(x.shape[2], x.shape[3])
        if (height, width) == (x.shape[2], x.shape[3]):
            x = x.float()
        elif x.device.type == "cpu":
            x = self.uint8_resize(x, height, width)
        else:
            x = self.float_resize(x.float(), height, width)
        if self.crop is not None:
            crop_height, crop_width = self.crop
            if crop_height > height or crop_width > width:
                raise UsageError(f"center crop {self.crop} is larger than the resized panorama {(height, width)}")
            top, left = (height - crop_height) // 2, (width - crop_width) // 2
            x = x[:, :, top:top + crop_height, left:left + crop_width]  # [B, 3, crop_h, crop_w]
        if self.rescale is not None:
            x = x * self.rescale
        if self.mean is not None:
            x = (x - _per_channel(self.mean, x.device)) / _per_channel(self.std, x.device)
        return x.contiguous()


@functools.cache
def _per_channel(values: tuple[float, ...], device: torch.device) -> torch.Tensor:
    """[1, C, 1, 1] on the device, made once: a fresh host-to-device copy on every batch would
    wait for the GPU to finish all the work queued before it."""
    return torch.tensor(values).view(1, -1, 1, 1).to(device)


def upload(panoramas: Sequence[np.ndarray], device: torch.device) -> torch.Tensor:
    """uint8 RGB panoramas (B of [S, S, 3], or one [B, S, S, 3] array) -> [B, S, S, 3] on `device`.

    On CUDA in one copy from pinned memory that the host does not wait for (the kernels that read
    the batch queue behind it), so that every encoder of a batch shares one transfer.
    """
    if device.type != "cuda":
        return torch.from_numpy(panoramas if isinstance(panoramas, np.ndarray) else np.stack(panoramas))
    pinned = torch.empty((len(panoramas), *panoramas[0].shape), dtype=torch.uint8, pin_memory=True)
    np.stack(panoramas, out=pinned.numpy())
    return pinned.to(device, non_blocking=True)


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
            "encoder": name, "config": _architecture_config(model.config), "weights": _weights_digest(model),
            "preprocessing": metadata["preprocessing"], "dtype": metadata["dtype"]})
        self._embedding = _ARCHITECTURES[name].embedding

    def encode(self, panoramas: np.ndarray) -> np.ndarray:
        _check_panoramas(panoramas)
        return self.embed(upload(panoramas, self.device))[0].cpu().numpy()

    def encode_tokens(self, panoramas: np.ndarray, grid: TokenGrid) -> np.ndarray:
        _check_panoramas(panoramas)
        return self.embed(upload(panoramas, self.device), grid)[1].cpu().numpy()

    def token_layout(self, grid: TokenGrid) -> dict:
        return {"grid": grid.spec, "dimension": self.model.config.hidden_size, **grid.layout()}

    def embed(self, panoramas: torch.Tensor, grid: TokenGrid | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """uint8 RGB [B, S, S, 3] on the device -> (float32 embeddings [B, dim], and with a grid its
        float32 tokens [B, T, hidden], else None) on the device, from one forward pass, queued there:
        nothing waits for the result until it is copied out."""
        with torch.inference_mode():
            pixels = self.preprocessing(panoramas)  # [B, 3, H, W]
            with torch.autocast(self.device.type, dtype=self.autocast_dtype,
                                enabled=self.autocast_dtype is not None):
                output = self.model(pixel_values=pixels)
                embeddings = self._embedding(output)  # [B, D]
            tokens = None if grid is None else pool_patches(output.last_hidden_state.float(), grid)
        return embeddings.float(), tokens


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

    Each batch goes to the device once, for every encoder, and the embeddings stay there until
    `finish`, the one place that waits for the device: the host goes on collecting the next batch
    while the device computes this one. Tokens are kept there as float16, the cache's type.
    """

    def __init__(self, encoders: dict[str, PretrainedEncoder], batch_size: int, device: torch.device,
                 grids: dict[str, TokenGrid] | None = None):
        self.encoders, self.batch_size, self.device = encoders, batch_size, device
        self.grids = grids or {}  # encoder -> the grid of its tokens, for those whose tokens are wanted
        self.pending: list[np.ndarray] = []  # [S, S, 3] uint8 each
        self.embeddings: dict[str, list[torch.Tensor]] = {name: [] for name in encoders}  # [B, D] each
        self.tokens: dict[str, list[torch.Tensor]] = {name: [] for name in self.grids}  # [B, T, C] each

    def add(self, panoramas: np.ndarray) -> None:
        """[n, S, S, 3] uint8 RGB."""
        self.pending.extend(panoramas)
        while len(self.pending) >= self.batch_size:
            self._run(self.pending[:self.batch_size])
            self.pending = self.pending[self.batch_size:]

    def finish(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(encoder -> [N, D] float32 embeddings, encoder -> [N, T, C] float16 tokens for those given
        a grid) of every panorama added, in order."""
        if self.pending:
            self._run(self.pending)
            self.pending = []
        embeddings = {name: (torch.cat(batches).cpu().numpy() if batches
                             else np.zeros((0, self.encoders[name].dim), np.float32))
                      for name, batches in self.embeddings.items()}
        tokens = {}
        for name, batches in self.tokens.items():
            layout = self.encoders[name].token_layout(self.grids[name])
            tokens[name] = (torch.cat(batches).cpu().numpy() if batches else
                            np.zeros((0, len(layout["camera"]), layout["dimension"]), np.float16))
        return embeddings, tokens

    def _run(self, panoramas: list[np.ndarray]) -> None:
        batch = upload(panoramas, self.device)  # [B, S, S, 3] uint8
        for name, encoder in self.encoders.items():
            embeddings, tokens = encoder.embed(batch, self.grids.get(name))
            self.embeddings[name].append(embeddings)  # [B, D] float32
            if tokens is not None:
                self.tokens[name].append(tokens.half())  # [B, T, C] float16


def _architecture_config(config) -> dict:
    return {key: value for key, value in config.to_dict().items()
            if not key.startswith("_") and key not in _PROVENANCE_KEYS}


def _weights_digest(model: torch.nn.Module) -> str:
    """sha256 over every parameter and buffer: the checkpoint's identity, wherever it was loaded from."""
    digest = hashlib.sha256()
    for key, tensor in sorted(model.state_dict().items()):
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def _offline() -> bool:
    # Read at call time: huggingface_hub reads its own flag once, at import.
    return any(os.environ.get(variable, "").upper() in _TRUE for variable in _OFFLINE_VARIABLES)


def _hub_revision(spec: str) -> str | None:
    """The commit hash of the cached snapshot a Hub name resolves to, if it is cached."""
    cached = try_to_load_from_cache(spec, CONFIG_NAME)
    if not isinstance(cached, str):
        return None
    snapshot = Path(cached).parent  # .../models--org--name/snapshots/<commit>/config.json
    return snapshot.name if snapshot.parent.name == "snapshots" else None


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def _is_repo_id(spec: str) -> bool:
    try:
        huggingface_hub.utils.validate_repo_id(spec)
    except huggingface_hub.errors.HFValidationError:
        return False
    return True


def _hub_unreachable(spec: str) -> str | None:
    """Why the Hub cannot give `spec` now, from one request of at most HUB_PROBE_S; None if it can."""
    try:
        huggingface_hub.HfApi().model_info(spec, timeout=HUB_PROBE_S)
    except huggingface_hub.errors.RepositoryNotFoundError:
        return "the Hub has no such model (or it is private: log in with `hf auth login`)"
    except Exception as error:  # noqa: BLE001 - whatever stops the probe (DNS, proxy, timeout, HTTP) stops a download
        return f"the Hub cannot be reached ({type(error).__name__}: {_first_line(error)})"
    return None


def _weights_unavailable(name: str, spec: str, reason: str) -> UsageError:
    if Path(spec).is_dir():
        return UsageError(f"{name} checkpoint directory {spec} does not load: {reason}")
    return UsageError(
        f"{name} weights {spec!r} are not here: not in the Hugging Face cache, and {reason}; on a machine with "
        f"internet run `hf download {spec}` (`huggingface-cli download` with older huggingface_hub), copy the "
        f"cache (HF_HOME) or the snapshot directory here and pass that directory as the {name} SPEC; the SPEC "
        f"'{TINY}' builds a small random model for tests")


def _from_pretrained(architecture: _Architecture, source: str, local_files_only: bool):
    # Only the processor's settings are read; the PIL backend needs no torchvision.
    processor = transformers.AutoImageProcessor.from_pretrained(source, backend="pil",
                                                                local_files_only=local_files_only)
    model, loading = architecture.model_class.from_pretrained(source, local_files_only=local_files_only,
                                                              output_loading_info=True)
    return processor, model, loading


def _seed_pooler(model: transformers.ViTModel) -> None:
    """Initialise the pooler's dense layer as ViT's own init does, but from a fixed seed."""
    generator = torch.Generator().manual_seed(POOLER_SEED)
    with torch.no_grad():
        torch.nn.init.normal_(model.pooler.dense.weight, std=model.config.initializer_range, generator=generator)
        torch.nn.init.zeros_(model.pooler.dense.bias)


def _load_pretrained(name: str, source: str, checkpoint: str, device: torch.device) -> PretrainedEncoder:
    """Load a checkpoint (Hub name or directory) through `from_pretrained`, frozen, on the device."""
    architecture = _ARCHITECTURES[name]
    local = Path(source).is_dir()
    try:  # a directory, or a Hub name already in the local cache: no network
        processor, model, loading = _from_pretrained(architecture, source, local_files_only=True)
    except OSError as error:
        if local:
            raise _weights_unavailable(name, source, _first_line(error)) from None
        if _offline():
            raise _weights_unavailable(name, source, "the Hub is off (HF_HUB_OFFLINE)") from None
        # One short probe first: an unreachable Hub would otherwise cost minutes of retries.
        unreachable = _hub_unreachable(source)
        if unreachable is not None:
            raise _weights_unavailable(name, source, unreachable) from None
        try:
            processor, model, loading = _from_pretrained(architecture, source, local_files_only=False)
        except OSError as error:
            raise _weights_unavailable(name, source, _first_line(error)) from None
    missing = sorted(loading["missing_keys"])
    pooler_missing = name == "vit" and any(key.startswith("pooler.") for key in missing)
    lacking = [key for key in missing if not (name == "vit" and key.startswith("pooler."))]
    if lacking:
        raise UsageError(f"{source} is not a {name} checkpoint: {architecture.model_class.__name__} weights "
                         f"missing from it: {', '.join(lacking[:3])}{' ...' if len(lacking) > 3 else ''}")
    if pooler_missing:
        _seed_pooler(model)
        warnings.warn(f"{source} has no ViT pooler weights (a classification checkpoint): the pooler is "
                      f"initialised from seed {POOLER_SEED}, so its embeddings are reproducible but the "
                      f"pooler is not pretrained (metadata pooler_pretrained: false)", stacklevel=3)
    model.eval().requires_grad_(False).to(device)

    preprocessing = Preprocessing.from_processor(processor, source)
    dtype = autocast_dtype(device)
    metadata = {
        "encoder": name, "checkpoint": checkpoint, "revision": None if local else _hub_revision(source),
        "dimension": architecture.dimension(model.config),
        "parameters": sum(p.numel() for p in model.parameters()),  # for the submission's model size
        "pretrained": not (local and (Path(source) / RANDOM_INIT_FILE).is_file()),
        "preprocessing": preprocessing.describe(),
        "dtype": str(dtype or torch.float32).removeprefix("torch."),
    }
    if name == "vit":
        metadata["pooler_pretrained"] = metadata["pretrained"] and not pooler_missing
    return PretrainedEncoder(name, model, preprocessing, metadata, device, dtype)


def save_random_checkpoint(name: str, directory: str | Path, size: str = TINY, seed: int = TINY_SEED) -> Path:
    """A randomly initialised `name` model ("tiny", or "base" = the real checkpoint's architecture)
    and its checkpoint's image processor config, saved with `save_pretrained` under `directory`.

    Built from `seed`, so every build is the same model; written to a temporary directory and
    renamed, and left alone if `directory` already exists. `RANDOM_INIT_FILE` marks it not pretrained.
    """
    architecture = _ARCHITECTURES[name]
    directory = Path(directory)
    if directory.is_dir():
        return directory
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = architecture.model_class(architecture.config_class(**architecture.sizes[size]))
        model.save_pretrained(staging)
        (staging / IMAGE_PROCESSOR_NAME).write_text(json.dumps(architecture.processor, indent=2))
        (staging / RANDOM_INIT_FILE).write_text(json.dumps({"encoder": name, "size": size, "seed": seed}))
        try:
            staging.rename(directory)
        except OSError:
            if not directory.is_dir():  # else another process saved the same model first
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def _thumbnail_grid(spec: str | None) -> int:
    if spec is None:
        return THUMBNAIL_GRID
    if not str(spec).isdigit():
        raise UsageError(f"the thumbnail SPEC is its grid size, a positive integer; got {spec!r}")
    return int(spec)


def load_encoder(name: str, spec: str | None = None, device: str = "cpu",
                 backbones_dir: str | Path | None = None) -> ImageEncoder:
    """The encoder `name` (one of ENCODERS) with the weights `spec`: None for the default checkpoint,
    a Hub name, a checkpoint directory or `tiny` (saved under `backbones_dir`); for `thumbnail`, the
    grid size. Raises `UsageError` with what to do when the weights are not available."""
    if name not in ENCODERS:
        raise UsageError(f"unknown encoder {name!r}; choose from {', '.join(ENCODERS)}")
    transformers.utils.logging.disable_progress_bar()  # loading bars would garble the caller's own
    if name == "thumbnail":
        return ThumbnailEncoder(_thumbnail_grid(spec))
    torch_device = torch.device(device)
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"device {device!r} asked for, but CUDA is not available here")
    checkpoint = spec or DEFAULT_CHECKPOINTS[name]
    source = checkpoint
    if checkpoint != TINY and not Path(checkpoint).is_dir() and not _is_repo_id(checkpoint):
        state = "is a file, not a checkpoint directory" if Path(checkpoint).exists() else "does not exist"
        raise UsageError(f"{name} checkpoint directory {checkpoint} {state} (and it is not a Hub name)")
    if checkpoint == TINY:
        if backbones_dir is None:
            raise UsageError(f"the '{TINY}' {name} encoder is saved under CACHE/backbones: give backbones_dir")
        source = str(save_random_checkpoint(name, Path(backbones_dir) / f"{name}-{TINY}"))
    return _load_pretrained(name, source, checkpoint, torch_device)
