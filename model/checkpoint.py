"""A run's checkpoints: where they are, what they hold, how they are written, resumed from and
loaded for prediction.

    RUN/checkpoints/{best,last}.pt         one run (`checkpoint_path`)
    RUN/seed-N/checkpoints/{best,last}.pt  `train --seeds`, one run per seed (`seed_runs`)

A checkpoint holds all that resuming needs (model, optimiser, loss scaler, step, best so far,
every rank's RNG state) and all that prediction needs (model config, normalisation, encoder
metadata), under the keys `checkpoint_state` writes. It is written atomically (`save_checkpoint`):
a full or read-only disk leaves the previous one whole. `resume_from` restores a run from one, on the
same options and data only: the data is known by `data_fingerprint`, what the cache's manifest
records of the outputs the run reads (features/outputs.py), so the cache and the run may have moved
and nothing is read to tell. It may resume on another device or number of processes (module
docstring of model/train.py says what that changes). `load_run` loads one for scoring and submission.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pickle
from pathlib import Path

import torch

from common.atomic import atomic_file
from common.errors import BadInput, UsageError
from common.processes import Processes, rank_seed, restore_rng_state
from features import outputs
from model.network.mtrvp import MTRVP, ModelConfig
from model.network.normalization import Normalization
from model.predict import TrainedRun

CHECKPOINTS_DIR = "checkpoints"
SEED_DIR = "seed-{}"  # `train --seeds` writes one run per seed, RUN/seed-N/
CHECKPOINT_NAMES = ("best", "last")
# May change between a run and its resumption: the paths are where the cache and the run are now
# (the data is compared by its fingerprint instead), and where and on how many processes it runs.
RESUME_FREE_FIELDS = ("resume", "device", "compile", "cache", "out", "token_placement", "world_size")
DATA_FINGERPRINT = "data_outputs"  # the saved train config's key for `data_fingerprint`
OLD_DATA_FINGERPRINT = "data"  # that of runs which hashed the values of their frames
TUNING = "tuning"  # the saved train config's key for what `tune` tuned a run on (model/tune.py)


def checkpoint_path(run_dir: str | os.PathLike, name: str) -> Path:
    return Path(run_dir) / CHECKPOINTS_DIR / f"{name}.pt"


def seed_runs(run_dir: str | os.PathLike) -> dict[int, Path]:
    """{seed: RUN/seed-N} of a run trained with `train --seeds`, in seed order; {} for a single run."""
    prefix = SEED_DIR.format("")
    found = {int(path.name.removeprefix(prefix)): path for path in Path(run_dir).glob(f"{prefix}*")
             if path.is_dir() and path.name.removeprefix(prefix).isdigit()}
    return dict(sorted(found.items()))


def checkpoint_state(model: MTRVP, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler, step: int,
                     best: dict, rng: list[dict], train_config: dict, normalization: Normalization,
                     encoder_metadata: dict[str, dict]) -> dict:
    """What a checkpoint holds after `step`: the model, optimiser and loss scaler states, the best
    holdout record so far and every rank's RNG states (`rng_states`), then the run's saved train
    config (with its `DATA_FINGERPRINT`), model config, normalisation and encoder metadata."""
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
            "step": step, "best": best, "rng": rng, "train_config": train_config,
            "model_config": dataclasses.asdict(model.config), "normalization": normalization.state_dict(),
            "encoder_metadata": encoder_metadata}


def save_checkpoint(checkpoint: dict, path: Path) -> None:
    """torch.save into memory, then the bytes to `path` atomically: a full or read-only disk fails
    as an OSError naming `path` (torch's zip writer would fail mid-file with a RuntimeError about
    stream positions), and the checkpoint that was there stays."""
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    with atomic_file(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def data_fingerprint(cache: str | os.PathLike, split: str, network: ModelConfig) -> str:
    """What the run learns from: the manifest's record of the outputs of `split` it reads (its
    kinematics, its encoders' embeddings and tokens, side-camera tokens too), by
    `features.outputs.fingerprint`. Where the cache lives or how its path was typed does not enter;
    no value is read."""
    stages = ["kinematics", *(f"images/{name}" for name in network.encoders),
              *(f"tokens/{name}" for name in network.token_encoders),
              *(f"side_tokens/{name}" for name in network.side_token_encoders)]
    return outputs.fingerprint(cache, split, stages)


def resume_from(path: Path, model: MTRVP, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler,
                train_config: dict, place: Processes, device: torch.device,
                option_defaults: dict | None = None) -> tuple[int, dict]:
    """Load a checkpoint into the model, the optimiser and the loss scaler and restore this rank's
    RNG state, where it was trained as `train_config` says now; returns its step and the best
    holdout record so far. `option_defaults` (option -> default) stand in for the options a run
    saved before they existed: it was trained as their default is."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    _check_resumable({**(option_defaults or {}), **checkpoint["train_config"]}, train_config, path)
    model.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    # A scaler that was off (float32, bf16) saved nothing; one that is on now (fp16) starts afresh, and
    # one that is off now has nothing to restore.
    saved_scale = checkpoint.get("scaler") or {}
    if saved_scale and scaler.is_enabled():
        scaler.load_state_dict(saved_scale)
    step = checkpoint["step"]
    restore_rng_state(checkpoint["rng"], place, device, rank_seed(train_config["seed"], place.rank, step))
    return step, checkpoint["best"]



def _check_resumable(saved: dict, current: dict, path: Path) -> None:
    saved, current = json.loads(json.dumps(saved)), json.loads(json.dumps(current))  # a tuple saved is a list
    if TUNING in saved:  # trained on, its checkpoints would no longer say which val sequences it saw
        raise UsageError(f"{path} is tuned on val sequences (`mtrvp tune`) and is not trained further: train "
                         "into a new --out")
    if DATA_FINGERPRINT not in saved and OLD_DATA_FINGERPRINT in saved:
        raise UsageError(f"{path} was written before runs knew their data by the cache's manifest, and cannot "
                         "be resumed: train into a new --out (it still scores and submits)")
    if saved.get(DATA_FINGERPRINT) != current[DATA_FINGERPRINT]:
        raise UsageError(f"{path} was trained on other data than --cache {current['cache']} holds (training "
                         f"and holdout frames fingerprint {saved.get(DATA_FINGERPRINT)} -> "
                         f"{current[DATA_FINGERPRINT]}): resume with the cache it was trained on, or train "
                         "into a new --out")
    changed = [f"{key} {saved.get(key)!r} -> {current[key]!r}" for key in current
               if key not in (*RESUME_FREE_FIELDS, DATA_FINGERPRINT)
               and saved.get(key) != current[key]]
    if changed:
        raise UsageError(f"{path} was trained with other options ({'; '.join(changed)}): resume with "
                         "the original options, or train into a new --out")


def load_run(run_dir: str | os.PathLike, checkpoint: str | os.PathLike = "best",
             device: str | torch.device = "cpu") -> TrainedRun:
    """Load RUN/checkpoints/{best,last}.pt (or a checkpoint file) onto `device`."""
    path = checkpoint_path(run_dir, checkpoint) if checkpoint in CHECKPOINT_NAMES else Path(checkpoint)
    if not path.is_file():
        seeds = seed_runs(run_dir)
        if seeds and checkpoint in CHECKPOINT_NAMES:
            raise UsageError(f"{run_dir} holds one run per seed ({', '.join(p.name for p in seeds.values())}): "
                             f"give one of them, e.g. {next(iter(seeds.values()))}, or all of them with --ensemble")
        raise UsageError(f"no checkpoint {path}: `cli.py train --cache CACHE --out {run_dir}` makes one")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        model_config = ModelConfig(**state["model_config"])
        normalization = Normalization.from_state_dict(state["normalization"])
        model = MTRVP(model_config, normalization)
        model.load_state_dict(state["model"])
    except (pickle.UnpicklingError, RuntimeError, EOFError, KeyError, TypeError) as error:
        # a file that is not torch.save's, one cut short, or a checkpoint of something else
        raise BadInput("not a checkpoint of `cli.py train`", f"{type(error).__name__}: {error}".splitlines()[0],
                       file=str(path)) from None
    model.to(device).eval()
    return TrainedRun(model=model, model_config=model_config, train_config=state["train_config"],
                      normalization=normalization, encoder_metadata=state["encoder_metadata"],
                      checkpoint=path, step=state["step"])
