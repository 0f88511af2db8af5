"""`cli.py tune`: fine-tune a trained run on part of val's rated frames, towards the raters, and keep
the rest of val held out, untouched.

    mtrvp tune --cache CACHE --run RUN --out TUNED [--fraction 0.5] [--seed 0] [--epochs E | --steps N] [--lr LR]

Only val carries rater trajectories (one rated frame per sequence, WOD-E2E.md), and the leaderboard
ranks by the Rater Feedback Score they define; entries above MTR-VP tune on such frames with a
reward from the score. Whatever is tuned on them is then no longer a fair measure on them, so:

- The split is by sequence, never by frame (a sequence's frames are near-copies): `--fraction` of the
  val sequences that have a rated frame, drawn by `--seed` within each scenario cluster
  (`tuning_split`). A sequence rated twice goes wholly to one side; one never rated is never tuned on.
- Only the rated frames of the tuned sequences are trained on, and nothing of the held-out sequences
  is read while tuning: no evaluation, no checkpoint selection. best.pt is the last step.
- TUNED records the tuning (the source run and checkpoint, the fraction, the seed and the exact list
  of tuned sequence ids) in its config.json and in its checkpoints' train config, under
  `model.checkpoint.TUNING`. `score` of TUNED on val scores every frame of the other sequences only
  (ADE too: the tuned sequences' other frames are near-copies of their rated one) and says so;
  `compare` of TUNED against any run compares them on those frames alone, on both sides. The
  training and test splits are untouched by tuning: `submit` works as for any run.

What it optimises (`rater_objective`), per tuned rated frame with its raters padded as the metric
pads them (`pad_raters`: 20 waypoints, repeating the last point):

    d[k, p]     = mean over the 20 waypoints of `trust_region_distances`(mode k, rater p): the offset
                  along and across rater p's heading, each over the score's tolerance at that time,
                  speed-scaled as the score scales it (headings from the rater, as the score takes them)
    regression  = sum over the frame's raters p of w_p * min_k d[k, p],  w_p = s_p / sum of s (its scores)
    winner      = argmin_k d[k, p*], p* the highest-scored rater
    objective   = regression + cross-entropy(logits, winner)   (the regression alone with one mode)

averaged over the batch. Why this and not the score itself: the score is flat almost everywhere (10x
per tolerance outside a trust region, floored at 4.0, constant inside one), so its gradient is zero
where a prediction is far and where it is already good, and an RL estimate of it needs many samples
per frame. This objective has a gradient everywhere, in the score's own units (a metre sideways costs
four along), and it is lowest where the score is highest: each rater pulls the mode nearest it, in
proportion to its score, and the probabilities learn to rank first the mode nearest the best-rated
rater, the one a top-1 must be near to score that rater's score. It differs from the score where
the score is a box (max of the two normalised offsets, at 3 s and 5 s only) and this an ellipse at
every waypoint; with one mode, the single trajectory is pulled towards all raters at once.

Adam at a constant --lr from RUN's weights (a fresh optimiser state), in float32, dropout as the run
trained; the batches are a permutation of the tuned frames per epoch, a function of (seed, epoch).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from common.atomic import atomic_file, write_json
from common.device import default_device
from common.errors import UsageError
from common.options import option
from common.processes import Processes, rng_states
from common.progress import progress_bar
from features.dataset import SplitData, load_split
from model.checkpoint import TUNING, checkpoint_path, checkpoint_state, data_fingerprint, load_run, save_checkpoint
from model.evaluation.metric_set import NO_CLUSTER, ScoringTargets, frame_metrics
from model.evaluation.metrics import pad_raters, rated_frames
from model.network.loss import trust_region_distances
from model.predict import TrainedRun, predict_logits
from model.train import rank_shares
from wod_e2e.frames import frame_key

TUNED_SPLIT = "val"  # the one split with raters
DEFAULT_EPOCHS = 20  # passes over the tuned rated frames, unless --epochs or --steps says otherwise
OBJECTIVE = "score-weighted trust-region winner-takes-all against the raters (model/tune.py)"


@dataclasses.dataclass
class TuneConfig:
    cache: Path = option(help="the preprocessed cache whose val split carries the rater trajectories", must_exist=True)
    run: Path = option(help="the run to tune (RUN of `mtrvp train --out RUN`)", must_exist=True)
    out: Path = option(help="the tuned run's directory: config.json, metrics.jsonl, checkpoints/ (new)")
    fraction: float = option(0.5, "share of the val sequences with a rated frame to tune on, in (0, 1); the "
                                  "others stay held out and are the only ones `score` scores the tuned run on")
    seed: int = option(0, "seed of the choice of tuned sequences, the batch order and dropout")
    checkpoint: str = option("best", "RUN's checkpoint to start from: best, last, or a checkpoint file")
    epochs: int | None = option(None, f"passes over the tuned rated frames (default {DEFAULT_EPOCHS} unless "
                                      "--steps is given)")
    steps: int | None = option(None, "optimiser steps, instead of --epochs")
    batch_size: int = option(32, "frames a step (at most the tuned rated frames)")
    lr: float = option(1e-4, "learning rate, constant (Adam, a fresh state)")
    grad_clip: float = option(1.0, "clip the global gradient norm to this (0: no clipping)")
    log_every: int = option(10, "log the mean objective every N steps")
    device: str | None = option(None, "cpu, cuda or cuda:N (default: cuda when available)")

    def validate(self) -> None:
        """Refuse, with one UsageError, any option that cannot make a tuning (before anything loads)."""
        if not 0 < self.fraction < 1:  # NaN fails too
            raise UsageError(f"--fraction is the share of val's rated sequences to tune on, strictly between 0 "
                             f"and 1 (the rest stays held out); got {self.fraction}")
        if self.epochs is not None and self.steps is not None:
            raise UsageError("give --epochs or --steps, not both")
        for name in ("epochs", "steps", "batch_size", "log_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UsageError(f"--lr must be a finite number above 0, got {self.lr}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise UsageError(f"--grad-clip must be a finite number, 0 or more; got {self.grad_clip}")
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out} is a file; a tuned run is a directory")
        if checkpoint_path(out, "last").is_file():
            raise UsageError(f"--out {out} already holds a run: tune into a new --out (a tuning is short and is "
                             "not resumed; remove the directory to redo it)")


def tuning_split(sequence_id: np.ndarray, rated: np.ndarray, cluster: np.ndarray, fraction: float,
                 seed: int) -> list[str]:
    """The sequences to tune on, sorted: round(fraction x R) of the R sequences that have a rated frame
    (at least 1, at most R - 1: both sides keep one), shared among the scenario clusters in proportion
    to their rated sequences (whole numbers by the largest remainders, ties drawn by the seed), and
    drawn within each cluster by the seed. Sequences without a rated frame are never chosen; a sequence
    is chosen whole, however many rated frames it has. A function of (sequence, rated, cluster) as a
    set, the fraction and the seed: the frames' order does not enter.

    sequence_id [N], rated [N] bool, cluster [N] (None where the side file has none), one per frame."""
    cluster_of = {sequence: NO_CLUSTER if label is None else label for sequence, label in zip(sequence_id, cluster)}
    eligible = sorted(set(sequence_id[rated]))
    if len(eligible) < 2:
        raise UsageError(f"val has {len(eligible)} sequence(s) with a rated frame: tuning needs two, one to tune "
                         "on and one held out")
    count = min(max(round(fraction * len(eligible)), 1), len(eligible) - 1)
    strata: dict[str, list[str]] = {}
    for sequence in eligible:
        strata.setdefault(cluster_of[sequence], []).append(sequence)
    clusters = sorted(strata)
    sizes = np.array([len(strata[c]) for c in clusters])  # [C]
    quotas, remainders = np.divmod(count * sizes, len(eligible))  # [C] whole shares and what is left of each
    rng = np.random.default_rng(seed)
    tiebreak = rng.permutation(len(clusters))
    by_remainder = sorted(range(len(clusters)), key=lambda c: (-remainders[c], tiebreak[c]))
    quotas[by_remainder[:count - int(quotas.sum())]] += 1
    tuned = [str(sequence) for c, quota in zip(clusters, quotas) for sequence in rng.permutation(strata[c])[:quota]]
    return sorted(tuned)


def sequences_of(data: SplitData) -> np.ndarray:
    """[N] object: each frame's sequence id."""
    return data.sequence_ids[data.sequence_codes.cpu().numpy()]


def held_out(data: SplitData, tuned: list[str]) -> SplitData:
    """Every frame of the sequences not in `tuned`, and nothing of those."""
    return data.select(np.flatnonzero(~np.isin(sequences_of(data), tuned)))


def held_out_frames(frame_names: np.ndarray, tuned: list[str]) -> np.ndarray:
    """[N] bool: the frames (by name) of the sequences not in `tuned`."""
    return ~np.isin(np.asarray([frame_key(name)[0] for name in frame_names], dtype=object), tuned)


def tuning_of(run: TrainedRun) -> dict | None:
    """The record `tune` left in a run's checkpoint; None for a run that was not tuned."""
    return run.train_config.get(TUNING)


def shared_tuning(runs: list[TrainedRun]) -> dict | None:
    """The tuning of runs scored together (a --seeds run's seeds, an ensemble's members): the first's,
    when all were tuned on the same val sequences; None when none was tuned. Refuses (UsageError) runs
    whose held-out sequences differ, as no one set of val frames is unseen by all of them."""
    tunings = [tuning_of(run) for run in runs]
    tuned = [None if tuning is None else sorted(tuning["tuned_sequences"]) for tuning in tunings]  # per run
    different = [run for run, sequences in zip(runs, tuned) if sequences != tuned[0]]
    if different:
        raise UsageError(f"{runs[0].checkpoint} and {different[0].checkpoint} were tuned on different val sequences "
                         "(or only one was tuned): no val frames are held out from both; score them apart")
    return tunings[0]


def held_out_note(tuning: dict, sequences: int, held: int) -> str:
    """What `score` says of a tuned run's figures on val, which has `sequences` sequences in the
    cache, `held` of them held out."""
    return (f"tuned on {len(tuning['tuned_sequences'])} of {sequences} val sequences; scored on the other {held}; "
            "these figures are not comparable with an untuned run's on all of val (`mtrvp tune` --fraction "
            f"{tuning['fraction']} --seed {tuning['seed']} of {tuning['source_run']}; `mtrvp compare` with that run "
            "compares both on the held-out frames)")


def rater_objective(trajectories: torch.Tensor, logits: torch.Tensor, raters: torch.Tensor, scores: torch.Tensor,
                    real: torch.Tensor, initial_speed: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(objective, {"regression", "classification"}) of a batch, as the module docstring defines it.

    trajectories [B, K, T, 2] metres, logits [B, K]; raters [B, P, T, 2] metres and scores [B, P] padded
    as `pad_raters` pads them, real [B, P] bool the raters that are not padding (a rater repeated to
    fill P would weigh twice); initial_speed [B] m/s."""
    batch, modes = logits.shape
    count = raters.shape[1]
    distance = trust_region_distances(
        trajectories.repeat_interleave(count, dim=0), raters.flatten(0, 1), initial_speed.repeat_interleave(count)
    ).mean(-1).view(batch, count, modes)  # [B, P, K]
    weights = torch.where(real, scores, 0.0)
    weights = weights / weights.sum(1, keepdim=True).clamp(min=torch.finfo(weights.dtype).tiny)  # [B, P]
    regression = (weights * distance.min(dim=2).values).sum(1).mean()
    best = torch.where(real, scores, -math.inf).argmax(dim=1)  # [B] the highest-scored rater
    winner = distance[torch.arange(batch, device=distance.device), best].argmin(dim=1)  # [B]
    classification = F.cross_entropy(logits, winner) if modes > 1 else torch.zeros((), device=logits.device)
    return regression + classification, {"regression": regression.detach(), "classification": classification.detach()}


@dataclasses.dataclass
class TunedFrames:
    """The rated frames of the tuned sequences: their rows of the data and their padded raters."""

    rows: torch.Tensor  # [M] int64 rows of the data
    raters: torch.Tensor  # [M, P, T, 2] float32 metres
    scores: torch.Tensor  # [M, P] float32
    real: torch.Tensor  # [M, P] bool
    initial_speed: torch.Tensor  # [M] float32 m/s
    targets: ScoringTargets  # theirs, to score them

    @classmethod
    def of(cls, targets: ScoringTargets, device: torch.device) -> "TunedFrames":
        """Those of `targets` (aligned with the data's rows), their raters on `device`."""
        rated = np.flatnonzero(rated_frames(targets.rater_scores))
        if not len(rated):
            raise UsageError("no rated frame of the tuned sequences has the run's embeddings in the cache")
        targets = targets.select(targets.frame_names[rated])
        raters, scores = pad_raters(targets.rater_trajectories, targets.rater_scores)  # [M, P, T, 2], [M, P]
        counts = np.array([len(frame) for frame in targets.rater_scores])[:, None]  # [M, 1]
        return cls(rows=torch.from_numpy(rated), raters=torch.from_numpy(raters).float().to(device),
                   scores=torch.from_numpy(scores).float().to(device),
                   real=torch.from_numpy(np.arange(scores.shape[1]) < counts).to(device),
                   initial_speed=torch.from_numpy(targets.initial_speed).to(device), targets=targets)

    def __len__(self) -> int:
        return len(self.rows)

    def objective(self, trajectories: torch.Tensor, logits: torch.Tensor,
                  picked: torch.Tensor | slice = slice(None)) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`rater_objective` of predictions of the frames at `picked` (positions among these)."""
        return rater_objective(trajectories, logits, self.raters[picked], self.scores[picked], self.real[picked],
                               self.initial_speed[picked])

    @torch.no_grad()
    def evaluate(self, model, data: SplitData) -> dict[str, float]:
        """The objective on all these frames in eval mode, and their top-1 RFS (in-sample: tuned on)."""
        trajectories, logits = predict_logits(model, data, self.rows)  # [M, K, T, 2], [M, K]
        logits = torch.from_numpy(logits)
        objective, _ = self.objective(torch.from_numpy(trajectories).to(self.raters.device),
                                      logits.to(self.raters.device))
        rfs = frame_metrics(trajectories, logits.softmax(dim=-1).numpy(), self.targets)["rfs"]
        return {"tuned_objective": float(objective), "tuned_rfs_frame_mean": float(rfs.mean())}


def tune(config: TuneConfig, show_progress: bool = True) -> dict:
    """Tune config.run into config.out (module docstring); returns {out, record, steps, seconds, before,
    after}, before and after `TunedFrames.evaluate` of the tuned frames."""
    started = time.perf_counter()
    config.validate()
    device = torch.device(config.device or default_device())
    run = load_run(config.run, config.checkpoint, device)
    if tuning_of(run) is not None:
        raise UsageError(f"{config.run} is itself tuned on val (`mtrvp tune`): tune its source run "
                         f"{tuning_of(run)['source_run']} instead")
    targets = ScoringTargets.read(config.cache, TUNED_SPLIT)
    rated = rated_frames(targets.rater_scores)
    if not rated.any():
        raise UsageError(f"the val split of {config.cache} carries no rater trajectories: tuning needs the "
                         "release's val split, whose one frame per sequence is rated")
    tuned = tuning_split(targets.sequence_id, rated, targets.cluster, config.fraction, config.seed)
    data = load_split(config.cache, TUNED_SPLIT, run.encoders, run.token_encoders, run.side_token_encoders)
    # the tuned sequences whole (their rated frames' past frames are theirs), as `predict` feeds the model
    data = run.model_input(data.select(np.flatnonzero(np.isin(sequences_of(data), tuned))), blank_images=False)
    frames = TunedFrames.of(targets.select(data.frame_names), device)

    batch_size = min(config.batch_size, len(frames))
    total_steps = config.steps or (config.epochs or DEFAULT_EPOCHS) * (len(frames) // batch_size)
    model = run.model
    record = {"source_run": str(Path(config.run).resolve()), "source_checkpoint": str(run.checkpoint),
              "source_step": run.step, "split": TUNED_SPLIT, "fraction": config.fraction, "seed": config.seed,
              "stratified_by": "scenario cluster", "val_sequences": len(set(targets.sequence_id)),
              "rated_sequences": len(set(targets.sequence_id[rated])), "tuned_sequences": tuned,
              "tuned_frames": len(frames), "steps": total_steps, "batch_size": batch_size, "lr": config.lr,
              "objective": OBJECTIVE, "val_data_outputs": data_fingerprint(config.cache, TUNED_SPLIT, run.model_config)}
    out = Path(config.out)
    write_json(out / "config.json", {"tune": {key: str(value) if isinstance(value, Path) else value
                                              for key, value in dataclasses.asdict(config).items()},
                                     "tuning": record, "source": run.train_config,
                                     "model": dataclasses.asdict(run.model_config),
                                     "num_parameters": run.num_parameters})
    before = frames.evaluate(model, data)
    optimizer, log = _fit(model, data, frames, config, batch_size, total_steps, show_progress)
    after = frames.evaluate(model, data)
    if not math.isfinite(after["tuned_objective"]):
        raise UsageError(f"tuning diverged: the objective after {total_steps} steps is {after['tuned_objective']}; "
                         "no checkpoint was written. Tune again with a lower --lr")
    with atomic_file(out / "metrics.jsonl") as tmp:
        tmp.write_text("".join(json.dumps(entry) + "\n" for entry in [{"step": 0, **before}, *log,
                                                                       {"step": total_steps, **after}]))
    scaler = torch.amp.GradScaler(device.type, enabled=False)  # float32: nothing to scale
    checkpoint = checkpoint_state(model, optimizer, scaler, total_steps, {"step": total_steps, **after},
                                  rng_states(Processes()), {**run.train_config, TUNING: record}, run.normalization,
                                  run.encoder_metadata)
    for name in ("last", "best"):  # no held-out evaluation selects a step: best is the last
        save_checkpoint(checkpoint, checkpoint_path(out, name))
    return {"out": str(out), "record": record, "steps": total_steps, "seconds": time.perf_counter() - started,
            "before": before, "after": after}


def _fit(model, data: SplitData, frames: TunedFrames, config: TuneConfig, batch_size: int, total_steps: int,
         show_progress: bool) -> tuple[torch.optim.Optimizer, list[dict]]:
    """The tuning steps, in place on `model`: Adam at a constant --lr, each epoch a permutation of the
    tuned frames drawn from (seed, epoch). Returns the optimiser and the log, a record every
    --log-every steps; a mean objective that is not finite stops it."""
    device = next(model.parameters()).device
    steps_per_epoch = len(frames) // batch_size
    torch.manual_seed(config.seed)  # dropout
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    model.train()
    sums, logged, log = torch.zeros(3, device=device), 0, []
    progress = progress_bar(total=total_steps, desc="tune", disable=not show_progress, dynamic_ncols=True)
    # each step's positions among the frames, as `train` draws its rows (one process: the whole batch)
    shares = rank_shares(torch.arange(len(frames)), config.seed, steps_per_epoch, batch_size, Processes(), 0,
                         total_steps)
    for step, share in zip(range(total_steps), shares):
        picked = torch.from_numpy(share)  # [b] positions among the frames
        batch = data.batch(frames.rows[picked], model.config.encoders, model.config.token_encoders,
                           model.config.history_encoder, side_tokens=model.config.side_token_encoders).to(device)
        trajectories, logits = model(batch.past, batch.intent, batch.embeddings, batch.tokens, batch.history,
                                     batch.history_present, batch.side_tokens)
        objective, parts = frames.objective(trajectories, logits, picked.to(device))
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        sums += torch.stack([objective.detach(), parts["regression"], parts["classification"]])
        logged += 1
        progress.update()
        if (step + 1) % config.log_every == 0 or step + 1 == total_steps:
            means = (sums / logged).tolist()
            if not all(map(math.isfinite, means)):
                progress.close()
                raise UsageError(f"tuning diverged: the mean objective of steps {step + 2 - logged}-{step + 1} is "
                                 f"{means[0]}; no checkpoint was written. Tune again with a lower --lr")
            log.append({"step": step + 1, "epoch": (step + 1) / steps_per_epoch, "lr": config.lr,
                        **dict(zip(("loss", "regression", "classification"), means))})
            progress.set_postfix(objective=f"{means[0]:.3f}")
            sums.zero_()
            logged = 0
    progress.close()
    return optimizer, log


def format_summary(summary: dict) -> str:
    """A few lines for the terminal: what was tuned on, what is held out, and the objective."""
    record, before, after = summary["record"], summary["before"], summary["after"]
    tuned = len(record["tuned_sequences"])
    source = f"{record['source_run']} ({Path(record['source_checkpoint']).name}, step {record['source_step']})"
    return "\n".join([
        f"{summary['out']}: {source} tuned on {tuned} of the {record['rated_sequences']} rated val sequences "
        f"(--fraction {record['fraction']}, --seed {record['seed']}; {record['tuned_frames']} rated frames), "
        f"{summary['steps']} steps in {summary['seconds']:.0f} s",
        f"on the tuned frames (in-sample): objective {before['tuned_objective']:.3f} -> "
        f"{after['tuned_objective']:.3f}, top-1 RFS (frame mean) {before['tuned_rfs_frame_mean']:.3f} -> "
        f"{after['tuned_rfs_frame_mean']:.3f}",
        f"held out, untouched: the other {record['val_sequences'] - tuned} val sequences "
        f"({record['rated_sequences'] - tuned} of them rated); `mtrvp score --run {summary['out']}` scores only "
        "those, and its figures are not comparable with an untuned run's on all of val"])


CONFIGS = (TuneConfig,)  # `mtrvp tune` (cli.py): its options, the fields of these


def command(config: TuneConfig, progress: bool) -> None:
    print(format_summary(tune(config, progress)))
