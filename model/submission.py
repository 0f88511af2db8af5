"""Challenge submissions: `E2EDChallengeSubmission` shards packed as one tar.gz, and back; `cli.py submit`.

One trajectory per frame (20 x, y waypoints at 4 Hz in the t=0 ego frame, no modes), named by the
frame's context name. Large submissions are split into several serialized shards; the tar.gz holds
them under one directory, as Waymo's tutorial packs them.

`submit` writes one for a trained run, or with `--ensemble` for several as one (model/ensemble.py:
all their modes pooled): the top-1 trajectory (the most probable mode, or the one `--select`
chooses, model.evaluation.select) of each frame listed in `test_sequence_frames_for_submission.json`
next to the test shards (found through the cache's manifest, or given with --data). The parameter
count is the planners' plus the frozen encoders' they were trained on (each encoder once);
`uses_public_model_pretraining` is true when any of those encoders was pretrained.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import math
import tarfile
import zlib
from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError

from common.atomic import atomic_file
from common.device import default_device
from common.errors import BadInput, UsageError
from common.options import option
from features import manifest
from features.dataset import load_split
from features.kinematics import read_kinematics
from model.ensemble import ensemble_members, load_predictors, run_paths
from model.evaluation.metrics import top1
from model.evaluation.select import SELECTIONS, select_modes
from wod_e2e import schema
from wod_e2e.frames import frame_key, frame_name
from wod_e2e.shards import load_submission_frames

TEST_SPLIT = "test"
PREDICTIONS_PER_SHARD = 5000
FrameKey = tuple[str, int]  # (sequence id, frame index)
_PARAMETER_SUFFIXES = ((10**12, "T"), (10**9, "B"), (10**6, "M"), (10**3, "K"))
# The --select choices in words, for `submit` and `score`.
SELECTIONS_HELP = ("argmax the most probable; mbr the one with the highest expected RFS against the predicted "
                   "modes; consensus the one inside whose trust regions the most probability lies; calibrated the "
                   "most probable once each run's probabilities are calibrated on its own holdout frames; learned "
                   "the one the run's mode scorer (train --mode-scorer) scores highest")


@dataclasses.dataclass
class SubmissionInfo:
    """The submission's required and descriptive fields."""

    account_name: str
    unique_method_name: str
    num_model_parameters: str
    uses_public_model_pretraining: bool
    authors: tuple[str, ...] = ()
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    public_model_names: tuple[str, ...] = ()


def format_parameter_count(count: int) -> str:
    """An integer with a multiplier suffix, as the proto asks ("200K"): 86_389_248 -> "86M"."""
    for scale, suffix in _PARAMETER_SUFFIXES:
        if count >= scale:
            return f"{round(count / scale)}{suffix}"
    return f"{max(1, math.ceil(count / 1000))}K"


def check_predictions(frame_names: list[str], trajectories: np.ndarray, expected: list[FrameKey] | None,
                      allow_partial: bool = False) -> list[str]:
    """Refuse what the server would reject; returns the names of the expected frames that are missing.

    trajectories: [N, 20, 2]; expected: (sequence id, frame index) keys, as `load_submission_frames`
    returns them. Frames are matched by key, so `abc-8` and `abc-008` are one frame. Raises
    UsageError on a name that is not `<sequence id>-<frame index>`, a wrong shape, non-finite values,
    duplicate frames, or (unless `allow_partial`) missing expected frames, listing them.
    """
    trajectories = np.asarray(trajectories)
    if trajectories.shape != (len(frame_names), schema.FUTURE_STEPS, 2):
        raise UsageError(f"expected trajectories of shape ({len(frame_names)}, {schema.FUTURE_STEPS}, 2), "
                         f"got {trajectories.shape}")
    bad = [name for name, t in zip(frame_names, trajectories) if not np.isfinite(t).all()]
    if bad:
        raise UsageError(f"{len(bad)} trajectories are not finite, e.g. frame {bad[0]}")
    keys = [frame_key(name) for name in frame_names]
    if None in keys:
        raise UsageError(f"{frame_names[keys.index(None)]!r} is not a frame name '<sequence id>-<frame index>'")
    duplicates = [frame_name(*key) for key, count in collections.Counter(keys).items() if count > 1]
    if duplicates:
        raise UsageError(f"{len(duplicates)} frames appear more than once, e.g. {duplicates[0]}")
    predicted = set(keys)
    missing = [frame_name(*key) for key in expected if key not in predicted] if expected is not None else []
    if missing and not allow_partial:
        listed = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        raise UsageError(f"{len(missing)} of {len(expected)} test frames have no prediction: {listed} "
                         f"(--allow-partial writes the submission anyway)")
    return missing


def write_submission(path: str | Path, frame_names: list[str], trajectories: np.ndarray,
                     info: SubmissionInfo, expected: list[FrameKey] | None = None,
                     allow_partial: bool = False) -> dict:
    """Check and write the tar.gz atomically; returns a summary (frames, shards, missing)."""
    missing = check_predictions(frame_names, trajectories, expected, allow_partial)
    path = Path(path)
    folder = path.name.removesuffix(".tar.gz").removesuffix(".tgz")
    shards = max(1, math.ceil(len(frame_names) / PREDICTIONS_PER_SHARD))
    with atomic_file(path) as tmp, tarfile.open(tmp, "w:gz") as tar:
        for k in range(shards):
            chunk = slice(k * PREDICTIONS_PER_SHARD, (k + 1) * PREDICTIONS_PER_SHARD)
            message = _shard_message(frame_names[chunk], np.asarray(trajectories)[chunk], info)
            data = message.SerializeToString()
            member = tarfile.TarInfo(f"{folder}/part{k}")
            member.size = len(data)
            tar.addfile(member, io.BytesIO(data))
    return {"path": str(path), "frames": len(frame_names), "shards": shards, "missing": missing}


def _shard_message(frame_names, trajectories, info: SubmissionInfo):
    message = schema.E2EDChallengeSubmission(
        submission_type=schema.SUBMISSION_TYPE_E2ED,
        account_name=info.account_name,
        unique_method_name=info.unique_method_name,
        authors=list(info.authors),
        affiliation=info.affiliation,
        description=info.description,
        method_link=info.method_link,
        uses_public_model_pretraining=info.uses_public_model_pretraining,
        num_model_parameters=info.num_model_parameters,
        public_model_names=list(info.public_model_names))
    for name, trajectory in zip(frame_names, trajectories):
        prediction = message.predictions.add(frame_name=name)
        prediction.trajectory.pos_x.extend(trajectory[:, 0].tolist())
        prediction.trajectory.pos_y.extend(trajectory[:, 1].tolist())
    return message


def read_submission(path: str | Path) -> tuple[list[str], np.ndarray, list]:
    """(frame names, trajectories [N, 20, 2] float32, the shard messages) of any submission tar.gz."""
    names, trajectories, messages = [], [], []
    try:
        with tarfile.open(path, "r:*") as tar:
            for member in sorted((m for m in tar.getmembers() if m.isfile()), key=lambda m: m.name):
                message = schema.E2EDChallengeSubmission.FromString(tar.extractfile(member).read())
                messages.append(message)
                for prediction in message.predictions:
                    x, y = prediction.trajectory.pos_x, prediction.trajectory.pos_y
                    if len(x) != schema.FUTURE_STEPS or len(y) != schema.FUTURE_STEPS:
                        raise BadInput("bad submission", f"{member.name} has {len(x)} x and {len(y)} y waypoints, "
                                       f"expected {schema.FUTURE_STEPS}", file=str(path), frame=prediction.frame_name)
                    names.append(prediction.frame_name)
                    trajectories.append(np.stack([x, y], axis=1))
    except (tarfile.TarError, OSError, EOFError, zlib.error, DecodeError) as error:  # EOFError: a cut gzip stream
        raise BadInput("not a readable submission tar.gz", str(error) or type(error).__name__, file=str(path)) from None
    stacked = np.asarray(trajectories, dtype=np.float32).reshape(-1, schema.FUTURE_STEPS, 2)
    return names, stacked, messages

@dataclasses.dataclass
class SubmitConfig:
    cache: Path = option(help="the preprocessed cache (`cli.py preprocess`)", must_exist=True)
    run: tuple[Path, ...] = option(help="training run directory; several (--run A --run B) with --ensemble",
                                   must_exist=True)
    out: Path = option(help="the submission file to write, e.g. MyMethod.tar.gz")
    method_name: str = option(help="unique_method_name: short, descriptive, unique")
    account: str = option(help="account_name: the email registered at waymo.com/open")
    authors: tuple[str, ...] = option((), "authors")
    affiliation: str = option("", "affiliation")
    description: str = option("", "a brief description of the method")
    method_link: str = option("", "link to a paper or page describing the method")
    public_model_names: tuple[str, ...] = option((), "public pretrained models used (default: the run's pretrained encoders)")
    checkpoint: str = option("best", "best, last, or a checkpoint file")
    data: Path | None = option(None, "WOD-E2E directory holding the submission frame list (default: from the manifest)")
    allow_partial: bool = option(False, "write even if some listed test frames have no prediction")
    ensemble: bool = option(False, "the runs given (a run of `train --seeds`: its seeds) predict as one ensemble, "
                                   "all their modes pooled, and the submitted mode is chosen among them")
    select: str = option("argmax", f"which mode is submitted: {SELECTIONS_HELP}", choices=tuple(SELECTIONS))
    device: str | None = option(None, "where the model predicts: cpu, cuda, cuda:N (default: cuda when available)")

    def __post_init__(self):
        self.run = run_paths(self.run)


def _data_dir(cache: Path, frame_source_file: str) -> Path:
    path = manifest.input_path(cache, frame_source_file)
    if path is None:
        raise UsageError("cannot tell where the test shards were read from; pass --data DIR")
    return path.parent


def submit(config: SubmitConfig) -> dict:
    if Path(config.out).is_dir():  # before the predictions, not after
        raise UsageError(f"--out {config.out} is a directory; give the file to write, e.g. "
                         f"{Path(config.out) / config.method_name}.tar.gz")
    (predictor,) = load_predictors({None: ensemble_members(config.run, config.ensemble)}, config.checkpoint,
                                   config.device or default_device(), config.select, config.cache).values()
    data = load_split(config.cache, TEST_SPLIT, predictor.encoders, predictor.token_encoders,
                      predictor.side_token_encoders)
    data_dir = config.data or _data_dir(Path(config.cache), _first_source_file(config.cache))
    expected = load_submission_frames(data_dir)
    wanted = set(expected)
    listed = np.flatnonzero([frame_key(name) in wanted for name in data.frame_names])  # [M] of the split's N
    # Only the listed frames are predicted (1,505 of the release's 205 k test frames), each with its past
    # frames from the whole split.
    # [M, K, 20, 2], [M, K], [M, K] (None without a mode scorer)
    trajectories, probabilities, mode_scores = predictor.predict(data, rows=listed, mode_scores=True)
    selected = select_modes(trajectories, probabilities, data.initial_speed.numpy()[listed], config.select,
                            mode_scores)  # [M]
    submitted = top1(trajectories, probabilities, selected)  # [M, 20, 2]

    encoder_parameters = sum(int(meta.get("parameters", 0)) for meta in predictor.encoder_metadata.values())
    pretrained = [meta["checkpoint"] for meta in predictor.encoder_metadata.values() if meta.get("pretrained")]
    info = SubmissionInfo(
        account_name=config.account, unique_method_name=config.method_name,
        num_model_parameters=format_parameter_count(predictor.num_parameters + encoder_parameters),
        uses_public_model_pretraining=predictor.uses_public_model_pretraining,
        authors=tuple(config.authors), affiliation=config.affiliation, description=config.description,
        method_link=config.method_link, public_model_names=tuple(config.public_model_names or pretrained))
    summary = write_submission(config.out, list(data.frame_names[listed]), submitted, info, expected,
                               config.allow_partial)
    return summary | {"num_model_parameters": info.num_model_parameters,
                      "uses_public_model_pretraining": info.uses_public_model_pretraining}


def _first_source_file(cache: Path) -> str:
    table = read_kinematics(cache, TEST_SPLIT, columns=["source_file"])
    return table.column("source_file")[0].as_py()


CONFIGS = (SubmitConfig,)  # `mtrvp submit` (cli.py): its options, the fields of these


def command(config: SubmitConfig, progress: bool) -> None:
    summary = submit(config)
    missing = f", {len(summary['missing'])} listed frames missing" if summary["missing"] else ""
    print(f"wrote {summary['path']}: {summary['frames']} frames in {summary['shards']} shards{missing}; "
          f"num_model_parameters {summary['num_model_parameters']}, "
          f"uses_public_model_pretraining {summary['uses_public_model_pretraining']}")
