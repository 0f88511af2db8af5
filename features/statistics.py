"""Per-feature sums of the cache's outputs, recorded beside them, so that a split's means and standard
deviations (what the model normalises its inputs by) come without reading its values again.

    CACHE/manifest/statistics/<stage>/<input shard>.npz     stage: kinematics, images-<encoder>, tokens-<encoder>
        per field: its count, sum and sum of squares (float64), and the key of the output they are of

    stage          fields
    kinematics     past [6]: x, y, vx, vy, ax, ay over every frame and past step
                   future [40]: each waypoint's x and y, over the frames with a logged future
    images/<e>     embeddings [D]
    tokens/<e>     tokens [T C]: each token's each value
    side_tokens/<e>  tokens [T C]: the same, of the frames that had their side cameras

Preprocess records an output's sums when it commits the output (`record`). A cache made before sums
were recorded gains them the first time a split is read: `split_statistics` computes what is missing
from the outputs themselves and records it where the cache is writable, so a split is read once,
not at every start of every run. A record made from another version of an output (a shard made
again) no longer fits its key (`manifest.output_key`) and is made again.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from common.atomic import atomic_file
from common.errors import UsageError
from features import manifest
from features.kinematics import FUTURE_XY_VALUES, table_path
from features.outputs import output_path, split_inputs
from features.store import TOKEN_GROUPS, TokenFile, group_path, token_files
from wod_e2e import schema

STATISTICS_DIR = "statistics"  # in manifest.MANIFEST_DIR: what a run knows of its data without reading it
CHUNK_ROWS = 4096  # rows summed at a time: a token shard's 75 MB, never a whole split
KEY = "output_key"


@dataclasses.dataclass(frozen=True)
class Sums:
    """count, sum [width] and sum of squares [width] of some rows of one field, in float64."""

    count: int
    total: np.ndarray
    squares: np.ndarray

    @classmethod
    def of(cls, rows: np.ndarray) -> Sums:
        """The sums of `rows` [n, width] (any float type; a Zarr array is read a chunk at a time)."""
        total, squares = np.zeros(rows.shape[1]), np.zeros(rows.shape[1])
        for start in range(0, rows.shape[0], CHUNK_ROWS):
            chunk = np.asarray(rows[start:start + CHUNK_ROWS], dtype=np.float64)
            total += chunk.sum(0)
            squares += np.square(chunk).sum(0)
        return cls(rows.shape[0], total, squares)

    def __add__(self, other: Sums) -> Sums:
        return Sums(self.count + other.count, self.total + other.total, self.squares + other.squares)

    def moments(self, min_std: float) -> tuple[np.ndarray, np.ndarray]:
        """(mean, standard deviation) float32 [width]; a deviation below `min_std` (a feature constant
        over the rows, as a blank image is) is 1, so that the feature is centred, not blown up."""
        mean = self.total / max(self.count, 1)
        std = np.sqrt(np.maximum(self.squares / max(self.count, 1) - mean * mean, 0.0))
        return mean.astype(np.float32), np.where(std < min_std, 1.0, std).astype(np.float32)


def kinematics_sums(table: pa.Table) -> dict[str, Sums]:
    """The kinematics stage's sums of a shard's table (features/kinematics.py)."""
    past = table["past_states"].combine_chunks().flatten().to_numpy()  # [n 16 6]
    future = table["future_xy"].combine_chunks().drop_null().flatten().to_numpy()  # [m 40], logged frames only
    return {"past": Sums.of(past.reshape(-1, len(schema.PAST_COLUMNS))),
            "future": Sums.of(future.reshape(-1, FUTURE_XY_VALUES))}


def _path(cache: str | os.PathLike, stage: str, input_name: str) -> Path:
    return Path(cache) / manifest.MANIFEST_DIR / STATISTICS_DIR / stage.replace("/", "-") / f"{input_name}.npz"


def record(cache: str | os.PathLike, stage: str, input_name: str, sums: dict[str, Sums]) -> None:
    """Record the sums of the output `stage` of `input_name`, as it is now (its manifest entry written)."""
    arrays = {KEY: np.asarray(manifest.output_key(cache, stage, input_name, output_path(cache, stage, input_name)))}
    for field, value in sums.items():
        arrays |= {f"{field}/count": np.asarray(value.count), f"{field}/total": value.total,
                   f"{field}/squares": value.squares}
    with atomic_file(_path(cache, stage, input_name)) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _recorded(cache: str | os.PathLike, stage: str, input_name: str) -> dict[str, Sums] | None:
    path = _path(cache, stage, input_name)
    if not path.is_file():
        return None
    with np.load(path) as saved:
        if str(saved[KEY]) != manifest.output_key(cache, stage, input_name, output_path(cache, stage, input_name)):
            return None
        fields = {name.split("/")[0] for name in saved.files if "/" in name}
        return {field: Sums(int(saved[f"{field}/count"]), saved[f"{field}/total"], saved[f"{field}/squares"])
                for field in fields}


def _computed(cache: str | os.PathLike, stage: str, input_name: str) -> dict[str, Sums]:
    """The sums of one output, from its values."""
    kind, _, encoder = stage.partition("/")
    if kind == "kinematics":
        return kinematics_sums(pq.read_table(table_path(cache, input_name), columns=["past_states", "future_xy"]))
    group = zarr.open_group(group_path(cache, encoder, input_name), mode="r")
    if kind == "images":
        return {"embeddings": Sums.of(group["embeddings"])}
    stored = group[TOKEN_GROUPS[kind]]
    tokens = stored["tokens"]
    present = stored["present"][:] if "present" in stored else np.ones(tokens.shape[0], dtype=bool)  # [n]
    width = int(np.prod(tokens.shape[1:]))
    files = token_files(tokens)
    sums, first = Sums(0, np.zeros(width), np.zeros(width)), 0
    for source in files if files is not None else [tokens]:
        rows = source.rows if isinstance(source, TokenFile) else source.shape[0]
        for start in range(0, rows, CHUNK_ROWS):
            index = np.arange(start, min(start + CHUNK_ROWS, rows))
            values = source.read(index) if isinstance(source, TokenFile) else source[start:start + len(index)]
            sums = sums + Sums.of(values.reshape(len(index), width)[present[first + index]])
        first += rows
    return {"tokens": sums}


def output_sums(cache: str | os.PathLike, stage: str, input_name: str) -> dict[str, Sums]:
    """The sums of one output: as recorded, else computed from it (and recorded, where the cache is
    writable: a read-only cache computes them at every start)."""
    sums = _recorded(cache, stage, input_name)
    if sums is None:
        sums = _computed(cache, stage, input_name)
        if os.access(cache, os.W_OK):
            record(cache, stage, input_name, sums)
    return sums


def split_statistics(cache: str | os.PathLike, split: str, stage: str) -> dict[str, Sums]:
    """field -> the sums of every output of `stage` of the split's shards."""
    inputs = split_inputs(cache, split, stage)
    if not inputs:
        raise UsageError(f"the cache {cache} has no {stage} output of a '{split}' shard (named like "
                         f"'{split}_<stamp>.tfrecord-00000-of-00042'): run "
                         f"{manifest.preprocess_hint(cache, f'--splits {split}')}")
    total: dict[str, Sums] = {}
    for input_name in inputs:
        for field, sums in output_sums(cache, stage, input_name).items():
            total[field] = total[field] + sums if field in total else sums
    return total
