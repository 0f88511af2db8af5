"""`cli.py submit`: the top-1 trajectory of a trained run for each test frame, as a challenge tar.gz.

The frames to cover come from `test_sequence_frames_for_submission.json` next to the test shards
(found through the cache's manifest, or given with --data). The parameter count is the planner's
plus the frozen encoders' it was trained on; `uses_public_model_pretraining` is true when any of
those encoders was pretrained.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from features.dataset import load_split
from features.kinematics import read_kinematics
from model.predict import load_run
from model.submission import SubmissionInfo, format_parameter_count, write_submission
from pipeline import manifest
from pipeline.errors import UsageError
from pipeline.shards import load_submission_frames

TEST_SPLIT = "test"


@dataclasses.dataclass
class SubmitConfig:
    cache: Path  # cache directory written by `cli.py preprocess`
    run: Path  # training run directory
    out: Path  # the submission file to write, e.g. MyMethod.tar.gz
    method_name: str  # unique_method_name: short, descriptive, unique
    account: str  # account_name: the email registered at waymo.com/open
    authors: tuple[str, ...] = ()  # authors
    affiliation: str = ""  # affiliation
    description: str = ""  # a brief description of the method
    method_link: str = ""  # link to a paper or page describing the method
    public_model_names: tuple[str, ...] = ()  # public pretrained models used (default: the run's pretrained encoders)
    checkpoint: str = "best"  # best, last, or a checkpoint file
    data: Path | None = None  # WOD-E2E directory holding the submission frame list (default: from the manifest)
    allow_partial: bool = False  # write even if some listed test frames have no prediction
    device: str = "cpu"  # where the model predicts


def _data_dir(cache: Path, frame_source_file: str) -> Path:
    path = manifest.input_path(cache, frame_source_file)
    if path is None:
        raise UsageError("cannot tell where the test shards were read from; pass --data DIR")
    return path.parent


def submit(config: SubmitConfig) -> dict:
    run = load_run(config.run, config.checkpoint, config.device)
    data = load_split(config.cache, TEST_SPLIT, run.encoders)
    trajectories, probabilities = run.predict(data)
    top1 = trajectories[np.arange(len(data)), np.argmax(probabilities, axis=1)]  # [N, 20, 2]

    data_dir = config.data or _data_dir(Path(config.cache), _first_source_file(config.cache))
    expected = load_submission_frames(data_dir)
    wanted = set(expected)
    keep = np.array([name in wanted for name in data.frame_names], dtype=bool)

    encoder_parameters = sum(int(meta.get("parameters", 0)) for meta in run.encoder_metadata.values())
    pretrained = [meta["checkpoint"] for meta in run.encoder_metadata.values() if meta.get("pretrained")]
    info = SubmissionInfo(
        account_name=config.account, unique_method_name=config.method_name,
        num_model_parameters=format_parameter_count(run.num_parameters + encoder_parameters),
        uses_public_model_pretraining=run.uses_public_model_pretraining,
        authors=tuple(config.authors), affiliation=config.affiliation, description=config.description,
        method_link=config.method_link, public_model_names=tuple(config.public_model_names or pretrained))
    summary = write_submission(config.out, list(data.frame_names[keep]), top1[keep], info, expected,
                               config.allow_partial)
    return summary | {"num_model_parameters": info.num_model_parameters,
                      "uses_public_model_pretraining": info.uses_public_model_pretraining}


def _first_source_file(cache: Path) -> str:
    table = read_kinematics(cache, TEST_SPLIT, columns=["source_file"])
    return table.column("source_file")[0].as_py()
