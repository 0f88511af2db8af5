"""Do the futures of a dataset need the cameras? A closed-form check with two ridge regressions.

Per frame: the state features are the 16 past states (x, y, vx, vy, ax, ay) and the one-hot intent;
the image features are the thumbnail that MTR-VP's `thumbnail` encoder computes (the front panorama
area-downsampled to 16x16 RGB and standardised per frame), plus the thumbnail times each turn intent,
because one junction seen ahead means "turn left here" under GO_LEFT and "turn right here" under
GO_RIGHT, which a sum of features cannot express otherwise. Ridge regression (a) predicts the 40
future x, y values from the state features, (b) from both; both are scored by ADE@5s on held-out
sequences (folds group frames by sequence: a sequence's frames are near-copies of each other).

The image block has its own, much stronger penalty: 2304 noisy pixels against 100 informative state
values. Both penalties were chosen once on a 200-sequence dataset and are fixed here.

`python -m bench.vision_probe DATA [--grids 6x2 12x4 ...]` (`grid_probe`) asks which image tokens to
cache: the same ridge, trained on the training split and scored on val, with one forward pass of a
ViT giving its pooled output, its CLS and its patch tokens pooled to each camera-aligned grid, each
against the bytes per frame it would cost at ViT-B/16@384; the image penalty is chosen per feature
on a held-out fifth of the training sequences.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Iterable

import numpy as np

from common.options import option, parse_config
from features.encoders import ThumbnailEncoder
from features.panorama import front_panorama
from wod_e2e.frames import Frame, parse_frame
from wod_e2e.schema import FUTURE_STEPS, HORIZON_5S_STEPS, Intent
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import read_records

STATE_PENALTY = 3.0
IMAGE_PENALTY = 3000.0
FOLDS = 4
_PANORAMA_BATCH = 64  # panoramas held at once while computing thumbnails


@dataclasses.dataclass
class ProbeData:
    states: np.ndarray  # (N, 16 * 6 + 4) past states and one-hot intent
    images: np.ndarray  # (N, 3 * 768) thumbnail, thumbnail * [GO_LEFT], thumbnail * [GO_RIGHT]
    future: np.ndarray  # (N, 40) future x, y
    sequences: np.ndarray  # (N,) sequence ids


def _states_and_futures(frames: Iterable[Frame], encode_panoramas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states (N, 100), future (N, 40), sequence ids (N,)) of frames that have a future, handing their
    front panoramas to `encode_panoramas` (P, H, W, 3) uint8 _PANORAMA_BATCH at a time, in frame order."""
    states, future, sequences, batch = [], [], [], []
    for frame in frames:
        intent = np.eye(len(Intent))[frame.intent]
        states.append(np.concatenate([frame.past_states.ravel(), intent]))
        future.append(frame.future_states[:FUTURE_STEPS, :2].ravel())
        sequences.append(frame.sequence_id)
        batch.append(front_panorama(frame.images))
        if len(batch) == _PANORAMA_BATCH:
            encode_panoramas(np.stack(batch))
            batch.clear()
    if batch:
        encode_panoramas(np.stack(batch))
    return np.asarray(states, dtype=np.float64), np.asarray(future, dtype=np.float64), np.asarray(sequences)


def probe_data(frames: Iterable[Frame]) -> ProbeData:
    """The features of parsed frames that have a future (val and training)."""
    encoder = ThumbnailEncoder()
    thumbnails = []
    states, future, sequences = _states_and_futures(frames, lambda panoramas: thumbnails.append(
        encoder.encode(panoramas)))
    thumbnail = np.concatenate(thumbnails).astype(np.float64)
    turns = [states[:, -len(Intent) + int(turn)][:, None] for turn in (Intent.GO_LEFT, Intent.GO_RIGHT)]
    images = np.concatenate([thumbnail] + [thumbnail * turn for turn in turns], axis=1)
    return ProbeData(states, images, future, sequences)


def _fit_predict(train: np.ndarray, test: np.ndarray, targets: np.ndarray, penalty: np.ndarray) -> np.ndarray:
    """Ridge on standardised features with an unpenalised intercept: predictions for `test`."""
    mean, std = train.mean(axis=0), train.std(axis=0) + 1e-6
    train = np.c_[(train - mean) / std, np.ones(len(train))]
    test = np.c_[(test - mean) / std, np.ones(len(test))]
    weights = np.linalg.solve(train.T @ train + np.diag(np.r_[penalty, 0.0]), train.T @ targets)
    return test @ weights


def ridge_ade(data: ProbeData, with_images: bool, folds: int = FOLDS) -> float:
    """Mean ADE@5s (m) over held-out sequences, each sequence held out in one of `folds` folds."""
    features = np.c_[data.states, data.images] if with_images else data.states
    penalty = np.r_[np.full(data.states.shape[1], STATE_PENALTY),
                    np.full(data.images.shape[1] if with_images else 0, IMAGE_PENALTY)]
    ids = np.unique(data.sequences)
    fold_of = dict(zip(ids, np.arange(len(ids)) % folds))
    fold = np.array([fold_of[s] for s in data.sequences])
    errors = []
    for k in range(folds):
        held = fold == k
        predicted = _fit_predict(features[~held], features[held], data.future[~held], penalty)
        offsets = (predicted - data.future[held]).reshape(-1, FUTURE_STEPS, 2)[:, :HORIZON_5S_STEPS]
        errors.append(np.linalg.norm(offsets, axis=2).mean(axis=1))
    return float(np.concatenate(errors).mean())


def vision_gain(directory: str | os.PathLike, split: str = "training") -> dict:
    """The check on a dataset directory's split: {frames, ade_5s_states, ade_5s_with_images (m),
    gain (the relative cut from the thumbnail)}."""
    frames = (parse_frame(payload) for shard in find_shards(directory, (split,))
              for _, payload in read_records(shard.path))
    data = probe_data(frames)
    states = ridge_ade(data, with_images=False)
    images = ridge_ade(data, with_images=True)
    return {"frames": len(data.future), "ade_5s_states": states, "ade_5s_with_images": images,
            "gain": 1 - images / states}


# --- Which image tokens to cache: ridge gain against bytes per frame, per token grid. ---

GRIDS = ("3x1", "6x1", "3x2", "6x2", "12x2", "6x4", "12x4")  # camera-aligned, COLUMNSxROWS
PENALTIES = (1.0, 10.0, 100.0, 1e3, 1e4, 1e5)  # the image block's, chosen on a held-out fifth
VIT_B_WIDTH = 768  # ViT-B/16@384's token width: what the cache stores per token for the real encoder
FULL_DATASET_FRAMES = 726_000  # every frame of the release (../shared/WOD-E2E.md)


@dataclasses.dataclass
class VisionProbeBench:
    data: Path = option(help="a (synthetic) WOD-E2E directory with training and val splits", positional=True)
    grids: tuple[str, ...] = option(GRIDS, "token grids to compare, COLUMNSxROWS")
    vit: str = option("tiny", "the ViT checkpoint (default: the demo's tiny random one)")
    backbones: str | None = option(None, "where the tiny checkpoint is saved (default: a temporary dir)")


@dataclasses.dataclass
class EncoderProbeData:
    states: np.ndarray  # (N, 100) as ProbeData's
    future: np.ndarray  # (N, 40)
    sequences: np.ndarray  # (N,)
    features: dict[str, np.ndarray]  # name -> (N, F): pooler, cls, thumbnail, grid COLUMNSxROWS


def encoder_probe_data(frames: Iterable[Frame], encoder, grids: tuple[str, ...]) -> EncoderProbeData:
    """Per frame: states, future and the image features of one forward pass of a Hugging Face
    `encoder` (features.encoders.PretrainedEncoder): its pooled output, its CLS token and its patch
    tokens pooled to each grid (flattened); and the thumbnail."""
    import torch

    from features.encoders import pool_patches
    from features.token_grid import TokenGrid

    grids = {spec: TokenGrid.parse(spec) for spec in grids}
    thumbnail = ThumbnailEncoder()
    features: dict[str, list[np.ndarray]] = {}

    def encode(panoramas: np.ndarray) -> None:
        with torch.inference_mode():
            output = encoder.model(pixel_values=encoder.preprocessing(torch.from_numpy(panoramas)))
        hidden = output.last_hidden_state.float()  # [B, 1 + h * w, C]
        found = {"pooler": output.pooler_output, "cls": hidden[:, 0], "thumbnail": thumbnail.encode(panoramas)}
        found.update({f"grid {spec}": pool_patches(hidden, grid).flatten(1) for spec, grid in grids.items()})
        for name, values in found.items():
            features.setdefault(name, []).append(np.asarray(values, dtype=np.float64))

    states, future, sequences = _states_and_futures(frames, encode)
    return EncoderProbeData(states, future, sequences, {name: np.concatenate(v) for name, v in features.items()})


def _with_turns(states: np.ndarray, image: np.ndarray) -> np.ndarray:
    """The image block, and it times each turn intent (see the module docstring)."""
    turns = [states[:, -len(Intent) + int(turn)][:, None] for turn in (Intent.GO_LEFT, Intent.GO_RIGHT)]
    return np.concatenate([image] + [image * turn for turn in turns], axis=1)


def _ade_5s(predicted: np.ndarray, future: np.ndarray) -> float:
    offsets = (predicted - future).reshape(-1, FUTURE_STEPS, 2)[:, :HORIZON_5S_STEPS]
    return float(np.linalg.norm(offsets, axis=2).mean())


def _ridge_fits(train: np.ndarray, targets: np.ndarray, penalties: list[np.ndarray]) -> list[tuple]:
    """One Gram matrix, a solve per penalty vector: [(mean, std, weights)] of ridge on standardised
    features with an unpenalised intercept."""
    mean, std = train.mean(axis=0), train.std(axis=0) + 1e-6
    design = np.c_[(train - mean) / std, np.ones(len(train))]
    gram, moment = design.T @ design, design.T @ targets
    return [(mean, std, np.linalg.solve(gram + np.diag(np.r_[penalty, 0.0]), moment)) for penalty in penalties]


def _predict(fit: tuple, test: np.ndarray) -> np.ndarray:
    mean, std, weights = fit
    return np.c_[(test - mean) / std, np.ones(len(test))] @ weights


def transfer_ade(train: EncoderProbeData, val: EncoderProbeData, feature: str | None) -> tuple[float, float]:
    """(val ADE@5s of ridge trained on the training split, the image penalty chosen): states alone
    (feature None) or states plus the feature (with its turn interactions); the image block's
    penalty chosen among PENALTIES on a held-out fifth of the training sequences."""
    def block(data):
        return data.states if feature is None else np.c_[data.states, _with_turns(data.states, data.features[feature])]

    x_train, x_val = block(train), block(val)
    width = x_train.shape[1] - train.states.shape[1]
    penalties = [np.r_[np.full(train.states.shape[1], STATE_PENALTY), np.full(width, p)]
                 for p in (PENALTIES if width else (0.0,))]
    ids = np.unique(train.sequences)
    held = np.isin(train.sequences, np.random.default_rng(0).permutation(ids)[:len(ids) // 5])
    fits = _ridge_fits(x_train[~held], train.future[~held], penalties)
    scores = [_ade_5s(_predict(fit, x_train[held]), train.future[held]) for fit in fits]
    best = int(np.argmin(scores))
    final = _ridge_fits(x_train, train.future, [penalties[best]])[0]
    return _ade_5s(_predict(final, x_val), val.future), (PENALTIES[best] if width else 0.0)


def grid_probe(directory: str | os.PathLike, encoder, grids: tuple[str, ...] = GRIDS) -> dict:
    """{features: {name: {tokens, kb_per_frame_vit_b, gb_full_dataset_vit_b, ade_5s, gain, penalty}},
    ade_5s_states, frames}: each image feature's ridge gain (training -> val) with the bytes the cache
    would spend on it per frame for ViT-B/16@384 (float16, 768 wide per token)."""
    def frames(split):
        return (parse_frame(payload) for shard in find_shards(directory, (split,))
                for _, payload in read_records(shard.path))

    train, val = (encoder_probe_data(frames(split), encoder, grids) for split in ("training", "val"))
    states, _ = transfer_ade(train, val, None)
    results = {}
    for name in train.features:
        ade, penalty = transfer_ade(train, val, name)
        tokens = (int(np.prod([int(n) for n in name.removeprefix("grid ").split("x")])) if name.startswith("grid")
                  else 1)
        size = tokens * VIT_B_WIDTH * 2 if name != "thumbnail" else train.features[name].shape[1] * 2
        results[name] = {"tokens": tokens, "kb_per_frame_vit_b": size / 1e3,
                         "gb_full_dataset_vit_b": size * FULL_DATASET_FRAMES / 1e9,
                         "ade_5s": ade, "gain": 1 - ade / states, "penalty": penalty}
    return {"frames": {"training": len(train.future), "val": len(val.future)}, "ade_5s_states": states,
            "features": results}


def run(config: VisionProbeBench) -> dict:
    from features.encoders import load_encoder  # torch and transformers: only for this probe

    with tempfile.TemporaryDirectory() as scratch:
        encoder = load_encoder("vit", config.vit, "cpu", config.backbones or scratch)
        result = grid_probe(config.data, encoder, config.grids)
    print(f"states alone: ADE@5s {result['ade_5s_states']:.3f} m ({result['frames']} frames)")
    print(f"{'feature':<12}{'tokens':>7}{'KB/frame ViT-B':>16}{'GB 726k':>9}{'ADE@5s':>9}{'gain':>8}")
    for name, row in result["features"].items():
        print(f"{name:<12}{row['tokens']:>7}{row['kb_per_frame_vit_b']:>16.1f}{row['gb_full_dataset_vit_b']:>9.1f}"
              f"{row['ade_5s']:>9.3f}{100 * row['gain']:>7.1f}%")
    print(json.dumps(result))
    return result


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(VisionProbeBench, argv, "python -m bench.vision_probe", __doc__))


if __name__ == "__main__":
    main()
