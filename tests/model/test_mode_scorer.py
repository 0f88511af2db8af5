"""`train --mode-scorer` end to end: the planner trains as without it, and `score` and `submit
--select learned` submit the mode it scores highest (refused for a run without one)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import cli
from bench.train import one_thread
from features.dataset import load_split
from model import score, submission
from model.checkpoint import checkpoint_path, load_run
from model.predict import TrainedRun
from model.submission import read_submission
from model.train import train
from tests.support.networks import SCORER
from tests.support.training import config, metrics

PLANNER_LOGS = ("loss", "regression", "classification")


@pytest.mark.parametrize("decoder", ["intent", "modes"])
def test_the_planner_trains_bit_for_bit_as_without_the_mode_scorer(cache, tmp_path, decoder):
    # Dropout on (the scorer must draw nothing from its RNG) and every step's gradient clipped (the
    # scorer's gradient must not enter the planner's norm).
    options = dict(steps=40, eval_every=20, dropout=0.1, grad_clip=0.05, decoder=decoder)
    with one_thread():
        train(config(cache, tmp_path / "planner", **options))
        train(config(cache, tmp_path / "scored", mode_scorer=True, **options))
    planner = torch.load(checkpoint_path(tmp_path / "planner", "last"), weights_only=True)["model"]
    scored = torch.load(checkpoint_path(tmp_path / "scored", "last"), weights_only=True)["model"]
    assert sorted(planner) == sorted(name for name in scored if not name.startswith(SCORER))
    assert any(name.startswith(SCORER) for name in scored)
    for name, tensor in planner.items():
        assert torch.equal(scored[name], tensor), name

    alone, beside = metrics(tmp_path / "planner"), metrics(tmp_path / "scored")
    for a, b in zip(alone, beside, strict=True):  # the planner's figures the same; the loss is both heads'
        assert {k: v for k, v in a.items() if k != "loss"} == {k: v for k, v in b.items() if not k.startswith(
            ("loss", "mode_scorer", "holdout_mode_scorer"))}
        if "loss" in a:
            assert b["loss"] == pytest.approx(a["loss"] + b["mode_scorer"], rel=1e-5)
    logged = [r["mode_scorer"] for r in beside if "mode_scorer" in r]
    evaluated = [r["holdout_mode_scorer"] for r in beside if "holdout_mode_scorer" in r]
    assert len(logged) == 4 and len(evaluated) == 2 and np.isfinite(logged + evaluated).all()
    assert logged[-1] < logged[0]  # it learns
    assert json.loads((tmp_path / "scored" / "config.json").read_text())["model"]["mode_scorer"] is True


@pytest.fixture(scope="module")
def runs(synthetic_cache, tmp_path_factory) -> dict:
    """Two runs on the synthetic cache, with and without the mode scorer."""
    out = tmp_path_factory.mktemp("runs")
    with one_thread():
        for name, mode_scorer in (("scored", True), ("plain", False)):
            train(config(synthetic_cache, out / name, batch_size=16, steps=10, eval_every=5, log_every=5, modes=6,
                         mode_scorer=mode_scorer))
    return {"scored": out / "scored", "plain": out / "plain"}


def test_a_run_with_the_scorer_predicts_its_scores_beside_the_probabilities(synthetic_cache, runs):
    scored, plain = load_run(runs["scored"]), load_run(runs["plain"])
    assert scored.has_mode_scorer and not plain.has_mode_scorer
    data = load_split(synthetic_cache, "val", scored.encoders)
    trajectories, probabilities, scores = scored.predict(data, mode_scores=True)
    assert scores.shape == probabilities.shape == (len(data), 6) and scores.dtype == np.float32
    assert np.isfinite(scores).all()
    again, again_probabilities = scored.predict(data)  # not asked: as for any run
    np.testing.assert_array_equal(again, trajectories)
    np.testing.assert_array_equal(again_probabilities, probabilities)
    assert plain.predict(data, mode_scores=True)[2] is None and len(plain.predict(data)) == 2


def test_score_and_submit_select_the_mode_the_scorer_scores_highest(synthetic_cache, runs, tmp_path):
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["scored"], split="val",
                                           out=tmp_path / "learned", select="learned", report=False))
    assert json.loads((tmp_path / "learned" / score.METRICS_FILE).read_text())["select"] == "learned"
    with np.load(tmp_path / "learned" / score.PREDICTIONS_FILE) as saved:
        trajectories, probabilities, scores = saved["trajectories"], saved["probabilities"], saved["mode_scores"]
    chosen = scores.argmax(1)
    assert (chosen != probabilities.argmax(1)).any()  # else the selection would not be tested
    future = load_split(synthetic_cache, "val", load_run(runs["scored"]).encoders).future.numpy()
    submitted = trajectories[np.arange(len(chosen)), chosen]
    ade = np.linalg.norm(submitted - future, axis=-1).mean()
    assert result["ade_5s_top1"] == pytest.approx(ade, rel=1e-6)

    out = tmp_path / "LEARNED.tar.gz"
    submission.submit(submission.SubmitConfig(cache=synthetic_cache, run=runs["scored"], out=out, method_name="m",
                                              account="a@b.c", select="learned"))
    names, written, _ = read_submission(out)
    test = load_split(synthetic_cache, "test", load_run(runs["scored"]).encoders)
    predicted, _, test_scores = load_run(runs["scored"]).predict(test, mode_scores=True)
    rows = [list(test.frame_names).index(name) for name in names]
    np.testing.assert_allclose(written, predicted[rows, test_scores[rows].argmax(1)], atol=1e-6)


@pytest.mark.parametrize("command", ["score", "submit"])
def test_learned_is_refused_in_one_line_for_a_run_without_a_scorer(synthetic_cache, runs, tmp_path, capsys,
                                                                   monkeypatch, command):
    monkeypatch.setattr(TrainedRun, "predict", lambda *args, **kwargs: pytest.fail("predicted before refusing"))
    options = (["--out", str(tmp_path / "m.tar.gz"), "--method-name", "m", "--account", "a@b.c"]
               if command == "submit" else ["--out", str(tmp_path / "score")])
    code = cli.main([command, "--cache", str(synthetic_cache), "--run", str(runs["plain"]), "--select", "learned",
                     *options])
    error = capsys.readouterr().err
    assert code == 2 and error.count("\n") == 1
    assert f"--select learned submits the mode a mode scorer scores highest, and " \
           f"{checkpoint_path(runs['plain'], 'best')} has none: train the run with --mode-scorer" in error
