"""A small cache written through the real writers, whose future only the 'images' can tell.

Each frame drives straight at a constant speed for its whole past; its future follows a circular
arc whose curvature is in no kinematic input. The intent gives only the sign of a sharp turn; the
embeddings carry the curvature itself (a fixed random projection of it, plus noise), so a model that
reads them beats one with blank images, and both beat constant velocity.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from features.kinematics import kinematics_table, write_kinematics
from features.store import SIDE_TOKENS_GROUP, write_embeddings, write_tokens
from features.token_grid import SIDE_CAMERAS, TokenGrid
from wod_e2e.frames import Frame
from wod_e2e.schema import FUTURE_STEPS, PAST_STEPS, STATE_HZ, Intent

MAX_CURVATURE = 0.03  # 1/m: a 33 m radius at the sharpest
TURN_CURVATURE = 0.01  # above this the intent says left or right
SPEED_RANGE = (4.0, 12.0)  # m/s
EMBEDDING_NOISE = 0.05


@dataclasses.dataclass
class ToyCache:
    path: Path
    frames: list[Frame]  # every frame written to the kinematics, in no particular order
    embeddings: dict[str, dict[str, np.ndarray]]  # encoder -> frame name -> [D] float16 as written
    blank: dict[str, np.ndarray]  # encoder -> [D] float16
    tokens: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)  # encoder -> name -> [T, D]
    blank_tokens: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # encoder -> [T, D] float16
    # the side cameras' tokens, of the frames that have them: encoder -> name -> [T', D]; and their blank
    side_tokens: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    blank_side_tokens: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def toy_frame(sequence: str, index: int, speed: float, curvature: float, with_future: bool) -> Frame:
    past_t = (np.arange(PAST_STEPS) - (PAST_STEPS - 1)) / STATE_HZ  # (16,) -3.75 .. 0 s
    past = np.zeros((PAST_STEPS, 6), dtype=np.float32)
    past[:, 0], past[:, 2] = speed * past_t, speed  # x, vx
    arc = speed * np.arange(1, FUTURE_STEPS + 1) / STATE_HZ  # (20,) metres along the arc
    angle = curvature * arc
    safe = curvature if curvature != 0 else 1.0
    future = np.zeros((FUTURE_STEPS, 3), dtype=np.float32)
    future[:, 0] = np.where(curvature != 0, np.sin(angle) / safe, arc)
    future[:, 1] = np.where(curvature != 0, (1 - np.cos(angle)) / safe, 0.0)
    intent = (Intent.GO_LEFT if curvature > TURN_CURVATURE else
              Intent.GO_RIGHT if curvature < -TURN_CURVATURE else Intent.GO_STRAIGHT)
    return Frame(name=f"{sequence}-{index:03d}", sequence_id=sequence, frame_index=index,
                 intent=int(intent), past_states=past, future_states=future if with_future else None,
                 rater_trajectories=[], rater_scores=np.zeros(0, dtype=np.float32), images={},
                 _context=None)


def write_toy_cache(path: str | Path, sequences: int = 12, frames_per_sequence: int = 10,
                    encoders: dict[str, int] | None = None, split: str = "training",
                    shards: int = 2, seed: int = 0, token_grid: str | None = None, side_tokens: bool = False,
                    frames_without_sides: int = 0) -> ToyCache:
    """Write kinematics and embeddings (encoder -> dimension, default {'vit': 16}) for one split, and
    with a token grid each encoder's tokens: its embedding scaled differently per token, plus noise;
    with `side_tokens` its side-camera tokens too (as many cells per camera, noise), but for the
    first `frames_without_sides` frames (as from a front-only copy)."""
    path = Path(path)
    encoders = {"vit": 16} if encoders is None else encoders
    rng = np.random.default_rng(seed)
    frames, latents = [], []
    for s in range(sequences):
        base_speed = rng.uniform(*SPEED_RANGE)
        for i in range(frames_per_sequence):
            speed = float(np.clip(base_speed + rng.normal(0, 0.5), *SPEED_RANGE))
            curvature = float(rng.uniform(-MAX_CURVATURE, MAX_CURVATURE))
            frames.append(toy_frame(f"seq{s:04d}", i, speed, curvature, with_future=split != "test"))
            latents.append([curvature / MAX_CURVATURE, speed / SPEED_RANGE[1]])
    latents = np.asarray(latents)
    shuffled = rng.permutation(len(frames))  # a shard holds frames of many sequences, shuffled
    cache = ToyCache(path, frames, {}, {})
    for name, dim in encoders.items():
        projection = rng.normal(size=(latents.shape[1], dim))
        values = (latents @ projection + EMBEDDING_NOISE * rng.normal(size=(len(frames), dim))).astype(np.float16)
        cache.embeddings[name] = {f.name: values[k] for k, f in enumerate(frames)}
        cache.blank[name] = rng.normal(size=dim).astype(np.float16)
        if token_grid is not None:
            count = TokenGrid.parse(token_grid).tokens
            scale = np.linspace(0.5, 1.5, count)[None, :, None]  # [1, T, 1]
            tokens = (values[:, None] * scale + EMBEDDING_NOISE * rng.normal(size=(len(frames), count, dim)))
            cache.tokens[name] = {f.name: tokens[k].astype(np.float16) for k, f in enumerate(frames)}
            cache.blank_tokens[name] = rng.normal(size=(count, dim)).astype(np.float16)
        if side_tokens:
            count = TokenGrid.parse(token_grid).on_cameras(SIDE_CAMERAS).tokens
            sides = rng.normal(size=(len(frames), count, dim)).astype(np.float16)
            cache.side_tokens[name] = {f.name: sides[k] for k, f in enumerate(frames) if k >= frames_without_sides}
            cache.blank_side_tokens[name] = rng.normal(size=(count, dim)).astype(np.float16)
    for shard, rows in enumerate(np.array_split(shuffled, shards)):
        source = f"{split}_toy.tfrecord-{shard:05d}-of-{shards:05d}"
        shard_frames = [frames[k] for k in rows]
        write_kinematics(path, source, kinematics_table(shard_frames, list(range(len(rows))), split,
                                                        source, {}))
        for name, dim in encoders.items():
            write_embeddings(path, name, source, split, [f.name for f in shard_frames],
                             np.stack([cache.embeddings[name][f.name] for f in shard_frames]),
                             cache.blank[name], {"identity": f"toy-{name}", "dimension": dim,
                                                 "pretrained": False, "checkpoint": "toy"})
            if token_grid is not None:
                grid = TokenGrid.parse(token_grid)
                write_tokens(path, name, source, [f.name for f in shard_frames],
                             np.stack([cache.tokens[name][f.name] for f in shard_frames]), cache.blank_tokens[name],
                             {"grid": grid.spec, "dimension": dim, **grid.layout()})
            if side_tokens:
                side, blank = grid.on_cameras(SIDE_CAMERAS), cache.blank_side_tokens[name]
                present = np.array([f.name in cache.side_tokens[name] for f in shard_frames])
                write_tokens(path, name, source, [f.name for f in shard_frames],
                             np.stack([cache.side_tokens[name].get(f.name, blank) for f in shard_frames]), blank,
                             {"grid": side.spec, "dimension": dim, **side.layout()}, SIDE_TOKENS_GROUP, present)
    return cache
