"""The workers of the preprocess stages: a run of records in; kinematics rows, panoramas and
thumbnail features out (with `--side-cameras` the side panoramas and their thumbnails too).

Kept apart from the stage runner so that a worker process imports only what it uses (no torch, no
transformers): with the spawn start method each worker imports this module afresh.

A chunk's panoramas (16 of 442 KB) do not cross the pipe: the worker writes them into a block of
shared memory that the main process gave that chunk (`PanoramaSlots`, one set for the pool's life),
and the main process copies them from there once, into the encoders' batch. Pickled, they were copied five times on the
way, in the one process that feeds every encoder; the side panoramas follow the front ones in the
same block, which is then twice the size. Where /dev/shm has no room for the blocks (a container's
default 64 MB), the panoramas are pickled as before, and a warning says so.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
from multiprocessing import shared_memory
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
import pyarrow as pa

from common.errors import BadInput
from common.workers import process_pool, submitted_ahead
from features.kinematics import kinematics_table
from features.panorama import PANORAMA_SIZE, front_panorama, side_panorama
from features.thumbnail import thumbnail_embeddings
from wod_e2e.frames import parse_frame
from wod_e2e.tfrecord import read_records

RECORDS_PER_CHUNK = 16  # a worker's unit of work: ~37 MB of real frames
CHUNKS_IN_FLIGHT_PER_WORKER = 2
PANORAMA_BYTES = PANORAMA_SIZE * PANORAMA_SIZE * 3
SHARED_MEMORY = "/dev/shm"
SHARED_MEMORY_SPARE = 0.5  # the slots take at most this share of /dev/shm's free room

logger = logging.getLogger(__name__)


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
    slot: str | None = None  # the shared-memory block to write the panoramas into (`PanoramaSlots`)
    side_panoramas: bool = False  # return the frames' side panoramas too (for the main process's encoders)
    side_thumbnail_grid: int | None = None  # compute the thumbnail feature of each side panorama on this grid

    @property
    def sides(self) -> bool:
        """Whether each frame with a panorama needs its side one: its lack is bad input for those outputs."""
        return self.side_panoramas or self.side_thumbnail_grid is not None


@dataclasses.dataclass
class ChunkResult:
    kinematics: pa.Table | None
    frame_names: list[str]  # the frames that have a panorama, in order
    panoramas: np.ndarray | None  # [n, S, S, 3] uint8 RGB (in the main process, a view of the chunk's slot)
    thumbnails: np.ndarray | None  # [n, grid * grid * 3] float32
    skipped_kinematics: list[dict]
    skipped_images: list[dict]
    in_slot: bool = False  # the n panoramas (and the m side ones where the chunk asks for them) are in its slot
    # With `Chunk.sides`: which of the n frames have their side panorama [n] bool, those m panoramas
    # [m, S, S, 3] uint8 (or after the n in the slot) and their thumbnails [m, grid * grid * 3], and
    # the frames without, skipped by the side outputs only.
    with_sides: np.ndarray | None = None
    side_panoramas: np.ndarray | None = None
    side_thumbnails: np.ndarray | None = None
    skipped_sides: list[dict] = dataclasses.field(default_factory=list)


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
    camera JPEG does not decode only by the images stage, a frame without its side cameras only by
    the side outputs)."""
    skipped_kinematics, skipped_images, skipped_sides = [], [], []
    images = chunk.panoramas or chunk.thumbnail_grid is not None or chunk.sides

    def bad(error: BadInput, for_kinematics: bool = True) -> None:
        if not chunk.skip:
            raise error
        if for_kinematics and chunk.kinematics:
            skipped_kinematics.append(skip_entry(error))
        if images:
            skipped_images.append(skip_entry(error))

    record_index = {offset: chunk.start_index + k for k, offset in enumerate(chunk.offsets)}
    frames, frame_offsets, names, panoramas = [], [], [], []
    with_sides, side_panoramas = [], []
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
            else:
                if chunk.sides:
                    side = _side_panorama(frame, chunk.skip, skipped_sides, **location)
                    with_sides.append(side is not None)
                    side_panoramas += [side] if side is not None else []
        if chunk.kinematics:
            # Without its images the frame no longer holds the record's payload (megabytes of JPEGs):
            # the reader can reuse that memory for the next record instead of faulting in fresh pages.
            frames.append(dataclasses.replace(frame, images={}) if images else frame)
            frame_offsets.append(offset)
    in_slot = bool(panoramas) and chunk.panoramas and chunk.slot is not None
    sides_in_slot = in_slot and chunk.side_panoramas
    if in_slot:
        in_block = panoramas + (side_panoramas if sides_in_slot else [])
        np.stack(in_block, out=_attached(chunk.slot, len(in_block)))
    return ChunkResult(
        kinematics=(kinematics_table(frames, frame_offsets, chunk.split, Path(chunk.path).name, chunk.clusters)
                    if chunk.kinematics else None),
        frame_names=names,
        panoramas=np.stack(panoramas) if panoramas and chunk.panoramas and not in_slot else None,
        thumbnails=(thumbnail_embeddings(panoramas, chunk.thumbnail_grid)
                    if panoramas and chunk.thumbnail_grid is not None else None),
        skipped_kinematics=skipped_kinematics,
        skipped_images=skipped_images,
        in_slot=in_slot,
        with_sides=np.asarray(with_sides, dtype=bool) if chunk.sides else None,
        side_panoramas=(np.stack(side_panoramas) if side_panoramas and chunk.side_panoramas and not sides_in_slot
                        else None),
        side_thumbnails=(thumbnail_embeddings(side_panoramas, chunk.side_thumbnail_grid)
                         if side_panoramas and chunk.side_thumbnail_grid is not None else None),
        skipped_sides=skipped_sides)


def _side_panorama(frame, skip: bool, skipped: list[dict], **location) -> np.ndarray | None:
    """The frame's side panorama; where it has not the side cameras (a front-only copy) or one does
    not decode, the error is raised, or with `skip` recorded in `skipped` and None returned."""
    try:
        return side_panorama(frame.images, PANORAMA_SIZE)
    except BadInput as error:
        error = dataclasses.replace(error.located(**location, frame=frame.name),
                                    detail=f"{error.detail} (--side-cameras reads them; --on-error skip leaves "
                                           "such frames without side tokens)")
        if not skip:
            raise error from None
        skipped.append(skip_entry(error))
        return None


_slots_here: dict[str, shared_memory.SharedMemory] = {}  # in a worker: the pool's blocks it opened (kept for its life)


def _attached(name: str, count: int) -> np.ndarray:
    """[count, S, S, 3] uint8, the start of the main process's block `name`, opened once a worker
    (the chunk's panoramas, then its side panoramas)."""
    if name not in _slots_here:
        _slots_here[name] = shared_memory.SharedMemory(name)
    return _panoramas(_slots_here[name].buf, count)


def _panoramas(buffer, count: int) -> np.ndarray:
    """[count, S, S, 3] uint8 over the start of a shared-memory block's `buffer`."""
    return np.ndarray((count, PANORAMA_SIZE, PANORAMA_SIZE, 3), np.uint8, buffer=buffer)


def _block_bytes(per_record: int) -> int:
    """The size of one block: room for a chunk's records, `per_record` panoramas each."""
    return per_record * RECORDS_PER_CHUNK * PANORAMA_BYTES


class PanoramaSlots:
    """Blocks of shared memory, each for one chunk's panoramas, made and removed by the main
    process (and, were it killed, removed by Python's resource tracker, which it registered them
    with). A context manager."""

    def __init__(self, count: int, per_record: int = 1):
        self.per_record = per_record  # panoramas a record that a block has room for
        self.blocks = {}
        try:
            for _ in range(count):
                block = shared_memory.SharedMemory(create=True, size=_block_bytes(per_record))
                self.blocks[block.name] = block
        except BaseException:
            self.close()
            raise
        self.free = list(self.blocks)

    @staticmethod
    def fit(count: int, per_record: int = 1) -> bool:
        """Whether `count` blocks of `per_record` panoramas a record fit the room /dev/shm has
        (writing past its end kills the process)."""
        if not os.path.isdir(SHARED_MEMORY):
            return False
        blocks = count * _block_bytes(per_record)
        return blocks <= SHARED_MEMORY_SPARE * shutil.disk_usage(SHARED_MEMORY).free

    def view(self, name: str, count: int) -> np.ndarray:
        """[count, S, S, 3] uint8: what a worker wrote into block `name`, valid until it is given out again."""
        return _panoramas(self.blocks[name].buf, count)

    def close(self) -> None:
        """Close and remove every block, each of them even where another's close or unlink raises."""
        blocks, self.blocks, self.free = self.blocks, {}, []
        with contextlib.ExitStack() as each:
            for block in blocks.values():
                each.callback(block.unlink)
                each.callback(block.close)  # runs before its unlink: the stack unwinds last in, first out

    def __enter__(self) -> PanoramaSlots:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _single_threaded() -> None:
    """Worker initializer: one thread each, since the parallelism is the worker processes."""
    cv2.setNumThreads(1)


class WorkerPool:
    """`read_chunk` over streams of chunks in order, with a bounded number in flight; inline when
    workers == 0. Its shared-memory blocks are made once, at the first chunk that carries panoramas,
    and serve every stream it maps after: a worker keeps each block it opened for its life, so blocks
    made afresh for each stream would pile up there, mapped though removed. None are made when no
    chunk carries panoramas. A context manager: leaving it removes the blocks and stops the workers."""

    def __init__(self, workers: int):
        self.workers = workers
        self._held = contextlib.ExitStack()
        self.pool = self._held.enter_context(process_pool(workers, _single_threaded)) if workers else None
        self.slots: PanoramaSlots | None = None  # the blocks, once made
        self._slots_sized = False  # whether they were made, or found no room

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc_info) -> None:
        self._held.close()

    def _slots_for(self, count: int, per_record: int) -> PanoramaSlots | None:
        """The pool's blocks, made at the first call: `count` of them with room for `per_record`
        panoramas a record; None, said once, where /dev/shm has no room for them."""
        if not self._slots_sized:
            self._slots_sized = True
            if PanoramaSlots.fit(count, per_record):
                self.slots = self._held.enter_context(PanoramaSlots(count, per_record))
            else:
                logger.warning("%s has no room for %d MB of panoramas in flight: they cross the pipe instead, "
                               "which costs the main process more (give a container --shm-size)",
                               SHARED_MEMORY, count * _block_bytes(per_record) >> 20)
        return self.slots

    def map(self, chunks: Iterable[Chunk], frames_in_flight: int = 0,
            panoramas_per_record: int = 1) -> Iterator[tuple[Chunk, ChunkResult]]:
        """(chunk, result) in the order of `chunks`, which is read lazily: the next chunk is taken
        as each result is handed out, so a stream of several shards keeps the workers busy across
        the shards' ends. In flight: two chunks per worker, and at least `frames_in_flight` records.
        A result's panoramas are a view of shared memory, valid until the next result is asked for.
        The pool's blocks are made for the first stream that carries panoramas, with room for
        `panoramas_per_record` a record (2 where chunks ask for side panoramas); a chunk that finds
        none free with room for its panoramas sends them through the pipe."""
        if self.pool is None:
            yield from ((chunk, read_chunk(chunk)) for chunk in chunks)
            return
        window = max(self.workers * CHUNKS_IN_FLIGHT_PER_WORKER, math.ceil(frames_in_flight / RECORDS_PER_CHUNK))
        taken = set()  # this stream's blocks: those of the chunks in flight and of the one handed out

        def with_slot(chunk: Chunk) -> Chunk:
            # as many blocks as chunks in flight, and one for the chunk being handed out
            slots = self._slots_for(window + 1, panoramas_per_record) if chunk.panoramas else None
            if slots is not None and slots.free and 1 + chunk.side_panoramas <= slots.per_record:
                chunk = dataclasses.replace(chunk, slot=slots.free.pop())
                taken.add(chunk.slot)
            return chunk

        results = submitted_ahead((with_slot(chunk) for chunk in chunks),
                                  lambda chunk: self.pool.submit(read_chunk, chunk), window)
        try:
            for chunk, result in results:
                if result.in_slot:
                    fronts = len(result.frame_names)
                    sides = int(result.with_sides.sum()) if chunk.side_panoramas else 0
                    held = self.slots.view(chunk.slot, fronts + sides)  # fronts, then sides
                    result = dataclasses.replace(result, panoramas=held[:fronts], side_panoramas=(
                        held[fronts:] if sides else result.side_panoramas))
                yield chunk, result
                if chunk.slot is not None:
                    taken.discard(chunk.slot)
                    self.slots.free.append(chunk.slot)  # used: a chunk to come may have it
        finally:
            results.close()  # the chunks not handed out cancelled, those running waited for: no worker writes a block
            if taken:
                self.slots.free.extend(taken)  # free for the pool's next stream
