from __future__ import annotations

import dataclasses
import json
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import zarr

from bench.train import one_thread
from common.errors import UsageError
from common.processes import Processes
from features import outputs
from model.checkpoint import (
    DATA_FINGERPRINT,
    checkpoint_path,
    checkpoint_state,
    data_fingerprint,
    resume_from,
    save_checkpoint,
)
from model.network.mtrvp import MTRVP, ModelConfig
from model.train import TrainConfig, train
from tests.support.networks import DIMS, normalization
from tests.support.networks import TINY as NETWORK
from tests.support.training import REPO, SUBPROCESS_ENV, config, metrics


def run_python(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, env=SUBPROCESS_ENV,
                          capture_output=True, text=True, timeout=300)


def test_the_data_fingerprint_is_what_the_cache_records_of_its_outputs_not_where_it_is(cache, tmp_path):
    network = ModelConfig(image_encoder="vit")
    fingerprint = data_fingerprint(cache, "training", network)
    moved = shutil.copytree(cache, tmp_path / "elsewhere")  # copied with their times, as `cp -a` does
    assert data_fingerprint(moved, "training", network) == fingerprint
    name = outputs.split_inputs(moved, "training", "images/vit")[0]
    group = zarr.open_group(outputs.output_path(moved, "images/vit", name), mode="r+")
    group.attrs["identity"] = "another-vit"  # another version of one shard's embeddings
    assert data_fingerprint(moved, "training", network) != fingerprint
    assert data_fingerprint(cache, "training", dataclasses.replace(network, image_tokens="grid",
                                                                   token_layouts={"vit": {}})) != fingerprint


def test_an_existing_run_needs_resume_and_the_same_options(cache, tmp_path):
    train(config(cache, tmp_path / "run", steps=20))
    with pytest.raises(UsageError, match="already holds a run"):
        train(config(cache, tmp_path / "run", steps=20))
    with pytest.raises(UsageError, match=r"other options \(steps 20 -> 40; lr 0.003 -> 0.01\)"):
        train(config(cache, tmp_path / "run", steps=40, lr=1e-2, resume=True))
    with pytest.raises(UsageError, match="nothing to resume"):
        train(config(cache, tmp_path / "fresh", resume=True))



def test_a_run_saved_before_an_option_existed_resumes_as_its_default(cache, tmp_path):
    run = tmp_path / "run"
    train(config(cache, run, steps=20))
    last = checkpoint_path(run, "last")
    checkpoint = torch.load(last, weights_only=True)
    for newer in ("mode_scorer", "side_tokens", "loss"):  # as a run of an older version saved it
        del checkpoint["train_config"][newer]
    torch.save(checkpoint, last)
    train(config(cache, run, steps=20, resume=True))  # refused before: "other options (mode_scorer None -> False)"
    with pytest.raises(UsageError, match=r"other options \(mode_scorer False -> True\)"):
        train(config(cache, run, steps=20, resume=True, mode_scorer=True))

KILL_9 = """
import contextlib, json, os, signal, sys
from torch.optim.optimizer import register_optimizer_step_pre_hook
import model.checkpoint as checkpoint
import model.train as training

config, kill_at = json.loads(sys.argv[1]), sys.argv[2]
def die():
    os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no flush: as a preempted job dies
if kill_at == "mid-checkpoint":  # the second last.pt: all its bytes written, not yet renamed into place
    atomic_file, saves = checkpoint.atomic_file, []
    @contextlib.contextmanager
    def dying(path):
        with atomic_file(path) as tmp:
            yield tmp
            saves.append(path.name)
            if saves.count("last.pt") == 2:
                die()
    checkpoint.atomic_file = dying
else:  # before optimiser step number `kill_at`
    steps = []
    def count(optimizer, args, kwargs):
        steps.append(None)
        if len(steps) == int(kill_at):
            die()
    register_optimizer_step_pre_hook(count)
training.train(training.TrainConfig(**config))
"""


def _uninterrupted(cache, tmp_path_factory, **changes) -> TrainConfig:
    """A run trained without interruption, dropout on (so that resuming must restore the RNG state too)."""
    whole = config(cache, tmp_path_factory.mktemp("whole") / "run", dropout=0.1, **changes)
    with one_thread():
        train(whole)
    return whole


@pytest.fixture(scope="module")
def uninterrupted(cache, tmp_path_factory) -> TrainConfig:
    return _uninterrupted(cache, tmp_path_factory)


@pytest.mark.parametrize("kill_at", ["a random step", "mid-checkpoint"])
def test_a_run_killed_at_a_random_point_and_resumed_ends_bit_exact_like_an_uninterrupted_one(
        uninterrupted, tmp_path, kill_at):
    _kill_and_resume(uninterrupted, tmp_path, kill_at)


def test_a_run_with_a_mode_scorer_killed_and_resumed_ends_bit_exact_like_an_uninterrupted_one(
        cache, tmp_path_factory, tmp_path):
    scored = _uninterrupted(cache, tmp_path_factory, mode_scorer=True)
    assert any(name.startswith("mode_scorer.") for name in torch.load(checkpoint_path(scored.out, "last"),
                                                                       weights_only=True)["model"])
    _kill_and_resume(scored, tmp_path, "a random step")


def _kill_and_resume(uninterrupted: TrainConfig, tmp_path: Path, kill_at: str) -> None:
    """Kill a run like `uninterrupted` at `kill_at`, resume it, and compare the two bit for bit."""
    # A random step after the first checkpoint (before it there is nothing to resume), or while the
    # second last.pt is written. Only the killed run needs a process of its own.
    interrupted = dataclasses.replace(uninterrupted, out=str(tmp_path / "killed"))
    if kill_at == "mid-checkpoint":
        argument, resumed_from = kill_at, interrupted.eval_every
    else:
        step = random.randint(interrupted.eval_every + 2, interrupted.steps)
        argument, resumed_from = str(step), (step - 1) // interrupted.eval_every * interrupted.eval_every
        kill_at = f"before step {step}"
    killed = run_python(KILL_9, json.dumps(dataclasses.asdict(interrupted)), argument)
    assert killed.returncode == -9, (kill_at, killed.stderr)
    assert torch.load(checkpoint_path(interrupted.out, "last"), weights_only=True)["step"] == resumed_from, kill_at
    with one_thread():
        train(dataclasses.replace(interrupted, resume=True))

    expected = torch.load(checkpoint_path(uninterrupted.out, "last"), weights_only=True)
    actual = torch.load(checkpoint_path(interrupted.out, "last"), weights_only=True)
    assert actual["step"] == expected["step"] == 60
    for name, tensor in expected["model"].items():
        assert torch.equal(actual["model"][name], tensor), (kill_at, name)
    assert metrics(Path(interrupted.out)) == metrics(Path(uninterrupted.out)), kill_at
    assert actual["best"] == expected["best"], kill_at
    assert not [path for path in Path(interrupted.out).rglob("*") if ".tmp-" in path.name], kill_at


def _saved(tmp_path: Path, scaler: torch.amp.GradScaler, world_size: int = 1) -> tuple[Path, dict]:
    """A checkpoint of a tiny network written with `scaler`, by `world_size` ranks; and its train config."""
    model, optimizer = _fresh()
    train_config = {"seed": 3, DATA_FINGERPRINT: "data", "world_size": world_size}
    rng = [{"cpu": torch.get_rng_state()}] * world_size
    path = tmp_path / "last.pt"
    save_checkpoint(checkpoint_state(model, optimizer, scaler, 7, {}, rng, train_config, normalization(), {}), path)
    return path, train_config


def _fresh() -> tuple[MTRVP, torch.optim.Optimizer]:
    model = MTRVP(ModelConfig(image_encoder="vit", embedding_dims=DIMS, **NETWORK), normalization())
    return model, torch.optim.Adam(model.parameters())


@pytest.mark.parametrize("saved_on, resumed_on", [(False, True), (True, False), (True, True)])
def test_a_run_resumes_whether_its_loss_scaler_was_or_is_on(tmp_path, saved_on, resumed_on):
    # A CPU or bf16 run (no scaling) resumed on an fp16 GPU (scaling), and the reverse.
    saved_scaler = torch.amp.GradScaler("cpu", enabled=saved_on, init_scale=1024.0)
    path, train_config = _saved(tmp_path, saved_scaler)
    scaler = torch.amp.GradScaler("cpu", enabled=resumed_on)
    step, _ = resume_from(path, *_fresh(), scaler, train_config, Processes(), torch.device("cpu"))
    assert step == 7
    if resumed_on:
        assert scaler.get_scale() == (1024.0 if saved_on else 65536.0)  # its own, or a fresh one


def test_a_run_resumes_on_another_number_of_processes(tmp_path):
    path, train_config = _saved(tmp_path, torch.amp.GradScaler("cpu", enabled=False), world_size=1)
    two = {**train_config, "world_size": 2}
    saved_state = torch.load(path, weights_only=True)["rng"][0]["cpu"]
    for rank in (0, 1):
        place = Processes(rank=rank, local_rank=rank, world_size=2, local_world_size=2, launched=True)
        resume_from(path, *_fresh(), torch.amp.GradScaler("cpu", enabled=False), two, place, torch.device("cpu"))
        if rank == 0:  # the saved rank 0's stream
            assert torch.equal(torch.get_rng_state(), saved_state)
        else:  # a stream of its own, the same at every resumption
            first = torch.rand(3)
            resume_from(path, *_fresh(), torch.amp.GradScaler("cpu", enabled=False), two, place, torch.device("cpu"))
            assert torch.equal(torch.rand(3), first) and not torch.equal(torch.get_rng_state(), saved_state)
