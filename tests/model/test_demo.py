import dataclasses
import html
import json
import re

import pytest

from common.errors import UsageError
from model import demo, score
from model.checkpoint import SEED_DIR
from tests.support.synthetic import SMALL_SYNTH

# The demo's whole path on the test suite's small dataset, with runs a few steps long: this checks
# the plumbing (every run, score, submission, report, rerun), not the numbers.
TINY = demo.DemoSettings(
    synth=dataclasses.replace(SMALL_SYNTH, training_sequences=8, val_sequences=4, test_sequences=2,
                              frames_per_sequence=5),
    training={"size": "compact", "d_model": 16, "n_heads": 2, "n_layers": 1, "d_feedforward": 32,
              "d_intent": 8, "d_decoder": 16, "decoder_heads": 2, "steps": 4, "batch_size": 8,
              "warmup_steps": 1, "eval_every": 4},
    report_frames=1)  # the figures are most of a tiny run's cost; tests/model/test_score.py checks them


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, demo.run_demo(demo.DemoConfig(out=out), TINY)


def test_every_run_is_scored_and_reported(finished):
    out, summary = finished
    assert set(summary["results"]) == {run.name for run in demo.DEMO_RUNS}
    for run in demo.DEMO_RUNS:
        assert (out / "runs" / run.name / "score-val" / "report.html").is_file()
        first = out / "runs" / run.name / (SEED_DIR.format(run.seeds[0]) if run.seeds else "")
        trained = json.loads((first / "config.json").read_text())["train"]
        assert trained["image_tokens"] == run.image_tokens
    assert "cells" in {run.image_tokens for run in demo.DEMO_RUNS}
    page = (out / "report.html").read_text()
    for run in demo.DEMO_RUNS:
        assert run.label in page and f'href="runs/{run.name}/score-val/report.html"' in page
    assert "baseline: constant_velocity" in page and "synthetic" in page and "not pretrained" in page
    header = re.search(r"<table><caption>[^<]*</caption><tr><th></th>(.*?)</tr>", page).group(1)
    for column in ("ADE@3s top-1 (m)", "ADE@5s top-1 (m)", "ADE@3s best of top-5 (m)", "ADE@5s best of top-5 (m)",
                   "ADE@3s best of top-10 (m)", "ADE@5s best of top-10 (m)", "RFS, cluster mean"):
        assert column in header
    assert "RFS by cluster" in re.findall(r'<img alt="([^"]+)"', page)
    # Both blank-image protocols, in the table and in metrics.json, and the vision claim as worded.
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    for twin in ("MTR-VP, trained with images, evaluated blank", "MTR-VP, trained and evaluated blank",
                 "MTR-VP, thumbnail feature, trained with images, evaluated blank (3 seeds)",
                 "MTR-VP, thumbnail feature, trained and evaluated blank (3 seeds)"):
        assert twin in page and twin in rows
    assert html.escape(demo.VISION_CLAIM) in page
    # The images-against-blank table names each run as the results table does.
    vision_rows = re.findall(r"<tr><td>([^<]*)</td><td>[0-9.]+</td><td>[0-9.]+</td>", page)
    runs = {run.name: run for run in demo.DEMO_RUNS}
    labels = [runs[name].label + (f" ({len(runs[name].seeds)} seeds)" if runs[name].seeds else "")
              for name, _, _ in demo.VISION_PAIRS]
    assert vision_rows == [html.escape(label) for label in labels]
    assert (out / "submission.tar.gz").is_file() and summary["submission"]["missing"] == []


def test_vision_checks_compare_each_run_with_its_blank_twin(finished):
    _, summary = finished
    checks = {c["run"]: c for c in summary["vision"]}
    assert set(checks) == {"mtrvp-thumbnail", "mtrvp", "fusion"}
    for check in checks.values():
        assert check["gain"] == pytest.approx(1 - check["ade_5s_top1"] / check["blank_ade_5s_top1"])
        low, high = check["gain_interval"]
        assert low <= check["gain"] <= high
        judged = check["run"] == "mtrvp-thumbnail"  # the demo's ViT is random: nothing to pass
        assert check["passes"] == ((check["gain"] >= demo.VISION_MARGIN and low > 0) if judged else None)
        assert check["ade_5s_top1"] == summary["results"][check["run"]]["ade_5s_top1"]
    # The thumbnail pair is trained with three seeds, each in its own directory.
    assert summary["results"]["mtrvp-thumbnail"]["seeds"] == list(demo.HEADLINE_SEEDS)


@pytest.mark.parametrize("change, quick, passes, verdict", [
    ((-0.25, -0.30, -0.20), False, True, "yes"),  # 25 % lower, the interval clear of zero
    ((-0.15, -0.20, -0.10), False, False, "NO"),  # lower, but by less than the margin
    ((-0.25, -0.50, 0.05), False, False, "NO"),  # the margin on average, but the interval reaches zero
    ((-0.25, -0.30, -0.20), True, None, "not judged (--quick: too little data)")])
def test_only_the_full_demos_thumbnail_pair_is_held_to_the_margin(change, quick, passes, verdict):
    def comparison(value, low, high):
        return {score.TRAINED_BLANK: {"ade_5s_top1": {"relative": {"value": value, "low": low, "high": high}}}}

    comparisons = {"mtrvp-thumbnail": comparison(*change), "mtrvp": comparison(-0.5, -0.6, -0.4),
                   "fusion": comparison(-0.5, -0.6, -0.4)}
    results = {name: {"ade_5s_top1": 1.0} for pair in demo.VISION_PAIRS for name in pair[:2]}
    checks = {c["run"]: c for c in demo.vision_checks(results, comparisons, quick)}
    assert (checks["mtrvp-thumbnail"]["passes"], checks["mtrvp-thumbnail"]["verdict"]) == (passes, verdict)
    assert checks["mtrvp-thumbnail"]["gain_interval"] == pytest.approx([-change[2], -change[1]])
    assert ("no measurable difference" in checks["mtrvp-thumbnail"]["difference"]) == (change[2] > 0)
    for random_encoder in ("mtrvp", "fusion"):  # a 50 % gain, but a random ViT has nothing to prove
        assert checks[random_encoder]["gain"] == pytest.approx(0.5)
        assert checks[random_encoder]["passes"] is None
        assert checks[random_encoder]["verdict"] == "not judged (random encoder)"


def test_a_rerun_reuses_everything(finished):
    out, summary = finished
    checkpoints = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*.pt")}
    scores = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("metrics.json")}
    again = demo.run_demo(demo.DemoConfig(out=out), TINY)
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*.pt")} == checkpoints
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("metrics.json")} == scores
    assert again["results"] == json.loads(json.dumps(summary["results"]))


def test_a_directory_holds_one_demo(finished):
    out, _ = finished
    with pytest.raises(UsageError, match="holds a demo made with other settings"):
        demo.run_demo(demo.DemoConfig(out=out), dataclasses.replace(TINY, training={**TINY.training, "steps": 5}))
