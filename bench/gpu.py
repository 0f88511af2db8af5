"""The GPU check: what a GPU machine does with each stage, in one run that prints one table and
writes a JSON copy.

    python -m bench.gpu [--quick] [--json gpu_results.json] [--device cuda]    (or: mtrvp bench --gpu)

1. Stage 1 on realistic full-size synthetic frames with the real encoder architectures (random
   ViT-B/16@384, CLIP ViT-B/32, DINOv2-B): frames/s of each encoder and of all three together,
   how busy the GPU was (NVML, when nvidia-ml-py is installed, and the frames/s over what the
   encoders do alone on ready panoramas), the decode workers used; and the three ceilings that
   name the bottleneck: the decode workers alone, the main process moving the workers' panoramas
   to the device with nothing encoding them (the transfer), and the encoders alone.
2. The device's autocast embeddings against CPU float32 ones of the same panoramas: cosine
   similarity per frame, the minimum.
3. Training the paper-size model from a cache: samples/s in one process and under
   `torchrun --nproc_per_node=1` (DDP on NCCL), and a step split into data, forward + backward and
   optimiser.
4. score and submit with a checkpoint trained on the device, on the device and on the CPU: the
   metrics and the submitted trajectories must agree.

Each part's rows are printed, and the JSON copy rewritten, as soon as the part is done, so a run
cut off by its time slot still gives what it measured; `--markdown FILE` writes the table for
docs/benchmarks.md too. The full check stops at once, saying what torch sees, where there is no
working GPU, unless `--device cpu` asks for the CPU; `--quick` (tiny encoders, small frames, a
compact network) runs the same code anywhere in a minute or two, and a test runs it so.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bench.preprocess import realistic_shards
from bench.timing import in_child, report
from bench.train import SIMULATED_DIMS, write_simulated_cache
from common.device import autocast_dtype, check_device_spec, default_device
from common.errors import UsageError
from common.options import option, parse_config
from common.processes import cores_per_rank
from common.progress import progress_bar
from features.dataset import holdout_split, load_split
from features.encoders import EncoderBatches, PretrainedEncoder, load_encoder
from features.manifest import entries
from features.panorama import front_panorama
from features.preprocessing import upload
from features.weights import save_random_checkpoint
from model.network.loss import winner_takes_all_loss
from model.network.mtrvp import MTRVP
from model.score import PREDICTIONS_FILE, ScoreConfig, load_predictions, score
from model.submission import SubmitConfig, read_submission, submit
from model.train import TrainConfig, build_optimizer, cache_normalization, model_config, train
from pipeline.decode import WorkerPool
from pipeline.preprocess import (
    FRAMES_IN_FLIGHT_BATCHES,
    INDEXING_THREADS,
    PreprocessConfig,
    ShardRun,
    preprocess,
    shard_chunks,
)
from pipeline.synth.release import SynthConfig, generate
from wod_e2e.frames import parse_frame
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import read_records

NO_CUDA = "no CUDA device"
DEVICE_ENCODERS = ("vit", "clip", "dino")
BUSY_SAMPLE_SECONDS = 0.1
DEVICE_ALONE_BATCHES = 5
BELOW_CEILING = 0.8  # a stage 1 run this far below the decode and encoder ceilings waits for the main process


@dataclasses.dataclass(frozen=True)
class Sizes:
    """How big each part of the check is."""

    encoders: str  # "base": the default checkpoints' architectures; "tiny"
    shards: int  # stage 1 input shards (the pool must keep going across their ends)
    records_per_shard: int
    distinct_frames: int  # the shards cycle through this many synthetic frames
    image_scale: float  # of the synthetic cameras: 1.0 is the real size
    batch_size: int  # stage 1 encoder batch
    precision_frames: int  # panoramas of the autocast / float32 comparison
    network: dict  # TrainConfig's size fields: the paper's network, or a tiny one
    train_frames: int
    train_batch: int
    train_steps: int
    split_warmup: int  # steps before the step split is timed
    synth: SynthConfig  # the small dataset that score and submit run on
    score_steps: int  # training steps of the run that score and submit read


FULL = Sizes(encoders="base", shards=4, records_per_shard=512, distinct_frames=8, image_scale=1.0, batch_size=64,
             precision_frames=32, network={"size": "paper"}, train_frames=4000, train_batch=64, train_steps=300,
             split_warmup=10,
             synth=SynthConfig(training_sequences=16, val_sequences=8, test_sequences=4, frames_per_sequence=8,
                               training_shards=2, val_shards=1, test_shards=1, image_scale=0.25),
             score_steps=100)
QUICK = Sizes(encoders="tiny", shards=2, records_per_shard=4, distinct_frames=2, image_scale=0.15, batch_size=2,
              precision_frames=4, network=dict(size="compact", d_model=32, n_heads=2, n_layers=1, d_feedforward=64,
                                               d_intent=16, d_decoder=32, decoder_heads=2),
              train_frames=1000, train_batch=16, train_steps=4, split_warmup=1,
              synth=SynthConfig(training_sequences=10, val_sequences=6, test_sequences=4, frames_per_sequence=6,
                                training_shards=2, val_shards=2, test_shards=1, image_scale=0.15),
              score_steps=4)
SCORE_BATCH = 8  # the short run that score and submit read


@dataclasses.dataclass
class GpuBench:
    quick: bool = option(False, "tiny encoders, small frames, a compact network: the same code in a minute or two")
    json: Path = option(Path("gpu_results.json"), "where to write the JSON copy")
    device: str | None = option(None, "cuda or cuda:N (default: cuda when available, else the CPU)")
    workers: int | None = option(None, "stage 1 decode workers (default: the cores available)")
    data: Path | None = option(None, "a WOD-E2E directory for the score and submit part (default: a small "
                                     "synthetic one, made here)", must_exist=True)
    markdown: Path | None = option(None, "also write the table as Markdown to this file (for docs/benchmarks.md)")


class GpuBusy:
    """The GPU's utilisation while the block runs, sampled from NVML (the share of time a kernel was
    running); `fraction` is None off CUDA or without NVML, and `unavailable` then says why."""

    def __init__(self, device: torch.device):
        self.device, self.samples, self.fraction = device, [], None
        self.unavailable = None if device.type == "cuda" else NO_CUDA
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.wait(BUSY_SAMPLE_SECONDS):
            self.samples.append(torch.cuda.utilization(self.device))

    def __enter__(self) -> GpuBusy:
        if self.device.type == "cuda":
            try:
                torch.cuda.utilization(self.device)
            except ModuleNotFoundError:  # pynvml, from nvidia-ml-py (pip install -e '.[bench]')
                self.unavailable = "pip install -e '.[bench]' for nvidia-ml-py"
                return self
            except Exception as error:  # noqa: BLE001 - an NVML that is there but does not load: no figure, no abort
                self.unavailable = f"NVML does not load: {type(error).__name__}: {error}"
                return self
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join()
            self.fraction = statistics.mean(self.samples) / 100 if self.samples else None


def _last_shard_rate(cache: Path) -> float:
    """frames/s of the run's last shard: the stream's steady state, after start-up and warm-up."""
    last = sorted(entries(cache), key=lambda entry: entry["input"]["name"])[-1]
    return last["rows"] / last["seconds"]


def device_alone(encoders: dict[str, PretrainedEncoder], panoramas: np.ndarray, device: torch.device,
                 batches: int) -> dict[str, float]:
    """frames/s of the encoders on a batch already on the device: what the device can do at most."""
    batch = upload(panoramas, device)

    def rate(chosen: list[PretrainedEncoder]) -> float:
        for encoder in chosen:  # warm-up: kernels chosen, memory allocated
            encoder.embed(batch)
        _synchronize(device)
        start = time.perf_counter()
        for _ in range(batches):
            for encoder in chosen:
                encoder.embed(batch)
        _synchronize(device)
        return batches * len(panoramas) / (time.perf_counter() - start)

    rates = {name: rate([encoder]) for name, encoder in encoders.items()}
    rates["all three"] = rate(list(encoders.values()))
    return rates


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def stage1(work: Path, sizes: Sizes, device: torch.device, workers: int | None) -> dict:
    data = work / "frames"
    data.mkdir()
    realistic_shards(data, sizes.records_per_shard, sizes.distinct_frames, sizes.shards, sizes.image_scale)
    checkpoints = {name: str(save_random_checkpoint(name, work / "checkpoints" / name, size=sizes.encoders))
                   for name in DEVICE_ENCODERS}

    def run(encoders: tuple[str, ...]) -> dict:
        cache = work / f"cache-{'-'.join(encoders)}"
        with GpuBusy(device) as busy:
            summary = preprocess(PreprocessConfig(data=data, cache=cache, stages=("images",), encoders=encoders,
                                                  **checkpoints, device=str(device), workers=workers,
                                                  batch_size=sizes.batch_size, force=True), progress=False)
        return {"frames_per_s": _last_shard_rate(cache), "workers": summary["workers"], "gpu_busy_nvml": busy.fraction,
                "nvml_unavailable": busy.unavailable}

    runs = {"decode workers alone": run(("thumbnail",))}  # the thumbnail is computed in the workers
    runs["transfer alone"] = transfer_alone(data, workers, sizes.batch_size, device)
    runs.update({name: run((name,)) for name in DEVICE_ENCODERS})
    runs["all three"] = run(DEVICE_ENCODERS)
    panoramas = np.stack([front_panorama(parse_frame(payload).images)
                          for _, payload in read_records(find_shards(data)[0].path, count=sizes.distinct_frames)])
    panoramas = panoramas[np.arange(sizes.batch_size) % len(panoramas)]
    encoders = {name: load_encoder(name, checkpoints[name], str(device)) for name in DEVICE_ENCODERS}
    alone = device_alone(encoders, panoramas, device, batches=DEVICE_ALONE_BATCHES)
    for name, row in runs.items():
        if name in alone:
            row["device_alone_frames_per_s"] = alone[name]
            row["busy_estimate"] = row["frames_per_s"] / alone[name]  # the encoders' share of the wall time
    return {"encoders": sizes.encoders, "frames": sizes.shards * sizes.records_per_shard, "runs": runs,
            "checkpoints": checkpoints,
            "bottleneck": bottleneck(runs["all three"]["frames_per_s"], runs["decode workers alone"]["frames_per_s"],
                                     runs["transfer alone"]["frames_per_s"], alone["all three"])}


def bottleneck(achieved: float, decode: float, transfer: float, encode: float) -> str:
    """What limits stage 1, from what it achieved with the three encoders and its three ceilings:
    the decode workers alone, the transfer alone (decode workers, then the main process moving
    their panoramas to the device, nothing encoding), the encoders alone on a ready batch. A run
    well below both the decode and the encoders' ceilings waits for neither: the main process."""
    if achieved < BELOW_CEILING * min(decode, encode):
        return "main process / transfer" + ("" if transfer < min(decode, encode) else
                                            " (its ceiling alone is higher: the encoders and the transfer contend)")
    return "decode workers" if decode < encode else "encoders"


class NoEncoder:
    """An encoder that encodes nothing: what the panoramas' way to the device costs alone."""

    dim = 1

    def embed(self, batch: torch.Tensor, grid=None) -> tuple[torch.Tensor, None]:
        return torch.zeros(len(batch), self.dim, device=batch.device), None


def transfer_alone(data: Path, workers: int | None, batch_size: int, device: torch.device) -> dict:
    """frames/s of the decode workers and the main process taking their panoramas (shared memory)
    into batches on the device, as preprocess does (the same stream of every shard's chunks), with
    `NoEncoder` for the encoders; the last shard's rate, as the other runs' (`_last_shard_rate`: its
    frames over the stream's time since the shard before it was done)."""
    workers = cores_per_rank() if workers is None else workers
    runs = [ShardRun(shard=shard, identity=shard.identity(), outputs=[],
                     batches=EncoderBatches({"none": NoEncoder()}, batch_size, device)) for shard in find_shards(data)]
    by_path = {str(run.shard.path): run for run in runs}
    with (WorkerPool(workers) as pool, concurrent.futures.ThreadPoolExecutor(INDEXING_THREADS) as indexing,
          progress_bar(total=0, disable=True) as bar):
        done = time.perf_counter()
        for chunk, result in pool.map(shard_chunks(runs, indexing, False, None, {}, bar),
                                      frames_in_flight=FRAMES_IN_FLIGHT_BATCHES * batch_size):
            run = by_path[chunk.path]
            run.add(result)
            run.chunks_left -= 1
            if run.chunks_left == 0:
                run.batches.flush()
                run.batches.results()  # waits for the device
                now = time.perf_counter()
                seconds, done = now - done, now
    return {"frames_per_s": runs[-1].records / seconds, "workers": workers}


def precision(checkpoints: dict[str, str], panoramas: np.ndarray, device: torch.device) -> dict:
    """Per encoder: cosine similarity per frame of the device's embeddings and the CPU's float32 ones."""
    if device.type != "cuda":
        return {"status": NO_CUDA}
    rows = {"frames": len(panoramas)}
    for name in DEVICE_ENCODERS:
        on_device = load_encoder(name, checkpoints[name], str(device))
        reference = load_encoder(name, checkpoints[name], "cpu").encode(panoramas)  # [N, D] float32
        embeddings = on_device.encode(panoramas)
        norms = np.linalg.norm(embeddings, axis=1) * np.linalg.norm(reference, axis=1)
        cosine = (embeddings * reference).sum(1) / norms
        rows[name] = {"dtype": on_device.metadata["dtype"], "min_cosine": float(cosine.min()),
                      "median_cosine": float(np.median(cosine))}
    return rows


def _train_process(config: TrainConfig) -> dict:
    """The training summary of `torchrun --nproc_per_node=1`: DDP with one process (bench/child.py)."""
    return in_child("train", json.dumps(dataclasses.asdict(config)),
                    launcher=("-m", "torch.distributed.run", "--standalone", "--nproc_per_node=1"))


def step_split(config: TrainConfig, device: torch.device, warmup: int, steps: int) -> dict[str, float]:
    """Milliseconds per step of gathering the batch, forward + backward and the optimiser (clip
    included), on the device's own clock (CUDA events) or the host's."""
    data = load_split(config.cache, config.split, model_config(config).encoders).to(device)
    rows, _ = holdout_split(data, config.holdout, config.seed)
    rows = rows.to(device)
    torch.manual_seed(config.seed)
    network = model_config(config, data)
    model = MTRVP(network, cache_normalization(config.cache, config.split, network, data)).to(device)
    optimizer = build_optimizer(model, config)
    precision = autocast_dtype(device)
    scaler = torch.amp.GradScaler(device.type, enabled=precision == torch.float16)
    clock = _Clock(device)
    totals = np.zeros(3)
    for step in range(warmup + steps):
        first = (step * config.batch_size) % (len(rows) - config.batch_size)
        marks = [clock.mark()]
        batch = data.batch(rows[first:first + config.batch_size])
        marks.append(clock.mark())
        with torch.autocast(device.type, dtype=precision, enabled=precision is not None):
            trajectories, logits = model(batch.past, batch.intent, batch.embeddings)
        loss, _ = winner_takes_all_loss(trajectories, logits, batch.future)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        marks.append(clock.mark())
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        scaler.step(optimizer)
        scaler.update()
        marks.append(clock.mark())
        if step >= warmup:
            totals += clock.intervals(marks)
    return dict(zip(("data_ms", "forward_backward_ms", "optimizer_ms"), (totals / steps).tolist()))


class _Clock:
    """Time marks: CUDA events on the device's stream, or the host's clock."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def mark(self):
        if not self.cuda:
            return time.perf_counter()
        event = torch.cuda.Event(enable_timing=True)
        event.record()
        return event

    def intervals(self, marks: list) -> np.ndarray:
        """Milliseconds between consecutive marks."""
        if not self.cuda:
            return np.diff(marks) * 1e3
        marks[-1].synchronize()
        return np.array([a.elapsed_time(b) for a, b in zip(marks, marks[1:])])


def training(work: Path, sizes: Sizes, device: torch.device) -> dict:
    cache = work / "train-cache"
    write_simulated_cache(cache, sizes.train_frames, {"vit": SIMULATED_DIMS["vit"]})
    config = TrainConfig(cache=str(cache), out="", batch_size=sizes.train_batch, steps=sizes.train_steps,
                         device=str(device), **sizes.network)
    one = train(dataclasses.replace(config, out=str(work / "run-one")))
    ddp = _train_process(dataclasses.replace(config, out=str(work / "run-torchrun")))
    return {"size": sizes.network["size"], "batch_size": sizes.train_batch, "steps": sizes.train_steps,
            "backend": "nccl" if device.type == "cuda" else "gloo",
            "one_process": _training_figures(one), "torchrun_one_process": _training_figures(ddp),
            "step_ms": step_split(config, device, sizes.split_warmup, sizes.train_steps)}


def _training_figures(summary: dict) -> dict:
    return {"samples_per_s": summary["samples_per_second"], "seconds": summary["seconds"],
            "evaluation_share": summary["evaluation_seconds"] / summary["seconds"]}


def _numbers(tree, prefix: str = "") -> dict[str, float]:
    """Every number in a nested dict, by its dotted path."""
    if isinstance(tree, dict):
        return {k: v for key, value in tree.items() for k, v in _numbers(value, f"{prefix}{key}.").items()}
    if isinstance(tree, (int, float)) and not isinstance(tree, bool):
        return {prefix.rstrip("."): float(tree)}
    return {}


def score_and_submit(work: Path, data: Path, sizes: Sizes, device: torch.device, workers: int | None) -> dict:
    """Train a short run on the device, then score and submit it on the device and on the CPU."""
    cache, run = work / "synth-cache", work / "synth-run"
    preprocess(PreprocessConfig(data=data, cache=cache, encoders=("thumbnail",), device=str(device), workers=workers),
               progress=False)
    train(TrainConfig(cache=str(cache), out=str(run), image_encoder="thumbnail", batch_size=SCORE_BATCH,
                      steps=sizes.score_steps, eval_every=sizes.score_steps, device=str(device),
                      **{**sizes.network, "size": "compact"}))
    metrics = {where: score(ScoreConfig(cache=cache, run=run, out=run / f"score-{where}", device=on, report=False))
               for where, on in (("device", str(device)), ("cpu", "cpu"))}
    # The same score in a process that never trained: one setting of the device's arithmetic everywhere
    in_child("score", str(cache), str(run), str(run / "score-fresh"), str(device))
    trained_here = load_predictions(run / "score-device" / PREDICTIONS_FILE)[1]
    fresh = load_predictions(run / "score-fresh" / PREDICTIONS_FILE)[1]
    submitted = {}
    for where, on in (("device", str(device)), ("cpu", "cpu")):
        path = work / f"submission-{where}.tar.gz"
        submit(SubmitConfig(cache=cache, run=run, out=path, method_name="gpu-check", account="check@example.com",
                            device=on))
        submitted[where] = read_submission(path)[:2]  # frame names, trajectories [N, 20, 2]
    device_numbers, cpu_numbers = _numbers(metrics["device"]), _numbers(metrics["cpu"])
    differences = {key: abs(device_numbers[key] - cpu_numbers[key]) for key in cpu_numbers
                   if key in device_numbers and np.isfinite(cpu_numbers[key])}
    worst = max(differences, key=differences.get)
    (names, device_trajectories), (cpu_names, cpu_trajectories) = submitted["device"], submitted["cpu"]
    return {"compared": "CPU against CPU: " + NO_CUDA if device.type != "cuda" else f"{device} against cpu",
            "metrics_compared": len(differences), "max_metric_difference": differences[worst],
            "max_metric_difference_key": worst, "rfs": {k: metrics[k]["rfs"] for k in metrics},
            "max_fresh_process_difference_m": float(np.abs(trained_here - fresh).max()),
            "submission_frames": len(names), "same_submitted_frames": list(names) == list(cpu_names),
            "max_submitted_difference_m": float(np.abs(device_trajectories - cpu_trajectories).max())}


def panoramas_of(data: Path, count: int) -> np.ndarray:
    """[count, S, S, 3]: the front panoramas of the dataset's first `count` val frames."""
    frames = []
    for shard in find_shards(data, ("val",)):
        frames.extend(front_panorama(parse_frame(payload).images) for _, payload in read_records(shard.path))
        if len(frames) >= count:
            break
    return np.stack(frames[:count])


def working_device(config: GpuBench) -> torch.device:
    """The device the check runs on; the full check refuses, at once, a machine where torch sees no
    working GPU (unless --device cpu asks for the CPU), saying what torch sees."""
    if config.device is not None:
        check_device_spec(config.device)
    device = torch.device(config.device or default_device())
    if device.type == "cpu" and config.device != "cpu" and not config.quick:
        build = f"CUDA {torch.version.cuda} build" if torch.version.cuda else "a CPU-only build"
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        raise UsageError(f"the full GPU check needs a working GPU, and torch {torch.__version__} ({build}) sees "
                         f"{torch.cuda.device_count()} CUDA devices"
                         + (f" (CUDA_VISIBLE_DEVICES={visible!r})" if visible is not None else "")
                         + ": give --device cpu to run it on the CPU anyway (its base encoders take tens of "
                           "minutes there), or --quick")
    return device


def run(config: GpuBench) -> dict:
    """Every part of the check; each part's rows printed and the JSON copy (and the Markdown table)
    rewritten as soon as it is done. Returns what was measured."""
    sizes = QUICK if config.quick else FULL
    device = working_device(config)
    started = time.perf_counter()
    results = {"machine": {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else NO_CUDA,
                           "platform": platform.platform(), "cpus": len(os.sched_getaffinity(0)),
                           "torch": torch.__version__, "quick": config.quick}}
    print(f"GPU check on {results['machine']['device']} ({'quick' if config.quick else 'full'})", flush=True)
    rows, printed = [("figure", "value")], 1

    def done(part: str, figures: dict) -> None:
        nonlocal printed
        results[part] = figures
        results["machine"]["seconds"] = time.perf_counter() - started
        rows.extend(SECTION_ROWS[part](figures))
        printed = report(rows, printed, results, config.json, config.markdown, heading(results["machine"]))

    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        data = config.data
        if data is None:
            data = work / "synth"
            generate(data, sizes.synth, progress=False)
        done("stage1", stage1(work, sizes, device, config.workers))
        done("score_submit", score_and_submit(work, data, sizes, device, config.workers))
        done("precision", precision(results["stage1"]["checkpoints"], panoramas_of(data, sizes.precision_frames),
                                    device))
        done("training", training(work, sizes, device))
    print(f"\n{results['machine']['seconds']:.0f} s; JSON copy: {config.json}"
          + (f"; Markdown: {config.markdown}" if config.markdown is not None else ""))
    return results


def heading(machine: dict) -> str:
    """What heads the Markdown table: the machine it ran on."""
    return (f"GPU check on {machine['device']} ({machine['cpus']} CPUs, torch {machine['torch']}, "
            f"{'quick' if machine['quick'] else 'full'}, {machine['seconds']:.0f} s so far)\n\n")


def _share(value: float | None, unavailable: str | None = None) -> str:
    return f"{100 * value:.0f} %" if value is not None else f"n/a ({unavailable or 'not measured'})"


def stage1_rows(stage: dict) -> list[tuple[str, str]]:
    rows = []
    for name, row in stage["runs"].items():
        value = f"{row['frames_per_s']:.1f} frames/s, {row['workers']} decode workers"
        if "busy_estimate" in row:
            value += (f"; the encoders alone {row['device_alone_frames_per_s']:.0f} frames/s, busy "
                      f"{_share(row['busy_estimate'])} of the time; NVML: "
                      f"{_share(row['gpu_busy_nvml'], row['nvml_unavailable'])}")
        rows.append((f"stage 1, {stage['encoders']} {name}", value))
    rows.append(("stage 1 bottleneck", stage["bottleneck"]))
    return rows


def precision_rows(accuracy: dict) -> list[tuple[str, str]]:
    if "status" in accuracy:
        return [("autocast vs CPU float32 embeddings, cosine", accuracy["status"])]
    return [(f"{name} {row['dtype']} vs CPU float32, {accuracy['frames']} panoramas",
             f"cosine min {row['min_cosine']:.5f}, median {row['median_cosine']:.5f}")
            for name, row in accuracy.items() if name in DEVICE_ENCODERS]


def training_rows(trained: dict) -> list[tuple[str, str]]:
    rows = []
    for key, label in (("one_process", "one process"),
                       ("torchrun_one_process", f"torchrun, 1 process, {trained['backend']}")):
        figures = trained[key]
        rows.append((f"training {trained['size']}, batch {trained['batch_size']}, {label}",
                     f"{figures['samples_per_s']:,.0f} samples/s; evaluation and checkpoints "
                     f"{_share(figures['evaluation_share'])} of {figures['seconds']:.0f} s"))
    step = trained["step_ms"]
    rows.append(("training step split", f"data {step['data_ms']:.2f} ms, forward + backward "
                 f"{step['forward_backward_ms']:.2f} ms, optimiser {step['optimizer_ms']:.2f} ms"))
    return rows


def score_submit_rows(checked: dict) -> list[tuple[str, str]]:
    return [(f"score: {checked['compared']}", f"{checked['metrics_compared']} metrics, largest difference "
             f"{checked['max_metric_difference']:.2e} ({checked['max_metric_difference_key']})"),
            ("score in the process that trained, against a fresh process", f"largest prediction difference "
             f"{checked['max_fresh_process_difference_m']:.2e} m"),
            (f"submit: {checked['compared']}", f"{checked['submission_frames']} frames, "
             f"{'the same' if checked['same_submitted_frames'] else 'DIFFERENT'} frames, largest "
             f"waypoint difference {checked['max_submitted_difference_m']:.2e} m")]


SECTION_ROWS = {"stage1": stage1_rows, "score_submit": score_submit_rows, "precision": precision_rows,
                "training": training_rows}


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(GpuBench, argv, "python -m bench.gpu", __doc__)
    try:
        return run(config)
    except UsageError as error:  # one line and status 2, as the command line gives a call that cannot run
        print(f"python -m bench.gpu: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
