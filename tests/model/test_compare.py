"""`cli.py compare`: two scored runs, each figure's difference with its interval, from what score saved."""

from __future__ import annotations

import json

import pytest

import cli
from common.errors import UsageError
from model import compare, score
from model.train import TrainConfig, train

TINY_RUN = dict(size="compact", d_model=32, n_layers=1, d_feedforward=64, d_decoder=32, d_intent=16, modes=6,
                steps=30, batch_size=16, warmup_steps=5, eval_every=15, device="cpu")


@pytest.fixture(scope="module")
def scored_runs(synthetic_cache, tmp_path_factory):
    """Two runs that differ only in their seed, each scored on val: {seed: (run dir, metrics)}."""
    runs = {}
    for seed in (0, 1):
        run = tmp_path_factory.mktemp(f"run-{seed}")
        train(TrainConfig(cache=str(synthetic_cache), out=str(run), seed=seed, **TINY_RUN))
        runs[seed] = run, score.score(score.ScoreConfig(cache=synthetic_cache, run=run, split="val", report=False))
    return runs


def test_the_difference_is_between_the_figures_score_reported(synthetic_cache, scored_runs):
    (a, metrics_a), (b, metrics_b) = scored_runs[0], scored_runs[1]
    result = compare.compare_scored(synthetic_cache, "val", (a, "model"), (b, "model"))
    for key in ("ade_5s_top1", "ade_3s_top1", "rfs"):
        assert result[key]["a"]["value"] == pytest.approx(metrics_a[key])
        assert result[key]["b"]["value"] == pytest.approx(metrics_b[key])
        difference = result[key]["difference"]
        assert difference["value"] == pytest.approx(metrics_a[key] - metrics_b[key])
        assert difference["low"] <= difference["value"] <= difference["high"]
        assert result[key]["relative"]["value"] == pytest.approx(metrics_a[key] / metrics_b[key] - 1)


def test_one_run_against_its_blank_self_is_scores_own_paired_comparison(synthetic_cache, scored_runs):
    run, metrics = scored_runs[0]
    result = compare.compare_scored(synthetic_cache, "val", (run, "model"), (run, "evaluated_blank"),
                                    paired_seeds=True)
    for key, expected in metrics["images_vs_blank"].items():
        assert result[key]["difference"] == pytest.approx(expected["difference"])
        assert result[key]["relative"] == pytest.approx(expected["relative"])


def test_the_command_words_each_figure_by_its_interval(synthetic_cache, scored_runs, tmp_path, capsys):
    (a, _), (b, _) = scored_runs[0], scored_runs[1]
    out = tmp_path / "comparison.json"
    assert cli.main(["compare", "--cache", str(synthetic_cache), str(a), str(b), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out.splitlines()
    written = json.loads(out.read_text())
    for key, comparison in written["comparison"].items():
        line = next(line for line in printed if line.startswith(f"{key}:"))
        low, high = comparison["difference"]["low"], comparison["difference"]["high"]
        assert ("no measurable difference" in line.split("A - B")[1].split(";")[0]) == (low <= 0 <= high)


def test_an_unscored_run_is_refused_with_the_command_that_scores_it(synthetic_cache, scored_runs, tmp_path):
    with pytest.raises(UsageError, match="mtrvp score --cache CACHE --run"):
        compare.compare_scored(synthetic_cache, "val", (tmp_path, "model"), (scored_runs[0][0], "model"))


def test_runs_scored_on_different_frames_are_refused(synthetic_cache, scored_runs, tmp_path):
    names, sets = score.load_frame_metrics(scored_runs[1][0] / "score-val" / score.FRAME_METRICS_FILE)
    fewer = tmp_path / "fewer"
    score.save_frame_metrics(fewer / score.FRAME_METRICS_FILE, names[1:],
                             {name: {key: values[:, 1:] for key, values in keys.items()} for name, keys in sets.items()})
    with pytest.raises(UsageError, match="different val frames"):
        compare.compare_scored(synthetic_cache, "val", (scored_runs[0][0], "model"), (fewer, "model"))


def test_scores_of_the_same_checkpoints_pair_their_seeds(synthetic_cache, scored_runs, tmp_path):
    (a, _), (b, _) = scored_runs[0], scored_runs[1]
    rescored = tmp_path / "mbr"  # the same checkpoint scored again, another mode submitted
    score.score(score.ScoreConfig(cache=synthetic_cache, run=a, split="val", out=rescored, select="mbr",
                                  report=False))
    config = compare.CompareConfig(cache=synthetic_cache, a=rescored, b=a / "score-val")
    result = compare.compare_runs(config)
    assert result["paired_seeds"] and "resampled together" in compare.format_comparison(result)
    assert result["comparison"] == compare.compare_scored(synthetic_cache, "val", (rescored, "model"),
                                                          (a / "score-val", "model"), paired_seeds=True)
    assert not compare.compare_runs(compare.CompareConfig(cache=synthetic_cache, a=rescored, b=b))["paired_seeds"]
