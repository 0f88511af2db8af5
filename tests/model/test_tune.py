"""`cli.py tune`: a run fine-tuned towards the raters on part of val, split by sequence, and scored and
compared on the other part only."""

from __future__ import annotations

import dataclasses
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from common.errors import UsageError
from features.dataset import load_split
from model import compare, score, submission, tune
from model.checkpoint import load_run
from model.evaluation.metric_set import ScoringTargets
from model.evaluation.metrics import pad_raters, rated_frames
from model.network.loss import trust_region_distances
from model.train import TrainConfig, train
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.synth.release import generate
from tests.support.cli import run_cli
from tests.support.synthetic import SMALL_SYNTH
from tests.support.toy_cache import write_toy_cache
from wod_e2e.frames import frame_key

# The release's quirks (WOD-E2E.md): a val sequence with no rated frame, one with two.
QUIRKS = dataclasses.replace(SMALL_SYNTH, training_sequences=6, val_sequences=9, test_sequences=2,
                             unrated_val_sequences=1, twice_rated_val_sequences=1)
TINY_RUN = dict(size="compact", d_model=32, n_layers=1, d_feedforward=64, d_decoder=32, d_intent=16, modes=6,
                image_encoder="thumbnail", steps=20, batch_size=16, warmup_steps=5, eval_every=10, device="cpu")
TUNING = dict(fraction=0.5, seed=0, steps=40, lr=1e-3, device="cpu")


@pytest.fixture(scope="module")
def quirks(tmp_path_factory):
    """(data, cache, run): the quirky synthetic release, its thumbnail cache and a tiny run trained on it."""
    data, cache, run = (tmp_path_factory.mktemp(name) for name in ("quirks", "quirks-cache", "quirks-run"))
    generate(data, QUIRKS, progress=False)
    preprocess(PreprocessConfig(data=data, cache=cache, encoders=("thumbnail",), workers=0), progress=False)
    train(TrainConfig(cache=str(cache), out=str(run), **TINY_RUN), show_progress=False)
    return data, cache, run


@pytest.fixture(scope="module")
def tuned(quirks, tmp_path_factory):
    """(tuned run directory, `tune`'s summary)."""
    _, cache, run = quirks
    out = tmp_path_factory.mktemp("tuned") / "TUNED"
    return out, tune.tune(tune.TuneConfig(cache=cache, run=run, out=out, **TUNING), show_progress=False)


@pytest.fixture(scope="module")
def scored(quirks, tuned):
    """metrics.json of the source run and of the tuned run, each scored on val."""
    _, cache, run = quirks
    return {name: score.score(score.ScoreConfig(cache=cache, run=path, split="val", report=False))
            for name, path in (("source", run), ("tuned", tuned[0]))}


def _release_like(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sequence_id, rated, cluster) per frame of 40 sequences of 4 frames in 4 clusters (one of them
    None: no side file entry), the first never rated, the second rated twice, the rest once; the frames
    shuffled by `seed`."""
    sequences, rated, clusters = [], [], []
    labels = ["Construction", "Intersection", "Cut-ins", None]
    for s in range(40):
        for frame in range(4):
            sequences.append(f"seq{s:03d}")
            rated.append(s != 0 and (frame == 2 or (s == 1 and frame == 3)))
            clusters.append(labels[s % len(labels)] if s % 7 else labels[0])
    order = np.random.default_rng(seed).permutation(len(sequences))
    return (np.asarray(sequences, dtype=object)[order], np.asarray(rated)[order],
            np.asarray(clusters, dtype=object)[order])


def test_the_split_is_by_sequence_deterministic_and_stratified_by_cluster():
    sequence, rated, cluster = _release_like()
    chosen = tune.tuning_split(sequence, rated, cluster, 0.5, seed=0)
    eligible = sorted(set(sequence[rated]))
    assert len(eligible) == 39 and "seq000" not in eligible
    assert chosen == tune.tuning_split(sequence, rated, cluster, 0.5, seed=0)
    assert chosen == tune.tuning_split(*_release_like(seed=1), 0.5, seed=0)  # the frames' order does not enter
    assert len(chosen) == round(0.5 * 39) and set(chosen) <= set(eligible)
    by_seed = {tuple(tune.tuning_split(sequence, rated, cluster, 0.5, seed)) for seed in range(20)}
    assert len(by_seed) > 10
    assert all("seq000" not in split for split in by_seed)  # never rated: never tuned on
    cluster_of = dict(zip(sequence, cluster))
    for split in by_seed:
        for label in set(cluster):
            members = [s for s in eligible if cluster_of[s] == label]
            share = sum(cluster_of[s] == label for s in split)
            assert abs(share - len(split) * len(members) / len(eligible)) < 1
    assert len(tune.tuning_split(sequence, rated, cluster, 0.001, seed=0)) == 1  # both sides keep one
    assert len(tune.tuning_split(sequence, rated, cluster, 0.999, seed=0)) == 38


def test_a_sequence_rated_twice_goes_wholly_to_one_side_and_one_never_rated_is_held_out(quirks, tuned):
    _, cache, _ = quirks
    data = load_split(cache, "val", ("thumbnail",))
    targets = ScoringTargets.read(cache, "val").select(data.frame_names)
    rated = rated_frames(targets.rater_scores)
    per_sequence = {s: int(rated[targets.sequence_id == s].sum()) for s in set(targets.sequence_id)}
    assert sorted(per_sequence.values()) == [0] + [1] * 7 + [2]
    tuned_sequences = tuned[1]["record"]["tuned_sequences"]
    never = next(s for s, count in per_sequence.items() if count == 0)
    assert never not in tuned_sequences
    assert tuned[1]["record"]["tuned_frames"] == sum(per_sequence[s] for s in tuned_sequences)
    held = tune.held_out(data, tuned_sequences)
    held_sequences = set(tune.sequences_of(held))
    assert held_sequences.isdisjoint(tuned_sequences) and held_sequences | set(tuned_sequences) == set(per_sequence)
    assert len(held) == sum(s not in tuned_sequences for s in targets.sequence_id)  # every frame of the rest


def test_the_selection_keeps_every_per_frame_field_and_the_past_frames_of_whole_sequences(quirks):
    _, cache, _ = quirks
    data = load_split(cache, "val", ("thumbnail",)).with_image_history((0.5,))
    rows = np.flatnonzero(tune.sequences_of(data) != data.sequence_ids[0])
    selected = data.select(rows)
    for field in dataclasses.fields(data):
        value = getattr(data, field.name)
        if hasattr(value, "__len__") and len(value) == len(data) and field.name != "sequence_ids":
            assert len(getattr(selected, field.name)) == len(rows), field.name
    assert list(selected.frame_names) == list(data.frame_names[rows])
    assert list(tune.sequences_of(selected)) == list(tune.sequences_of(data)[rows])
    # a past frame is the same frame before and after (both in the selection: whole sequences)
    names = dict(zip(range(len(rows)), data.frame_names[rows]))
    before = {data.frame_names[i]: data.frame_names[j] if j >= 0 else None
              for i, j in enumerate(data.history[:, 0].tolist())}
    after = {names[i]: names[j] if j >= 0 else None for i, j in enumerate(selected.history[:, 0].tolist())}
    assert after == {name: before[name] for name in after}
    np.testing.assert_array_equal(selected.embeddings["thumbnail"].numpy(), data.embeddings["thumbnail"][rows].numpy())


def _top1_distance_to_best_rater(run_dir, cache, sequences) -> float:
    """Mean over the rated frames of `sequences` of the top-1's trust-region distance to the best rater."""
    run = load_run(run_dir)
    data = load_split(cache, "val", run.encoders)
    targets = ScoringTargets.read(cache, "val").select(data.frame_names)
    rows = np.flatnonzero(rated_frames(targets.rater_scores) & np.isin(targets.sequence_id, sequences))
    trajectories, probabilities = run.predict(data, rows=rows)
    top1 = trajectories[np.arange(len(rows)), probabilities.argmax(1)]  # [M, T, 2]
    raters, scores = pad_raters([targets.rater_trajectories[i] for i in rows], [targets.rater_scores[i] for i in rows])
    best = raters[np.arange(len(rows)), scores.argmax(1)]  # [M, T, 2]
    distance = trust_region_distances(torch.from_numpy(top1)[:, None].double(), torch.from_numpy(best),
                                      torch.from_numpy(targets.initial_speed[rows]).double())
    return float(distance.mean())


def test_tuning_moves_the_tuned_frames_towards_the_raters(quirks, tuned):
    _, cache, run = quirks
    out, summary = tuned
    assert summary["after"]["tuned_objective"] < 0.8 * summary["before"]["tuned_objective"]
    sequences = summary["record"]["tuned_sequences"]
    assert _top1_distance_to_best_rater(out, cache, sequences) < _top1_distance_to_best_rater(run, cache, sequences)


def test_the_objective_weighs_raters_by_score_and_ignores_padding():
    raters = torch.zeros(1, 3, 20, 2, dtype=torch.float64)
    raters[0, :, :, 0] = torch.linspace(1, 20, 20, dtype=torch.float64)  # straight ahead, 1 m a step
    raters[0, 1:, :, 0] /= 2  # a slower rater, the same heading
    scores = torch.tensor([[10.0, 5.0, 5.0]], dtype=torch.float64)
    real = torch.tensor([[True, True, False]])  # the third is the second, repeated by the padding
    speed = torch.tensor([4.0], dtype=torch.float64)
    modes = raters[:, :2].clone()  # one mode on each real rater
    logits = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    on_both, parts = tune.rater_objective(modes, logits, raters, scores, real, speed)
    assert parts["regression"] == 0 and parts["classification"] == pytest.approx(np.log(2))  # winner: mode 0
    shifted = modes.clone()
    shifted[0, 0, :, 1] += 0.3  # the mode on the best rater moves off it sideways ...
    off_best = tune.rater_objective(shifted, logits, raters, scores, real, speed)[1]["regression"]
    shifted = modes.clone()
    shifted[0, 1, :, 1] += 0.3  # ... or the one on the other, by as much: that costs half (scores 10 and 5)
    off_other = tune.rater_objective(shifted, logits, raters, scores, real, speed)[1]["regression"]
    assert off_best == pytest.approx(2 * off_other)


def test_the_tuned_run_is_a_run_that_records_its_tuning(quirks, tuned):
    _, cache, run = quirks
    out, summary = tuned
    record = summary["record"]
    config = json.loads((out / "config.json").read_text())
    assert config["tuning"] == record and config["tune"]["fraction"] == 0.5
    assert record["source_run"] == str(run.resolve()) and record["seed"] == 0 and record["fraction"] == 0.5
    assert record["tuned_sequences"] == sorted(record["tuned_sequences"]) and len(record["tuned_sequences"]) == 4
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert lines[0]["step"] == 0 and lines[-1]["step"] == TUNING["steps"] and "loss" in lines[1]
    for name in ("best", "last"):
        loaded = load_run(out, name)
        assert tune.tuning_of(loaded) == record and loaded.step == TUNING["steps"]
    with pytest.raises(UsageError, match="already holds a run"):
        tune.tune(tune.TuneConfig(cache=cache, run=run, out=out, **TUNING), show_progress=False)
    with pytest.raises(UsageError, match="itself tuned"):
        tune.tune(tune.TuneConfig(cache=cache, run=out, out=out.parent / "again", **TUNING), show_progress=False)
    with pytest.raises(UsageError, match="is tuned on val sequences"):
        train(TrainConfig(cache=str(cache), out=str(out), resume=True, **TINY_RUN), show_progress=False)


def test_score_of_a_tuned_run_leaves_out_every_frame_of_every_tuned_sequence_and_says_so(quirks, tuned, scored):
    _, cache, _ = quirks
    out, summary = tuned
    tuned_sequences = summary["record"]["tuned_sequences"]
    names = score.load_predictions(out / "score-val" / score.PREDICTIONS_FILE)[0]
    all_names = score.load_predictions(quirks[2] / "score-val" / score.PREDICTIONS_FILE)[0]
    assert sorted(names) == sorted(n for n in all_names if frame_key(n)[0] not in tuned_sequences)
    result = scored["tuned"]
    assert result["tuning"]["tuned_sequences"] == tuned_sequences
    assert result["n_frames"] == len(names) < scored["source"]["n_frames"]
    assert result["tuned_on_val"].startswith("tuned on 4 of 9 val sequences; scored on the other 5; these figures "
                                             "are not comparable with an untuned run's on all of val")
    assert "tuning" not in scored["source"] and "tuned_on_val" not in scored["source"]
    assert f"WARNING: {result['tuned_on_val']}" in score.headline(result)


def test_compare_of_a_tuned_run_and_its_source_uses_the_held_out_frames_on_both_sides(quirks, tuned, scored, tmp_path):
    _, cache, run = quirks
    out, summary = tuned
    result = compare.compare_scored(cache, "val", (out, "model"), (run, "model"))
    names, sets = score.load_frame_metrics(run / "score-val" / score.FRAME_METRICS_FILE)
    held = tune.held_out_frames(names, summary["record"]["tuned_sequences"])
    assert 0 < held.sum() < len(names)
    assert result["ade_5s_top1"]["b"]["value"] == pytest.approx(np.nanmean(sets["model"]["ade_5s_top1"][:, held]))
    assert result["ade_5s_top1"]["b"]["value"] != pytest.approx(scored["source"]["ade_5s_top1"])
    assert result["ade_5s_top1"]["a"]["value"] == pytest.approx(scored["tuned"]["ade_5s_top1"])
    assert result["rfs"]["a"]["value"] == pytest.approx(scored["tuned"]["rfs"])
    printed = compare.format_comparison(compare.compare_runs(compare.CompareConfig(cache=cache, a=out, b=run)))
    assert "4 val sequences tuned on" in printed
    # Another tuning's held-out set: refused.
    other = tmp_path / "other"
    shutil.copytree(out / "score-val", other)
    metrics = json.loads((other / score.METRICS_FILE).read_text())
    metrics["tuning"]["tuned_sequences"] = metrics["tuning"]["tuned_sequences"][1:]
    (other / score.METRICS_FILE).write_text(json.dumps(metrics))
    with pytest.raises(UsageError, match="tuned on different val sequences"):
        compare.compare_scored(cache, "val", (out, "model"), (other, "model"))


def test_a_tuned_run_submits_as_any_run(quirks, tuned, tmp_path):
    _, cache, _ = quirks
    out = tmp_path / "TUNED.tar.gz"
    summary = submission.submit(submission.SubmitConfig(cache=cache, run=tuned[0], out=out, method_name="m",
                                                        account="a@b.c"))
    assert out.is_file() and summary["missing"] == []


def _one_line_error(capsys, *args) -> tuple[int, str]:
    status, _, err = run_cli(capsys, *args)
    err = err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mtrvp tune"), err
    return status, err


def test_the_command_refuses_what_is_not_a_run_a_fraction_outside_0_1_and_a_cache_without_val_raters(
        quirks, tmp_path, capsys):
    _, cache, run = quirks
    base = ("tune", "--cache", cache, "--out", tmp_path / "out", "--quiet")
    status, err = _one_line_error(capsys, *base, "--run", tmp_path)
    assert status == 2 and "no checkpoint" in err
    for fraction in ("0", "1", "1.5", "-0.2", "nan"):
        status, err = _one_line_error(capsys, *base, "--run", run, "--fraction", fraction)
        assert status == 2 and "--fraction" in err
    unrated = write_toy_cache(tmp_path / "toy", sequences=3, frames_per_sequence=2, split="val").path
    status, err = _one_line_error(capsys, "tune", "--cache", unrated, "--run", run, "--out", tmp_path / "o2", "--quiet")
    assert status == 2 and "carries no rater trajectories" in err
    no_val = write_toy_cache(tmp_path / "toy-training", sequences=3, frames_per_sequence=2).path
    status, err = _one_line_error(capsys, "tune", "--cache", no_val, "--run", run, "--out", tmp_path / "o3", "--quiet")
    assert status == 2 and "'val'" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "o2").exists()


def test_runs_scored_together_share_one_tuning_or_are_refused():
    def run(name, sequences=None):
        tuning = None if sequences is None else {"tuned_sequences": sequences, "fraction": 0.5, "seed": 0}
        return SimpleNamespace(checkpoint=f"{name}/checkpoints/best.pt",
                               train_config={} if tuning is None else {"tuning": tuning})

    assert tune.shared_tuning([run("a"), run("b")]) is None
    assert tune.shared_tuning([run("a", ["s1", "s2"]), run("b", ["s2", "s1"])])["tuned_sequences"] == ["s1", "s2"]
    for other in (run("b", ["s3"]), run("b")):
        with pytest.raises(UsageError, match=r"^a/checkpoints/best.pt and b/checkpoints/best.pt were tuned on "
                                             r"different val sequences"):
            tune.shared_tuning([run("a", ["s1"]), other])
