"""Ensembles of runs (model/ensemble.py): their pooled modes, their calibration, and `score` and
`submit` with --ensemble."""

import json

import numpy as np
import pytest
import torch

import cli
from common.errors import UsageError
from features.dataset import holdout_split, load_split
from model import score, submission
from model.checkpoint import checkpoint_path, load_run, seed_runs
from model.ensemble import ensemble_members, load_ensemble, load_predictors
from model.evaluation.select import TEMPERATURE_RANGE, select_modes
from model.submission import format_parameter_count, read_submission
from model.train import TrainConfig, train, train_seeds
from wod_e2e.frames import frame_key
from wod_e2e.shards import load_submission_frames

TINY = dict(size="compact", d_model=16, n_layers=1, d_feedforward=32, d_decoder=16, d_intent=8, steps=4,
            batch_size=16, warmup_steps=1, eval_every=4, device="cpu")


@pytest.fixture(scope="module")
def runs(synthetic_cache, tmp_path_factory):
    """A --seeds run of two seeds with 3 modes (RUN/seed-0, RUN/seed-1), a CLIP run with 2 and a ViT run
    trained blind."""
    root = tmp_path_factory.mktemp("ensemble")
    train_seeds(TrainConfig(cache=str(synthetic_cache), out=str(root / "seeds"), modes=3, seeds=(0, 1), **TINY))
    train(TrainConfig(cache=str(synthetic_cache), out=str(root / "clip"), image_encoder="clip", modes=2, seed=5,
                      **TINY))
    train(TrainConfig(cache=str(synthetic_cache), out=str(root / "blank"), modes=2, blank_images=True, **TINY))
    return {"seeds": root / "seeds", "clip": root / "clip", "blank": root / "blank"}


def test_an_ensembles_modes_are_its_members_modes_each_weighed_by_one_over_the_members(synthetic_cache, runs):
    members = ensemble_members([runs["seeds"], runs["clip"]], ensemble=True)
    assert members == [runs["seeds"] / "seed-0", runs["seeds"] / "seed-1", runs["clip"]]
    ensemble = load_ensemble(members)
    assert ensemble.encoders == ("vit", "clip")  # members of other encoders: the split has both
    data = load_split(synthetic_cache, "val", ensemble.encoders, ensemble.token_encoders)
    rows = np.random.default_rng(0).permutation(len(data))[:7]  # any frames, in any order
    trajectories, probabilities = ensemble.predict(data, rows=rows)
    assert trajectories.shape == (7, 3 + 3 + 2, 20, 2) and probabilities.shape == (7, 8)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, rtol=1e-6)
    start = 0
    for path in members:  # member after member, each as it predicts alone, on the frames asked, in order
        run = load_run(path)
        alone = load_split(synthetic_cache, "val", run.encoders)
        assert list(alone.frame_names) == list(data.frame_names)
        expected, expected_probabilities = run.predict(alone, rows=rows)
        modes = slice(start, start + run.model_config.modes)
        np.testing.assert_array_equal(trajectories[:, modes], expected)
        np.testing.assert_allclose(probabilities[:, modes], expected_probabilities / 3, rtol=1e-6)
        start = modes.stop
    # One run is an ensemble of one: its own predictions, bit for bit.
    run = load_run(runs["clip"])
    np.testing.assert_array_equal(load_ensemble([runs["clip"]]).predict(data)[1], run.predict(data)[1])


def test_members_trained_blind_and_with_images_are_refused_in_one_line(runs):
    with pytest.raises(UsageError, match=r"all trained with images or all with --blank-images; .*blank saw only"):
        load_ensemble([runs["clip"], runs["blank"]])


def test_what_an_ensemble_is_made_of_is_said_in_one_line(runs):
    with pytest.raises(UsageError, match="2 runs given: --ensemble pools them"):
        ensemble_members([runs["clip"], runs["blank"]], ensemble=False)
    with pytest.raises(UsageError, match="--ensemble pools several runs, and .*clip is one"):
        ensemble_members([runs["clip"]], ensemble=True)
    with pytest.raises(UsageError, match="seed-0 is in the ensemble twice"):
        ensemble_members([runs["seeds"], runs["seeds"] / "seed-0"], ensemble=True)
    with pytest.raises(UsageError, match="is one run's file, and 2 runs predict here .* each takes its best or last"):
        load_ensemble([runs["clip"], runs["seeds"] / "seed-0"], checkpoint_path(runs["clip"], "last"))


def test_a_checkpoint_file_is_refused_for_a_seeds_run_whose_seeds_would_all_load_it(synthetic_cache, runs):
    one_file = checkpoint_path(runs["seeds"] / "seed-0", "last")
    with pytest.raises(UsageError, match=r"is one run's file, and 2 runs predict here"):
        score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["seeds"], checkpoint=str(one_file)))
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["seeds"] / "seed-0",
                                           checkpoint=str(one_file), report_frames=0))
    assert result["checkpoint"] == str(one_file)


def test_score_of_a_seeds_run_as_an_ensemble_chooses_among_all_its_modes(synthetic_cache, runs):
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["seeds"], ensemble=True,
                                           select="consensus", report_frames=1))
    out = runs["seeds"] / "score-val-ensemble"  # beside the default score-val, the mean over seeds
    written = json.loads((out / score.METRICS_FILE).read_text())
    assert written == json.loads(json.dumps(result))
    assert written["ensemble"]["selection"] == written["select"] == "consensus"
    assert [m["run"] for m in written["ensemble"]["members"]] == [str(runs["seeds"] / f"seed-{s}") for s in (0, 1)]
    assert [m["modes"] for m in written["ensemble"]["members"]] == [3, 3] and written["ensemble"]["modes"] == 6
    assert [m["checkpoint"] for m in written["ensemble"]["members"]] == [
        str(checkpoint_path(runs["seeds"] / f"seed-{s}", "best")) for s in (0, 1)]
    assert "seeds" not in written and "temperatures" not in written
    names, trajectories, probabilities = score.load_predictions(out / score.PREDICTIONS_FILE)
    assert trajectories.shape[1] == 6
    # The figures are those of the mode consensus picks among the six.
    data = load_split(synthetic_cache, "val", ("vit",))
    chosen = select_modes(trajectories, probabilities, data.initial_speed.numpy(), "consensus")
    submitted = trajectories[np.arange(len(names)), chosen]
    ade = np.linalg.norm(submitted - data.future.numpy(), axis=-1).mean()
    assert result["ade_5s_top1"] == pytest.approx(ade, rel=1e-6)
    _, sets = score.load_frame_metrics(out / score.FRAME_METRICS_FILE)
    assert sets["model"]["ade_5s_top1"].shape == (1, len(names))  # one predictor, not two seeds
    assert "an ensemble of 2 runs" in (out / score.REPORT_FILE).read_text()


def test_score_of_several_runs_calibrated_records_each_members_holdout_temperature(synthetic_cache, runs, tmp_path,
                                                                                   capsys):
    out = tmp_path / "calibrated"
    assert cli.main(["score", "--cache", str(synthetic_cache), "--run", str(runs["seeds"]), "--run",
                     str(runs["clip"]), "--ensemble", "--select", "calibrated", "--out", str(out), "--no-report"]) == 0
    assert "an ensemble of 3 runs, 8 modes, its top-1 by --select calibrated" in capsys.readouterr().out
    written = json.loads((out / score.METRICS_FILE).read_text())
    members = written["ensemble"]["members"]
    assert written["temperatures"] == {m["run"]: m["temperature"] for m in members} and len(members) == 3
    names, trajectories, probabilities = score.load_predictions(out / score.PREDICTIONS_FILE)
    training = load_split(synthetic_cache, "training", ("vit", "clip"))
    val = load_split(synthetic_cache, "val", ("vit", "clip"))
    low, high = TEMPERATURE_RANGE
    start = 0
    for member in members:
        run = load_run(member["run"])
        temperature = member["temperature"]
        # Its probabilities, pooled, are softmax(logits / T) over the three members.
        modes = slice(start, start + member["modes"])
        val_logits = torch.from_numpy(run.predict_logits(val, np.arange(len(val)))[1])
        np.testing.assert_allclose(probabilities[:, modes], (val_logits / temperature).softmax(dim=1) / 3, rtol=1e-5)
        start = modes.stop
        # T minimises the cross-entropy of the ADE winners on the sequences its run held out.
        _, holdout = holdout_split(training, run.train_config["holdout"], run.train_config["seed"])
        predicted, logits = run.predict_logits(training, holdout.numpy())
        future = training.future[holdout].numpy()
        winners = np.linalg.norm(predicted - future[:, None], axis=-1).mean(-1).argmin(axis=1)

        def cross_entropy(t: float) -> float:
            log_probabilities = torch.log_softmax(torch.from_numpy(logits).double() / t, dim=1).numpy()
            return -float(log_probabilities[np.arange(len(winners)), winners].mean())

        # (a few steps of training teach the logits little: T may be at a bound, then only the inside counts)
        nearby = [t for t in (temperature * 1.05, temperature / 1.05) if low <= t <= high]
        assert nearby and cross_entropy(temperature) <= min(map(cross_entropy, nearby))
    assert cli.main(["score", "--cache", str(synthetic_cache), "--run", str(runs["seeds"]), "--run",
                     str(runs["clip"]), "--ensemble"]) == 2
    assert "give --out DIR" in capsys.readouterr().err


def test_a_single_run_is_calibrated_with_its_one_temperature(synthetic_cache, runs, tmp_path):
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["clip"], select="calibrated",
                                           out=tmp_path, report=False))
    assert list(result["temperatures"]) == [str(runs["clip"])] and result["temperatures"][str(runs["clip"])] > 0
    argmax = score.score(score.ScoreConfig(cache=synthetic_cache, run=runs["clip"], out=tmp_path / "argmax",
                                           report=False))
    assert result["ade_5s_top1"] == argmax["ade_5s_top1"]  # one run's argmax does not move with its temperature


def test_the_seeds_of_a_run_calibrated_each_on_its_own_load_their_training_split_once(synthetic_cache, runs,
                                                                                    monkeypatch):
    loaded = []
    monkeypatch.setattr("model.ensemble.load_split", lambda *key: loaded.append(key) or load_split(*key))
    seeds = {seed: [path] for seed, path in seed_runs(runs["seeds"]).items()}  # as `score` predicts a --seeds run
    predictors = load_predictors(seeds, "best", "cpu", "calibrated", synthetic_cache)
    assert list(predictors) == list(seeds) and all(len(p.temperatures) == 1 for p in predictors.values())
    assert len(loaded) == 1  # one training split, one set of encoders: loaded once for both seeds


def test_submit_of_an_ensemble_writes_one_trajectory_per_listed_frame_chosen_among_all_modes(
        synthetic_data, synthetic_cache, runs, tmp_path):
    out = tmp_path / "ensemble.tar.gz"
    summary = submission.submit(submission.SubmitConfig(
        cache=synthetic_cache, run=(runs["seeds"], runs["clip"]), ensemble=True, select="consensus", out=out,
        method_name="m", account="a@b.c"))
    names, written, messages = read_submission(out)
    assert sorted(map(frame_key, names)) == sorted(load_submission_frames(synthetic_data))
    assert summary["missing"] == [] and written.shape == (len(names), 20, 2)
    ensemble = load_ensemble(ensemble_members((runs["seeds"], runs["clip"]), ensemble=True))
    test = load_split(synthetic_cache, "test", ensemble.encoders)
    trajectories, probabilities = ensemble.predict(test)
    chosen = select_modes(trajectories, probabilities, test.initial_speed.numpy(), "consensus")
    rows = [list(test.frame_names).index(name) for name in names]
    np.testing.assert_allclose(written, trajectories[rows, chosen[rows]], atol=1e-6)
    # Three planners, and the two encoders they read counted once each.
    encoders = sum(int(meta.get("parameters", 0)) for meta in ensemble.encoder_metadata.values())
    assert set(ensemble.encoder_metadata) == {"vit", "clip"}
    assert messages[0].num_model_parameters == format_parameter_count(
        sum(load_run(path).num_parameters for path in ensemble.run_dirs) + encoders)


def test_submit_of_a_seeds_run_without_ensemble_names_the_option(synthetic_cache, runs, tmp_path, capsys):
    assert cli.main(["submit", "--cache", str(synthetic_cache), "--run", str(runs["seeds"]), "--out",
                     str(tmp_path / "s.tar.gz"), "--method-name", "m", "--account", "a@b.c"]) == 2
    assert "or all of them with --ensemble" in capsys.readouterr().err
