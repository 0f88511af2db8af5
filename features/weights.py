"""An encoder's weights: a Hub name, a checkpoint directory or `tiny`, loaded frozen onto a device.

A SPEC names the weights: a Hub name (read from the local Hugging Face cache first; only if it is
not there, one short probe of the Hub, then the download; never online when HF_HUB_OFFLINE /
TRANSFORMERS_OFFLINE say so), a checkpoint directory, or `tiny`, a small randomly
initialised model of the same architecture built from a fixed seed and saved under `backbones_dir`,
then loaded from there exactly like a downloaded checkpoint (for tests and smoke runs). Weights that
are nowhere fail at once, in one line saying how to get them.

`google/vit-base-patch16-384` is an ImageNet classification checkpoint (`ViTForImageClassification`,
which has no pooler), so it holds no `pooler.dense` weights and `ViTModel.from_pretrained` would
initialise the pooler at random, differently on every run. The pooler is then initialised from
`POOLER_SEED`, with a warning, and the metadata says `pooler_pretrained: false`.

`ARCHITECTURES` holds what differs between the three Hugging Face encoders; `weights_digest` and
`architecture_config` are what of a loaded model enters an encoder's identity.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Callable

import huggingface_hub
import torch
import transformers
from huggingface_hub import try_to_load_from_cache
from transformers.utils import CONFIG_NAME, IMAGE_PROCESSOR_NAME

from common.errors import UsageError
from features.encoder_names import DEFAULT_CHECKPOINTS, TINY

TINY_SEED = 0
POOLER_SEED = 0  # initialises a ViT pooler that the checkpoint lacks
RANDOM_INIT_FILE = "random_init.json"  # in a checkpoint directory: its weights are random, from a seed
HUB_PROBE_S = 3.0  # the one reachability check before a download: an unreachable Hub costs this, not retries
_OFFLINE_VARIABLES = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
_TRUE = {"1", "ON", "YES", "TRUE"}  # how huggingface_hub reads a boolean environment variable
# Config entries that record where a model came from, not what it computes.
_PROVENANCE_KEYS = {"architectures", "dtype", "torch_dtype", "transformers_version"}


@dataclasses.dataclass(frozen=True)
class Architecture:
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

ARCHITECTURES = {
    "vit": Architecture(
        model_class_name="ViTModel", config_class_name="ViTConfig",
        embedding=lambda output: output.pooler_output,
        dimension=lambda config: config.pooler_output_size or config.hidden_size,
        processor={"feature_extractor_type": "ViTFeatureExtractor", "do_resize": True, "size": 384,
                   "resample": 2, "do_normalize": True, "image_mean": [0.5] * 3, "image_std": [0.5] * 3},
        sizes={"tiny": dict(_TINY, intermediate_size=64, image_size=384, patch_size=16),
               "base": dict(_BASE, intermediate_size=3072, image_size=384, patch_size=16)}),
    "clip": Architecture(
        model_class_name="CLIPVisionModelWithProjection", config_class_name="CLIPVisionConfig",
        embedding=lambda output: output.image_embeds,
        dimension=lambda config: config.projection_dim,
        processor={"feature_extractor_type": "CLIPFeatureExtractor", "do_resize": True, "size": 224,
                   "resample": 3, "do_center_crop": True, "crop_size": 224, "do_normalize": True,
                   "image_mean": _CLIP_MEAN, "image_std": _CLIP_STD},
        sizes={"tiny": dict(_TINY, intermediate_size=64, image_size=224, patch_size=32, projection_dim=32),
               "base": dict(_BASE, intermediate_size=3072, image_size=224, patch_size=32, projection_dim=512)}),
    "dino": Architecture(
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


@dataclasses.dataclass(frozen=True)
class Weights:
    """A checkpoint as `load_weights` loads it: the model, frozen in eval mode on its device, the
    checkpoint's image processor (its settings: features/preprocessing.py applies them) and where
    the weights came from."""

    model: torch.nn.Module
    processor: object  # transformers' image processor of the checkpoint
    source: str  # what was loaded: a directory or a Hub name
    checkpoint: str  # the SPEC it was loaded for (the default checkpoint's name for none)
    revision: str | None  # the commit of the Hub snapshot; None for a directory
    pretrained: bool  # False for a random checkpoint (`RANDOM_INIT_FILE`)
    pooler_seeded: bool  # a ViT checkpoint without pooler weights: the pooler is from POOLER_SEED


def load_weights(name: str, spec: str | None, device: torch.device,
                 backbones_dir: str | Path | None = None) -> Weights:
    """The weights `spec` of the Hugging Face encoder `name`: None for its default checkpoint, a Hub
    name, a checkpoint directory or `tiny` (saved under `backbones_dir`), frozen on `device`.
    Raises `UsageError` with what to do when they are not available."""
    transformers.utils.logging.disable_progress_bar()  # loading bars would garble the caller's own
    checkpoint = spec or DEFAULT_CHECKPOINTS[name]
    source = _source(name, checkpoint, backbones_dir)
    architecture = ARCHITECTURES[name]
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
    return Weights(model, processor, source, checkpoint, revision=None if local else _hub_revision(source),
                   pretrained=not (local and (Path(source) / RANDOM_INIT_FILE).is_file()),
                   pooler_seeded=pooler_missing)


def _source(name: str, checkpoint: str, backbones_dir: str | Path | None) -> str:
    """What to load for `checkpoint`: a directory or a Hub name as given; for `tiny`, the random
    checkpoint saved under `backbones_dir` (built there the first time)."""
    if checkpoint != TINY and not Path(checkpoint).is_dir() and not _is_repo_id(checkpoint):
        state = "is a file, not a checkpoint directory" if Path(checkpoint).exists() else "does not exist"
        raise UsageError(f"{name} checkpoint directory {checkpoint} {state} (and it is not a Hub name)")
    if checkpoint != TINY:
        return checkpoint
    if backbones_dir is None:
        raise UsageError(f"the '{TINY}' {name} encoder is saved under CACHE/backbones: give backbones_dir")
    return str(save_random_checkpoint(name, Path(backbones_dir) / f"{name}-{TINY}"))


def save_random_checkpoint(name: str, directory: str | Path, size: str = TINY, seed: int = TINY_SEED) -> Path:
    """A randomly initialised `name` model ("tiny", or "base" = the real checkpoint's architecture)
    and its checkpoint's image processor config, saved with `save_pretrained` under `directory`.

    Built from `seed`, so every build is the same model; written to a temporary directory and
    renamed, and left alone if `directory` already exists. `RANDOM_INIT_FILE` marks it not pretrained.
    """
    architecture = ARCHITECTURES[name]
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


def architecture_config(config) -> dict:
    """A model config's entries that say what it computes (not where it came from)."""
    return {key: value for key, value in config.to_dict().items()
            if not key.startswith("_") and key not in _PROVENANCE_KEYS}


def weights_digest(model: torch.nn.Module) -> str:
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


def _from_pretrained(architecture: Architecture, source: str, local_files_only: bool):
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
