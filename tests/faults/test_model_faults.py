"""Fault injection on the model side: train, score and submit under bad options, a diverging run, a
full or read-only disk, a moved run, and files that are not what they should be.

Each test is one row of the table "What it promises under faults" (docs/faults.md). Every command runs
through `cli.main` in this process, so that anything but the promised one line would surface here as
a traceback; the networks are tiny and the data is the session's synthetic cache.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

import cli
import model.train as training
from model import score, submission
from model.checkpoint import checkpoint_path
from model.evaluation.metric_set import ScoringTargets
from pipeline.preprocess import PreprocessConfig, preprocess
from tests.support.cli import run_cli
from tests.support.toy_cache import write_toy_cache

TINY = ("--size", "compact", "--d-model", "32", "--n-heads", "2", "--n-layers", "1", "--d-feedforward", "64",
        "--d-intent", "16", "--d-decoder", "32", "--decoder-heads", "2")
STEPS, EVAL_EVERY = 40, 20


def _run(capsys, *args) -> tuple[int, str, list[str]]:
    """(exit status, stdout, stderr lines) of the command line, in this process."""
    status, out, err = run_cli(capsys, *args)
    return status, out, err.splitlines()


def _main(capsys, *args) -> tuple[int, list[str]]:
    """(exit status, stderr lines) of the command line, in this process."""
    status, _, errors = _run(capsys, *args)
    return status, errors


def _train_args(cache, out, *extra) -> list[str]:
    return [str(a) for a in ("train", "--cache", cache, "--out", out, "--device", "cpu", *TINY, "--batch-size", "8",
            "--steps", str(STEPS), "--eval-every", str(EVAL_EVERY), "--log-every", "10", "--dropout", "0",
            "--quiet", *extra)]


def _saved_step(run: Path) -> int:
    return torch.load(checkpoint_path(run, "last"), weights_only=True)["step"]


def _temporaries(run: Path) -> list[Path]:
    return [path for path in run.rglob("*") if ".tmp-" in path.name]


class _Stop(Exception):
    """Raised by a patched checkpoint writer: the run ends there, as a killed one would."""


def _stop_after_first_checkpoint(monkeypatch) -> None:
    save = training._RunDirectory.save

    def save_then_stop(self, checkpoint, best):
        save(self, checkpoint, best)
        raise _Stop

    monkeypatch.setattr(training._RunDirectory, "save", save_then_stop)


def test_resume_after_the_cache_and_the_run_moved_with_paths_typed_otherwise(synthetic_cache, tmp_path,
                                                                            monkeypatch, capsys):
    first_home = tmp_path / "first"
    shutil.copytree(synthetic_cache, first_home / "cache")
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(_Stop):
            cli.main(_train_args(first_home / "cache", first_home / "runs" / "a"))
    assert _saved_step(first_home / "runs" / "a") == EVAL_EVERY

    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    os.rename(first_home, moved)
    monkeypatch.chdir(moved / "runs")  # relative paths, from another directory, with ./ and ..
    status, errors = _main(capsys, *_train_args("../cache/", "./a", "--resume"))
    assert (status, errors) == (0, [])
    assert _saved_step(moved / "runs" / "a") == STEPS
    logged = [json.loads(line)["step"] for line in (moved / "runs" / "a" / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(logged) and logged[-1] == STEPS


def test_resume_on_other_data_is_refused_in_one_line(synthetic_cache, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(_Stop):
            cli.main(_train_args(synthetic_cache, run))
    other = write_toy_cache(tmp_path / "other", sequences=10, frames_per_sequence=6).path
    status, errors = _main(capsys, *_train_args(other, run, "--resume"))
    assert status == 2 and len(errors) == 1
    assert "last.pt was trained on other data than --cache" in errors[0] and str(other) in errors[0]
    assert _saved_step(run) == EVAL_EVERY


@pytest.mark.parametrize("option, value, complaint", [
    ("--lr", "inf", "--lr must be a finite number above 0, got inf"),
    ("--lr", "nan", "--lr must be a finite number above 0, got nan"),
    ("--lr", "-1", "--lr must be a finite number above 0, got -1.0"),
    ("--weight-decay", "nan", "--weight-decay must be a finite number, 0 or more; got nan"),
    ("--grad-clip", "-1", "--grad-clip must be a finite number, 0 or more; got -1.0"),
    ("--dropout", "2", "--dropout is a probability in [0, 1), got 2.0"),
    ("--n-heads", "7", "--d-model 32 must be a multiple of --n-heads 7"),
    ("--decoder-heads", "3", "--d-decoder 32 must be a multiple of --decoder-heads 3"),
    ("--batch-size", "0", "--batch-size must be at least 1, got 0"),
    ("--steps", "0", "--steps must be at least 1, got 0"),
    ("--d-model", "0", "--d-model must be at least 1, got 0"),
    ("--min-lr-ratio", "nan", "--min-lr-ratio is a fraction of --lr, between 0 and 1; got nan"),
])
def test_an_option_that_cannot_make_a_run_fails_before_anything_is_written(synthetic_cache, tmp_path, capsys,
                                                                          option, value, complaint):
    status, errors = _main(capsys, *_train_args(synthetic_cache, tmp_path / "run", option, value))
    assert status == 2
    assert len(errors) == 1 and errors[0].startswith("mtrvp train: error: ") and complaint in errors[0]
    assert not (tmp_path / "run").exists()


def test_epochs_zero_fails_before_anything_is_written(synthetic_cache, tmp_path, capsys):
    args = [a for a in _train_args(synthetic_cache, tmp_path / "run") if a not in ("--steps", str(STEPS))]
    status, errors = _main(capsys, *args, "--epochs", "0")
    assert (status, errors) == (2, ["mtrvp train: error: --epochs must be at least 1, got 0"])


@pytest.mark.parametrize("steps, log_every, caught_by", [
    (40, 10, "the mean loss of steps 31-40 (epoch 6.67) is nan"),
    (50, 25, "the weights are not finite after step 40"),
])
def test_a_loss_turning_non_finite_stops_the_run_and_keeps_the_last_good_checkpoint(
        synthetic_cache, tmp_path, monkeypatch, capsys, steps, log_every, caught_by):
    # From the 31st step on the loss is NaN: the loss log of step 40 sees it, or with a log every
    # 25 steps the checkpoint of step 40 (before the log of step 50) finds the weights it ruined.
    loss, calls = training.training_loss, []

    def poisoned(*args):
        calls.append(None)
        value, parts = loss(*args)
        return (value * float("nan"), parts) if len(calls) > 30 else (value, parts)

    monkeypatch.setattr(training, "training_loss", poisoned)
    run = tmp_path / "run"
    args = _train_args(synthetic_cache, run)
    args[args.index("--log-every") + 1], args[args.index("--steps") + 1] = str(log_every), str(steps)
    status, errors = _main(capsys, *args)
    assert status == 2 and len(errors) == 1
    assert caught_by in errors[0]
    assert f"{checkpoint_path(run, 'last')} keeps step {EVAL_EVERY}, the last good one" in errors[0]
    saved = torch.load(checkpoint_path(run, "last"), weights_only=True)
    assert saved["step"] == EVAL_EVERY
    assert all(torch.isfinite(tensor).all() for tensor in saved["model"].values())


def test_an_absurd_learning_rate_that_overflows_stops_the_run_in_one_line(synthetic_cache, tmp_path, capsys):
    status, errors = _main(capsys, *_train_args(synthetic_cache, tmp_path / "run", "--lr", "1e30",
                                                "--warmup-steps", "0"))
    assert status == 2 and len(errors) == 1
    assert errors[0].startswith("mtrvp train: error: training diverged: the mean loss of steps 1-10 (epoch ")
    assert "no checkpoint had been written" in errors[0]


def _fill(directory: Path) -> None:
    """Take every free byte of the filesystem `directory` is on."""
    (directory / "filler").write_bytes(b"\0" * shutil.disk_usage(directory).free)


def test_a_full_disk_while_checkpointing_names_the_file_and_keeps_the_previous_checkpoint(
        synthetic_cache, tmp_path, small_filesystem, monkeypatch, capsys):
    # A run stopped at its first checkpoint, moved onto the small disk (last.pt is all a resumption
    # needs); the disk fills up just before the next checkpoint is written.
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(_Stop):
            cli.main(_train_args(synthetic_cache, tmp_path / "run"))
    run = small_filesystem / "run"
    shutil.copytree(tmp_path / "run", run, ignore=shutil.ignore_patterns("best.pt"))
    save = training.save_checkpoint

    def fill_then_save(checkpoint, path):
        if checkpoint["step"] == STEPS:
            _fill(small_filesystem)
        save(checkpoint, path)

    monkeypatch.setattr(training, "save_checkpoint", fill_then_save)
    status, errors = _main(capsys, *_train_args(synthetic_cache, run, "--resume"))
    assert (status, errors) == (1, [f"mtrvp train: error: {checkpoint_path(run, 'last')}: no space left on device"])
    assert _saved_step(run) == EVAL_EVERY
    assert _temporaries(run) == []


def test_a_read_only_run_directory_fails_before_training(synthetic_cache, tmp_path, read_only, capsys):
    (tmp_path / "run").mkdir()
    run = read_only(tmp_path / "run")
    status, errors = _main(capsys, *_train_args(synthetic_cache, run))
    expected = f"mtrvp train: error: {run / 'checkpoints'}: cannot write the run directory: read-only file system"
    assert (status, errors) == (1, [expected])


# --- score and submit ------------------------------------------------------------------------

def _val_names(cache) -> list[str]:
    return list(ScoringTargets.read(cache, "val").frame_names)


def _pack(path: Path, names: list[str], trajectories: np.ndarray) -> Path:
    """A submission tar.gz as the server reads it, with whatever the caller put in (no checks)."""
    data = submission._shard_message(names, trajectories, INFO).SerializeToString()
    with tarfile.open(path, "w:gz") as tar:
        member = tarfile.TarInfo("sub/part0")
        member.size = len(data)
        tar.addfile(member, io.BytesIO(data))
    return path


INFO = submission.SubmissionInfo("a@b.c", "m", "1K", False)


@pytest.mark.parametrize("fault, complaint", [
    ("nan", "bad submission: 1 trajectories are not finite, e.g. frame {frame}"),
    ("duplicate", "bad submission: 1 frames appear more than once, e.g. {frame}"),
])
def test_score_refuses_a_submission_with_non_finite_or_duplicate_frames(synthetic_cache, tmp_path, capsys,
                                                                         fault, complaint):
    names = _val_names(synthetic_cache)
    trajectories = np.zeros((len(names), 20, 2), dtype=np.float32)
    if fault == "nan":
        trajectories[3, 7, 1] = np.nan
    else:
        names[5] = names[3]
    path = _pack(tmp_path / "sub.tar.gz", names, trajectories)
    status, errors = _main(capsys, "score", "--cache", synthetic_cache, "--submission", path, "--out", tmp_path / "s")
    assert (status, errors) == (1, [f"mtrvp score: bad input: {path}: {complaint.format(frame=names[3])}"])
    assert not (tmp_path / "s").exists()


def test_a_partial_submission_is_scored_with_a_warning_without_out_too(synthetic_cache, tmp_path, capsys):
    names = _val_names(synthetic_cache)
    half = len(names) // 2
    path = _pack(tmp_path / "half.tar.gz", names[:half], np.zeros((half, 20, 2), dtype=np.float32))
    status, printed, errors = _run(capsys, "score", "--cache", synthetic_cache, "--submission", path)
    assert (status, errors) == (0, [])
    warning = f"{half} of {len(names)} val frames submitted"
    assert f"WARNING: {warning}" in printed
    saved = json.loads((tmp_path / "half-score-val" / score.METRICS_FILE).read_text())  # the help's default
    assert saved["partial_coverage"].startswith(warning) and "not the leaderboard's" in saved["partial_coverage"]
    assert saved["n_split_frames_not_submitted"] == len(names) - half and saved["n_frames"] == half


def test_a_cache_made_without_the_cluster_file_is_scored_with_a_warning(synthetic_data, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    for shard in synthetic_data.glob("val_*.tfrecord-*"):
        shutil.copy(shard, data)  # the val shards, not val_sequence_name_to_scenario_cluster.json
    cache = tmp_path / "cache"
    preprocess(PreprocessConfig(data=data, cache=cache, stages=("kinematics",), splits=("val",), workers=0),
               progress=False)
    names = _val_names(cache)
    path = _pack(tmp_path / "sub.tar.gz", names, np.zeros((len(names), 20, 2), dtype=np.float32))
    status, printed, errors = _run(capsys, "score", "--cache", cache, "--submission", path, "--out", tmp_path / "s")
    assert (status, errors) == (0, [])
    saved = json.loads((tmp_path / "s" / score.METRICS_FILE).read_text())
    rated = saved["n_rated_frames"]
    assert rated > 0 and saved["rfs_clusters_missing"].startswith(f"{rated} of {rated} rated frames have no scenario "
                                                                  "cluster")
    assert f"WARNING: {saved['rfs_clusters_missing']}" in printed


def test_submit_to_a_directory_fails_before_predicting(synthetic_cache, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()  # no checkpoint: the --out check comes first
    status, errors = _main(capsys, "submit", "--cache", synthetic_cache, "--run", run, "--out", tmp_path,
                           "--method-name", "m", "--account", "a@b.c")
    expected = f"mtrvp submit: error: --out {tmp_path} is a directory; give the file to write, e.g. {tmp_path / 'm'}.tar.gz"
    assert (status, errors) == (2, [expected])


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", "a dict"])
def test_a_checkpoint_that_is_not_one_is_one_line(synthetic_cache, tmp_path, capsys, content):
    path = tmp_path / "bogus.pt"
    if content == "a dict":
        torch.save({"weights": torch.zeros(3)}, path)
    else:
        path.write_bytes(content)
    status, errors = _main(capsys, "score", "--cache", synthetic_cache, "--run", tmp_path, "--checkpoint", path,
                           "--out", tmp_path / "s")
    assert status == 1 and len(errors) == 1
    assert errors[0].startswith(f"mtrvp score: bad input: {path}: not a checkpoint of `cli.py train`: ")


def test_a_truncated_submission_is_one_line(synthetic_cache, tmp_path, capsys):
    names = _val_names(synthetic_cache)
    path = _pack(tmp_path / "sub.tar.gz", names, np.zeros((len(names), 20, 2), dtype=np.float32))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    status, errors = _main(capsys, "score", "--cache", synthetic_cache, "--submission", path, "--out", tmp_path / "s")
    assert status == 1 and len(errors) == 1
    assert errors[0].startswith(f"mtrvp score: bad input: {path}: not a readable submission tar.gz: ")


def test_scores_into_a_read_only_folder_are_one_line(synthetic_cache, tmp_path, read_only, capsys):
    names = _val_names(synthetic_cache)
    path = _pack(tmp_path / "sub.tar.gz", names, np.zeros((len(names), 20, 2), dtype=np.float32))
    out = tmp_path / "scores"
    out.mkdir()
    read_only(out)
    status, errors = _main(capsys, "score", "--cache", synthetic_cache, "--submission", path, "--out", out)
    assert (status, errors) == (1, [f"mtrvp score: error: {out / score.METRICS_FILE}: read-only file system"])


def test_submit_into_a_read_only_folder_is_one_line_and_loses_nothing(synthetic_cache, tmp_path, read_only, capsys):
    run = tmp_path / "run"
    assert _main(capsys, *_train_args(synthetic_cache, run, "--steps", "10", "--eval-every", "10")) == (0, [])
    out = tmp_path / "submissions"
    out.mkdir()
    earlier = out / "earlier.tar.gz"
    earlier.write_bytes(b"an earlier submission")
    run_files = {path: path.read_bytes() for path in run.rglob("*") if path.is_file()}
    read_only(out)
    target = out / "m.tar.gz"
    status, errors = _main(capsys, "submit", "--cache", synthetic_cache, "--run", run, "--out", target,
                           "--method-name", "m", "--account", "a@b.c", "--device", "cpu")
    assert (status, errors) == (1, [f"mtrvp submit: error: {target}: read-only file system"])
    assert list(out.iterdir()) == [earlier] and earlier.read_bytes() == b"an earlier submission"
    assert {path: path.read_bytes() for path in run.rglob("*") if path.is_file()} == run_files
