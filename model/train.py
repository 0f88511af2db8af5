"""Train MTR-VP from the cache, in one process or many: `train()` is the loop, top to bottom.

    cli.py train --cache CACHE --out RUN --variant mtrvp                      # one CPU or GPU
    torchrun --nproc_per_node=8 cli.py train --cache CACHE --out RUN ...      # DDP, 8 GPUs
    torchrun --nnodes=2 --node_rank=R --nproc_per_node=8 --rdzv-backend=c10d \\
        --rdzv-endpoint=HOST:29500 cli.py train --cache CACHE --out RUN ...   # 2 nodes, shared disk

Each process holds the whole training split in memory (on its GPU, if it has one) and gathers its
batches by index. `--batch-size` is the global batch: every step draws it from one epoch
permutation that all ranks compute alike, and rank r takes the r-th of world-size equal slices, so
a DDP run sees the same samples per step as a single process and DDP's gradient average equals the
single-process batch gradient. Rank 0 alone evaluates, logs and checkpoints: by default whenever
that keeps evaluation and checkpoints within --eval-budget of the wall time (the other ranks wait
for it in the next all-reduce), or every --eval-every steps, the same steps on every machine. On a
GPU the network runs under autocast: bf16 from compute capability 8.0, fp16 with a scaled loss
before it.

RUN/ holds config.json, metrics.jsonl (one JSON object per log or evaluation), TensorBoard events
when tensorboard is installed, and checkpoints/{best,last}.pt, which hold all that resuming and
prediction need (model/checkpoint.py). The schedule is a function of the step and the epoch
permutation a function of (seed, epoch), so a resumed run continues exactly where the killed one
stopped: on CPU, with --eval-every, it ends with the same weights and losses, bit for bit.

The file reads top to bottom: the options (`TrainConfig`), the network they make, the schedule,
the loop (`train`), `train_seeds` and `format_summary`; then the helpers the loop calls, in the
order it calls them.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from common.atomic import atomic_file, naming, remove_stale, temporary_path, write_json
from common.device import autocast_dtype, rank_device, run_devices
from common.errors import UsageError
from common.options import option
from common.processes import (
    Processes,
    barrier,
    end_process_group,
    processes,
    rank_seed,
    rng_states,
    start_process_group,
)
from common.progress import progress_bar
from common.workers import claimed_device, device_pool
from features import statistics
from features.dataset import TOKEN_PLACEMENTS, BatchStream, SplitData, history_steps, holdout_split, load_split
from features.encoder_names import ENCODERS
from model.checkpoint import (
    DATA_FINGERPRINT,
    SEED_DIR,
    checkpoint_path,
    checkpoint_state,
    data_fingerprint,
    resume_from,
    save_checkpoint,
)
from model.evaluation.metrics import ade_against_log, padded_rater_feedback
from model.network.loss import LOSSES, mode_scorer_loss, training_loss
from model.network.mtrvp import DECODERS, IMAGE_TOKENS, INTENT_ENCODINGS, MTRVP, SIZES, VARIANTS, ModelConfig
from model.network.normalization import Normalization
from model.predict import predict_rows
from wod_e2e.schema import BEST_RATER_SCORE, FUTURE_STEPS, PAST_COLUMNS, SPLITS

try:
    from torch.utils.tensorboard import SummaryWriter
except ImportError:  # tensorboard is optional; metrics.jsonl has everything
    SummaryWriter = None

DEFAULT_EPOCHS = 30  # the default for users, when neither --epochs nor --steps is given (the demo sets 20)
MIN_STD = 1e-6  # a feature constant over the training part (a blank image) is centred, not scaled
OPTIMIZERS = ("adam", "adamw")
BEST_METRIC = "holdout_ade_5s_top1"  # the best checkpoint is the one lowest in this
DEFAULT_EVAL_BUDGET = 0.05  # evaluation and checkpoints: at most this fraction of the wall time
MODEL_WIDTH_FIELDS = ("d_model", "n_heads", "n_layers", "d_feedforward", "d_intent", "d_decoder", "decoder_heads")
MODEL_SIZE_FIELDS = (*MODEL_WIDTH_FIELDS, "dropout")


@dataclasses.dataclass
class TrainConfig:
    """One field per `cli.py train` option."""

    cache: str = option(help="the preprocessed cache (kinematics and embeddings) to train from")
    out: str = option(help="the run directory: config.json, metrics.jsonl, checkpoints/")
    variant: str = option("mtrvp", "network variant: mtrvp, fusion or clip_dino", choices=VARIANTS)
    image_encoder: str = option("vit", "cached embedding for the image token", choices=ENCODERS)
    image_tokens: str = option("embedding", "what of the image the model reads: embedding (one cached vector per "
                                            "encoder, the paper's), grid (the encoder's cached grid of image "
                                            "tokens, with learned camera, row and column embeddings) or cells "
                                            "(those tokens through one linear map into one image token; not "
                                            "with fusion)",
                               choices=IMAGE_TOKENS)
    token_placement: str = option("auto", "with --image-tokens grid or cells, where the tokens live: device "
                                          "(copied to it), stream (read from the cache per batch) or auto (device when they take at "
                                          "most half its free memory)", choices=TOKEN_PLACEMENTS)
    modes: int = option(20, "K predicted trajectories; 1 is the single-trajectory ablation")
    intent: str = option("embedding", "how the intent enters the decoder query: embedding (a learned vector "
                                      "per value) or linear (the paper's: a linear layer on the integer)",
                         choices=INTENT_ENCODINGS)
    decoder: str = option("intent", "the decoder's queries: intent (the paper's: one intent query, whose output "
                                    "the heads turn into all K modes) or modes (K learned mode queries, each plus "
                                    "the intent, each attending to the scene and giving one mode and its logit)",
                          choices=DECODERS)
    image_history: tuple[float, ...] = option((), "seconds: the model also reads the image encoder's images (with "
                                                  "--image-tokens grid its tokens) of the same sequence's frames that "
                                                  "much earlier, each with a learned time embedding, a learned "
                                                  "'missing' token where the split lacks the frame (e.g. 1,2)")
    side_tokens: bool = option(False, "with --image-tokens grid or cells, the model also reads the image encoder's "
                                      "tokens of the side cameras (SIDE_LEFT | SIDE_RIGHT, `preprocess "
                                      "--side-cameras`), each with learned camera, row and column embeddings of "
                                      "its own (grid), or into the one cells token (cells)")
    loss: str = option("ade", "the error winner-takes-all trains on: ade (the paper's: the mean distance to the "
                              "logged future) or trust-region (the Rater Feedback Score's: along and across the "
                              "log's heading, each over the score's tolerance, so that a metre sideways costs four "
                              "along it)", choices=LOSSES)
    mode_scorer: bool = option(False, "also train a mode scorer: a head that predicts each mode's Rater Feedback "
                                      "Score against the logged future from the decoder's features, detached (the "
                                      "planner trains exactly as without it), for `score`/`submit --select learned`")
    blank_images: bool = option(False, "replace every embedding by the encoder's all-black-panorama "
                                        "embedding, in training and evaluation")
    size: str = option("paper", "network size preset: paper (d_model 768, 4 layers) or compact "
                                 "(d_model 128, 2 layers, for CPUs); the options below override it",
                       choices=tuple(SIZES))
    d_model: int | None = option(None, "state and image token width")
    n_heads: int | None = option(None, "attention heads of the state encoder and the fusion")
    n_layers: int | None = option(None, "state encoder layers")
    d_feedforward: int | None = option(None, "state encoder MLP width")
    d_intent: int | None = option(None, "intent embedding width (the decoder query)")
    d_decoder: int | None = option(None, "decoder width")
    decoder_heads: int | None = option(None, "decoder cross-attention heads")
    dropout: float | None = option(None, "dropout in attention and MLPs")
    epochs: int | None = option(None, f"passes over the training frames (default {DEFAULT_EPOCHS} "
                                       "unless --steps is given)")
    steps: int | None = option(None, "optimiser steps, instead of --epochs")
    batch_size: int = option(64, "global batch size, split evenly across DDP processes")
    lr: float = option(1e-3, "peak learning rate")
    optimizer: str = option("adam", "adam, or adamw (decoupled weight decay)", choices=OPTIMIZERS)
    weight_decay: float = option(0.0, "weight decay of matrices and embeddings (not biases or norms)")
    warmup_steps: int = option(100, "linear warmup steps before the cosine decay")
    min_lr_ratio: float = option(0.1, "the cosine decays to lr times this at the last step")
    grad_clip: float = option(1.0, "clip the global gradient norm to this (0: no clipping)")
    holdout: float = option(0.2, "fraction of training sequences held out for model selection")
    eval_every: int | None = option(None, "evaluate on the holdout and checkpoint every N steps (default: "
                                          "as often as --eval-budget allows)")
    eval_budget: float = option(DEFAULT_EVAL_BUDGET, "without --eval-every: the fraction of the wall time that "
                                                     "evaluation and checkpoints may take")
    log_every: int = option(20, "log the mean training loss every N steps")
    split: str = option("training", "the cache split to train on", choices=SPLITS)
    seed: int = option(0, "seed of the holdout split, the initialisation, the batch order and dropout")
    seeds: tuple[int, ...] = option((), "train one run per seed, into RUN/seed-N/ (instead of --seed); "
                                        "`score --run RUN` makes them one row with an interval over seeds")
    device: str | None = option(None, "cpu, cuda (each local rank its GPU) or cuda:N (local rank r on GPU N + r); "
                                      "default: cuda when available")
    resume: bool = option(False, "continue RUN from checkpoints/last.pt (same options and training data "
                                 "required; the cache and RUN may have moved)")
    compile: bool = option(False, "torch.compile the model")

    def validate(self) -> None:
        """Refuse, with one UsageError, any option that cannot make a run (before anything loads)."""
        if not self.cache or not self.out:
            raise UsageError("train needs --cache and --out")
        if self.epochs is not None and self.steps is not None:
            raise UsageError("give --epochs or --steps, not both")
        for name in ("modes", "epochs", "steps", "batch_size", "eval_every", "log_every", *MODEL_WIDTH_FIELDS):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise UsageError(f"{_flag(name)} must be at least 1, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            raise UsageError(f"--warmup-steps must be 0 or more, got {self.warmup_steps}")
        # Written as `not (...)` so that NaN, which fails every comparison, is refused too.
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UsageError(f"--lr must be a finite number above 0, got {self.lr}")
        for name in ("weight_decay", "grad_clip"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise UsageError(f"{_flag(name)} must be a finite number, 0 or more; got {getattr(self, name)}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise UsageError(f"--min-lr-ratio is a fraction of --lr, between 0 and 1; got {self.min_lr_ratio}")
        if self.dropout is not None and not 0 <= self.dropout < 1:
            raise UsageError(f"--dropout is a probability in [0, 1), got {self.dropout}")
        if not 0 <= self.holdout < 1:
            raise UsageError(f"--holdout is a fraction in [0, 1), got {self.holdout}")
        if not 0 < self.eval_budget < 1:
            raise UsageError(f"--eval-budget is a fraction of the wall time, between 0 and 1; got {self.eval_budget}")
        network = model_config(self)
        try:
            network.check()
        except ValueError as error:
            raise UsageError(str(error)) from None
        for offset in self.image_history:
            history_steps(offset)
        if len(set(self.image_history)) != len(self.image_history):
            raise UsageError(f"--image-history repeats an offset: {self.image_history}")
        if len(set(self.seeds)) != len(self.seeds):
            raise UsageError(f"--seeds repeats a seed: {self.seeds}")
        for width, heads in (("d_model", "n_heads"), ("d_decoder", "decoder_heads")):
            if getattr(network, width) % getattr(network, heads):
                raise UsageError(f"{_flag(width)} {getattr(network, width)} must be a multiple of {_flag(heads)} "
                                 f"{getattr(network, heads)} (each head takes an equal share)")


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def model_config(config: TrainConfig, data: SplitData | None = None) -> ModelConfig:
    """The network for a TrainConfig: a size preset, overridden field by field; embedding dims from
    the loaded data (left empty without it)."""
    if config.size not in SIZES:
        raise UsageError(f"--size must be one of {list(SIZES)}, got {config.size!r}")
    overrides = {name: getattr(config, name) for name in MODEL_SIZE_FIELDS if getattr(config, name) is not None}
    result = ModelConfig(variant=config.variant, image_encoder=config.image_encoder, modes=config.modes,
                         intent=config.intent, image_tokens=config.image_tokens, decoder=config.decoder,
                         image_history=tuple(config.image_history), side_tokens=config.side_tokens,
                         mode_scorer=config.mode_scorer,
                         **{**SIZES[config.size], **overrides})
    if data is not None:
        result.embedding_dims = {name: int(data.embeddings[name].shape[1]) for name in result.encoders}
        result.token_layouts = {name: data.tokens[name].layout for name in result.token_encoders}
        result.side_token_layouts = {name: data.side_tokens[name].layout for name in result.side_token_encoders}
    return result


def learning_rate(step: int, total_steps: int, config: TrainConfig) -> float:
    """Linear warmup to `lr`, then a cosine down to `lr * min_lr_ratio` at the last step."""
    warmup = min(config.warmup_steps, total_steps // 2)
    if step < warmup:
        return config.lr * (step + 1) / (warmup + 1)
    progress = (step - warmup) / max(1, total_steps - 1 - warmup)
    min_lr = config.lr * config.min_lr_ratio
    return min_lr + 0.5 * (1.0 + math.cos(math.pi * progress)) * (config.lr - min_lr)


def train(config: TrainConfig, show_progress: bool = True) -> dict | None:
    """Train one run (with a progress bar on rank 0 where `show_progress`). Under torchrun every
    process calls it; rank 0 returns {run_dir, steps, best_step, best (holdout metrics), seconds,
    startup_seconds (before the first step), samples_per_second (training steps only, not evaluation),
    evaluation_seconds (evaluations and checkpoints), num_parameters}, the other ranks None."""
    started = time.perf_counter()
    _check_options(config)
    place = processes()
    device = rank_device(config.device, place)
    owns_process_group = start_process_group(place, device)
    world_size = place.world_size
    if config.batch_size % world_size:
        raise UsageError(f"--batch-size {config.batch_size} must divide evenly across {world_size} processes")
    data, train_rows, holdout_rows, normalization, network = _load_data(config, device, place)
    steps_per_epoch = len(train_rows) // config.batch_size  # whole batches only: every step alike
    total_steps = config.steps or (config.epochs or DEFAULT_EPOCHS) * steps_per_epoch

    saved_config = {**dataclasses.asdict(config), "world_size": world_size,
                    DATA_FINGERPRINT: data_fingerprint(config.cache, config.split, network)}
    precision = autocast_dtype(device)  # None: float32
    autocast = torch.autocast(device.type, dtype=precision, enabled=precision is not None)
    # fp16 (GPUs before compute capability 8.0) needs its loss scaled; bf16 and float32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=precision == torch.float16)
    raw_model, optimizer, start_step, best = _model_and_optimizer(config, network, normalization, saved_config,
                                                                  place, device, scaler)
    model = wrap(raw_model, device, place.launched, config.compile)
    outputs = None
    if place.master:
        outputs = _RunDirectory(Path(config.out), {
            "train": saved_config, "model": dataclasses.asdict(network), "encoders": data.encoder_metadata,
            "train_frames": len(train_rows), "holdout_frames": len(holdout_rows), "steps": total_steps,
            "num_parameters": raw_model.num_parameters()}, start_step if config.resume else None)

    progress = progress_bar(total=total_steps, initial=start_step, desc=f"train {config.variant}",
                            disable=not (place.master and show_progress), dynamic_ncols=True)
    # the loss and its parts since the last log (the mode scorer's where it trains one), and rank 0's say
    # on evaluating now
    logged_parts = ("regression", "classification", *(("mode_scorer",) if config.mode_scorer else ()))
    log_sums = torch.zeros(1 + len(logged_parts) + 1, device=device)
    logged_steps, postfix = 0, {}
    train_seconds, evaluation_seconds, last_evaluation = 0.0, 0.0, 0.0
    # this rank's share of each step's batch, its streamed tokens read ahead (features/dataset.py)
    shares = rank_shares(train_rows, config.seed, steps_per_epoch, config.batch_size, place, start_step, total_steps)
    clip_groups = raw_model.clipping_groups()  # the planner's, the scorer's: each clipped to its own norm
    with BatchStream(data, shares, device, network.encoders, network.token_encoders,
                     network.history_encoder, network.side_token_encoders) as batches:
        tick = time.perf_counter()
        startup_seconds = tick - started  # options, data, statistics, network, before the first step
        for step, batch in zip(range(start_step, total_steps), batches):
            lr = learning_rate(step, total_steps, config)
            for group in optimizer.param_groups:
                group["lr"] = lr
            with autocast:
                # float32 metres, logits, and where the run trains a mode scorer its scores [B, K]
                trajectories, logits, *scores = model(batch.past, batch.intent, batch.embeddings, batch.tokens,
                                                      batch.history, batch.history_present, batch.side_tokens,
                                                      mode_scores=config.mode_scorer)
            loss, parts = training_loss(config.loss, trajectories, logits, batch.future, batch.past)
            if config.mode_scorer:  # it reads the planner's outputs detached: its loss moves its own weights only
                parts["mode_scorer"] = mode_scorer_loss(scores[0], trajectories, batch.future, batch.past)
                loss = loss + parts["mode_scorer"]
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            if config.grad_clip > 0:
                scaler.unscale_(optimizer)
                for parameters in clip_groups:
                    torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            log_sums[:-1] += torch.stack([loss.detach(), *(parts[name].detach() for name in logged_parts)])
            logged_steps += 1
            progress.update()

            done = step + 1
            evaluate_now = done == total_steps or (config.eval_every is not None and done % config.eval_every == 0)
            if done % config.log_every == 0 or done == total_steps:
                log_sums[-1] = float(place.master and config.eval_every is None and evaluation_due(
                    time.perf_counter() - tick, last_evaluation, config.eval_budget))
                means, budget_allows = _mean_losses(log_sums, logged_steps, place)
                if not all(map(math.isfinite, means)):  # all-reduced: every rank stops here together
                    raise _diverged(f"the mean loss of steps {done - logged_steps + 1}-{done} (epoch "
                                    f"{done / steps_per_epoch:.2f}) is {means[0]}", outputs, progress)
                evaluate_now = evaluate_now or budget_allows
                if place.master:
                    outputs.log({"step": done, "epoch": done / steps_per_epoch, "lr": lr, "loss": means[0],
                                 **dict(zip(logged_parts, means[1:]))})
                    postfix["loss"] = f"{means[0]:.3f}"
                    progress.set_postfix(postfix)
                log_sums.zero_()
                logged_steps = 0
            if evaluate_now:
                train_seconds += time.perf_counter() - tick
                tick = time.perf_counter()
                record, best = _evaluate_and_checkpoint(done, raw_model, optimizer, scaler, best, place, data,
                                                        holdout_rows, outputs, saved_config, normalization, progress)
                if BEST_METRIC in record:
                    postfix["ade5"] = f"{record[BEST_METRIC]:.2f}"
                    progress.set_postfix(postfix)
                last_evaluation = time.perf_counter() - tick
                evaluation_seconds += last_evaluation
                tick = time.perf_counter()
    train_seconds += time.perf_counter() - tick
    progress.close()
    if outputs is not None:
        outputs.close()
    barrier(place)  # rank 0's last checkpoint is written before any rank goes on (the next seed)
    end_process_group(owns_process_group)
    if not place.master:
        return None
    trained = total_steps - start_step
    return {"run_dir": str(Path(config.out)), "steps": total_steps, "best_step": best.get("step"),
            "best": {k: v for k, v in best.items() if k != "step"},
            "seconds": time.perf_counter() - started, "startup_seconds": startup_seconds,
            "samples_per_second": trained * config.batch_size / train_seconds if trained else 0.0,
            "evaluation_seconds": evaluation_seconds,
            "num_parameters": raw_model.num_parameters()}


def train_seeds(config: TrainConfig, progress: bool = True) -> list[dict | None]:
    """`cli.py train`: the run, or with --seeds one run per seed in RUN/seed-N/. --resume continues
    the seeds that have a checkpoint and starts the others. Returns each run's `train` summary.

    Under torchrun the command holds one process group for all its seeds, trained one after the
    other by every rank together. Alone on a machine with several GPUs (`--device cuda` or none),
    the seeds train at once, one a GPU: this model's step is too small for DDP to speed it up (a
    batch in the thousands would be needed), while each GPU trains a run of its own at full speed."""
    config.validate()
    if not config.seeds:
        return [train(config, progress)]
    runs = []
    for seed in config.seeds:
        out = Path(config.out) / SEED_DIR.format(seed)
        resume = config.resume and checkpoint_path(out, "last").is_file()
        runs.append(dataclasses.replace(config, seed=seed, seeds=(), out=str(out), resume=resume))
    place = processes()
    devices = [] if place.launched else run_devices(config.device)
    if len(devices) > 1:
        with device_pool(devices[:len(runs)]) as pool:
            return list(pool.map(_train_on_claimed_device, runs))
    device = rank_device(config.device, place)
    started = start_process_group(place, device)
    summaries = [train(run, progress) for run in runs]
    end_process_group(started)
    return summaries


def _train_on_claimed_device(config: TrainConfig) -> dict:
    """One seed's run in a worker of `device_pool`, on the device that worker holds (no bar: the
    runs of the other GPUs print at the same time)."""
    return train(dataclasses.replace(config, device=claimed_device()), show_progress=False)


def format_summary(summary: dict) -> str:
    """A few lines for the terminal: what ran, how fast, and the best holdout ADE."""
    lines = [f"{summary['run_dir']}: {summary['steps']} steps in {summary['seconds']:.0f} s "
             f"({summary['startup_seconds']:.1f} s before the first; {summary['samples_per_second']:,.0f} samples/s), "
             f"{summary['num_parameters']:,} parameters"]
    if summary["best"]:
        ade = summary["best"]
        lines.append(f"best holdout, step {summary['best_step']}: ADE@3s top-1 {ade['holdout_ade_3s_top1']:.3f} m, "
                     f"ADE@5s top-1 {ade['holdout_ade_5s_top1']:.3f} m, top-5 {ade['holdout_ade_5s_top5']:.3f} m, "
                     f"top-10 {ade['holdout_ade_5s_top10']:.3f} m")
    else:
        lines.append("no holdout (--holdout 0): checkpoints/best.pt is the last step")
    return "\n".join(lines)


def _check_options(config: TrainConfig) -> None:
    """Refuse options that cannot make a run, and a run directory that does not fit --resume."""
    config.validate()
    run_dir = Path(config.out)
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"--out {run_dir} is a file; a run is a directory")
    last_path = checkpoint_path(run_dir, "last")
    if config.resume and not last_path.is_file():
        raise UsageError(f"nothing to resume: {last_path} does not exist")
    if not config.resume and last_path.is_file():
        raise UsageError(f"{run_dir} already holds a run: pass --resume to continue it, or choose "
                         "another --out")
    _check_writable(run_dir)


def _check_writable(run_dir: Path) -> None:
    """Write and remove a file in RUN/checkpoints now: a read-only or full disk fails here, as an
    OSError naming the directory, not at the first checkpoint."""
    folder = checkpoint_path(run_dir, "last").parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = temporary_path(folder / "probe")
        probe.write_bytes(b"\0")
        probe.unlink()
    except OSError as error:
        raise OSError(error.errno, f"cannot write the run directory: {error.strerror.lower()}", str(folder)) from error


def _load_data(config: TrainConfig, device: torch.device, place: Processes
               ) -> tuple[SplitData, torch.Tensor, torch.Tensor, Normalization, ModelConfig]:
    """The training split on `device`, its training and holdout rows, the normalisation statistics of
    the split and the network that fits the data's embeddings."""
    network = model_config(config)
    data = load_split(config.cache, config.split, network.encoders, network.token_encoders,
                      network.side_token_encoders)
    train_rows, holdout_rows = holdout_split(data, config.holdout, config.seed)  # [N_train], [N_holdout]
    if len(train_rows) < config.batch_size:
        raise UsageError(f"--batch-size {config.batch_size} exceeds the {len(train_rows)} training frames")
    if config.blank_images:  # before placing the tokens: a blank one is not read, and stays one row
        data = data.with_blank_images()
    data = data.to(device, config.token_placement).with_image_history(config.image_history)
    network = model_config(config, data)
    if not place.master:
        barrier(place)  # rank 0 records what the cache lacks of the split's sums first, once for every rank
    normalization = cache_normalization(config.cache, config.split, network, data, config.blank_images)
    if place.master:
        barrier(place)
    return data, train_rows.to(device), holdout_rows, normalization, network


def cache_normalization(cache: str | os.PathLike, split: str, network: ModelConfig, data: SplitData,
                        blank_images: bool = False) -> Normalization:
    """The means and standard deviations the model normalises its inputs by: those of every frame of
    `split`, from the sums the cache records (features/statistics.py), never from reading the values
    at each start. With blank images, each encoder's input is its one blank row: centred on it."""
    def moments(sums: statistics.Sums, shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        mean, std = sums.moments(MIN_STD)
        return torch.from_numpy(mean).view(shape), torch.from_numpy(std).view(shape)

    def per_encoder(stage: str, field: str, blanks: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        """({encoder: mean}, {encoder: std}) of each encoder's values, shaped as its blank row: the
        split's recorded sums of `stage`/ENCODER's `field`, or with blank images that one row."""
        stats = {name: (blank.float().cpu(), torch.ones(blank.shape)) if blank_images else
                 moments(statistics.split_statistics(cache, split, f"{stage}/{name}")[field], tuple(blank.shape))
                 for name, blank in blanks.items()}
        return {name: mean for name, (mean, _) in stats.items()}, {name: std for name, (_, std) in stats.items()}

    kinematics = statistics.split_statistics(cache, split, "kinematics")  # the past's and the future's sums
    past_mean, past_std = moments(kinematics["past"], (len(PAST_COLUMNS),))
    future_mean, future_std = moments(kinematics["future"], (FUTURE_STEPS, 2))
    embedding_mean, embedding_std = per_encoder(
        "images", "embeddings", {name: data.blank_embeddings[name] for name in network.encoders})
    token_mean, token_std = per_encoder(
        "tokens", "tokens", {name: data.tokens[name].blank for name in network.token_encoders})
    side_token_mean, side_token_std = per_encoder(
        "side_tokens", "tokens", {name: data.side_tokens[name].blank for name in network.side_token_encoders})
    return Normalization(past_mean, past_std, future_mean, future_std, embedding_mean, embedding_std,
                         token_mean, token_std, side_token_mean, side_token_std)


def _model_and_optimizer(config: TrainConfig, network: ModelConfig, normalization: Normalization,
                         saved_config: dict, place: Processes, device: torch.device, scaler: torch.amp.GradScaler
                         ) -> tuple[MTRVP, torch.optim.Optimizer, int, dict]:
    """The network and its optimiser, new or resumed from last.pt, the step to start from and the
    best holdout record so far. A new run seeds the same initial weights on every rank, then one
    dropout stream per rank; a resumed one restores the RNG state it saved."""
    torch.manual_seed(config.seed)
    model = MTRVP(network, normalization).to(device)
    optimizer = build_optimizer(model, config)
    if config.resume:
        defaults = {field.name: field.default for field in dataclasses.fields(TrainConfig)
                    if field.default is not dataclasses.MISSING}  # for options newer than the run
        return model, optimizer, *resume_from(checkpoint_path(config.out, "last"), model, optimizer, scaler,
                                              saved_config, place, device, defaults)
    # rank 0's stream is the one a single process uses
    torch.manual_seed(rank_seed(config.seed, place.rank))
    return model, optimizer, 0, {}


def build_optimizer(model: MTRVP, config: TrainConfig) -> torch.optim.Optimizer:
    """The --optimizer over the model's parameters, at --lr (the loop sets each step's rate)."""
    # Weight decay regularises the matrices and embeddings only; biases and norm gains stay free.
    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": config.weight_decay},
              {"params": no_decay, "weight_decay": 0.0}]
    # fused: one kernel per step for all parameters instead of several per parameter tensor
    if config.optimizer == "adam":
        return torch.optim.Adam(groups, lr=config.lr, fused=True)
    if config.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=config.lr, fused=True)
    raise UsageError(f"--optimizer must be adam or adamw, got {config.optimizer!r}")


def wrap(model: MTRVP, device: torch.device, distributed: bool, compile: bool) -> torch.nn.Module:
    """The module the loop calls: DDP around the model under torchrun, then torch.compile around
    that if asked (the order torch's DDP notes ask for: the compiled graph breaks at DDP's bucket
    boundaries, so the all-reduces overlap the backward pass)."""
    if distributed:
        # No buffer sync before each forward: the only buffers are the normalisation statistics,
        # the same on every rank and never changed. (torch 2.13 renamed the option.)
        options = inspect.signature(DistributedDataParallel).parameters
        no_sync = "forward_sync_buffers" if "forward_sync_buffers" in options else "broadcast_buffers"
        model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                        **{no_sync: False})
    return torch.compile(model) if compile else model


class _RunDirectory:
    """Rank 0's outputs in RUN/: config.json, metrics.jsonl (and TensorBoard events) and the
    checkpoints. On resumption, what the killed run logged after `resumed_step` is dropped, and the
    temporaries it left behind."""

    def __init__(self, run_dir: Path, run_config: dict, resumed_step: int | None):
        self.last, self.best = checkpoint_path(run_dir, "last"), checkpoint_path(run_dir, "best")
        self.saved_step = resumed_step  # the step last.pt holds
        self.metrics = run_dir / "metrics.jsonl"
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "config.json", run_config)
        kept = []
        if resumed_step is not None:
            remove_stale(run_dir)
            kept = [line for line in self.metrics.read_text().splitlines()
                    if _logged_step(line) <= resumed_step] if self.metrics.exists() else []
        with atomic_file(self.metrics) as tmp:  # on a full disk the old log stays whole
            tmp.write_text("".join(line + "\n" for line in kept))
        self.writer = SummaryWriter(run_dir / "tensorboard") if SummaryWriter is not None else None

    def log(self, record: dict) -> None:
        """One line of metrics.jsonl, and each value but the step as a TensorBoard scalar."""
        with naming(self.metrics), self.metrics.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for key, value in record.items():
                if key != "step":
                    self.writer.add_scalar(key, value, record["step"])

    def save(self, checkpoint: dict, best: bool) -> None:
        """last.pt, and best.pt too where `best`."""
        save_checkpoint(checkpoint, self.last)
        self.saved_step = checkpoint["step"]
        if best:
            save_checkpoint(checkpoint, self.best)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _logged_step(line: str) -> float:
    """The step of a metrics.jsonl line; inf for the partial line a kill mid-append leaves (always
    the last, and after the checkpoint that the run resumes from)."""
    try:
        return json.loads(line)["step"]
    except json.JSONDecodeError:
        return math.inf


def rank_shares(train_rows: torch.Tensor, seed: int, steps_per_epoch: int, batch_size: int, place: Processes,
                start_step: int, total_steps: int) -> Iterator[np.ndarray]:
    """This rank's rows of each step from `start_step` on, on the host: the step's slice of its
    epoch's permutation of the training rows, a function of (seed, epoch) so that every rank and
    every resumption computes it alike, and the rank's share of that slice."""
    rows, share = train_rows.cpu().numpy(), batch_size // place.world_size
    for epoch in range(start_step // steps_per_epoch, math.ceil(total_steps / steps_per_epoch)):
        order = rows[np.random.default_rng((seed, epoch)).permutation(len(rows))]  # [N_train]
        for step in range(max(start_step, epoch * steps_per_epoch), min(total_steps, (epoch + 1) * steps_per_epoch)):
            first = (step % steps_per_epoch) * batch_size + place.rank * share
            yield order[first:first + share]


def evaluation_due(seconds_since: float, last_cost: float, budget: float) -> bool:
    """Whether to evaluate and checkpoint now, `seconds_since` seconds of training after the last
    time, which cost `last_cost` seconds: only if that keeps them within `budget` of the wall time,
    i.e. after (1 - budget) / budget times their cost of training (19x at 5 %)."""
    return seconds_since * budget >= last_cost * (1.0 - budget)


def _mean_losses(log_sums: torch.Tensor, steps: int, place: Processes) -> tuple[list[float], bool]:
    """The loss sums of `steps` steps on every rank and rank 0's say on evaluating now, last -> (the
    losses' means over all ranks, the say), by one collective: every rank learns rank 0's verdict."""
    if place.launched:
        dist.all_reduce(log_sums)
    sums = log_sums.tolist()
    return [value / (steps * place.world_size) for value in sums[:-1]], sums[-1] > 0


def _diverged(what: str, outputs: _RunDirectory | None, progress) -> UsageError:
    """The error that stops a run whose loss or weights are no longer finite, saying which
    checkpoint is the last good one (nothing non-finite is ever saved)."""
    progress.close()  # so that the error is a line of its own, not the end of the bar's
    kept = "no checkpoint had been written"
    if outputs is not None:
        outputs.close()
        if outputs.saved_step is not None:
            kept = f"{outputs.last} keeps step {outputs.saved_step}, the last good one"
    return UsageError(f"training diverged: {what}; {kept}. Train again into a new --out with a lower --lr "
                      "(or a --grad-clip)")


def _evaluate_and_checkpoint(step: int, model: MTRVP, optimizer: torch.optim.Optimizer,
                             scaler: torch.amp.GradScaler, best: dict, place: Processes, data: SplitData,
                             holdout_rows: torch.Tensor, outputs: _RunDirectory | None, saved_config: dict,
                             normalization: Normalization, progress) -> tuple[dict, dict]:
    """Every rank joins the collectives (weights in sync, RNG states); rank 0 evaluates on the
    holdout, logs the record and writes last.pt, and best.pt where this step is the best so far (or
    always, without a holdout). Returns (this step's record, the best record so far). Weights that
    are no longer finite stop the run before anything is written (`_diverged`)."""
    fingerprint = _weights_fingerprint(model)
    if not torch.isfinite(fingerprint).all():  # the same on every rank: the weights are in sync
        raise _diverged(f"the weights are not finite after step {step}", outputs, progress)
    spread = _weight_spread(fingerprint, place.world_size)
    rng = rng_states(place)
    if not place.master:
        return {}, best
    record = {"step": step}
    if len(holdout_rows):
        record.update(evaluate(model, data, holdout_rows))
        if not best or record[BEST_METRIC] < best[BEST_METRIC]:
            best = dict(record)
    if place.launched:
        record["ddp_weight_spread"] = spread
    outputs.log(record)
    checkpoint = checkpoint_state(model, optimizer, scaler, step, best, rng, saved_config, normalization,
                                  data.encoder_metadata)
    outputs.save(checkpoint, best=best.get("step") == step or not len(holdout_rows))
    return record, best


def evaluate(model: MTRVP, data: SplitData, rows: torch.Tensor) -> dict[str, float]:
    """Holdout ADE@3s/5s against the log: top-1 and min over the top 5 and 10 modes; with a mode scorer
    its loss too (`mode_scorer_loss`, the target by the metric's own code)."""
    trajectories, probabilities, mode_scores = predict_rows(model, data, rows, mode_scores=True)
    future = data.future[rows.to(data.future.device)].cpu().numpy()
    record = {f"holdout_{name}": float(values.mean())
              for name, values in ade_against_log(trajectories, probabilities, future).items()}
    if mode_scores is not None:
        log_as_rater = np.full((len(future), 1), BEST_RATER_SCORE)  # [M, 1]
        speed = data.initial_speed[rows.to(data.initial_speed.device)].cpu().numpy()
        target = padded_rater_feedback(trajectories, probabilities, future[:, None], log_as_rater, speed).mode_scores
        record["holdout_mode_scorer"] = float((((mode_scores - target) / BEST_RATER_SCORE) ** 2).mean())
    return record


def _weights_fingerprint(model: MTRVP) -> torch.Tensor:
    """[2] float64 sum and sum of squares of every weight: equal on ranks in sync, NaN or inf where
    a weight is."""
    return torch.stack([sum(p.detach().double().sum() for p in model.parameters()),
                        sum(p.detach().double().square().sum() for p in model.parameters())])


def _weight_spread(fingerprint: torch.Tensor, world_size: int) -> float:
    """Largest difference between ranks of the weights' fingerprint (0 when in sync)."""
    if world_size == 1:
        return 0.0
    low, high = fingerprint.clone(), fingerprint.clone()
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    return float((high - low).abs().max())


CONFIGS = (TrainConfig,)  # `mtrvp train` (cli.py): its options, the fields of these


def command(config: TrainConfig, progress: bool) -> None:
    for summary in train_seeds(config, progress):
        if summary is not None:  # None on the ranks of a DDP job other than rank 0
            print(format_summary(summary))
