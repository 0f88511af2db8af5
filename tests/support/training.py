"""What the training tests share: a tiny network, the toy cache they train it on, a run's options
and its metrics.jsonl."""

from __future__ import annotations

import json
import os
from pathlib import Path

from model.train import TrainConfig
from tests.support.toy_cache import write_toy_cache

REPO = Path(__file__).resolve().parents[2]
TINY = dict(size="compact", d_model=32, n_heads=2, n_layers=1, d_feedforward=64, d_intent=16,
            d_decoder=32, decoder_heads=2)
# Two processes of one thread each: bit-exact CPU runs, and the DDP test's ranks do not fight
# over the two cores.
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def toy_training_cache(root: Path) -> Path:
    """30 sequences of 12 frames with 16-dimensional 'vit' embeddings, written under `root`."""
    return write_toy_cache(root, sequences=30, frames_per_sequence=12, encoders={"vit": 16}).path


def config(cache, out, **changes) -> TrainConfig:
    base = dict(cache=str(cache), out=str(out), device="cpu", batch_size=32, lr=3e-3,
                warmup_steps=20, holdout=0.25, eval_every=20, log_every=10, steps=60, seed=3,
                dropout=0.0, **TINY)
    return TrainConfig(**{**base, **changes})


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
