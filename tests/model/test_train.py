from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.optim.optimizer import register_optimizer_step_pre_hook

import model.train as training
from bench.train import one_thread
from common.errors import UsageError
from features import statistics
from features.dataset import holdout_split, load_split
from model.checkpoint import checkpoint_path, load_run
from model.evaluation.baselines import BASELINES
from model.evaluation.metrics import average_displacement_error
from model.network.mtrvp import MTRVP, ModelConfig
from model.network.normalization import Normalization
from model.train import (
    MIN_STD,
    TrainConfig,
    cache_normalization,
    evaluation_due,
    learning_rate,
    model_config,
    train,
    wrap,
)
from tests.support.toy_cache import write_toy_cache
from tests.support.training import REPO, SUBPROCESS_ENV, TINY, config, metrics
from wod_e2e.schema import HORIZON_5S_STEPS


def test_model_config_from_size_preset_and_overrides():
    network = model_config(TrainConfig(cache="", out="", size="compact", d_model=64, variant="fusion", modes=1))
    assert (network.d_model, network.n_layers, network.variant, network.modes) == (64, 2, "fusion", 1)
    assert model_config(TrainConfig(cache="", out="")) == ModelConfig()  # the paper's sizes
    with pytest.raises(UsageError, match="--size"):
        model_config(TrainConfig(cache="", out="", size="huge"))


def test_learning_rate_warms_up_then_decays_by_cosine():
    cfg = TrainConfig(cache="", out="", lr=1e-3, warmup_steps=10, min_lr_ratio=0.1)
    rates = [learning_rate(step, 111, cfg) for step in range(111)]  # decay over steps 10..110
    assert rates[0] == pytest.approx(1e-3 / 11) and rates[9] == pytest.approx(1e-3 * 10 / 11)
    assert rates[10] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-4)
    assert rates[60] == pytest.approx(1e-4 + 0.5 * (1 + math.cos(math.pi * 0.5)) * 9e-4)
    assert all(a >= b for a, b in zip(rates[10:], rates[11:]))


def test_evaluation_waits_until_it_fits_the_budget():
    # 5 %: an evaluation that took 1 s is followed by at least 19 s of training.
    assert not evaluation_due(18.9, 1.0, 0.05) and evaluation_due(19.0, 1.0, 0.05)
    assert evaluation_due(0.0, 0.0, 0.05)  # nothing measured yet: evaluate, and measure it
    assert not evaluation_due(1.9, 2.0, 0.5) and evaluation_due(2.0, 2.0, 0.5)


def test_by_default_evaluation_follows_the_time_budget(cache, tmp_path):
    summary = train(config(cache, tmp_path / "run", eval_every=None, eval_budget=0.05, steps=60))
    evaluated = [r["step"] for r in metrics(tmp_path / "run") if "holdout_ade_5s_top1" in r]
    # The first log step (nothing measured yet), then only log steps the budget allows, and the last.
    assert evaluated[0] == 10 and evaluated[-1] == 60 and all(step % 10 == 0 for step in evaluated)
    assert summary["evaluation_seconds"] > 0 and checkpoint_path(tmp_path / "run", "best").is_file()
    with pytest.raises(UsageError, match="--eval-budget"):
        train(config(cache, tmp_path / "bad", eval_budget=1.5))
    with pytest.raises(UsageError, match="use --image-tokens grid with --variant fusion"):
        train(config(cache, tmp_path / "bad", variant="fusion", image_tokens="cells"))


def test_fp16_trains_with_a_scaled_loss(cache, tmp_path, monkeypatch):
    # What a GPU before compute capability 8.0 gets, here on the CPU's fp16 autocast.
    monkeypatch.setattr(training, "autocast_dtype", lambda device: torch.float16)
    train(config(cache, tmp_path / "fp16", steps=40))
    losses = [r["loss"] for r in metrics(tmp_path / "fp16") if "loss" in r]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    scaler = torch.load(checkpoint_path(tmp_path / "fp16", "last"), weights_only=True)["scaler"]
    assert scaler["scale"] > 1.0  # the loss really was scaled


def test_ddp_wraps_the_model_before_compiling_and_broadcasts_no_buffers(tmp_path):
    network = ModelConfig(embedding_dims={"vit": 4}, **{k: v for k, v in TINY.items() if k != "size"})
    zeros, ones = torch.zeros(6), torch.ones(6)
    model = MTRVP(network, Normalization(zeros, ones, torch.zeros(20, 2), torch.ones(20, 2),
                                         {"vit": torch.zeros(4)}, {"vit": torch.ones(4)}))
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        wrapped = wrap(model, torch.device("cpu"), distributed=True, compile=True)
        assert isinstance(wrapped, torch._dynamo.eval_frame.OptimizedModule)
        ddp = wrapped._orig_mod
        assert isinstance(ddp, DistributedDataParallel) and ddp.module is model and not ddp.broadcast_buffers
    finally:
        dist.destroy_process_group()
    assert wrap(model, torch.device("cpu"), distributed=False, compile=False) is model


def test_training_drives_the_loss_down_and_beats_constant_velocity(cache, tmp_path):
    with one_thread():  # a tiny model: a second thread only spins, and on a busy machine it costs 10x
        summary = train(config(cache, tmp_path / "run", steps=300, eval_every=100))
    records = metrics(tmp_path / "run")
    evaluations = {r["step"]: r["holdout_ade_5s_top1"] for r in records if "holdout_ade_5s_top1" in r}
    assert summary["steps"] == 300 and summary["best_step"] == min(evaluations, key=evaluations.get)
    losses = [r["loss"] for r in records if "loss" in r]
    assert losses[-1] < 0.3 * losses[0]

    run = load_run(tmp_path / "run", "best")
    data = load_split(cache, "training", run.encoders)
    _, holdout = holdout_split(data, 0.25, seed=3)
    trajectories, probabilities = run.predict(data)
    assert trajectories.shape == (len(data), 20, 20, 2) and trajectories.dtype == np.float32
    np.testing.assert_allclose(probabilities.sum(1), 1.0, rtol=1e-5)
    future = data.future[holdout].numpy()
    top1 = trajectories[holdout.numpy(), probabilities[holdout.numpy()].argmax(1)]
    model_ade = average_displacement_error(top1, future, HORIZON_5S_STEPS).mean()
    assert model_ade == pytest.approx(summary["best"]["holdout_ade_5s_top1"], rel=1e-5)
    constant_velocity = BASELINES["constant_velocity"](data.past[holdout].numpy())
    baseline_ade = average_displacement_error(constant_velocity, future, HORIZON_5S_STEPS).mean()
    assert model_ade < 0.5 * baseline_ade

    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["variant"] == "mtrvp" and saved["model"]["d_model"] == 32
    assert saved["train_frames"] + saved["holdout_frames"] == len(data)


@pytest.mark.parametrize("variant, image_tokens", [(variant, image_tokens) for image_tokens in ("embedding", "grid")
                                                  for variant in ("mtrvp", "fusion", "clip_dino")]
                         + [("mtrvp", "cells")])
def test_every_variant_trains_and_predicts_on_the_preprocessed_synthetic_cache(synthetic_cache, tmp_path, variant,
                                                                               image_tokens):
    # The real path end to end: generator -> preprocess (tiny encoders) -> train -> predict on val.
    # Its 60 training frames are too few to learn from; the toy cache above tests learning.
    summary = train(config(synthetic_cache, tmp_path / variant, variant=variant, batch_size=16, steps=6,
                           eval_every=3, log_every=3, image_tokens=image_tokens))
    assert np.isfinite(summary["best"]["holdout_ade_5s_top1"])
    run = load_run(tmp_path / variant, "best")
    assert run.train_config["image_tokens"] == image_tokens
    assert run.token_encoders == (run.encoders if image_tokens != "embedding" else ())
    val = load_split(synthetic_cache, "val", run.encoders, run.token_encoders)
    trajectories, probabilities = run.predict(val)
    assert trajectories.shape == (len(val), 20, 20, 2) and np.isfinite(trajectories).all()
    assert run.encoder_metadata.keys() == set(run.encoders) and not run.uses_public_model_pretraining


@pytest.mark.parametrize("modes", [1, 20])
def test_the_mode_decoder_is_recorded_and_the_run_predicts_with_it(cache, tmp_path, modes):
    assert model_config(TrainConfig(cache="", out="", decoder="modes")).decoder == "modes"
    with one_thread():
        summary = train(config(cache, tmp_path / "modes", decoder="modes", modes=modes, steps=20))
    assert np.isfinite(summary["best"]["holdout_ade_5s_top1"])
    saved = json.loads((tmp_path / "modes" / "config.json").read_text())
    assert saved["train"]["decoder"] == saved["model"]["decoder"] == "modes"
    run = load_run(tmp_path / "modes", "last")  # score, predict and submit load it so
    assert run.model_config.decoder == "modes" and run.model.decoder.mode_queries.shape == (modes, 32)
    trajectories, probabilities = run.predict(load_split(cache, "training", run.encoders))
    assert trajectories.shape[1:] == (modes, 20, 2) and np.isfinite(trajectories).all()
    np.testing.assert_allclose(probabilities.sum(1), 1.0, rtol=1e-5)


def test_blank_images_replace_the_embeddings_in_training_and_prediction(cache, tmp_path, monkeypatch):
    train(config(cache, tmp_path / "blank", blank_images=True, steps=20))
    run = load_run(tmp_path / "blank", "last")

    def noised_split(*args, **kwargs):  # the same frames, other embeddings: a blank run must not see them
        data = load_split(*args, **kwargs)
        data.embeddings["vit"].normal_()
        return data
    monkeypatch.setattr(training, "load_split", noised_split)
    train(config(cache, tmp_path / "blank-noised", blank_images=True, steps=20))
    monkeypatch.undo()
    noised = load_run(tmp_path / "blank-noised", "last")
    for name, weights in run.model.state_dict().items():
        assert torch.equal(noised.model.state_dict()[name], weights), name
    data = load_split(cache, "training", run.encoders)
    trajectories, _ = run.predict(data)
    data.embeddings["vit"].normal_()  # what the cameras show must not matter any more
    again, _ = run.predict(data)
    np.testing.assert_array_equal(again, trajectories)
    assert (run.normalization.embedding_std["vit"] == 1.0).all()  # blank: constant, not scaled

    train(config(cache, tmp_path / "images", steps=20))
    seeing = load_run(tmp_path / "images", "last")
    with_images, _ = seeing.predict(data)
    blanked, _ = seeing.predict(data, blank_images=True)
    expected, _ = seeing.predict(data.with_blank_images())
    np.testing.assert_array_equal(blanked, expected)
    assert not np.allclose(with_images, blanked)


def test_grid_tokens_train_alike_read_per_batch_or_held_and_blank_ignores_them(tmp_path):
    toy = write_toy_cache(tmp_path / "cache", sequences=20, frames_per_sequence=8, encoders={"vit": 8},
                          token_grid="6x2").path
    with one_thread():
        streamed = train(config(toy, tmp_path / "stream", image_tokens="grid", token_placement="stream", steps=20))
        held = train(config(toy, tmp_path / "device", image_tokens="grid", token_placement="device", steps=20))
    assert streamed["best"] == held["best"]
    run = load_run(tmp_path / "stream", "last")
    assert run.normalization.token_mean["vit"].shape == (12, 8)
    data = load_split(toy, "training", run.encoders, run.token_encoders).to("cpu", "device")
    seen, _ = run.predict(data)
    blanked, _ = run.predict(data, blank_images=True)
    assert not np.allclose(seen, blanked)

    train(config(toy, tmp_path / "blank", image_tokens="grid", blank_images=True, steps=10))
    blank = load_run(tmp_path / "blank", "last")
    before, _ = blank.predict(data)
    data.tokens["vit"].values.normal_()  # what the cameras show must not matter any more
    np.testing.assert_array_equal(blank.predict(data)[0], before)
    other = dataclasses.replace(data.tokens["vit"], layout={**data.tokens["vit"].layout, "grid": "3x4"})
    with pytest.raises(UsageError, match="grid 3x4"):
        run.predict(dataclasses.replace(data, tokens={"vit": other}))


def test_prediction_refuses_embeddings_of_another_encoder(cache, tmp_path):
    train(config(cache, tmp_path / "run", steps=10, eval_every=10))
    run = load_run(tmp_path / "run", "last")
    data = load_split(cache, "training", run.encoders)
    data.encoder_metadata["vit"] = {**data.encoder_metadata["vit"], "identity": "another-vit"}
    with pytest.raises(UsageError, match="not the ones"):
        run.predict(data)


TRAIN = """
import json, os, sys
import torch.distributed as dist
from model.train import TrainConfig, train
if "WORLD_SIZE" in os.environ:  # under torchrun: one process group for all the runs given
    dist.init_process_group("gloo")
for argument in sys.argv[1:]:
    train(TrainConfig(**json.loads(argument)))
"""


def test_ddp_on_two_cpu_processes_matches_one_process(cache, tmp_path):
    # K = 20, and the single-trajectory ablation (K = 1), in one launch each: starting the
    # processes costs more than the runs.
    singles = [config(cache, tmp_path / f"single-{modes}", steps=40, modes=modes) for modes in (20, 1)]
    ddps = [dataclasses.replace(single, out=str(tmp_path / f"ddp-{single.modes}")) for single in singles]
    with one_thread():
        for single in singles:
            train(single)
    script = tmp_path / "train_script.py"
    script.write_text(TRAIN)
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
         str(script), *(json.dumps(dataclasses.asdict(ddp)) for ddp in ddps)],
        cwd=REPO, env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    for single, ddp in zip(singles, ddps):
        _assert_same_training(Path(single.out), Path(ddp.out), cache)


def test_torchrun_trains_every_seed_of_the_command_in_one_process_group(cache, tmp_path):
    # Each seed's ranks meet where rank 0 has written its last checkpoint, before the next seed starts.
    run = tmp_path / "seeds"
    options = ["--cache", str(cache), "--out", str(run), "--device", "cpu", "--batch-size", "16", "--steps", "6",
               "--eval-every", "3", "--holdout", "0.25", "--seeds", "0,1", "--quiet", "--size", "compact",
               *(f"--{name.replace('_', '-')}={value}" for name, value in TINY.items())]
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                             str(REPO / "cli.py"), "train", *options],
                            cwd=REPO, env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    for seed in (0, 1):
        saved = torch.load(checkpoint_path(run / f"seed-{seed}", "last"), weights_only=True)
        assert saved["step"] == 6 and saved["train_config"]["seed"] == seed and len(saved["rng"]) == 2
        spreads = [r["ddp_weight_spread"] for r in metrics(run / f"seed-{seed}") if "ddp_weight_spread" in r]
        assert spreads == [0.0, 0.0]


def test_seeds_train_at_once_one_a_device_where_there_are_several(cache, tmp_path, monkeypatch):
    # Two "devices" (both the CPU here; on a GPU machine cuda:0 and cuda:1): one worker each.
    monkeypatch.setattr(training, "run_devices", lambda spec: ["cpu", "cpu"])
    parallel = config(cache, tmp_path / "parallel", steps=10, eval_every=10, seeds=(0, 1))
    summaries = training.train_seeds(parallel)
    assert [Path(summary["run_dir"]).name for summary in summaries] == ["seed-0", "seed-1"]
    train(config(cache, tmp_path / "alone", steps=10, eval_every=10, seed=1))
    alone = torch.load(checkpoint_path(tmp_path / "alone", "last"), weights_only=True)["model"]
    placed = torch.load(checkpoint_path(tmp_path / "parallel" / "seed-1", "last"), weights_only=True)["model"]
    for key in alone:  # the same run, in a worker of its own (threads may sum in another order)
        torch.testing.assert_close(placed[key], alone[key], rtol=1e-5, atol=1e-6)


def _assert_same_training(single: Path, ddp: Path, cache: Path) -> None:
    ddp_metrics, single_metrics = metrics(ddp), metrics(single)
    evaluations = [r for r in ddp_metrics if "ddp_weight_spread" in r]
    assert len(evaluations) == 2 and all(r["ddp_weight_spread"] == 0.0 for r in evaluations)
    assert json.loads((ddp / "config.json").read_text())["train"]["world_size"] == 2
    # The two ranks' half-batch means, averaged by the all-reduce, equal the one-process batch
    # mean up to float32 rounding, so the runs must predict alike. Their weights are compared
    # through what they compute: attention key biases have a true gradient of zero (softmax
    # ignores a shift shared by all keys), so Adam turns rounding noise into lr-sized steps there
    # that differ between the runs without changing any output. Rounding keeps the predictions far
    # inside the tolerances below; a wrong batch share or a missing all-reduce moves them by
    # centimetres to metres.
    single_run, ddp_run = load_run(single, "last"), load_run(ddp, "last")
    data = load_split(cache, "training", single_run.encoders)
    expected, expected_probabilities = single_run.predict(data)
    actual, actual_probabilities = ddp_run.predict(data)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-3)
    np.testing.assert_allclose(actual_probabilities, expected_probabilities, rtol=0, atol=1e-4)
    for a, b in zip(ddp_metrics, single_metrics):
        assert a["step"] == b["step"]
        for key in b:
            assert a[key] == pytest.approx(b[key], rel=1e-3, abs=1e-5), key


def test_normalization_is_the_splits_as_the_cache_records_it_never_another_splits(cache, tmp_path, monkeypatch):
    data = load_split(cache, "training", ["vit"])
    network = model_config(config(cache, tmp_path / "run"), data)
    stats = cache_normalization(cache, "training", network, data)
    past = data.past.reshape(-1, 6).double()  # every frame of the split, holdout included
    torch.testing.assert_close(stats.past_mean, past.mean(0).float())
    std = past.std(0, unbiased=False)
    torch.testing.assert_close(stats.past_std, torch.where(std < MIN_STD, 1.0, std).float())
    assert stats.past_std[1] == 1.0  # y is always 0 in the toy past: constant, so not scaled
    torch.testing.assert_close(stats.future_mean, data.future.double().mean(0).float())
    vit = data.embeddings["vit"].double()
    torch.testing.assert_close(stats.embedding_mean["vit"], vit.mean(0).float())
    torch.testing.assert_close(stats.embedding_std["vit"], vit.std(0, unbiased=False).float(), rtol=1e-4, atol=1e-6)
    # Recorded once: a second start reads no value, and the val split's frames never enter.
    monkeypatch.setattr(statistics, "_computed", lambda *args: pytest.fail("the values were read again"))
    again = cache_normalization(cache, "training", network, data)
    torch.testing.assert_close(again.past_mean, stats.past_mean, rtol=0, atol=0)
    blank = cache_normalization(cache, "training", network, data.with_blank_images(), blank_images=True)
    torch.testing.assert_close(blank.embedding_mean["vit"], data.blank_embeddings["vit"].float())
    assert (blank.embedding_std["vit"] == 1).all()


def test_normalization_reads_each_stages_sums_once(cache, tmp_path, monkeypatch):
    data = load_split(cache, "training", ["vit"])
    network = model_config(config(cache, tmp_path / "run"), data)
    stages, read = [], statistics.split_statistics
    monkeypatch.setattr(statistics, "split_statistics",
                        lambda cache, split, stage: stages.append(stage) or read(cache, split, stage))
    cache_normalization(cache, "training", network, data)
    assert sorted(stages) == ["images/vit", "kinematics"]  # kinematics once, for past and future both


class RecordingWriter:
    """Stands in for TensorBoard's SummaryWriter: keeps what the run logs to it."""

    def __init__(self, log_dir):
        self.log_dir, self.scalars, self.closed = Path(log_dir), [], False
        RecordingWriter.made.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def close(self):
        self.closed = True


@pytest.fixture(scope="module")
def epochs_run(cache, tmp_path_factory):
    """Three epochs, evaluated every 4 steps, with TensorBoard recorded: (run dir, summary, writer)."""
    out = tmp_path_factory.mktemp("epochs") / "run"
    RecordingWriter.made = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("model.train.SummaryWriter", RecordingWriter)
        summary = train(config(cache, out, steps=None, epochs=3, eval_every=4, log_every=4))
    return out, summary, RecordingWriter.made[0]


def test_epochs_are_whole_passes_over_the_training_frames(cache, epochs_run):
    out, summary, _ = epochs_run
    data = load_split(cache, "training", ("vit",))
    train_rows, _ = holdout_split(data, 0.25, seed=3)
    assert len(train_rows) == 22 * 12  # 8 of the 30 sequences held out
    assert summary["steps"] == 3 * (264 // 32) == 24  # whole batches of 32 only
    logs = [r for r in metrics(out) if "loss" in r]
    assert [r["step"] for r in logs] == [4, 8, 12, 16, 20, 24] and logs[-1]["epoch"] == 3.0


def test_the_best_checkpoint_has_the_lowest_holdout_ade_of_all_evaluations(cache, epochs_run):
    out, summary, _ = epochs_run
    evaluations = [r for r in metrics(out) if "holdout_ade_5s_top1" in r]
    ades = [r["holdout_ade_5s_top1"] for r in evaluations]
    assert len(evaluations) == 6 and len(set(ades)) == 6  # distinct: the choice is visible
    lowest = evaluations[int(np.argmin(ades))]
    assert summary["best_step"] == lowest["step"] and summary["best"]["holdout_ade_5s_top1"] == min(ades)
    best = load_run(out, "best")
    assert best.step == lowest["step"]
    data = load_split(cache, "training", best.encoders)
    _, holdout = holdout_split(data, 0.25, seed=3)
    trajectories, probabilities = best.predict(data)
    top1 = trajectories[holdout.numpy(), probabilities[holdout.numpy()].argmax(1)]
    ade = np.linalg.norm(top1 - data.future[holdout].numpy(), axis=-1).mean()  # [20] waypoints, all frames
    assert ade == pytest.approx(min(ades), rel=1e-5)


def test_a_runs_normalisation_is_its_splits_every_frame_as_the_cache_records_it(cache, epochs_run):
    out, _, _ = epochs_run
    saved = torch.load(checkpoint_path(out, "last"), weights_only=True)["normalization"]
    data = load_split(cache, "training", ("vit",))
    past = data.past.numpy().astype(np.float64)  # [N, 16, 6], the holdout's frames included
    np.testing.assert_allclose(saved["past_mean"], past.reshape(-1, 6).mean(0), rtol=0, atol=1e-5)
    future = data.future.numpy().astype(np.float64)  # [N, 20, 2]
    np.testing.assert_allclose(saved["future_mean"], future.mean(0), rtol=0, atol=1e-4)
    vit = data.embeddings["vit"].numpy().astype(np.float64)  # [N, 16]
    np.testing.assert_allclose(saved["embedding_mean"]["vit"], vit.mean(0), rtol=0, atol=1e-5)
    np.testing.assert_allclose(saved["embedding_std"]["vit"], vit.std(0), rtol=1e-4)
    # Those of the training part alone are measurably different, so the check above means something.
    train_rows, _ = holdout_split(data, 0.25, seed=3)
    assert np.abs(future.mean(0) - future[train_rows].mean(0)).max() > 0.1


def test_tensorboard_receives_every_logged_scalar_at_its_step(epochs_run):
    out, _, writer = epochs_run
    assert writer.log_dir == out / "tensorboard" and writer.closed
    logged = [(key, value, record["step"]) for record in metrics(out) for key, value in record.items()
              if key != "step"]
    assert writer.scalars == logged and {"loss", "lr", "holdout_ade_5s_top1"} <= {tag for tag, _, _ in logged}


def _weights_after_one_step(cache, out, **changes) -> dict[str, torch.Tensor]:
    train(config(cache, out, steps=1, warmup_steps=0, eval_every=1, log_every=1, **changes))
    return torch.load(checkpoint_path(out, "last"), weights_only=True)["model"]


def test_adamw_decays_matrices_and_embeddings_by_lr_times_weight_decay_and_nothing_else(cache, tmp_path):
    # One step from the same weights and batch. Decoupled decay (AdamW) multiplies each decayed
    # weight by (1 - lr * weight_decay) on top of the Adam step, which the run without decay also
    # takes: so the two runs differ by lr * weight_decay * w. Adam's L2 decay would instead move
    # the gradient, and its first step (about lr * sign) barely differs at this small lr.
    lr, weight_decay = 1e-6, 1000.0  # lr * weight_decay = 1e-3
    plain = _weights_after_one_step(cache, tmp_path / "plain", optimizer="adamw", lr=lr)
    decayed = _weights_after_one_step(cache, tmp_path / "decayed", optimizer="adamw", lr=lr,
                                      weight_decay=weight_decay)
    for name, weights in plain.items():
        if weights.dim() >= 2:  # matrices, embeddings, the position table
            torch.testing.assert_close(weights - decayed[name], lr * weight_decay * weights, rtol=1e-2,
                                       atol=1e-8, msg=name)
        else:  # biases and norm gains are not decayed
            assert torch.equal(decayed[name], weights), name
    coupled = _weights_after_one_step(cache, tmp_path / "adam", optimizer="adam", lr=lr, weight_decay=weight_decay)
    matrix = plain["decoder.trajectory_head.weight"]
    assert (matrix - coupled["decoder.trajectory_head.weight"]).abs().max() < 3 * lr
    assert (lr * weight_decay * matrix).abs().max() > 100 * lr  # so the two optimisers are told apart


def test_gradients_are_clipped_to_the_global_norm(cache, tmp_path):
    norms = []

    def record_gradient_norm(optimizer, args, kwargs):
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        norms.append(float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))))

    hook = register_optimizer_step_pre_hook(record_gradient_norm)
    try:
        train(config(cache, tmp_path / "raw", steps=3, eval_every=3, grad_clip=0.0))
        raw, norms[:] = list(norms), []
        train(config(cache, tmp_path / "clipped", steps=3, eval_every=3, grad_clip=0.05))
    finally:
        hook.remove()
    assert min(raw) > 0.05  # unclipped, every step's gradient is larger than the limit
    assert norms[0] == pytest.approx(0.05, rel=1e-4)  # the same first gradient, scaled down to the limit
    assert max(norms) <= 0.05 * (1 + 1e-4)


def test_compile_trains_the_model_it_checkpoints(cache, tmp_path, monkeypatch):
    compiled = []
    real_compile = torch.compile

    def eager_compile(model, **options):  # dynamo traces the model; the eager backend needs no C++ build
        compiled.append(model)
        return real_compile(model, backend="eager", **options)

    monkeypatch.setattr(torch, "compile", eager_compile)
    train(config(cache, tmp_path / "compiled", steps=4, eval_every=2, log_every=2, compile=True))
    train(config(cache, tmp_path / "eager", steps=4, eval_every=2, log_every=2))
    assert len(compiled) == 1
    for with_compile, without in zip(metrics(tmp_path / "compiled"), metrics(tmp_path / "eager"), strict=True):
        assert with_compile == pytest.approx(without, rel=1e-5)
    data = load_split(cache, "training", ("vit",))
    expected, _ = load_run(tmp_path / "eager", "last").predict(data)
    actual, _ = load_run(tmp_path / "compiled", "last").predict(data)  # loads into an uncompiled model
    np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-4)


def test_past_frames_are_recorded_and_read_when_predicting(cache, tmp_path):
    with one_thread():
        train(config(cache, tmp_path / "history", image_history=(0.2, 0.5), steps=20))
        train(config(cache, tmp_path / "now", steps=20))
    saved = {name: json.loads((tmp_path / name / "config.json").read_text()) for name in ("history", "now")}
    assert saved["history"]["train"]["image_history"] == saved["history"]["model"]["image_history"] == [0.2, 0.5]
    # the same data, other options: a resumption compares both (tests/model/test_checkpoint.py)
    assert saved["history"]["train"]["data_outputs"] == saved["now"]["train"]["data_outputs"]
    run = load_run(tmp_path / "history", "last")  # score, predict and submit load it so
    assert run.model_config.history_encoder == "vit"
    data = load_split(cache, "training", run.encoders)  # no history: the run joins its own
    trajectories, _ = run.predict(data)
    history = data.with_image_history((0.2, 0.5)).history
    starts = torch.nonzero((history < 0).all(dim=1)).flatten()  # frames with neither past frame
    later = torch.nonzero((history >= 0).all(dim=1)).flatten()
    changed = data.embeddings["vit"].clone()
    changed[starts] = -changed[starts]  # the images of frames only their own prediction reads
    again, _ = run.predict(dataclasses.replace(data, embeddings={"vit": changed}))
    readers = torch.unique(torch.cat([torch.nonzero(torch.isin(history[:, h], starts)).flatten() for h in range(2)]))
    untouched = np.setdiff1d(np.arange(len(data)), np.union1d(starts.numpy(), readers.numpy()))
    np.testing.assert_array_equal(again[untouched], trajectories[untouched])
    assert not np.allclose(again[readers.numpy()], trajectories[readers.numpy()])  # later frames read them
    assert len(later) and len(readers)
    with pytest.raises(UsageError, match="positive multiple of 0.1 s"):
        TrainConfig(cache="c", out="o", image_history=(0.25,)).validate()


@pytest.mark.parametrize("image_tokens", ["grid", "cells"])
def test_side_tokens_are_trained_on_recorded_and_read_when_predicting(tmp_path, image_tokens):
    toy = write_toy_cache(tmp_path / "cache", sequences=20, frames_per_sequence=8, encoders={"vit": 8},
                          token_grid="6x2", side_tokens=True).path
    with one_thread():
        train(config(toy, tmp_path / "sides", image_tokens=image_tokens, side_tokens=True, steps=10, eval_every=10))
    saved = json.loads((tmp_path / "sides" / "config.json").read_text())
    assert saved["train"]["side_tokens"] and saved["model"]["side_token_layouts"]["vit"]["grid"] == "4x2"
    run = load_run(tmp_path / "sides", "last")  # score, predict and submit load what it reads so
    assert run.side_token_encoders == ("vit",)
    mean, std = statistics.split_statistics(toy, "training", "side_tokens/vit")["tokens"].moments(MIN_STD)
    np.testing.assert_array_equal(run.normalization.side_token_mean["vit"].numpy(), mean.reshape(8, 8))
    np.testing.assert_array_equal(run.normalization.side_token_std["vit"].numpy(), std.reshape(8, 8))
    data = load_split(toy, "training", run.encoders, run.token_encoders, run.side_token_encoders).to("cpu", "device")
    seen, _ = run.predict(data)
    changed = dataclasses.replace(data.side_tokens["vit"], values=-data.side_tokens["vit"].values)
    assert not np.allclose(run.predict(dataclasses.replace(data, side_tokens={"vit": changed}))[0], seen)
    with pytest.raises(UsageError, match="reads 'vit' side-camera tokens"):
        run.predict(load_split(toy, "training", run.encoders, run.token_encoders))
    other = dataclasses.replace(changed, layout={**changed.layout, "grid": "2x2"})
    with pytest.raises(UsageError, match="side-camera tokens \\(grid 2x2\\) are not the ones"):
        run.predict(dataclasses.replace(data, side_tokens={"vit": other}))


def test_without_side_tokens_a_run_is_the_same_whether_the_cache_has_them_or_not(tmp_path):
    # The same frames, embeddings and tokens (the side tokens are drawn after them), with and without side
    # tokens in the cache: a run without --side-tokens ends with the same weights, bit for bit.
    runs = {}
    for sides in (False, True):
        toy = write_toy_cache(tmp_path / f"cache-{sides}", sequences=12, frames_per_sequence=6, encoders={"vit": 8},
                              token_grid="6x2", side_tokens=sides).path
        with one_thread():
            train(config(toy, tmp_path / f"run-{sides}", image_tokens="grid", steps=10, eval_every=10))
        runs[sides] = torch.load(checkpoint_path(tmp_path / f"run-{sides}", "last"), weights_only=True)
    assert runs[True]["model"].keys() == runs[False]["model"].keys()
    for name, value in runs[False]["model"].items():
        assert torch.equal(runs[True]["model"][name], value), name


def test_the_trust_region_loss_trains_and_is_recorded(cache, tmp_path):
    with one_thread():
        train(config(cache, tmp_path / "trust", steps=10, eval_every=10, loss="trust-region"))
        train(config(cache, tmp_path / "ade", steps=10, eval_every=10))
    saved = torch.load(checkpoint_path(tmp_path / "trust", "last"), weights_only=True)["train_config"]
    assert saved["loss"] == "trust-region"
    trust, ade = (next(r for r in metrics(tmp_path / name) if "regression" in r) for name in ("trust", "ade"))
    assert math.isfinite(trust["loss"]) and trust["regression"] != ade["regression"]  # another error measured
