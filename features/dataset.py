"""The training dataset: one split's kinematics, cached embeddings and image tokens, joined by frame name.

Training reads nothing else: the Parquet kinematics and the Zarr embeddings of the encoders a model
needs are loaded once into torch tensors whose row i is the same frame everywhere, and a batch is a
gather by an index tensor (`SplitData.batch`), with no per-sample Python on the hot path. Embeddings
stay float16 in memory; they are normalised (and cast) on the device, inside the model.

Memory per frame (`SplitData.nbytes` measures it): past 384 B + future 160 B + intent, mask, speed
and sequence code 21 B + its name (~75 B as a Python str) + 2 D B per encoder of dimension D. With
ViT-B/16 (768), CLIP ViT-B/32 (512) and DINOv2-B (768) that is 4.7 KB: 400 k frames take 1.9 GB
(`python -m bench.train` measures the peak while loading).

Image tokens (`load_split(..., tokens=...)`) are larger, [T, C] float16 per frame (12 x 768 = 18 KB
for ViT-B on the 6x2 grid, 55 KB for the three encoders): a split's may not fit a host's memory.
They are `ImageTokens`: read from the cache's Zarr arrays a batch of frames at a time (each frame
its own chunk: a read of T x C x 2 bytes), or, where they fit the device (`SplitData.to`), copied to
it shard by shard, never whole in host memory.

The side cameras' tokens (`load_split(..., side_tokens=...)`, `preprocess --side-cameras`) are
`ImageTokens` too, kept and read beside the front ones (`SplitData.side_tokens`, `Batch.side_tokens`);
a frame preprocessed without its side cameras has none, and a split loaded with them leaves it out.

Past frames (`SplitData.with_image_history`): a frame's images some seconds earlier are those of
the frame of the same sequence whose index is that many FRAME_HZ steps lower; `history` [N, H]
holds its row per offset, -1 where the split has no such frame, and a batch gathers their
embeddings (or tokens) beside the frame's own.

Also here: the holdout split by sequence (`holdout_split`), which decides the training part.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import logging
import math
import os
import sys
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
import zarr

from common.errors import BadInput, UsageError
from features import manifest
from features.kinematics import KINEMATICS_DIR, read_kinematics
from features.store import (
    SIDE_TOKENS_GROUP,
    TokenFile,
    encoder_metadata,
    read_blank_embedding,
    read_embeddings,
    shard_groups,
    token_files,
    token_groups,
)
from wod_e2e.schema import FRAME_HZ, FUTURE_STEPS, PAST_COLUMNS, PAST_STEPS

CHUNK_ROWS = 65536  # whole-split scans (statistics, finite checks) go this many rows at a time
TOKEN_CHUNK_ROWS = 4096  # the same for image tokens, [T, C] each
TOKEN_PLACEMENTS = ("auto", "device", "stream")
RESIDENT_FRACTION = 0.5  # auto: tokens go to the device when they take at most this much of its free memory
PREFETCH_BATCHES = 4  # batches whose streamed tokens are read ahead of the step that uses them
READ_THREADS = 2  # threads reading them: a read waits on the disk more than on the CPU
HISTORY = "history"  # `SplitData.read_streamed`'s key for the past frames' tokens
SIDE = "side/"  # `SplitData.read_streamed`'s prefix of an encoder's side-camera tokens
DUPLICATE_FRAME = "duplicate frame"
NON_FINITE = "non-finite value"

_KINEMATICS_COLUMNS = ["frame_name", "sequence_id", "frame_index", "source_file", "record_offset", "intent",
                       "past_states", "future_xy", "initial_speed", "rater_trajectories",
                       "rater_scores", "scenario_cluster"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class Batch:
    """B frames gathered from a SplitData, on the device of its tensors."""

    past: torch.Tensor  # [B, 16, 6] float32, columns x, y, vx, vy, ax, ay, t=0 ego frame
    intent: torch.Tensor  # [B] int64, wod_e2e.schema.Intent values
    future: torch.Tensor  # [B, 20, 2] float32 logged waypoints (zeros where there is none)
    embeddings: dict[str, torch.Tensor]  # encoder -> [B, D] float16
    tokens: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)  # encoder -> [B, T, C] float16
    # one encoder's images of the H past frames: [B, H, D] embeddings or [B, H, T, C] tokens, float16,
    # and which past frames exist [B, H] bool (where not, the values are meaningless)
    history: torch.Tensor | None = None
    history_present: torch.Tensor | None = None
    side_tokens: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)  # encoder -> [B, T', C] float16

    def to(self, device: torch.device | str) -> Batch:
        def move(value: torch.Tensor | None) -> torch.Tensor | None:
            return None if value is None else moved(value, device)
        return Batch(move(self.past), move(self.intent), move(self.future),
                     {name: move(e) for name, e in self.embeddings.items()},
                     {name: move(t) for name, t in self.tokens.items()}, move(self.history), move(self.history_present),
                     {name: move(t) for name, t in self.side_tokens.items()})


def moved(tensor: torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """`tensor` on `device`. The copy overlaps the host's next work only towards a GPU from pinned
    memory; any other copy (a GPU's result to the host above all) is complete when this returns,
    so that it is never read before it has arrived."""
    device = torch.device(device)
    asynchronous = device.type == "cuda" and tensor.device.type == "cpu" and tensor.is_pinned()
    return tensor.to(device, non_blocking=asynchronous)


def _view_to(tensor: torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """`tensor` [N, ...] on `device`; a blank view (every row the same row, stride 0) stays a view
    of its one row there instead of becoming N copies."""
    if tensor.dim() and tensor.stride(0) == 0:
        return tensor[0].to(device).expand_as(tensor)
    return tensor.to(device)


def _available_bytes(device: torch.device) -> int:
    """Free memory of a CUDA device, or the host's available memory (MemAvailable) for the CPU."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    with open("/proc/meminfo") as meminfo:
        fields = dict(line.split(":", 1) for line in meminfo)
    return int(fields["MemAvailable"].split()[0]) * 1024


@dataclasses.dataclass
class ImageTokens:
    """One encoder's image tokens for a split's N frames, row i = frame i: `values` [N, T, C] float16
    where they are held (on some device, or a blank expanded view), else read from the cache per
    batch: frame i is row `local[i]` of `sources[source[i]]`, one of the cache's shard files
    (`features.store.TokenFile`, read directly) or, where its files cannot be read so, a Zarr array."""

    layout: dict  # the store's: grid, dimension, and per token camera, row, column
    blank: torch.Tensor  # [T, C] float16, an all-black panorama's
    values: torch.Tensor | None = None  # [N, T, C] float16, where resident
    sources: list[TokenFile | zarr.Array] = dataclasses.field(default_factory=list)  # each [m, T, C]
    source: np.ndarray | None = None  # [N] int64 index into sources
    local: np.ndarray | None = None  # [N] int64 row in it

    def __len__(self) -> int:
        return len(self.values) if self.values is not None else len(self.source)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self.blank.shape)

    @property
    def nbytes(self) -> int:
        """What holding all of them takes."""
        return len(self) * self.blank.numel() * self.blank.element_size()

    @property
    def resident(self) -> bool:
        return self.values is not None

    def read(self, rows: np.ndarray) -> np.ndarray:
        """[B, T, C] float16 of the frames at `rows` [B] int64, read from the cache (not resident)."""
        out = np.empty((len(rows), *self.blank.shape), dtype=np.float16)
        sources = self.source[rows]
        for source in np.unique(sources):
            where = np.flatnonzero(sources == source)
            local, inverse = np.unique(self.local[rows[where]], return_inverse=True)  # sorted reads
            origin = self.sources[source]
            values = (origin.read(local) if isinstance(origin, TokenFile)
                      else origin.get_orthogonal_selection((local, slice(None), slice(None))))
            out[where] = values[inverse]
        return out

    def gather(self, index: torch.Tensor) -> torch.Tensor:
        """[B, T, C] float16 of the frames at `index` [B] int64, on the device of `index`."""
        if self.values is not None:
            return self.values.index_select(0, index.to(self.values.device)).to(index.device)
        return moved(torch.from_numpy(self.read(index.cpu().numpy())), index.device)

    def to(self, device: torch.device | str, placement: str = "auto") -> ImageTokens:
        """Resident on `device` (placement "device", or "auto" where they take at most
        RESIDENT_FRACTION of its free memory), filled shard by shard; else read per batch."""
        if placement not in TOKEN_PLACEMENTS:
            raise UsageError(f"token placement must be one of {', '.join(TOKEN_PLACEMENTS)}, got {placement!r}")
        device = torch.device(device)
        if self.values is not None:
            return dataclasses.replace(self, values=_view_to(self.values, device), blank=self.blank.to(device))
        fits = self.nbytes <= RESIDENT_FRACTION * _available_bytes(device)
        if placement == "stream" or (placement == "auto" and not fits):
            return dataclasses.replace(self, blank=self.blank.to(device))
        values = torch.empty(self.shape, dtype=torch.float16, device=device)
        for start in range(0, len(self), TOKEN_CHUNK_ROWS):
            rows = torch.arange(start, min(start + TOKEN_CHUNK_ROWS, len(self)))
            values[start:start + len(rows)] = self.gather(rows).to(device)
        return dataclasses.replace(self, values=values, blank=self.blank.to(device), sources=[], source=None,
                                   local=None)

    def blanked(self) -> ImageTokens:
        """Every frame's tokens the blank panorama's: an expanded view, no memory per frame."""
        return ImageTokens(self.layout, self.blank, values=self.blank.expand(len(self), -1, -1))

    def select(self, kept: np.ndarray) -> ImageTokens:
        """The tokens of the frames at `kept` [M] only."""
        if self.values is not None:
            return dataclasses.replace(self, values=self.values[torch.from_numpy(kept).to(self.values.device)])
        return dataclasses.replace(self, source=self.source[kept], local=self.local[kept])


@dataclasses.dataclass
class SplitData:
    """One split in memory. Row i of every per-frame field is the same frame; N frames, S sequences.

    The tensors are what batches are gathered from; the rest (names, clusters, raters) is for
    grouping and scoring and stays in NumPy / Arrow.
    """

    split: str
    frame_names: np.ndarray  # [N] object (str), '<sequence id>-<frame index>'
    sequence_ids: np.ndarray  # [S] object (str), sorted
    sequence_codes: torch.Tensor  # [N] int64 index into sequence_ids
    frame_index: torch.Tensor  # [N] int64, the frame's index in its sequence (FRAME_HZ per second)
    past: torch.Tensor  # [N, 16, 6] float32
    intent: torch.Tensor  # [N] int64
    future: torch.Tensor  # [N, 20, 2] float32, zeros where has_future is False
    has_future: torch.Tensor  # [N] bool, False in the test split
    initial_speed: torch.Tensor  # [N] float32 m/s, norm of the last past velocity
    scenario_cluster: np.ndarray  # [N] object, the val cluster label or None
    embeddings: dict[str, torch.Tensor]  # encoder -> [N, D] float16
    blank_embeddings: dict[str, torch.Tensor]  # encoder -> [D] float16, an all-black panorama's
    encoder_metadata: dict[str, dict]  # encoder -> the store's metadata (checkpoint, pretrained, ...)
    rater_trajectories: pa.ChunkedArray  # [N] list<list<float32>> flattened [x0, y0, x1, y1, ...]
    rater_scores: pa.ChunkedArray  # [N] list<float32>, in the same order
    tokens: dict[str, ImageTokens] = dataclasses.field(default_factory=dict)  # encoder -> [N, T, C]
    history_offsets: tuple[float, ...] = ()  # seconds, those of `history`'s columns
    history: torch.Tensor | None = None  # [N, H] int64 row of the frame that many seconds earlier, or -1
    side_tokens: dict[str, ImageTokens] = dataclasses.field(default_factory=dict)  # encoder -> [N, T', C]

    def __len__(self) -> int:
        return len(self.frame_names)

    def batch(self, index: torch.Tensor, encoders: Sequence[str] | None = None, tokens: Sequence[str] = (),
              history_encoder: str | None = None, read: dict[str, torch.Tensor] | None = None,
              side_tokens: Sequence[str] = ()) -> Batch:
        """The frames at `index` [B] int64 (on the tensors' device), with the given embeddings (all
        without a list) and the given encoders' tokens (and side-camera tokens); with
        `history_encoder`, that encoder's images (its tokens where they are asked for, else its
        embeddings) of the past frames. Tokens that are not resident come from `read`
        (`read_streamed` of these frames, done ahead of time by a `BatchStream`), else they are read
        from the cache now."""
        names = self.embeddings if encoders is None else encoders
        if read is None and self.streams(tokens, side_tokens):
            read = self.read_streamed(index.cpu().numpy(), tokens, history_encoder, side_tokens=side_tokens)
        history = present = None
        if history_encoder is not None:
            if self.history is None:
                raise UsageError("past-frame images asked for without SplitData.with_image_history")
            rows = self.history.index_select(0, index)  # [B, H]
            present = rows >= 0
            safe = rows.clamp(min=0).flatten()  # a missing frame gathers row 0, which its mask hides
            if history_encoder not in tokens:
                values = self.embeddings[history_encoder].index_select(0, safe)  # [B H, D]
            elif self.tokens[history_encoder].resident:
                values = self.tokens[history_encoder].gather(safe)  # [B H, T, C]
            else:
                values = moved(read[HISTORY], index.device)
            history = values.view(*rows.shape, *values.shape[1:])  # [B, H, D] or [B, H, T, C]
        return Batch(self.past.index_select(0, index), self.intent.index_select(0, index),
                     self.future.index_select(0, index),
                     {name: self.embeddings[name].index_select(0, index) for name in names},
                     {name: self.tokens[name].gather(index) if self.tokens[name].resident
                      else moved(read[name], index.device) for name in tokens}, history, present,
                     {name: self.side_tokens[name].gather(index) if self.side_tokens[name].resident
                      else moved(read[SIDE + name], index.device) for name in side_tokens})

    def streams(self, tokens: Sequence[str], side_tokens: Sequence[str] = ()) -> bool:
        """Whether a batch of these tokens (and side-camera tokens) reads from the cache; its past frames'
        images are tokens only of an encoder among `tokens`, read where that encoder's are."""
        return (any(not self.tokens[name].resident for name in tokens)
                or any(not self.side_tokens[name].resident for name in side_tokens))

    def read_streamed(self, rows: np.ndarray, tokens: Sequence[str], history_encoder: str | None = None,
                      pin: bool = False, history: np.ndarray | None = None,
                      side_tokens: Sequence[str] = ()) -> dict[str, torch.Tensor]:
        """The tokens of the frames at `rows` [B] int64 that are read from the cache, as host tensors
        (in pinned memory where `pin`, for an asynchronous copy to a GPU): encoder -> [B, T, C],
        SIDE + encoder -> [B, T', C] its side-camera tokens, and HISTORY -> [B H, T, C], the past
        frames' of `history_encoder` (a missing one: row 0's), whose rows come from `history`, a
        host copy of `self.history` [N, H] (if not given, the rows of these frames are copied here)."""
        def host(values: np.ndarray) -> torch.Tensor:
            tensor = torch.from_numpy(values)
            return tensor.pin_memory() if pin else tensor

        read = {name: host(self.tokens[name].read(rows)) for name in tokens if not self.tokens[name].resident}
        read |= {SIDE + name: host(self.side_tokens[name].read(rows)) for name in side_tokens
                 if not self.side_tokens[name].resident}
        if history_encoder in tokens and not self.tokens[history_encoder].resident:
            past = (history[rows] if history is not None else  # [B, H]: only these frames' rows leave the device
                    self.history.index_select(0, torch.from_numpy(rows).to(self.history.device)).cpu().numpy())
            past_rows = past.clip(min=0).reshape(-1)  # [B H]
            read[HISTORY] = host(self.tokens[history_encoder].read(past_rows))
        return read

    def with_image_history(self, offsets: Sequence[float]) -> SplitData:
        """The same frames with `history` [N, H]: for each offset (seconds), the row of the frame of
        the same sequence that many seconds earlier (offset x FRAME_HZ frame indices), -1 where the
        split holds none (the clip's start, or a frame left out)."""
        offsets = tuple(float(offset) for offset in offsets)
        if offsets == self.history_offsets:
            return self
        if not offsets:
            return dataclasses.replace(self, history_offsets=(), history=None)
        codes, index = self.sequence_codes.cpu().numpy(), self.frame_index.cpu().numpy()
        keys = codes * (int(index.max(initial=0)) + 1) + index  # unique: frame names are
        order = np.argsort(keys, kind="stable")
        columns = []
        for offset in offsets:
            earlier = keys - history_steps(offset)
            found = np.searchsorted(keys, earlier, sorter=order).clip(max=len(keys) - 1)
            candidate = order[found]
            match = (keys[candidate] == earlier) & (index >= history_steps(offset))  # not the sequence before
            columns.append(np.where(match, candidate, -1))
        history = torch.from_numpy(np.stack(columns, axis=1).astype(np.int64).reshape(len(self), len(offsets)))
        return dataclasses.replace(self, history_offsets=offsets, history=history.to(self.past.device))

    def select(self, rows: np.ndarray) -> SplitData:
        """The frames at `rows` [M] int64 only, in that order (the sequences they leave, re-coded).
        Past frames are looked up again among the selected: select whole sequences to keep them."""
        def take(values: torch.Tensor) -> torch.Tensor:
            return values.index_select(0, torch.from_numpy(rows).to(values.device))

        sequences, codes = np.unique(self.sequence_codes.cpu().numpy()[rows], return_inverse=True)
        selected = dataclasses.replace(
            self, frame_names=self.frame_names[rows], sequence_ids=self.sequence_ids[sequences],
            sequence_codes=torch.from_numpy(codes.astype(np.int64)).to(self.sequence_codes.device),
            frame_index=take(self.frame_index), past=take(self.past), intent=take(self.intent),
            future=take(self.future), has_future=take(self.has_future), initial_speed=take(self.initial_speed),
            scenario_cluster=self.scenario_cluster[rows],
            embeddings={name: take(values) for name, values in self.embeddings.items()},
            rater_trajectories=self.rater_trajectories.take(pa.array(rows)),
            rater_scores=self.rater_scores.take(pa.array(rows)),
            tokens={name: tokens.select(rows) for name, tokens in self.tokens.items()},
            side_tokens={name: tokens.select(rows) for name, tokens in self.side_tokens.items()},
            history_offsets=(), history=None)
        return selected.with_image_history(self.history_offsets)

    def with_blank_images(self) -> SplitData:
        """The same frames, every embedding and token replaced by its encoder's blank-panorama one.

        The [N, ...] tensors are expanded views of the blank rows: no memory per frame.
        """
        blank = {name: self.blank_embeddings[name].expand(len(self), -1) for name in self.embeddings}
        return dataclasses.replace(self, embeddings=blank,
                                   tokens={name: tokens.blanked() for name, tokens in self.tokens.items()},
                                   side_tokens={name: tokens.blanked() for name, tokens in self.side_tokens.items()})

    def to(self, device: torch.device | str, token_placement: str = "auto") -> SplitData:
        """A copy whose tensors live on `device` (a GPU holds a whole split easily); image tokens
        there too where `token_placement` (ImageTokens.to) says, else read per batch."""
        tensors = {field.name: getattr(self, field.name).to(device) for field in dataclasses.fields(self)
                   if isinstance(getattr(self, field.name), torch.Tensor)}
        return dataclasses.replace(
            self, **tensors, embeddings={k: _view_to(v, device) for k, v in self.embeddings.items()},
            blank_embeddings={k: v.to(device) for k, v in self.blank_embeddings.items()},
            tokens={k: v.to(device, token_placement) for k, v in self.tokens.items()},
            side_tokens={k: v.to(device, token_placement) for k, v in self.side_tokens.items()})

    def nbytes(self) -> int:
        """Bytes held: tensors (an expanded view counts once), Arrow columns and the Python strs."""
        tensors = [self.sequence_codes, self.frame_index, self.past, self.intent, self.future, self.has_future,
                   self.initial_speed, *self.embeddings.values(), *self.blank_embeddings.values(),
                   *(t.values for t in (*self.tokens.values(), *self.side_tokens.values()) if t.values is not None)]
        storages = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}
        strings = sum(map(sys.getsizeof, self.frame_names)) + self.frame_names.nbytes
        return (sum(storages.values()) + strings + self.scenario_cluster.nbytes
                + self.rater_trajectories.nbytes + self.rater_scores.nbytes)


class BatchStream:
    """`SplitData.batch` of each index of `steps` (host int64 arrays, one a step), in order, on
    `device`. The tokens read from the cache (not resident) are read PREFETCH_BATCHES steps ahead by
    READ_THREADS threads, into pinned memory for a GPU, so that no step waits for the disk, and the
    index goes to the device without a synchronisation. A context manager: leaving it stops the
    reads still queued."""

    def __init__(self, data: SplitData, steps: Iterable[np.ndarray], device: torch.device | str,
                 encoders: Sequence[str] | None = None, tokens: Sequence[str] = (),
                 history_encoder: str | None = None, side_tokens: Sequence[str] = ()):
        self.data, self.device = data, torch.device(device)
        self.encoders, self.tokens, self.history_encoder = encoders, tuple(tokens), history_encoder
        self.side_tokens = tuple(side_tokens)
        self.steps = iter(steps)
        self.pin = self.device.type == "cuda"
        streams = data.streams(self.tokens, self.side_tokens)
        self.pool = concurrent.futures.ThreadPoolExecutor(READ_THREADS) if streams else None
        self.history = data.history.cpu().numpy() if streams and data.history is not None else None
        self.pending: collections.deque = collections.deque()
        for _ in range(PREFETCH_BATCHES):
            self._read_ahead()

    def _read_ahead(self) -> None:
        rows = next(self.steps, None)
        if rows is not None:
            read = None if self.pool is None else self.pool.submit(
                self.data.read_streamed, rows, self.tokens, self.history_encoder, self.pin, self.history,
                self.side_tokens)
            self.pending.append((rows, read))

    def __iter__(self) -> BatchStream:
        return self

    def __next__(self) -> Batch:
        if not self.pending:
            raise StopIteration
        rows, read = self.pending.popleft()
        self._read_ahead()
        index = torch.from_numpy(rows)
        index = moved(index.pin_memory() if self.pin else index, self.device)
        return self.data.batch(index, self.encoders, self.tokens, self.history_encoder,
                               read=None if read is None else read.result(), side_tokens=self.side_tokens)

    def __enter__(self) -> BatchStream:
        return self

    def __exit__(self, *exc_info) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)


def _fixed_lists(column: pa.ChunkedArray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(values [N, *shape] float32, zeros where null; valid [N] bool) of a fixed_size_list column."""
    array = column.combine_chunks()
    width = int(np.prod(shape))
    flat = array.values.slice(array.offset * width, len(array) * width)
    values = flat.to_numpy(zero_copy_only=False).reshape(len(array), *shape)
    valid = array.is_valid().to_numpy(zero_copy_only=False)
    return np.where(valid.reshape(-1, *[1] * len(shape)), values, np.float32(0)), valid


def _check_unique(names: pa.Array, where: str, field: str) -> None:
    if pc.count_distinct(names).as_py() != len(names):
        counts = pc.value_counts(names)
        repeated = counts.filter(pc.greater(counts.field("counts"), 1))
        raise BadInput(DUPLICATE_FRAME, f"{len(repeated)} frame names occur more than once, e.g. "
                       f"{repeated[0]['values'].as_py()!r}", file=where, field=field)


def _check_finite(values: np.ndarray | torch.Tensor, table: pa.Table, field: str) -> None:
    """Loud on NaN/inf in a per-frame array [N, ...] whose row i is `table` row i: names the shard,
    record offset and frame of the first bad one. Scans a chunk at a time (no [N, D] bool copy)."""
    values = torch.as_tensor(values)
    finite = torch.cat([torch.isfinite(chunk).reshape(len(chunk), -1).all(dim=1)
                        for chunk in values.split(CHUNK_ROWS)]).numpy()
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise BadInput(NON_FINITE, f"{int((~finite).sum())} frames have non-finite values",
                       file=table["source_file"][row].as_py(), offset=table["record_offset"][row].as_py(),
                       frame=table["frame_name"][row].as_py(), field=field)


def load_split(cache: str | os.PathLike, split: str, encoders: Sequence[str] = (),
               tokens: Sequence[str] = (), side_tokens: Sequence[str] = ()) -> SplitData:
    """Load a split's kinematics and the given encoders' embeddings, joined by frame name, and the
    image tokens of `tokens` and the side-camera tokens of `side_tokens` (both among `encoders`), to
    be read from the cache (see `SplitData.to`).

    Frames missing from an encoder's embeddings (their images were skipped in preprocessing), or
    without side-camera tokens where those are asked for, are dropped with a warning saying how
    many. Raises UsageError naming the preprocess command when the kinematics, an encoder or its
    tokens are absent, BadInput on duplicate frame names or non-finite values.
    """
    manifest.check_single_dataset(cache)
    table = read_kinematics(cache, split, columns=_KINEMATICS_COLUMNS)
    names = table["frame_name"].combine_chunks()
    _check_unique(names, str(os.path.join(cache, KINEMATICS_DIR)), "frame_name")
    past, _ = _fixed_lists(table["past_states"], (PAST_STEPS, len(PAST_COLUMNS)))  # [N, 16, 6]
    future, has_future = _fixed_lists(table["future_xy"], (FUTURE_STEPS, 2))  # [N, 20, 2], [N]
    _check_finite(past, table, "past_states")
    _check_finite(future, table, "future_xy")
    table = table.drop_columns(["past_states", "future_xy"])  # converted: free them before the embeddings

    # Join: for each kinematics row, its row in every encoder's embeddings (null where missing).
    keep = np.ones(len(names), dtype=bool)
    rows, metadata, shards = {}, {}, {}
    for encoder in dict.fromkeys(encoders):
        shards[encoder] = shard_groups(cache, encoder, split)  # listed once, read by all below
        metadata[encoder] = encoder_metadata(cache, encoder, split, shards[encoder])
        encoder_names, embeddings = read_embeddings(cache, encoder, split, shards[encoder])
        encoder_names = pa.array(encoder_names, pa.string())
        _check_unique(encoder_names, f"{cache}/features/{encoder}", "frame_names")
        positions = pc.index_in(names, value_set=encoder_names)
        present = positions.is_valid().to_numpy(zero_copy_only=False)
        if not present.all():
            logger.warning("%d of %d '%s' frames have no '%s' embedding (skipped in preprocessing) "
                           "and are left out", int((~present).sum()), len(names), split, encoder)
        keep &= present
        rows[encoder] = (positions.fill_null(0).to_numpy(zero_copy_only=False), embeddings)
    side_groups = {}
    for encoder in dict.fromkeys(side_tokens):
        if encoder not in rows:
            raise UsageError(f"side-camera tokens of '{encoder}' asked for without its embeddings")
        side_groups[encoder] = token_groups(cache, encoder, split, SIDE_TOKENS_GROUP, shards[encoder])
        with_sides = np.concatenate([group["present"][:] for group in side_groups[encoder]])[rows[encoder][0]]
        if not with_sides[keep].all():
            logger.warning("%d of %d '%s' frames have no '%s' side-camera tokens (preprocessed without their side "
                           "cameras) and are left out", int((~with_sides[keep]).sum()), len(names), split, encoder)
        keep &= with_sides
    if not keep.any():
        raise UsageError(f"no '{split}' frame of {cache} has embeddings of all of {list(rows)}"
                         f"{f' and side-camera tokens of {list(side_groups)}' if side_groups else ''}")
    kept = np.flatnonzero(keep)
    if len(kept) < len(keep):
        table, past, future, has_future = table.take(pa.array(kept)), past[kept], future[kept], has_future[kept]

    embeddings = {}
    for encoder, (positions, values) in rows.items():
        selected = positions[kept]
        identity = len(selected) == len(values) and (selected == np.arange(len(values))).all()
        embeddings[encoder] = torch.from_numpy(values if identity else values[selected])  # [N, D] f16
        _check_finite(embeddings[encoder], table, f"features/{encoder}/embeddings")
    image_tokens = {}
    for encoder in dict.fromkeys(tokens):
        if encoder not in rows:
            raise UsageError(f"tokens of '{encoder}' asked for without its embeddings")
        image_tokens[encoder] = _image_tokens(token_groups(cache, encoder, split, shards=shards[encoder]),
                                              rows[encoder][0][kept])
    side_image_tokens = {encoder: _image_tokens(groups, rows[encoder][0][kept])
                         for encoder, groups in side_groups.items()}

    # Sequence ids as integer codes into their sorted list, so grouping never depends on file order.
    encoded = pc.dictionary_encode(table["sequence_id"].combine_chunks())
    dictionary = np.asarray(encoded.dictionary.to_pylist(), dtype=object)
    order = np.argsort(dictionary)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    codes = rank[encoded.indices.to_numpy(zero_copy_only=False)]

    return SplitData(
        split=split,
        frame_names=np.asarray(table["frame_name"].to_pylist(), dtype=object),
        sequence_ids=dictionary[order],
        sequence_codes=torch.from_numpy(codes.astype(np.int64)),
        frame_index=torch.from_numpy(table["frame_index"].to_numpy().astype(np.int64)),
        past=torch.from_numpy(past),
        intent=torch.from_numpy(table["intent"].to_numpy().astype(np.int64)),
        future=torch.from_numpy(future),
        has_future=torch.from_numpy(has_future),
        initial_speed=torch.from_numpy(table["initial_speed"].to_numpy().astype(np.float32)),
        scenario_cluster=np.asarray(table["scenario_cluster"].to_pylist(), dtype=object),
        embeddings=embeddings,
        blank_embeddings={e: torch.from_numpy(read_blank_embedding(cache, e, split, shards[e])) for e in rows},
        encoder_metadata=metadata,
        rater_trajectories=table["rater_trajectories"],
        rater_scores=table["rater_scores"],
        tokens=image_tokens,
        side_tokens=side_image_tokens)


def _image_tokens(groups: list[zarr.Group], positions: np.ndarray) -> ImageTokens:
    """The tokens of an encoder's frames at `positions` [N] (rows of its shards' groups, concatenated
    in `read_embeddings` order) in its tokens `groups` (`token_groups`), to be read from the cache."""
    sources, starts = [], [0]  # each source's first row among the concatenated groups
    for group in groups:
        array = group["tokens"]
        files = token_files(array)
        for piece in files if files is not None else [array]:
            sources.append(piece)
            starts.append(starts[-1] + (piece.rows if isinstance(piece, TokenFile) else piece.shape[0]))
    starts = np.asarray(starts)
    source = np.searchsorted(starts, positions, side="right") - 1
    layout = {key: value for key, value in groups[0].attrs.items() if key != "rows"}
    return ImageTokens(layout, torch.from_numpy(groups[0]["blank"][:]), sources=sources,
                       source=source.astype(np.int64), local=(positions - starts[source]).astype(np.int64))


def history_steps(offset: float) -> int:
    """The frame indices `offset` seconds span; UsageError unless a positive whole number of them."""
    steps = round(offset * FRAME_HZ) if math.isfinite(offset) else 0
    if not (steps > 0 and math.isclose(steps, offset * FRAME_HZ, abs_tol=1e-6)):
        raise UsageError(f"a past-frame offset is a positive multiple of {1 / FRAME_HZ:g} s (the frames are "
                         f"{FRAME_HZ} Hz), got {offset}")
    return steps


def holdout_split(data: SplitData, fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(train rows [N_train], holdout rows [N_holdout]) int64, sorted: frames with a logged future,
    split by sequence so that no sequence is on both sides (a sequence's frames are near-copies).

    round(fraction * S) of the S sequences that have a future, at least one when fraction > 0,
    go to the holdout: a deterministic choice for (the set of sequence ids, seed).
    """
    if not 0 <= fraction < 1:
        raise UsageError(f"--holdout must be in [0, 1), got {fraction}")
    labelled = torch.nonzero(data.has_future.cpu()).flatten()  # [N_future]
    codes = data.sequence_codes.cpu()[labelled]
    sequences = torch.unique(codes).numpy()  # sorted codes = sorted sequence ids
    if len(sequences) == 0:
        raise UsageError(f"the '{data.split}' split has no frame with a logged future to train on")
    count = min(max(round(fraction * len(sequences)), 1 if fraction > 0 else 0), len(sequences) - 1)
    if fraction > 0 and count == 0:
        raise UsageError(f"--holdout {fraction} needs at least 2 sequences, the split has 1")
    held = np.random.default_rng(seed).permutation(sequences)[:count]
    in_holdout = torch.from_numpy(np.isin(codes.numpy(), held))
    return labelled[~in_holdout], labelled[in_holdout]
