import collections
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

import cli
from common.errors import BadInput, UsageError
from features.dataset import load_split
from features.kinematics import read_kinematics
from features.store import group_path, read_blank_embedding
from model import score, submission
from model.checkpoint import checkpoint_path, load_run
from model.evaluation.select import select_modes
from model.report import html as report_html
from model.report import plots
from model.submission import SubmissionInfo, format_parameter_count, read_submission, write_submission
from model.train import TrainConfig, train, train_seeds
from tests.support.rfs_reference import reference_rfs
from tests.support.toy_cache import write_toy_cache
from wod_e2e.frames import frame_key
from wod_e2e.shards import load_submission_frames

CHROMIUM = "chromium"
METRIC_KEYS = {"n_frames", "n_rated_frames", "ade_3s_top1", "ade_5s_top1", "ade_3s_top5", "ade_5s_top5",
               "ade_3s_top10", "ade_5s_top10", "ade_3s_rater", "ade_5s_rater", "rfs", "rfs_frame_mean",
               "rfs_all_modes", "rfs_by_cluster", "trust_region_rate", "by_intent"}


@pytest.fixture(scope="module")
def run_dir(synthetic_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(TrainConfig(cache=str(synthetic_cache), out=str(out), size="compact", d_model=32, n_layers=1,
                      d_feedforward=64, d_decoder=32, d_intent=16, modes=6, steps=30, batch_size=16,
                      warmup_steps=5, eval_every=15, device="cpu"))
    return out


@pytest.fixture(scope="module")
def scored(synthetic_cache, run_dir):
    return score.score(score.ScoreConfig(cache=synthetic_cache, run=run_dir, split="val"))


def _top1(trajectories: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
    return trajectories[np.arange(len(trajectories)), probabilities.argmax(1)]  # [N, 20, 2]


def _ade(predicted: np.ndarray, future: np.ndarray, steps: int) -> float:
    return float(np.linalg.norm(predicted[:, :steps] - future[:, :steps], axis=-1).mean())


def test_metrics_file_has_every_key_for_model_blank_images_and_baselines(scored, run_dir):
    written = json.loads((run_dir / "score-val" / score.METRICS_FILE).read_text())
    assert written == json.loads(json.dumps(scored))
    assert METRIC_KEYS <= set(written)
    assert METRIC_KEYS <= set(written["blank_images"])
    assert set(written["baselines"]) == {"constant_velocity", "constant_acceleration", "ctrv", "ctra"}
    for baseline in written["baselines"].values():
        assert METRIC_KEYS <= set(baseline)
    assert written["n_rated_frames"] == 6  # one rated frame per val sequence
    assert sum(c["n"] for c in written["rfs_by_cluster"].values()) == written["n_rated_frames"]


def test_the_model_is_scored_on_its_own_predictions_of_every_val_frame(scored, synthetic_cache, run_dir):
    run = load_run(run_dir)
    data = load_split(synthetic_cache, "val", run.encoders)
    names, trajectories, probabilities = score.load_predictions(run_dir / "score-val" / score.PREDICTIONS_FILE)
    assert list(names) == list(data.frame_names) and trajectories.shape == (len(data), 6, 20, 2)
    expected, expected_probabilities = run.predict(data)
    np.testing.assert_array_equal(trajectories, expected)
    np.testing.assert_array_equal(probabilities, expected_probabilities)

    top1, future = _top1(trajectories, probabilities), data.future.numpy()
    assert scored["ade_3s_top1"] == pytest.approx(_ade(top1, future, 12), rel=1e-6)
    assert scored["ade_5s_top1"] == pytest.approx(_ade(top1, future, 20), rel=1e-6)
    # RFS with the metric tests' scalar reference: each rated frame's top-1, a mean per cluster,
    # then the mean over clusters.
    rows = {row["frame_name"]: row for row in read_kinematics(synthetic_cache, "val").to_pylist()}
    by_cluster = collections.defaultdict(list)
    for name, trajectory in zip(names, top1, strict=True):
        row = rows[name]
        if row["rater_scores"]:
            raters = [np.reshape(r, (-1, 2)) for r in row["rater_trajectories"]]
            by_cluster[row["scenario_cluster"]].append(
                reference_rfs([trajectory], [1.0], raters, row["rater_scores"], row["initial_speed"]))
    assert scored["rfs"] == pytest.approx(np.mean([np.mean(v) for v in by_cluster.values()]), rel=1e-6)


def test_blank_images_are_the_same_checkpoint_fed_each_encoders_blank_embedding(scored, synthetic_cache, run_dir):
    run = load_run(run_dir)
    data = load_split(synthetic_cache, "val", run.encoders)
    for name in run.encoders:  # every frame's embedding replaced by the all-black panorama's
        blank = torch.from_numpy(read_blank_embedding(synthetic_cache, name, "val"))
        data.embeddings[name] = blank.expand_as(data.embeddings[name]).clone()
    trajectories, probabilities = run.predict(data)
    blank_ade = _ade(_top1(trajectories, probabilities), data.future.numpy(), 20)
    assert scored["blank_images"]["ade_5s_top1"] == pytest.approx(blank_ade, rel=1e-6)
    assert abs(blank_ade - scored["ade_5s_top1"]) > 1e-3  # the images change the predictions


def test_the_baselines_are_scored_on_the_same_frames(scored, synthetic_cache, run_dir):
    data = load_split(synthetic_cache, "val", load_run(run_dir).encoders)
    past, future = data.past.numpy(), data.future.numpy()  # [N, 16, 6], [N, 20, 2]
    times = np.arange(1, 21) / 4  # (20,) s
    straight_on = past[:, -1, None, 2:4] * times[:, None]  # the last velocity, from the origin
    assert scored["baselines"]["constant_velocity"]["ade_5s_top1"] == pytest.approx(
        _ade(straight_on, future, 20), rel=1e-5)


def test_report_is_self_contained_with_tables_and_figures(scored, run_dir):
    page = (run_dir / "score-val" / score.REPORT_FILE).read_text()
    assert "<table>" in page and "baseline: constant_velocity" in page
    assert "model, trained and evaluated with images" in page and "the same checkpoint, trained with images, " \
        "evaluated blank" in page
    headers = re.findall(r"<th>([^<]+)</th>", page)
    assert "ADE@5s top-1 (m)" in headers and report_html.FIGURE_LABELS["rfs"] in headers
    low, high = scored["intervals"]["ade_5s_top1"]
    assert f'{scored["ade_5s_top1"]:.3f}<span class="interval">{low:.3f}&ndash;{high:.3f}</span>' in page
    figures = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', page)
    assert {"RFS by cluster", "ADE@5s and RFS with intervals", "training curves"} <= set(figures)
    # Each frame: one title, then the bird's-eye view and the cameras, always in that order.
    frames = re.findall(r'<section class="frame">(.*?)</section>', page)
    assert frames and all(f.count("<h3>") == 1 for f in frames)
    assert all(re.findall(r'alt="([^"]+)"', f) == ["birds-eye view", "front cameras"] for f in frames)
    # one embedding: where the decoder looks is one line per frame, no heat map
    shares = [re.findall(r"its attention on the image token, ([\d.]+) % on the 16 state tokens", f) for f in frames]
    assert all(len(share) == 1 and 0 < float(share[0]) < 100 for share in shares)
    assert "no measurable difference" in page or " %" in page.split("Does the model use the cameras?")[1]
    assert "not pretrained" in page
    assert not re.search(r'src="(?!data:)', page), "the report must not link external files"


@pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="needs headless Chromium (apt-get install chromium)")
def test_the_report_fits_a_browser_window_without_scrolling_sideways(scored, run_dir, tmp_path):
    page = (run_dir / "score-val" / score.REPORT_FILE).read_text()
    probe = ("<script>addEventListener('load', () => document.body.setAttribute('data-overflow', "
             "document.documentElement.scrollWidth - innerWidth))</script>")
    path = tmp_path / "report.html"
    path.write_text(page.replace("</body>", probe + "</body>"))
    dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                          "--disable-background-networking", "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,2000", "--dump-dom",
                          path.as_uri()], capture_output=True, text=True, timeout=120, check=True).stdout
    overflow = re.search(r'data-overflow="(-?\d+)"', dom)
    assert overflow is not None, "the page did not finish loading"
    assert int(overflow.group(1)) <= 0, "the page is wider than the window"


def test_score_and_submit_follow_the_selection(synthetic_data, synthetic_cache, run_dir, scored, tmp_path):
    assert scored["select"] == "argmax"
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=run_dir, split="val", out=tmp_path / "mbr",
                                           select="mbr", report=False))
    assert json.loads((tmp_path / "mbr" / score.METRICS_FILE).read_text())["select"] == "mbr"
    names, trajectories, probabilities = score.load_predictions(tmp_path / "mbr" / score.PREDICTIONS_FILE)
    data = load_split(synthetic_cache, "val", load_run(run_dir).encoders)
    chosen = select_modes(trajectories, probabilities, data.initial_speed.numpy(), "mbr")
    assert (chosen != probabilities.argmax(1)).any()  # else the selection would not be tested
    submitted = trajectories[np.arange(len(names)), chosen]
    assert result["ade_5s_top1"] == pytest.approx(_ade(submitted, data.future.numpy(), 20), rel=1e-6)
    assert result["ade_5s_top5"] == scored["ade_5s_top5"]  # top-k: the most probable modes either way
    # The submission of the test split carries the chosen modes.
    out = tmp_path / "MBR.tar.gz"
    submission.submit(submission.SubmitConfig(cache=synthetic_cache, run=run_dir, out=out, method_name="m",
                                              account="a@b.c", select="mbr"))
    written_names, written, _ = read_submission(out)
    run = load_run(run_dir)
    test = load_split(synthetic_cache, "test", run.encoders)
    predicted, test_probabilities = run.predict(test)
    test_chosen = select_modes(predicted, test_probabilities, test.initial_speed.numpy(), "mbr")
    rows = [list(test.frame_names).index(name) for name in written_names]
    np.testing.assert_allclose(written, predicted[rows, test_chosen[rows]], atol=1e-6)
    assert (test_chosen[rows] != test_probabilities[rows].argmax(1)).any()


def test_a_submission_file_has_one_trajectory_to_select(synthetic_cache, tmp_path, capsys):
    path = tmp_path / "one.tar.gz"
    write_submission(path, ["nope-1"], np.zeros((1, 20, 2)), SubmissionInfo("a@b.c", "m", "1K", False))
    assert cli.main(["score", "--cache", str(synthetic_cache), "--submission", str(path), "--select", "mbr"]) == 2
    assert "--select mbr chooses among a run's modes" in capsys.readouterr().err


def test_a_split_without_labels_gets_the_ade_keys_only_and_says_why(synthetic_cache, run_dir, tmp_path):
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=run_dir, split="test", out=tmp_path,
                                           report=False))
    assert "rfs" not in result and "ade_5s_top1" not in result
    assert "rfs_unavailable" in result and "ade_unavailable" in result


def test_submission_round_trip_on_the_test_split(synthetic_data, synthetic_cache, run_dir, tmp_path):
    out = tmp_path / "MTRVP.tar.gz"
    summary = submission.submit(submission.SubmitConfig(cache=synthetic_cache, run=run_dir, out=out,
                                                method_name="m", account="a@b.c", authors=("A",)))
    expected = load_submission_frames(synthetic_data)
    names, trajectories, messages = read_submission(out)
    assert sorted(map(frame_key, names)) == sorted(expected) and summary["missing"] == []
    assert messages[0].uses_public_model_pretraining is False  # tiny random encoders
    run = load_run(run_dir)
    assert messages[0].num_model_parameters.endswith("K") and run.num_parameters > 0
    data = load_split(synthetic_cache, "test", run.encoders)
    predicted, probabilities = run.predict(data)
    row = list(data.frame_names).index(names[0])
    np.testing.assert_allclose(trajectories[0], predicted[row, np.argmax(probabilities[row])], atol=1e-6)


def test_the_submission_counts_the_frozen_encoders_and_names_the_pretrained_ones(synthetic_cache, tmp_path):
    cache = tmp_path / "cache"
    shutil.copytree(synthetic_cache, cache)
    # As if the ViT were a public pretrained checkpoint: what its groups in the cache say.
    encoders = {"vit": (300_000, True, "google/vit-base-patch16-384"), "clip": (200_000, False, "tiny"),
                "dino": (100_000, False, "tiny")}
    for name, (parameters, pretrained, checkpoint) in encoders.items():
        for group in group_path(cache, name, "any").parent.iterdir():
            zarr.open_group(group, mode="r+").attrs.update(parameters=parameters, pretrained=pretrained,
                                                           checkpoint=checkpoint)
    run = tmp_path / "run"
    train(TrainConfig(cache=str(cache), out=str(run), variant="clip_dino", size="compact", d_model=16, n_heads=2,
                      n_layers=1, d_feedforward=32, d_decoder=16, d_intent=8, decoder_heads=2, modes=2, steps=2,
                      batch_size=16, warmup_steps=1, eval_every=2, device="cpu"))
    out = tmp_path / "submission.tar.gz"
    submission.submit(submission.SubmitConfig(cache=cache, run=run, out=out, method_name="m", account="a@b.c"))
    _, _, messages = read_submission(out)
    weights = torch.load(checkpoint_path(run, "best"), weights_only=True)["model"]
    planner = sum(tensor.numel() for tensor in weights.values())
    assert messages[0].num_model_parameters == format_parameter_count(planner + 600_000)
    assert format_parameter_count(planner) != format_parameter_count(planner + 600_000)
    assert messages[0].uses_public_model_pretraining is True
    assert list(messages[0].public_model_names) == ["google/vit-base-patch16-384"]


def test_a_submission_file_is_scored_like_the_model(synthetic_cache, run_dir, scored, tmp_path):
    names, trajectories, probabilities = score.load_predictions(run_dir / "score-val" / score.PREDICTIONS_FILE)
    top1 = trajectories[np.arange(len(names)), np.argmax(probabilities, axis=1)]
    path = tmp_path / "val.tar.gz"
    write_submission(path, list(names), top1, SubmissionInfo("a@b.c", "m", "1K", False))
    result = score.score_submission(synthetic_cache, path, "val")
    for key in ("ade_3s_top1", "ade_5s_top1", "ade_5s_rater", "rfs", "rfs_frame_mean", "trust_region_rate"):
        assert result[key] == pytest.approx(scored[key], abs=1e-5)
    assert result["n_split_frames_not_submitted"] == 0
    # The same predictions under the other spelling of the frame index score the same.
    unpadded = [f"{sequence}-{index}" for sequence, index in map(frame_key, names)]
    assert unpadded != list(names)
    write_submission(tmp_path / "unpadded.tar.gz", unpadded, top1, SubmissionInfo("a@b.c", "m", "1K", False))
    assert score.score_submission(synthetic_cache, tmp_path / "unpadded.tar.gz", "val")["rfs"] == result["rfs"]


def test_scoring_a_frame_that_is_not_in_the_split_is_refused(synthetic_cache, tmp_path):
    path = tmp_path / "stranger.tar.gz"
    write_submission(path, ["nope-1"], np.zeros((1, 20, 2)), SubmissionInfo("a@b.c", "m", "1K", False))
    with pytest.raises(BadInput, match=f"{path}: bad submission: 1 predicted frames are not in this split, e.g. nope-1"):
        score.score_submission(synthetic_cache, path, "val")


def test_the_score_command_prints_the_headline(synthetic_cache, run_dir, tmp_path, capsys):
    assert cli.main(["score", "--cache", str(synthetic_cache), "--run", str(run_dir), "--out", str(tmp_path),
                     "--no-report"]) == 0
    printed = capsys.readouterr().out
    assert "evaluated blank" in printed and "constant_velocity" in printed and "rfs" in printed
    assert "95 % interval" in printed
    assert (tmp_path / score.METRICS_FILE).is_file() and not (tmp_path / score.REPORT_FILE).exists()


def test_a_side_token_run_scores_where_the_cache_has_them_and_is_refused_in_one_line_where_not(tmp_path, capsys):
    sides, front = tmp_path / "sides", tmp_path / "front"
    for split in ("training", "val"):
        write_toy_cache(sides, sequences=8, frames_per_sequence=6, encoders={"vit": 8}, split=split, token_grid="6x2",
                        side_tokens=True)
    for split in ("val", "test"):
        write_toy_cache(front, sequences=4, frames_per_sequence=6, encoders={"vit": 8}, split=split, token_grid="6x2")
    train(TrainConfig(cache=str(sides), out=str(tmp_path / "run"), image_tokens="cells", side_tokens=True,
                      size="compact", d_model=16, n_layers=1, d_feedforward=32, d_decoder=16, d_intent=8, modes=3,
                      steps=4, batch_size=16, warmup_steps=1, eval_every=4, device="cpu"))
    result = score.score(score.ScoreConfig(cache=sides, run=tmp_path / "run", out=tmp_path / "scored", report=False))
    assert result["n_frames"] == 48
    capsys.readouterr()  # the training's progress
    for command in (["score", "--run", str(tmp_path / "run"), "--out", str(tmp_path / "refused")],
                    ["submit", "--run", str(tmp_path / "run"), "--out", str(tmp_path / "refused.tar.gz"),
                     "--method-name", "m", "--account", "a"]):
        assert cli.main([*command, "--cache", str(front), "--device", "cpu"]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert re.search(r"no 'vit' side-camera image tokens for split '(val|test)'.*: run `cli.py preprocess .*"
                         r"--stages images --encoders vit --side-cameras` \(it adds only the tokens\)", line), line
    assert not (tmp_path / "refused").exists() and not (tmp_path / "refused.tar.gz").exists()


def test_several_seeds_train_into_one_directory_each_and_score_as_one_row(synthetic_cache, tmp_path):
    config = TrainConfig(cache=str(synthetic_cache), out=str(tmp_path / "run"), size="compact", d_model=16,
                         n_layers=1, d_feedforward=32, d_decoder=16, d_intent=8, modes=3, steps=4, batch_size=16,
                         warmup_steps=1, eval_every=4, device="cpu", seeds=(0, 3))
    summaries = train_seeds(config)
    assert [Path(s["run_dir"]).name for s in summaries] == ["seed-0", "seed-3"]
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=tmp_path / "run", report=False))
    assert result["seeds"] == [0, 3] and set(result["per_seed"]) == {"0", "3"}
    alone = score.score(score.ScoreConfig(cache=synthetic_cache, run=tmp_path / "run" / "seed-3",
                                          out=tmp_path / "alone", report=False))
    for key in ("ade_5s_top1", "rfs", "rfs_frame_mean"):  # each seed as scored alone; the row their mean
        assert result["per_seed"]["3"][key] == pytest.approx(alone[key])
        assert result[key] == pytest.approx(np.mean([result["per_seed"][s][key] for s in ("0", "3")]))
    assert result["blank_images"]["protocol"] == score.EVALUATED_BLANK
    names, sets = score.load_frame_metrics(tmp_path / "run" / "score-val" / score.FRAME_METRICS_FILE)
    assert sets["model"]["ade_5s_top1"].shape == (2, len(names))
    assert (tmp_path / "run" / "score-val" / "seed-3" / score.PREDICTIONS_FILE).is_file()
    with pytest.raises(UsageError, match="one run per seed"):
        load_run(tmp_path / "run")


def test_a_grid_run_is_scored_and_submitted_from_its_tokens(synthetic_cache, tmp_path):
    out = tmp_path / "grid"
    train(TrainConfig(cache=str(synthetic_cache), out=str(out), size="compact", d_model=32, n_layers=1,
                      d_feedforward=64, d_decoder=32, d_intent=16, modes=6, steps=6, batch_size=16,
                      warmup_steps=2, eval_every=6, device="cpu", variant="fusion", image_tokens="grid"))
    result = score.score(score.ScoreConfig(cache=synthetic_cache, run=out, split="val", report_frames=2))
    frames = re.findall(r'<section class="frame">(.*?)</section>', (out / "score-val" / score.REPORT_FILE).read_text())
    assert len(frames) == 2
    assert all(re.findall(r'alt="([^"]+)"', f) == ["birds-eye view", "front cameras", "decoder attention"]
               and "attention over the 12 image tokens" in f for f in frames)
    data = load_split(synthetic_cache, "val", ("vit",), ("vit",))
    trajectories, probabilities = load_run(out).predict(data)
    _, saved, _ = score.load_predictions(out / "score-val" / score.PREDICTIONS_FILE)
    np.testing.assert_allclose(saved, trajectories, rtol=1e-5, atol=1e-5)
    assert result["ade_5s_top1"] != result["blank_images"]["ade_5s_top1"]  # the blank tokens change the output
    summary = submission.submit(submission.SubmitConfig(cache=synthetic_cache, run=out, out=tmp_path / "s.tar.gz",
                                                        method_name="grid", account="a@b.c", description="grid"))
    names, submitted, _ = read_submission(summary["path"])
    test = load_split(synthetic_cache, "test", ("vit",), ("vit",))
    predicted, probabilities = load_run(out).predict(test)
    rows = [list(test.frame_names).index(name) for name in names]
    np.testing.assert_allclose(submitted, _top1(predicted, probabilities)[rows], atol=1e-3)


def test_training_curves_are_labelled_in_words_with_units(monkeypatch):
    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    rows = [{"step": 10, "loss": 2.0, "regression": 1.0, "classification": 1.0},
            {"step": 20, "holdout_ade_5s_top1": 1.5, "holdout_ade_3s_top5": 0.5}]
    plots.training_curves(rows)
    (figure,) = figures
    labels = [text.get_text() for axis in figure.axes for text in axis.get_legend().get_texts()]
    assert labels == ["loss", "regression", "classification", "ADE@3s best of top-5 (m)", "ADE@5s top-1 (m)"]
