"""How much the training loop costs beyond the model: samples/s of `model.train.train` beside the
bare forward + backward + clip + optimiser step on one pre-built batch of the same size, in the same
process, alternated so that both see the same machine load; and the peak memory of loading a
simulated 400 k-frame cache with three encoders into a SplitData.

And what reading the image as grid tokens costs training: samples/s of the training step (a batch
gathered, its tokens too, forward, loss, backward, clip, optimiser step) with `--image-tokens grid`
(6x2 tokens of 768 values, resident on the device) against `embedding`, one thread, timed as
bench/timing.py says (one pinned core, the two interleaved, CPU time, median of paired ratios).

    python -m bench.train [--size compact] [--batch-size 64] [--steps 100] [--repeats 5]
                          [--frames-in-memory 400000] [--device cpu]

The target is loop / bare >= 0.9: batch gathering, the schedule, logging and the progress bar
together cost under 10 %. `--frames-in-memory 0` skips the memory part (it writes ~2 GB to a
temporary directory and takes a minute or two). The grid against the embedding has no target: it
is what the 12 more tokens cost. It runs with `--device cpu` only (CPU time on one pinned core
times a CPU).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from statistics import median

import numpy as np
import torch

from bench.timing import in_child, interleaved, one_core, paired_ratio
from common.device import default_device
from common.options import option, parse_config
from features import manifest, outputs, statistics
from features.dataset import Batch, SplitData, holdout_split, load_split
from features.kinematics import kinematics_table, write_kinematics
from features.store import write_embeddings, write_tokens
from features.token_grid import DEFAULT_TOKEN_GRID, TokenGrid
from model.network.loss import winner_takes_all_loss
from model.network.mtrvp import IMAGE_TOKENS, MTRVP
from model.train import TrainConfig, build_optimizer, cache_normalization, model_config, train
from pipeline.synth.scenarios import SCENARIO_CLUSTERS
from wod_e2e.frames import Frame
from wod_e2e.schema import FUTURE_STEPS, PAST_STEPS, Intent

SEED = 0
THROUGHPUT_FRAMES = 4000  # the demo's size class; the loop's cost per step does not depend on it
# The default checkpoints' embedding sizes (features/encoders.py): ViT-B/16 pooler, CLIP ViT-B/32
# projection, DINOv2-B CLS.
SIMULATED_DIMS = {"vit": 768, "clip": 512, "dino": 768}
WARMUP_STEPS = 30
FRAMES_PER_SHARD = 10_000
SIMULATED_STAMP = "simulated"  # in the simulated shards' names: training_simulated.tfrecord-00000-of-00042
SIMULATED_CLUSTERS = tuple(c for c in SCENARIO_CLUSTERS if c != "Spotlight")  # never in the real val split
FRAMES_PER_SEQUENCE = 200  # 20 s at 10 Hz, as WOD-E2E's sequences


@dataclasses.dataclass
class TrainBench:
    size: str = option("compact", "network size preset, as train's --size")
    variant: str = option("mtrvp", "network variant, as train's --variant")
    batch_size: int = option(64, "training batch")
    steps: int = option(100, "training steps of each run")
    repeats: int = option(5, "pairs of runs, loop and bare step; rounds of the grid against the embedding")
    frames_in_memory: int = option(400_000, "frames of the simulated cache the memory part loads (0: no memory part)")
    device: str = option(default_device(), "cpu, cuda or cuda:N")


def write_simulated_cache(cache: Path, frames: int, dims: dict[str, int], seed: int = SEED,
                          grid: TokenGrid | None = None, shards: int | None = None,
                          split: str = "training", frames_per_sequence: int = FRAMES_PER_SEQUENCE) -> int:
    """A split of `frames` random frames as preprocess leaves one: through the real writers, in
    `shards` shards of as near equal sizes as they split into (default: one per FRAMES_PER_SHARD
    frames) named as the release's, each output with its manifest entry and recorded sums; with
    `grid`, each encoder's random image tokens too (dims[encoder] values a token). The frames of a
    sequence are consecutive; on val, each sequence's middle frame carries three rated trajectories
    (the first sequence none, the second two such frames, as in the release) and a scenario cluster;
    test frames have no future. Returns the number of shards written."""
    rng = np.random.default_rng(seed)
    shards = math.ceil(frames / FRAMES_PER_SHARD) if shards is None else shards
    if not 0 < shards <= frames:  # an empty shard is bad input (the release has none)
        raise ValueError(f"{frames} frames do not fill {shards} shards")
    for shard, rows_of_shard in enumerate(np.array_split(np.arange(frames), shards)):
        first, count = int(rows_of_shard[0]), len(rows_of_shard)
        past = rng.normal(size=(count, PAST_STEPS, 6)).astype(np.float32)
        future = rng.normal(size=(count, FUTURE_STEPS, 3)).astype(np.float32)
        rows = [_simulated_frame(first + i, frames_per_sequence, past[i], None if split == "test" else future[i], split)
                for i in range(count)]
        source = f"{split}_{SIMULATED_STAMP}.tfrecord-{shard:05d}-of-{shards:05d}"
        clusters = ({row.sequence_id: SIMULATED_CLUSTERS[int(row.sequence_id[3:]) % len(SIMULATED_CLUSTERS)]
                     for row in rows} if split == "val" else {})
        table = kinematics_table(rows, list(range(count)), split, source, clusters)
        write_kinematics(cache, source, table)
        _recorded(cache, "kinematics", source, count, statistics.kinematics_sums(table))
        for name, dim in dims.items():
            values = rng.standard_normal((count, dim), dtype=np.float32).astype(np.float16)
            write_embeddings(cache, name, source, split, [f.name for f in rows], values,
                             np.zeros(dim), {"identity": f"bench-{name}", "dimension": dim})
            _recorded(cache, f"images/{name}", source, count, {"embeddings": statistics.Sums.of(values)})
            if grid is not None:
                tokens = rng.standard_normal((count, grid.tokens, dim), dtype=np.float32).astype(np.float16)
                write_tokens(cache, name, source, [f.name for f in rows], tokens, np.zeros((grid.tokens, dim)),
                             {"grid": grid.spec, "dimension": dim, **grid.layout()})
                _recorded(cache, f"tokens/{name}", source, count,
                          {"tokens": statistics.Sums.of(tokens.reshape(count, -1))})
    return shards


def _simulated_frame(row: int, frames_per_sequence: int, past: np.ndarray, future: np.ndarray | None,
                     split: str) -> Frame:
    sequence, index = divmod(row, frames_per_sequence)
    middle = frames_per_sequence // 2
    rated = split == "val" and (index == middle and sequence != 0 or index == middle + 1 and sequence == 1)
    raters = ([np.cumsum(np.full((FUTURE_STEPS + 1, 2), (speed, 0.0), np.float32), axis=0) for speed in (2.0, 2.5, 3.0)]
              if rated else [])
    return Frame(name=f"seq{sequence:06d}-{index:03d}", sequence_id=f"seq{sequence:06d}", frame_index=index,
                 intent=int(Intent.GO_STRAIGHT), past_states=past, future_states=future, rater_trajectories=raters,
                 rater_scores=np.array([9.0, 6.0, 2.0] if rated else [], dtype=np.float32), images={}, _context=None)


def _recorded(cache: Path, stage: str, source: str, rows: int, sums: dict[str, statistics.Sums]) -> None:
    """What preprocess records of an output it made: its manifest entry, then its sums."""
    identity = {"name": source, "size": rows, "mtime_ns": 0}  # the input shard the simulation stands for
    manifest.write_entry(cache, stage, cache / "simulated" / source, identity, {"stage": stage, "simulated": True},
                         outputs.output_path(cache, stage, source), rows, [], 0.0)
    statistics.record(cache, stage, source, sums)


def loop_samples_per_second(config: TrainConfig) -> float:
    return train(config)["samples_per_second"]


@dataclasses.dataclass
class Training:
    """What a training step works on: the split on the device, the training rows in a random
    order, the model and its optimiser."""

    config: TrainConfig
    data: SplitData
    order: torch.Tensor  # [N_train] rows
    model: MTRVP
    optimizer: torch.optim.Optimizer

    @classmethod
    def prepare(cls, config: TrainConfig) -> Training:
        network = model_config(config)
        data = load_split(config.cache, config.split, network.encoders, network.token_encoders)
        train_rows, _ = holdout_split(data, config.holdout, config.seed)
        device = torch.device(config.device)
        data = data.to(device, config.token_placement)
        torch.manual_seed(config.seed)
        network = model_config(config, data)
        model = MTRVP(network, cache_normalization(config.cache, config.split, network, data)).to(device)
        return cls(config, data, train_rows[torch.randperm(len(train_rows))].to(device), model,
                   build_optimizer(model, config))

    def batches(self) -> int:
        return len(self.order) // self.config.batch_size

    def batch(self, i: int) -> Batch:
        """The i-th batch of the order (with the tokens a grid model reads)."""
        network, size = self.model.config, self.config.batch_size
        return self.data.batch(self.order[i * size:(i + 1) * size], network.encoders, network.token_encoders)

    def step(self, batch: Batch) -> None:
        trajectories, logits = self.model(batch.past, batch.intent, batch.embeddings, batch.tokens)
        loss, _ = winner_takes_all_loss(trajectories, logits, batch.future)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()

    def run(self) -> None:
        """`config.steps` steps, each gathering its batch as the loop does; the model trains on
        from call to call."""
        for step in range(self.config.steps):
            self.step(self.batch(step % self.batches()))


def bare_samples_per_second(config: TrainConfig) -> float:
    """The model's own steps on batches gathered beforehand: no gathering, schedule or logging.

    The batches differ as the loop's do (one repeated batch is soon fitted, and its vanishing
    gradients turn into denormal floats that slow a CPU several-fold)."""
    training = Training.prepare(config)
    batches = [training.batch(i) for i in range(training.batches())]
    start = time.perf_counter()
    for step in range(config.steps):
        training.step(batches[step % len(batches)])
    if torch.device(config.device).type == "cuda":
        torch.cuda.synchronize()
    return config.steps * config.batch_size / (time.perf_counter() - start)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """torch on one thread for the block (two threads on one pinned core would spin against each other)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def image_tokens_cost(cache: Path, config: TrainConfig, repeats: int) -> dict:
    """Samples/s of the training step with the embedding and with grid tokens (resident), paired;
    `cache` holds both."""
    cases: dict[str, Callable[[], None]] = {
        kind: Training.prepare(dataclasses.replace(config, cache=str(cache), image_tokens=kind,
                                                   token_placement="device")).run
        for kind in IMAGE_TOKENS}
    with one_core(), one_thread():
        seconds = interleaved(cases, repeats)
    samples = config.steps * config.batch_size
    return {"samples_per_second": {kind: samples / median(values) for kind, values in seconds.items()},
            "ratio": paired_ratio(seconds["embedding"], seconds["grid"]), "grid": DEFAULT_TOKEN_GRID,
            "cpu_seconds": seconds}


def load_memory(frames: int) -> dict:
    """Peak RSS of a process that loads a simulated cache of `frames` frames with three encoders,
    beside the SplitData's own bytes and the peak of a process that only imports the modules (each
    in a fresh process: bench/child.py)."""
    with tempfile.TemporaryDirectory() as cache:
        write_simulated_cache(Path(cache), frames, SIMULATED_DIMS)
        loaded = in_child("load", cache, ",".join(SIMULATED_DIMS))
    return {**loaded, "import_rss": in_child("import")["peak_rss"]}


def run(config: TrainBench) -> dict:
    with tempfile.TemporaryDirectory() as work:
        cache = Path(work) / "cache"
        write_simulated_cache(cache, THROUGHPUT_FRAMES, {"vit": SIMULATED_DIMS["vit"]},
                              grid=TokenGrid.parse(DEFAULT_TOKEN_GRID))
        train_config = TrainConfig(cache=str(cache), out="", size=config.size, variant=config.variant,
                                   batch_size=config.batch_size, steps=config.steps, holdout=0.0,
                                   eval_every=config.steps, device=config.device)
        # Warm up first (thread pools, allocator, kernel selection), outside both measurements.
        bare_samples_per_second(dataclasses.replace(train_config, steps=WARMUP_STEPS))
        # Pairs, back to back: on a shared machine the load changes from one minute to the next, so
        # each ratio compares two runs that saw about the same load.
        loop, bare = [], []
        for repeat in range(config.repeats):
            bare.append(bare_samples_per_second(train_config))
            out = str(Path(work) / f"run{repeat}")
            loop.append(loop_samples_per_second(dataclasses.replace(train_config, out=out)))
        tokens = (image_tokens_cost(cache, train_config, config.repeats) if torch.device(config.device).type == "cpu"
                  else None)
    ratios = [a / b for a, b in zip(loop, bare)]
    result = {"size": config.size, "variant": config.variant, "batch_size": config.batch_size,
              "device": config.device, "threads": torch.get_num_threads(),
              "bare_samples_per_second": max(bare), "loop_samples_per_second": max(loop),
              "ratio": median(ratios), "ratio_of_best": max(loop) / max(bare)}
    print(f"{config.size} {config.variant}, batch {config.batch_size}, {config.device}, {result['threads']} threads, "
          f"{config.repeats} pairs of {config.steps} steps")
    print(f"{'':>28}{'best samples/s':>16}  every run")
    print(f"{'bare step, pre-built batch':>28}{max(bare):>16,.0f}  " + " ".join(f"{v:,.0f}" for v in bare))
    print(f"{'whole training loop':>28}{max(loop):>16,.0f}  " + " ".join(f"{v:,.0f}" for v in loop))
    print(f"{'loop / bare':>28}{result['ratio']:>16.3f}  median of the pairs' ratios "
          f"({' '.join(f'{r:.2f}' for r in ratios)}); best / best {result['ratio_of_best']:.3f}; target >= 0.9")
    if tokens is not None:
        result["image_tokens"] = tokens
        rates = tokens["samples_per_second"]
        print(f"training step, one pinned core, 1 thread, {config.repeats} interleaved rounds of {config.steps} steps:")
        for kind, rate in rates.items():
            print(f"{f'--image-tokens {kind}':>28}{rate:>16,.0f}  CPU s: "
                  + " ".join(f"{v:.2f}" for v in tokens["cpu_seconds"][kind]))
        print(f"{'grid / embedding':>28}{tokens['ratio']:>16.3f}  median of the rounds' ratios "
              f"({tokens['grid']} tokens of {SIMULATED_DIMS['vit']}, resident)")
    if config.frames_in_memory:
        memory = load_memory(config.frames_in_memory)
        result["memory"] = memory
        dims = "+".join(f"{name} {dim}" for name, dim in SIMULATED_DIMS.items())
        print(f"{'SplitData bytes':>28}{memory['nbytes'] / 2**30:>15.2f}G  {memory['frames']:,} frames, "
              f"{dims}: {memory['nbytes'] / memory['frames']:,.0f} B/frame")
        print(f"{'peak RSS while loading':>28}{memory['peak_rss'] / 2**30:>15.2f}G  "
              f"(of which {memory['import_rss'] / 2**30:.2f}G is importing torch, zarr, pyarrow)")
    return result


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(TrainBench, argv, "python -m bench.train", __doc__))


if __name__ == "__main__":
    main()
