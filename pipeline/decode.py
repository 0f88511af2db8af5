"""The workers of the preprocess stages: a run of records in; kinematics rows, panoramas and
thumbnail features out.

Kept apart from the stage runner so that a worker process imports only what it uses (no torch, no
transformers): with the spawn start method each worker imports this module afresh.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
import pyarrow as pa

from common.errors import BadInput
from common.workers import process_pool
from features.kinematics import kinematics_table
from features.panorama import PANORAMA_SIZE, front_panorama
from features.thumbnail import thumbnail_embeddings
from wod_e2e.frames import parse_frame
from wod_e2e.tfrecord import read_records

RECORDS_PER_CHUNK = 16  # a worker's unit of work: ~37 MB of real frames
CHUNKS_IN_FLIGHT_PER_WORKER = 2


@dataclasses.dataclass
class Chunk:
    """A contiguous run of records of one shard, and what to make of them."""

    path: str
    split: str
    start_index: int  # the record index of offsets[0]
    offsets: list[int]  # byte offsets of contiguous records, from `index_records`
    kinematics: bool  # make kinematics rows
    panoramas: bool  # return the front panoramas (for the encoders in the main process)
    thumbnail_grid: int | None  # compute the thumbnail feature of each panorama on this grid
    clusters: dict[str, str]  # sequence id -> scenario cluster (val only)
    skip: bool  # record bad input and go on, instead of raising


@dataclasses.dataclass
class ChunkResult:
    kinematics: pa.Table | None
    frame_names: list[str]  # the frames that have a panorama, in order
    panoramas: np.ndarray | None  # [n, S, S, 3] uint8 RGB
    thumbnails: np.ndarray | None  # [n, grid * grid * 3] float32
    skipped_kinematics: list[dict]
    skipped_images: list[dict]


def skip_entry(error: BadInput) -> dict:
    """How a skipped record or frame is recorded in the manifest: `lost_records` frames are missing
    from the output because of it (None: at least one, how many the damage does not tell), and
    `lost_bytes` of the shard could not be read."""
    return {"record": error.record, "offset": error.offset, "frame": error.frame,
            "reason": error.reason, "detail": str(error),
            "lost_records": error.lost_records if error.lost_bytes is not None else 1,
            "lost_bytes": error.lost_bytes or 0}


def read_chunk(chunk: Chunk) -> ChunkResult:
    """Parse the chunk's records into kinematics rows and/or panoramas; bad input is raised, or
    recorded and skipped (a frame that does not parse is skipped by both stages, a frame whose
    camera JPEG does not decode only by the images stage)."""
    skipped_kinematics, skipped_images = [], []
    images = chunk.panoramas or chunk.thumbnail_grid is not None

    def bad(error: BadInput, for_kinematics: bool = True) -> None:
        if not chunk.skip:
            raise error
        if for_kinematics and chunk.kinematics:
            skipped_kinematics.append(skip_entry(error))
        if images:
            skipped_images.append(skip_entry(error))

    record_index = {offset: chunk.start_index + k for k, offset in enumerate(chunk.offsets)}
    frames, frame_offsets, names, panoramas = [], [], [], []
    records = (read_records(chunk.path, on_bad=bad, start_offset=chunk.offsets[0],
                            start_index=chunk.start_index, count=len(chunk.offsets)) if chunk.offsets else ())
    for offset, payload in records:
        location = dict(file=chunk.path, record=record_index[offset], offset=offset)
        try:
            frame = parse_frame(payload, images=images)
        except BadInput as error:
            bad(error.located(**location))
            continue
        if images:
            try:
                panoramas.append(front_panorama(frame.images, PANORAMA_SIZE))
                names.append(frame.name)
            except BadInput as error:
                bad(error.located(**location, frame=frame.name), for_kinematics=False)
        if chunk.kinematics:
            # Without its images the frame no longer holds the record's payload (megabytes of JPEGs):
            # the reader can reuse that memory for the next record instead of faulting in fresh pages.
            frames.append(dataclasses.replace(frame, images={}) if images else frame)
            frame_offsets.append(offset)
    return ChunkResult(
        kinematics=(kinematics_table(frames, frame_offsets, chunk.split, Path(chunk.path).name, chunk.clusters)
                    if chunk.kinematics else None),
        frame_names=names,
        panoramas=np.stack(panoramas) if panoramas and chunk.panoramas else None,
        thumbnails=(thumbnail_embeddings(panoramas, chunk.thumbnail_grid)
                    if panoramas and chunk.thumbnail_grid is not None else None),
        skipped_kinematics=skipped_kinematics,
        skipped_images=skipped_images)


def _single_threaded() -> None:
    """Worker initializer: one thread each, since the parallelism is the worker processes."""
    cv2.setNumThreads(1)


class WorkerPool:
    """`read_chunk` over a stream of chunks in order, with a bounded number in flight; inline when
    workers == 0. A context manager: leaving it stops the workers."""

    def __init__(self, workers: int):
        self.workers = workers
        self._processes = contextlib.ExitStack()
        self.pool = self._processes.enter_context(process_pool(workers, _single_threaded)) if workers else None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc_info) -> None:
        self._processes.close()

    def map(self, chunks: Iterable[Chunk], frames_in_flight: int = 0) -> Iterator[tuple[Chunk, ChunkResult]]:
        """(chunk, result) in the order of `chunks`, which is read lazily: the next chunk is taken
        as each result is handed out, so a stream of several shards keeps the workers busy across
        the shards' ends. In flight: two chunks per worker, and at least `frames_in_flight` records."""
        if self.pool is None:
            yield from ((chunk, read_chunk(chunk)) for chunk in chunks)
            return
        window = max(self.workers * CHUNKS_IN_FLIGHT_PER_WORKER, math.ceil(frames_in_flight / RECORDS_PER_CHUNK))
        remaining = iter(chunks)
        pending = collections.deque((chunk, self.pool.submit(read_chunk, chunk))
                                    for _, chunk in zip(range(window), remaining))
        try:
            while pending:
                chunk, future = pending.popleft()
                result = future.result()
                following = next(remaining, None)
                if following is not None:
                    pending.append((following, self.pool.submit(read_chunk, following)))
                yield chunk, result
        finally:
            for _, future in pending:
                future.cancel()
