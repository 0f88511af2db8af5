"""Several trained runs predicting as one: an ensemble, whose modes are all of its members' modes.

    ensemble = load_ensemble(ensemble_members([RUN_A, RUN_B], ensemble=True), "best", "cuda")
    data = load_split(cache, "val", ensemble.encoders, ensemble.token_encoders, ensemble.side_token_encoders)
    trajectories, probabilities = ensemble.predict(data)  # [N, K_A + K_B, 20, 2], [N, K_A + K_B]
    ensemble = calibrate(ensemble, cache)  # each member's temperature, fitted on its own holdout

A member is a run directory; a `train --seeds` run given as one is all its seeds (RUN/seed-N/). Every
member predicts the frames, and the ensemble's modes are theirs, member after member, each member's
probabilities divided by the number of members: a frame's sum to 1 and every member weighs the same,
whatever its K. model/evaluation/select.py then chooses the one mode submitted among all of them
(`score` and `submit`, `--ensemble --select ...`). Members may read different encoders (the split is
loaded with all of them) and predict different K; they are all trained with images, or all blank.

Calibration (`--select calibrated`): a run's probabilities are what its classification term taught
it, and two runs' need not be on one scale: one may be sharper than its winners' frequencies say,
another flatter, and pooled the sharper one would choose for both. So each member's logits are
divided by a temperature T fitted on its own holdout frames, the training split's sequences `train`
held out with the run's --holdout and --seed (`features.dataset.holdout_split`, frames it never
trained on): the T minimising the cross-entropy of softmax(logits / T) against the winner mode its
training loss picks (`model.network.loss`, --loss ade or trust-region), `select.fit_temperature`.

One run is an ensemble of one: the same predictions as `TrainedRun.predict`, bit for bit.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Hashable, Mapping, Sequence

import numpy as np
import torch

from common.errors import UsageError
from features.dataset import SplitData, holdout_split, load_split
from model.checkpoint import CHECKPOINT_NAMES, DATA_FINGERPRINT, data_fingerprint, load_run, seed_runs
from model.evaluation.select import CALIBRATED_SELECTIONS, check_selection, fit_temperature
from model.network.loss import training_loss
from model.predict import PREDICT_BATCH_SIZE, TrainedRun


@dataclasses.dataclass(frozen=True)
class Ensemble:
    """Trained runs that predict as one (module docstring); `members[i]` was loaded from `run_dirs[i]`."""

    members: tuple[TrainedRun, ...]
    run_dirs: tuple[Path, ...]
    temperatures: tuple[float, ...] | None = None  # one a member, by `calibrate`; None: the runs' own

    def __post_init__(self):
        if len({member.blank_images for member in self.members}) > 1:
            blank = [str(path) for path, member in zip(self.run_dirs, self.members) if member.blank_images]
            raise UsageError(f"an ensemble's members are all trained with images or all with --blank-images; "
                             f"{', '.join(blank)} saw only blank images and the others the cameras")

    @property
    def encoders(self) -> tuple[str, ...]:
        """The cached embeddings the members read, each once: the SplitData `predict` needs."""
        return self._each_once("encoders")

    @property
    def token_encoders(self) -> tuple[str, ...]:
        """The encoders whose image tokens any member reads."""
        return self._each_once("token_encoders")

    @property
    def side_token_encoders(self) -> tuple[str, ...]:
        """The encoders whose side-camera tokens any member reads (`train --side-tokens`)."""
        return self._each_once("side_token_encoders")

    def _each_once(self, encoders: str) -> tuple[str, ...]:
        """The names of the members' `encoders` (an attribute of TrainedRun: encoders, token_encoders...),
        member after member, each once."""
        return tuple(dict.fromkeys(name for member in self.members for name in getattr(member, encoders)))

    @property
    def blank_images(self) -> bool:
        return self.members[0].blank_images

    @property
    def num_parameters(self) -> int:
        """Trainable planner parameters of all members (the frozen encoders' are in their metadata)."""
        return sum(member.num_parameters for member in self.members)

    @property
    def encoder_metadata(self) -> dict[str, dict]:
        """encoder -> the feature store's metadata, of every encoder a member read, each once: the
        members share the frozen encoders' features (`predict` checks each against the cache's)."""
        metadata: dict[str, dict] = {}
        for member in self.members:
            for name, meta in member.encoder_metadata.items():
                metadata.setdefault(name, meta)
        return metadata

    @property
    def uses_public_model_pretraining(self) -> bool:
        return any(member.uses_public_model_pretraining for member in self.members)

    @property
    def has_mode_scorer(self) -> bool:
        """Whether every member scores its modes (`train --mode-scorer`): `--select learned` needs it."""
        return all(member.has_mode_scorer for member in self.members)

    def predict(self, data: SplitData, blank_images: bool = False, batch_size: int = PREDICT_BATCH_SIZE,
                rows: np.ndarray | None = None, mode_scores: bool = False) -> tuple[np.ndarray, ...]:
        """(trajectories [M, K, 20, 2] float32 metres, probabilities [M, K]) of the frames at `rows` [M]
        (all N without), K the members' modes together, member after member: each member's
        probabilities (softmax(logits / T) with its temperature where calibrated) divided by the
        number of members; with `mode_scores` a third, the members' mode scores [M, K] side by side
        (None unless every member has a mode scorer). `data` holds the embeddings and tokens of every
        member (`encoders`)."""
        temperatures = self.temperatures or (1.0,) * len(self.members)
        scored = mode_scores and self.has_mode_scorer  # the members' scorers run only where they are all used
        predictions = [member.predict(data, blank_images, batch_size, rows, temperature, mode_scores=scored)
                       for member, temperature in zip(self.members, temperatures)]
        trajectories = np.concatenate([prediction[0] for prediction in predictions], axis=1)
        probabilities = np.concatenate([prediction[1] for prediction in predictions], axis=1)
        probabilities = probabilities / len(self.members)  # each member weighs the same; a frame's sum to 1
        if not mode_scores:
            return trajectories, probabilities
        scores = np.concatenate([prediction[2] for prediction in predictions], axis=1) if scored else None
        return trajectories, probabilities, scores

    def describe(self) -> list[dict]:
        """Each member as metrics.json records it: its run, checkpoint, step, modes (and temperature)."""
        described = [{"run": str(path), "checkpoint": str(member.checkpoint), "step": member.step,
                      "modes": member.model_config.modes} for path, member in zip(self.run_dirs, self.members)]
        for entry, temperature in zip(described, self.temperatures or ()):
            entry["temperature"] = temperature
        return described


def run_paths(runs: str | os.PathLike | Sequence[str | os.PathLike]) -> tuple[Path, ...]:
    """The `--run` paths of a config: a tuple of them, or one path as a caller in Python names one run."""
    return (Path(runs),) if isinstance(runs, (str, os.PathLike)) else tuple(Path(run) for run in runs)


def ensemble_members(runs: Sequence[str | os.PathLike], ensemble: bool) -> list[Path]:
    """The run directories that predict as one. With `ensemble`, every run of `runs` in the order
    given, a `train --seeds` run as all its seeds (RUN/seed-N/), at least two in all and none twice;
    without, the one run that `runs` must be."""
    runs = [Path(run) for run in runs]
    if not ensemble:
        if len(runs) != 1:
            raise UsageError(f"{len(runs)} runs given: --ensemble pools them into one ensemble (to compare them "
                             "instead, score each and `mtrvp compare` them)")
        return runs
    members = [path for run in runs for path in (list(seed_runs(run).values()) or [run])]
    if len(members) < 2:
        raise UsageError(f"--ensemble pools several runs, and {runs[0]} is one: give more --run, or a run of "
                         "`train --seeds`")
    resolved = [path.resolve() for path in members]
    twice = [str(path) for path, where in zip(members, resolved) if resolved.count(where) > 1]
    if twice:
        raise UsageError(f"{twice[0]} is in the ensemble twice: give each run once")
    return members


def load_ensemble(run_dirs: Sequence[str | os.PathLike], checkpoint: str | os.PathLike = "best",
                  device: str | torch.device = "cpu") -> Ensemble:
    """The runs at `run_dirs` (`ensemble_members`), each its `checkpoint` (best or last; a file is one
    run's), as one Ensemble on `device`."""
    run_dirs = tuple(Path(path) for path in run_dirs)
    _check_one_file_for_one_run(checkpoint, run_dirs)
    return Ensemble(tuple(load_run(path, checkpoint, device) for path in run_dirs), run_dirs)


def _check_one_file_for_one_run(checkpoint: str | os.PathLike, run_dirs: Sequence[Path]) -> None:
    """A checkpoint file is one run's: refused where several runs predict (the members of an
    ensemble, or each seed of a --seeds run), which would otherwise all load that one file."""
    if len(run_dirs) > 1 and checkpoint not in CHECKPOINT_NAMES:
        raise UsageError(f"--checkpoint {checkpoint} is one run's file, and {len(run_dirs)} runs predict here "
                         f"(the members of an ensemble, or the seeds of a --seeds run): each takes its "
                         f"{' or '.join(CHECKPOINT_NAMES)}, or give the one run the file belongs to")


def load_predictors(groups: Mapping[Hashable, Sequence[str | os.PathLike]], checkpoint: str | os.PathLike,
                    device: str | torch.device, selection: str, cache: str | os.PathLike) -> dict[Hashable, Ensemble]:
    """What predicts in `score` and `submit`: each group of run directories (`ensemble_members`) as one
    Ensemble (`load_ensemble`), under the same keys; a `selection` that needs a mode scorer a member
    lacks refused before anything predicts (`check_selection`), and each calibrated on `cache` where
    the selection asks (`calibrate`), the groups sharing each training split's loading."""
    _check_one_file_for_one_run(checkpoint, [Path(path) for run_dirs in groups.values() for path in run_dirs])
    predictors = {key: load_ensemble(run_dirs, checkpoint, device) for key, run_dirs in groups.items()}
    for predictor in predictors.values():
        check_selection(selection, predictor.members)
    if selection in CALIBRATED_SELECTIONS:
        splits: dict[tuple, SplitData] = {}
        predictors = {key: calibrate(predictor, cache, splits) for key, predictor in predictors.items()}
    return predictors


def calibrate(ensemble: Ensemble, cache: str | os.PathLike, splits: dict[tuple, SplitData] | None = None) -> Ensemble:
    """The ensemble with each member's temperature fitted on its own holdout frames of `cache`, the
    cache it was trained on (`holdout_temperature`); members of one training split and encoders
    share its loading, kept in `splits` where given (to share it with other ensembles of `cache`)."""
    splits = {} if splits is None else splits
    temperatures = []
    for path, member in zip(ensemble.run_dirs, ensemble.members):
        split = member.train_config["split"]
        if member.train_config.get(DATA_FINGERPRINT) != data_fingerprint(cache, split, member.model_config):
            raise UsageError(f"{path} was not trained on the '{split}' split of {cache} as it is now: --select "
                             "calibrated fits its temperature on the frames it held out, and needs the cache it "
                             "was trained on")
        key = (split, member.encoders, member.token_encoders, member.side_token_encoders)  # as train loaded it
        if key not in splits:
            splits[key] = load_split(cache, *key)
        temperatures.append(holdout_temperature(member, splits[key]))
    return dataclasses.replace(ensemble, temperatures=tuple(temperatures))


def holdout_temperature(run: TrainedRun, training: SplitData) -> float:
    """The temperature that calibrates `run`'s probabilities (module docstring), fitted on its holdout
    frames of `training`, the split it was trained on, loaded as `train` loads it."""
    config = run.train_config
    _, holdout = holdout_split(training, config["holdout"], config["seed"])  # [N_holdout]
    if not len(holdout):
        raise UsageError(f"{run.checkpoint} was trained with --holdout 0: it has no holdout frames to calibrate "
                         "its probabilities on (--select calibrated)")
    trajectories, logits = run.predict_logits(training, holdout.numpy())  # [N_holdout, K, 20, 2], [N_holdout, K]
    _, parts = training_loss(config.get("loss", "ade"), torch.from_numpy(trajectories), torch.from_numpy(logits),
                             training.future[holdout], training.past[holdout])
    return fit_temperature(logits, parts["winner"].numpy())
