"""The offline stages: WOD-E2E shards -> Parquet kinematics (stage 2) and Zarr embeddings (stage 1).

For each input shard, one pass computes whatever of its outputs is missing or stale:

    shard --index_records--> chunks of records --worker processes--> parse_frame
        -> kinematics rows                      (stage 2, never decodes a JPEG)
        -> front_panorama (384x384 RGB)         (stage 1) -> thumbnail feature, in the worker
                                                          --main process, batched--> encoders
    -> CACHE/kinematics/<shard>.parquet, CACHE/features/<encoder>/<shard>/, CACHE/manifest/...

Stage 1 also stores each encoder's image tokens (`--token-grid`), from the forward pass that gives
the embedding, as their own output `tokens/<encoder>` inside the embeddings' group with its own
manifest entry: a cache made without them gains them by running the encoders again and writing
the tokens only. With `--side-cameras` the workers also make each frame's side panorama (SIDE_LEFT |
SIDE_RIGHT), which goes through the encoders in the same batches as the front one, and its tokens,
pooled to as many cells per camera, are the output `side_tokens/<encoder>` beside them; a frame
without the side cameras (a front-only copy) is bad input for that output only. A cache gains them
by one more run, which puts only the side panoramas through the encoders.

A few threads index the shards ahead (one small read per record: slow on network storage), and
every shard's chunks reach the workers as one stream, so the workers do not wait at a shard's end;
at most a bounded window of chunks is in flight (memory does not grow with the shard), and at least
two encoder batches. The workers hand the panoramas over in shared memory (pipeline/decode.py), the
main process copies each batch to the device once for all encoders, and a writer thread waits for
the device and writes each shard's arrays while the main process goes on with the next shard. Each
output is renamed into place when complete and then recorded in the manifest, in shard order, so a
killed run leaves nothing that looks done, and a rerun redoes only what is missing or stale.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from common import atomic
from common.device import PRECISIONS, check_device_spec, native_precision, rank_device
from common.errors import BadInput, UsageError
from common.options import option
from common.processes import cores_per_rank, processes, return_freed_memory
from common.progress import progress_bar
from common.workers import submitted_ahead
from features import manifest, statistics
from features.encoder_names import CHECKPOINT_SPEC, DEFAULT_CHECKPOINTS, ENCODERS, THUMBNAIL_GRID
from features.kinematics import kinematics_table, table_path, write_kinematics
from features.panorama import PANORAMA_SIZE
from features.store import (
    EMBEDDING_DTYPE,
    SIDE_TOKENS_GROUP,
    TOKEN_GROUPS,
    first_shard_group,
    group_path,
    tokens_path,
    write_embeddings,
    write_tokens,
)
from features.token_grid import DEFAULT_TOKEN_GRID, NO_TOKENS, SIDE_CAMERAS, TokenGrid
from pipeline.decode import RECORDS_PER_CHUNK, Chunk, ChunkResult, WorkerPool, skip_entry
from pipeline.lock import cache_lock
from wod_e2e import schema
from wod_e2e.shards import Shard, find_shards, load_clusters, partition
from wod_e2e.tfrecord import FRAMING_BYTES, empty_shard_error, index_records

if TYPE_CHECKING:
    from features.encoders import EncoderBatches

STAGES = ("kinematics", "images")
ON_ERROR = ("fail", "skip")
KINEMATICS_VERSION = 1  # bump when the table's content or schema changes
IMAGES_VERSION = 2  # bump when the panorama or the stored arrays change
TOKENS_VERSION = 1  # bump when the stored tokens change
SIDE_TOKENS_VERSION = 1  # bump when the side panorama or its stored tokens change
INDEXING_THREADS = 8  # shards indexed ahead at once: a small read per record, bound by storage latency
FRAMES_IN_FLIGHT_BATCHES = 2  # records in the workers: at least this many encoder batches
IN_WORKERS = "thumbnail"  # the encoder that the decode workers compute, beside the panorama


@dataclasses.dataclass
class PreprocessConfig:
    data: Path = option(help="directory of WOD-E2E shards and side JSON files (real or synthetic)", must_exist=True)
    cache: Path = option(help="cache directory (created if missing)")
    splits: tuple[str, ...] = option(schema.SPLITS, "splits to process", choices=schema.SPLITS)
    stages: tuple[str, ...] = option(STAGES, "stages to run: kinematics (Parquet), images (Zarr)", choices=STAGES)
    encoders: tuple[str, ...] = option(ENCODERS, "image encoders for the images stage", choices=ENCODERS)
    vit: str | None = option(None, f"vit checkpoint: {CHECKPOINT_SPEC} (default: {DEFAULT_CHECKPOINTS['vit']})")
    clip: str | None = option(None, f"clip checkpoint: {CHECKPOINT_SPEC} (default: {DEFAULT_CHECKPOINTS['clip']})")
    dino: str | None = option(None, f"dino checkpoint: {CHECKPOINT_SPEC} (default: {DEFAULT_CHECKPOINTS['dino']})")
    thumbnail: str | None = option(None, f"thumbnail grid cells per side (default: {THUMBNAIL_GRID})")
    token_grid: str = option(DEFAULT_TOKEN_GRID, "image tokens stored beside each embedding: the patch tokens "
                                                 "average-pooled to COLUMNSxROWS over the panorama (columns a "
                                                 "multiple of the 3 cameras; the thumbnail stores its cells); "
                                                 f"'{NO_TOKENS}': no tokens")
    side_cameras: bool = option(False, "also store each encoder's image tokens of the side cameras: SIDE_LEFT | "
                                       "SIDE_RIGHT stitched as the front panorama is, pooled to as many cells per "
                                       "camera as --token-grid (6x2: 4x2), for `train --side-tokens`; a frame "
                                       "without them (a front-only copy) is bad input for those tokens only")
    device: str | None = option(None, "where encoders run: cpu, cuda (each local rank its GPU) or cuda:N (local "
                                      "rank r on GPU N + r); default: cuda when available")
    precision: str = option("auto", "what the encoders compute in, one for the whole cache so that shards made on "
                                    "any GPU mix: auto (the cache's, else bfloat16 from compute capability 8.0, "
                                    "float16 on older GPUs, float32 on a CPU), bfloat16, float16 or float32",
                            choices=PRECISIONS)
    batch_size: int = option(64, "panoramas per encoder batch")
    workers: int | None = option(None, "processes that read, parse and decode (0: in the main process; "
                                       "default: the cores available to this rank)")
    shard_index: int = option(0, "this task's index in an array job")
    num_shards: int = option(1, "how many tasks of the array job share the input shards")
    on_error: str = option("fail", "bad input: stop with one line (fail) or count it, record it in the manifest "
                                   "and go on (skip)", choices=ON_ERROR)
    force: bool = option(False, "recompute the selected outputs even if they are current")

    @property
    def grid(self) -> TokenGrid | None:
        return None if self.token_grid == NO_TOKENS else TokenGrid.parse(self.token_grid)

    @property
    def side_grid(self) -> TokenGrid | None:
        """The side panorama's grid: as many cells per camera as the front one's."""
        return self.grid.on_cameras(SIDE_CAMERAS) if self.side_cameras and self.grid is not None else None

    def validate(self) -> None:
        """Refuse, before any work, a config that cannot run as asked (UsageError: one line, exit 2)."""
        unknown = [s for s in self.stages if s not in STAGES]
        if unknown:
            raise UsageError(f"unknown stage {unknown[0]!r}: choose from {', '.join(STAGES)}")
        if self.on_error not in ON_ERROR:
            raise UsageError(f"--on-error must be one of {', '.join(ON_ERROR)}")
        if Path(self.cache).exists() and not Path(self.cache).is_dir():
            raise UsageError(f"--cache {self.cache} is a file, not a directory")
        if self.batch_size < 1:
            raise UsageError(f"--batch-size must be at least 1, got {self.batch_size}")
        if self.workers is not None and self.workers < 0:
            raise UsageError(f"--workers must be 0 (in the main process) or more, got {self.workers}")
        if self.device is not None:
            check_device_spec(self.device)
        if self.side_cameras and self.grid is None:
            raise UsageError(f"--side-cameras stores tokens on the --token-grid's cells per camera: give a grid, "
                             f"not --token-grid {NO_TOKENS}")

    def checkpoints(self) -> dict[str, str]:
        """encoder -> the checkpoint asked for, for the encoders given one."""
        return {name: getattr(self, name) for name in ENCODERS if getattr(self, name) is not None}


@dataclasses.dataclass
class _Output:
    """One output of one shard that this run must (re)compute."""

    stage: str  # "kinematics", "images/<encoder>", "tokens/<encoder>" or "side_tokens/<encoder>"
    path: Path
    config: dict

    @property
    def kind(self) -> str:
        """"kinematics", "images", "tokens" or "side_tokens"."""
        return self.stage.split("/", 1)[0]

    @property
    def encoder(self) -> str | None:
        """The encoder of an images or tokens output."""
        return self.stage.split("/", 1)[1] if "/" in self.stage else None


@dataclasses.dataclass
class StageTally:
    """What one stage (kinematics, or one encoder's images) wrote in this run."""

    outputs: int = 0
    rows: int = 0
    skipped: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    lost_frames: int = 0  # frames of the input missing from the outputs because of the skips
    lost_frames_known: bool = True  # False when damage hid how many records a span held (then: at least)
    lost_bytes: int = 0  # bytes of the input that could not be read


def _plan(shard: Shard, config: PreprocessConfig, encoders: dict,
          clusters_hash: str | None) -> tuple[list[_Output], list[dict]]:
    """The outputs of `shard` that are missing, stale, or forced; and the manifest entries of the
    others, which are current."""
    identity = shard.identity()
    wanted = []
    if "kinematics" in config.stages:
        wanted.append(_Output("kinematics", table_path(config.cache, shard.name), {
            "stage": "kinematics", "version": KINEMATICS_VERSION,
            "clusters": clusters_hash if shard.split == "val" else None}))
    if "images" in config.stages:
        for name, encoder in encoders.items():
            wanted.append(_Output(f"images/{name}", group_path(config.cache, name, shard.name), {
                "stage": "images", "version": IMAGES_VERSION, "panorama_size": PANORAMA_SIZE,
                "encoder": encoder.identity}))
            if config.grid is not None:
                wanted.append(_Output(f"tokens/{name}", tokens_path(config.cache, name, shard.name), {
                    "stage": "tokens", "version": TOKENS_VERSION, "panorama_size": PANORAMA_SIZE,
                    "encoder": encoder.identity, "layout": encoder.token_layout(config.grid)}))
            if config.side_grid is not None:
                wanted.append(_Output(f"side_tokens/{name}", tokens_path(config.cache, name, shard.name,
                                                                         SIDE_TOKENS_GROUP), {
                    "stage": "side_tokens", "version": SIDE_TOKENS_VERSION, "panorama_size": PANORAMA_SIZE,
                    "encoder": encoder.identity, "layout": encoder.token_layout(config.side_grid)}))
    current = {o.stage: manifest.current_entry(config.cache, o.stage, identity, o.config, o.path)
               for o in wanted if not config.force}
    # Rewriting an embeddings group removes the tokens inside it: they are rewritten too.
    rewritten = {o.encoder for o in wanted if o.kind == "images" and current.get(o.stage) is None}
    for o in wanted:
        if o.kind in TOKEN_GROUPS and o.encoder in rewritten:
            current[o.stage] = None
    return [o for o in wanted if current.get(o.stage) is None], [e for e in current.values() if e is not None]


@dataclasses.dataclass
class ShardRun:
    """One shard's outputs in the making: its chunks go to the workers in one stream with the other
    shards', its results gather here, and it is committed when the last of them is back."""

    shard: Shard
    identity: dict  # the input's identity when the run planned it
    outputs: list[_Output]
    batches: EncoderBatches | None  # the encoders that run in this process, if any output needs them
    records: int = 0
    index_errors: list[BadInput] = dataclasses.field(default_factory=list)  # damage between its records
    chunks_left: int = 0
    tables: list = dataclasses.field(default_factory=list)
    names: list[str] = dataclasses.field(default_factory=list)
    thumbnails: list[np.ndarray] = dataclasses.field(default_factory=list)
    skipped_kinematics: list[dict] = dataclasses.field(default_factory=list)
    skipped_images: list[dict] = dataclasses.field(default_factory=list)
    with_sides: list[np.ndarray] = dataclasses.field(default_factory=list)  # [n] bool a chunk, with side outputs
    side_thumbnails: list[np.ndarray] = dataclasses.field(default_factory=list)
    skipped_sides: list[dict] = dataclasses.field(default_factory=list)  # frames without their side cameras

    @property
    def kinematics_output(self) -> _Output | None:
        return next((o for o in self.outputs if o.stage == "kinematics"), None)

    @property
    def image_outputs(self) -> dict[str, _Output]:
        return {o.encoder: o for o in self.outputs if o.kind == "images"}

    @property
    def token_outputs(self) -> dict[str, _Output]:
        return {o.encoder: o for o in self.outputs if o.kind == "tokens"}

    @property
    def side_outputs(self) -> dict[str, _Output]:
        return {o.encoder: o for o in self.outputs if o.kind == "side_tokens"}

    @property
    def encoders_needed(self) -> set[str]:
        """The encoders whose embeddings or tokens of the front panorama this shard writes."""
        return set(self.image_outputs) | set(self.token_outputs)

    @property
    def side_panoramas(self) -> bool:
        """Whether the workers hand over the side panoramas: an encoder of this process wants them
        (the thumbnail's side cells are made in the workers)."""
        return self.batches is not None and bool(self.batches.side_grids)

    def release(self) -> None:
        """Drop what the shard's outputs were made of (host and device), once they are committed."""
        self.tables, self.names, self.thumbnails = [], [], []
        self.skipped_kinematics, self.skipped_images = [], []
        self.with_sides, self.side_thumbnails, self.skipped_sides = [], [], []
        self.batches = None

    def add(self, result: ChunkResult) -> None:
        if result.kinematics is not None:
            self.tables.append(result.kinematics)
        self.names.extend(result.frame_names)
        if result.panoramas is not None:
            self.batches.add(result.panoramas, result.side_panoramas, result.with_sides)
        if result.thumbnails is not None:
            self.thumbnails.append(result.thumbnails)
        self.skipped_kinematics.extend(result.skipped_kinematics)
        self.skipped_images.extend(result.skipped_images)
        if result.with_sides is not None:
            self.with_sides.append(result.with_sides)
            self.skipped_sides.extend(result.skipped_sides)
        if result.side_thumbnails is not None:
            self.side_thumbnails.append(result.side_thumbnails)


def _encoder_batches(outputs: list[_Output], encoders: dict, batch_size: int, device,
                     grid: TokenGrid | None, side_grid: TokenGrid | None) -> EncoderBatches | None:
    """The batches of the encoders that run in this process (all but IN_WORKERS), for the shard's
    outputs that need them; with the grid for those whose tokens it writes, the side grid for those
    whose side tokens, and the front panoramas through those whose embeddings or tokens it writes."""
    names = {o.encoder for o in outputs if o.encoder is not None}
    in_process = {name: encoders[name] for name in sorted(names) if name != IN_WORKERS}
    if not in_process:
        return None
    from features.encoders import EncoderBatches  # loaded with the encoders already

    tokens = {o.encoder for o in outputs if o.kind == "tokens"}
    sides = {o.encoder for o in outputs if o.kind == "side_tokens"}
    front = {o.encoder for o in outputs if o.kind in ("images", "tokens")}
    return EncoderBatches(in_process, batch_size, device, {name: grid for name in tokens if name in in_process},
                          {name: side_grid for name in sides if name in in_process}, front & set(in_process))


def _index(path: Path) -> tuple[list[tuple[int, int, int]], list[BadInput]]:
    """The shard's intact records (index, offset, length), and the damage found between them: the
    index reads on after a damaged record, so that a skipping run loses only the damaged bytes."""
    if path.stat().st_size == 0:
        return [], [empty_shard_error(path)]
    errors = []
    return list(index_records(path, on_bad=errors.append)), errors


def _contiguous_runs(records: list[tuple[int, int, int]]) -> list[list[tuple[int, int, int]]]:
    """The records in runs of at most RECORDS_PER_CHUNK with no damaged bytes between them (a worker
    reads a run by following the lengths from its first record); one empty run if there are none."""
    runs = [[]]
    for record in records:
        last = runs[-1][-1] if runs[-1] else None
        if last is not None and (len(runs[-1]) == RECORDS_PER_CHUNK or last[1] + last[2] + FRAMING_BYTES != record[1]):
            runs.append([])
        runs[-1].append(record)
    return runs


def shard_chunks(runs: list[ShardRun], indexing: concurrent.futures.Executor, skip: bool,
                 thumbnail_grid: int | None, clusters: dict, bar: tqdm) -> Iterator[Chunk]:
    """Every shard's chunks, in order, as one stream; a shard without records gets one empty chunk,
    so that it is committed in its turn like the others. The shards are indexed INDEXING_THREADS
    ahead of the stream (each index is dropped once its chunks are made): never all of them.
    `skip`: bad input is recorded and skipped (--on-error skip)."""
    indexed = submitted_ahead(runs, lambda run: indexing.submit(_index, run.shard.path), INDEXING_THREADS)
    for run, (records, run.index_errors) in indexed:
        if run.index_errors and not skip:
            records = []  # the shard fails when committed, after the shards before it are
        run.records = len(records)
        bar.total = (bar.total or 0) + len(records)
        bar.refresh()
        shard, images, sides = run.shard, run.encoders_needed, run.side_outputs
        chunks = [Chunk(path=str(shard.path), split=shard.split, start_index=part[0][0] if part else 0,
                        offsets=[offset for _, offset, _ in part],
                        kinematics=run.kinematics_output is not None, panoramas=run.batches is not None,
                        thumbnail_grid=thumbnail_grid if IN_WORKERS in images else None,
                        clusters=clusters if shard.split == "val" else {}, skip=skip,
                        side_panoramas=run.side_panoramas,
                        side_thumbnail_grid=thumbnail_grid if IN_WORKERS in sides else None)
                  for part in _contiguous_runs(records)]
        run.chunks_left = len(chunks)
        yield from chunks


def _process_shards(plans: list[tuple[Shard, list[_Output]]], config: PreprocessConfig, encoders: dict,
                    device, blanks: dict, clusters: dict, workers: WorkerPool, bar: tqdm,
                    tallies: dict[str, StageTally]) -> int:
    """Compute and commit every planned shard's outputs; returns the number of records read.

    The shards are indexed ahead by a few threads, and their chunks reach the workers as one
    stream, so the workers never wait at a shard's end and at least two encoder batches of
    records are in flight."""
    thumbnail = encoders.get(IN_WORKERS)
    runs = [ShardRun(shard=shard, identity=shard.identity(), outputs=outputs,
                     batches=_encoder_batches(outputs, encoders, config.batch_size, device, config.grid,
                                              config.side_grid))
            for shard, outputs in plans]
    by_path = {str(run.shard.path): run for run in runs}
    frames = 0
    indexing = concurrent.futures.ThreadPoolExecutor(min(INDEXING_THREADS, len(runs)))
    try:
        stream = shard_chunks(runs, indexing, config.on_error == "skip", thumbnail.grid if thumbnail else None,
                              clusters, bar)
        committed = time.perf_counter()
        with _Writer() as writer:
            sides = any(run.side_panoramas for run in runs)  # the shared-memory blocks take them too
            for chunk, result in workers.map(stream, frames_in_flight=FRAMES_IN_FLIGHT_BATCHES * config.batch_size,
                                             panoramas_per_record=1 + sides):
                run = by_path[chunk.path]
                run.add(result)
                bar.update(len(chunk.offsets))
                run.chunks_left -= 1
                if run.chunks_left == 0:
                    bar.set_postfix_str(run.shard.name)
                    if run.batches is not None:
                        run.batches.flush()  # the shard's last batch to the encoders, from this thread
                    writer.commit(run, config, encoders, blanks, tallies, time.perf_counter() - committed)
                    frames += run.records
                    committed = time.perf_counter()
    finally:
        indexing.shutdown(wait=False, cancel_futures=True)
    return frames


class _Writer:
    """The shards' commits, in shard order, in a thread of their own, so that the main process goes
    on feeding the encoders while a shard's outputs wait for the device and reach the disk. One
    commit at a time waits to start: at most two shards' results are held. A commit's error stops
    the run when the next shard is handed over, or when the stream ends. A context manager."""

    def __init__(self):
        self.thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="commit")
        self.pending: concurrent.futures.Future | None = None

    def commit(self, run: ShardRun, *args) -> None:
        """`_commit(run, *args)`, then the shard's results released, after the shard before it."""
        self.wait()
        self.pending = self.thread.submit(_commit_and_release, run, *args)

    def wait(self) -> None:
        if self.pending is not None:
            pending, self.pending = self.pending, None
            pending.result()

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc_info) -> None:
        try:
            self.wait()  # the last shard's commit (on an error too: finished outputs are kept)
        finally:
            self.thread.shutdown()


def _commit_and_release(run: ShardRun, *args) -> None:
    _commit(run, *args)
    run.release()
    return_freed_memory()


def _commit(run: ShardRun, config: PreprocessConfig, encoders: dict, blanks: dict,
            tallies: dict[str, StageTally], seconds: float) -> None:
    """Write the shard's outputs and their manifest entries (`seconds`: the stream's time since the
    previous shard's commit)."""
    if run.index_errors:
        if config.on_error != "skip":
            raise run.index_errors[0]
        damage = [skip_entry(error) for error in run.index_errors]  # the records around it were read
        run.skipped_kinematics = sorted(run.skipped_kinematics + damage, key=lambda s: s["offset"])
        run.skipped_images = sorted(run.skipped_images + damage, key=lambda s: s["offset"])
    shard, output = run.shard, run.kinematics_output
    if output is not None:
        table = pa.concat_tables(run.tables) if run.tables else kinematics_table([], [], shard.split, shard.name, {})
        write_kinematics(config.cache, shard.name, table)
        manifest.write_entry(config.cache, "kinematics", shard.path, run.identity, output.config, output.path,
                             table.num_rows, run.skipped_kinematics, seconds)
        statistics.record(config.cache, "kinematics", shard.name, statistics.kinematics_sums(table))
        _count(tallies["kinematics"], table.num_rows, run.skipped_kinematics)
    # waits for the device
    embeddings, tokens, side_tokens = run.batches.results() if run.batches is not None else ({}, {}, {})
    if IN_WORKERS in run.encoders_needed:
        embeddings[IN_WORKERS] = (np.concatenate(run.thumbnails) if run.thumbnails
                                  else np.zeros((0, encoders[IN_WORKERS].dim), np.float32))
        tokens[IN_WORKERS] = encoders[IN_WORKERS].cells(embeddings[IN_WORKERS])
    if IN_WORKERS in run.side_outputs:
        side_tokens[IN_WORKERS] = encoders[IN_WORKERS].cells(
            np.concatenate(run.side_thumbnails) if run.side_thumbnails
            else np.zeros((0, encoders[IN_WORKERS].dim), np.float32))
    for name, output in run.image_outputs.items():
        write_embeddings(config.cache, name, shard.name, shard.split, run.names, embeddings[name], blanks[name][0],
                         encoders[name].metadata | {"identity": encoders[name].identity})
        _recorded(config, run, output, "embeddings", embeddings[name], run.skipped_images, seconds, tallies)
    for name, output in run.token_outputs.items():
        write_tokens(config.cache, name, shard.name, run.names, tokens[name], blanks[name][1],
                     output.config["layout"])
        _recorded(config, run, output, "tokens", tokens[name], run.skipped_images, seconds, tallies)
    if run.side_outputs:
        _commit_side_tokens(run, config, side_tokens, blanks, tallies, seconds)


def _commit_side_tokens(run: ShardRun, config: PreprocessConfig, side_tokens: dict[str, np.ndarray],
                        blanks: dict, tallies: dict[str, StageTally], seconds: float) -> None:
    """Write the shard's side tokens, a row per frame of its embeddings group: the M frames that had
    their side cameras [M, T', C] in their rows, the blank panorama's in the others (`present`)."""
    shard = run.shard
    present = np.concatenate(run.with_sides) if run.with_sides else np.zeros(0, dtype=bool)  # [N]
    skipped = sorted(run.skipped_images + run.skipped_sides, key=lambda s: s["offset"])
    for name, output in run.side_outputs.items():
        blank = np.asarray(blanks[name][2], dtype=EMBEDDING_DTYPE)  # [T', C]
        stored = np.repeat(blank[None], len(run.names), axis=0)  # [N, T', C]
        stored[present] = side_tokens[name]
        write_tokens(config.cache, name, shard.name, run.names, stored, blank, output.config["layout"],
                     SIDE_TOKENS_GROUP, present)
        _recorded(config, run, output, "tokens", side_tokens[name], skipped, seconds, tallies)


def _recorded(config: PreprocessConfig, run: ShardRun, output, field: str, written: np.ndarray, skipped: list[dict],
              seconds: float, tallies: dict[str, StageTally]) -> None:
    """What a shard's output leaves beside its arrays, once they are written: its manifest entry, the
    sums of the `written` rows [M, ...] (as the cache holds them) under `field` for the statistics, and
    its tally."""
    written = np.asarray(written, dtype=EMBEDDING_DTYPE)
    rows = written.reshape(len(written), int(np.prod(written.shape[1:])))  # [M, D], M may be 0
    manifest.write_entry(config.cache, output.stage, run.shard.path, run.identity, output.config, output.path,
                         len(rows), skipped, seconds)
    statistics.record(config.cache, output.stage, run.shard.name, {field: statistics.Sums.of(rows)})
    _count(tallies[output.stage], len(rows), skipped)


def _precision(config: PreprocessConfig, device, writable: bool) -> str:
    """The cache's one precision (manifest.cache_precision). A cache made before it was recorded
    keeps the one its embeddings were made in (its first group of each encoder says), rather than
    make them again in another."""
    def native() -> str:
        made = {group.attrs.get("dtype") for name in config.encoders if name != IN_WORKERS
                for group in [first_shard_group(config.cache, name)] if group is not None} - {None}
        return made.pop() if len(made) == 1 else native_precision(device)
    return manifest.cache_precision(config.cache, config.precision, native, writable)


def _recordable(encoder: str, spec: str) -> str:
    """A checkpoint SPEC as the cache records it: a directory by its absolute path, so that a rerun
    from anywhere finds it (the thumbnail's SPEC is its grid size)."""
    return str(Path(spec).resolve()) if encoder != "thumbnail" and Path(spec).is_dir() else spec


def _count(tally: StageTally, rows: int, skipped: list[dict]) -> None:
    tally.outputs += 1
    tally.rows += rows
    tally.skipped.update(s["reason"] for s in skipped)
    tally.lost_frames += sum(s["lost_records"] or 1 for s in skipped)
    tally.lost_frames_known &= all(s["lost_records"] is not None for s in skipped)
    tally.lost_bytes += sum(s["lost_bytes"] for s in skipped)


def _refuse_accepted_skips(entries: list[dict], cache: Path) -> None:
    """Fail when outputs that this run counts as done were made by skipping bad input: a default run
    must not pass over them in silence. --on-error skip accepts them."""
    skipping = sorted({e["input"]["name"] for e in entries if e["skipped"]})
    if not skipping:
        return
    lost = StageTally()
    for entry in entries:
        _count(lost, 0, entry["skipped"])
    raise BadInput("skipped input", f"outputs in {cache} of {len(skipping)} shards were made with --on-error skip "
                   f"and lack {'' if lost.lost_frames_known else 'at least '}{lost.lost_frames} frames of bad "
                   f"input: {', '.join(skipping)} (listed in {cache / manifest.MANIFEST_DIR}); rerun with "
                   f"--on-error skip to accept them, or replace those shards")


def preprocess(config: PreprocessConfig, progress: bool = True) -> dict:
    """Run the requested stages over this task's share of the shards; returns a summary."""
    config.validate()
    place = processes()
    part = (config.shard_index * place.world_size + place.rank, config.num_shards * place.world_size)
    shards = partition(find_shards(config.data, config.splits), *part)
    every_shard = find_shards(config.data)  # the directory's identity: the same for every task of a job
    clusters = load_clusters(config.data)
    clusters_hash = manifest.config_hash(clusters) if clusters else None
    started = time.perf_counter()

    with cache_lock(config.cache, part):
        writable = os.access(config.cache, os.W_OK)  # a read-only cache is fine when it is up to date
        data = manifest.join_data(config.cache, config.data, {s.name: s.identity()["size"] for s in every_shard})
        if writable:
            atomic.remove_stale(config.cache)
            if data != manifest.read_data(config.cache):
                manifest.write_data(config.cache, data)
        encoders, device, reused = {}, None, {}
        if "images" in config.stages:
            # Imported here: torch and transformers take seconds that the kinematics stage never needs.
            from features.encoders import load_encoder

            device = rank_device(config.device, place)
            precision = _precision(config, device, writable)
            backbones = Path(config.cache) / "backbones"
            recorded = manifest.read_checkpoints(config.cache)
            reused = {name: recorded[name] for name in config.encoders
                      if name in recorded and name not in config.checkpoints()}
            specs = {name: _recordable(name, spec) for name, spec in config.checkpoints().items()
                     if name in config.encoders} | reused
            encoders = {name: load_encoder(name, specs.get(name), device, backbones, precision)
                        for name in config.encoders}
            if writable and recorded | specs != recorded:
                manifest.write_checkpoints(config.cache, recorded | specs)
        plans = [(shard, *_plan(shard, config, encoders, clusters_hash)) for shard in shards]
        if config.on_error != "skip":
            _refuse_accepted_skips([entry for _, _, entries in plans for entry in entries], Path(config.cache))
        plans = [(shard, outputs) for shard, outputs, _ in plans if outputs]
        if plans and not writable:
            raise UsageError(f"cache {config.cache} is read-only here, and {sum(len(o) for _, o in plans)} outputs "
                             f"of {len(plans)} shards need writing: give a --cache this process can write")
        per_encoder = 1 + (config.grid is not None) + (config.side_grid is not None)  # embeddings, tokens, sides
        up_to_date = (len(shards) * (("kinematics" in config.stages) + per_encoder * len(encoders))
                      - sum(len(o) for _, o in plans))
        tallies = collections.defaultdict(StageTally)
        frames_read, processing_seconds = 0, 0.0
        workers = config.workers if config.workers is not None else cores_per_rank(place)
        if plans:
            # encoder -> (the blank panorama's embedding, and its tokens and side tokens when those are stored)
            blanks = {name: (encoder.blank_embedding(),
                             None if config.grid is None else encoder.blank_tokens(config.grid),
                             None if config.side_grid is None else encoder.blank_tokens(config.side_grid))
                      for name, encoder in encoders.items()}
            processing = time.perf_counter()
            with (WorkerPool(workers) as pool,
                  progress_bar(total=0, unit="frame", desc="preprocess", disable=not progress) as bar):
                frames_read = _process_shards(plans, config, encoders, device, blanks, clusters, pool, bar, tallies)
            processing_seconds = time.perf_counter() - processing
    return {"shards": len(shards), "part": part, "outputs_up_to_date": up_to_date,
            "outputs_written": sum(len(o) for _, o in plans), "frames_read": frames_read,
            "seconds": time.perf_counter() - started, "workers": workers, "device": str(device),
            "frames_per_second": frames_read / processing_seconds if processing_seconds else 0.0,
            "checkpoints_from_cache": reused,
            "stages": {stage: dataclasses.asdict(t) | {"skipped": dict(t.skipped)} for stage, t in tallies.items()}}


def format_summary(summary: dict) -> str:
    """The lines a user reads at the end of a run."""
    reused = summary["checkpoints_from_cache"]
    note = (f"\n  checkpoints as recorded in the cache: {', '.join(f'{n} {s}' for n, s in reused.items())} "
            f"(give --{'/--'.join(reused)} to change)" if reused else "")
    if not summary["outputs_written"]:
        return (f"preprocess: nothing to do: all {summary['outputs_up_to_date']} outputs of "
                f"{summary['shards']} shards are up to date{note}")
    lines = [f"preprocess: wrote {summary['outputs_written']} outputs ({summary['outputs_up_to_date']} "
             f"already up to date) from {summary['shards']} shards: {summary['frames_read']} frames "
             f"in {summary['seconds']:.1f} s ({summary['frames_per_second']:.1f} frames/s once loaded, "
             f"{summary['workers']} decode workers)"]
    width = max([18, *map(len, summary["stages"])])  # side_tokens/thumbnail is longer than the others
    for stage, tally in summary["stages"].items():
        skipped = ", ".join(f"{n} {reason}" for reason, n in tally["skipped"].items()) or "none"
        if tally["lost_frames"]:
            skipped += (f" ({'at least ' if not tally['lost_frames_known'] else ''}{tally['lost_frames']} "
                        f"frames lost, {tally['lost_bytes']} bytes unreadable)")
        lines.append(f"  {stage:<{width}} {tally['rows']:>8} frames in {tally['outputs']} outputs, skipped: {skipped}")
    return "\n".join(lines) + note


CONFIGS = (PreprocessConfig,)  # `mtrvp preprocess` (cli.py): its options, the fields of these


def command(config: PreprocessConfig, progress: bool) -> None:
    print(format_summary(preprocess(config, progress=progress)))
