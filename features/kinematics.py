"""The Parquet kinematics table: one row per frame, one file per input shard.

    CACHE/kinematics/<input shard file name>.parquet, readable as one dataset with
    `pyarrow.dataset.dataset(CACHE / "kinematics")`.

Columns are `KINEMATICS_SCHEMA`. Fixed-size lists hold the state arrays flattened row-major:
past_states 16 steps x [x, y, vx, vy, ax, ay], future_xy 20 steps x [x, y]; rater trajectories are
lists of flattened [x0, y0, x1, y1, ...] with their scores in the same order (only scored >= 0).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from common.atomic import atomic_file
from common.errors import UsageError
from features import manifest
from wod_e2e import schema
from wod_e2e.frames import Frame, initial_speed

KINEMATICS_DIR = "kinematics"
PAST_VALUES = schema.PAST_STEPS * len(schema.PAST_COLUMNS)  # 96
FUTURE_XY_VALUES = schema.FUTURE_STEPS * 2  # 40

KINEMATICS_SCHEMA = pa.schema([
    ("frame_name", pa.string()),
    ("sequence_id", pa.string()),
    ("frame_index", pa.int32()),
    ("split", pa.string()),
    ("source_file", pa.string()),
    ("record_offset", pa.int64()),
    ("intent", pa.int8()),
    ("past_states", pa.list_(pa.float32(), PAST_VALUES)),
    ("future_xy", pa.list_(pa.float32(), FUTURE_XY_VALUES)),
    ("future_z", pa.list_(pa.float32(), schema.FUTURE_STEPS)),
    ("initial_speed", pa.float32()),
    ("rater_trajectories", pa.list_(pa.list_(pa.float32()))),
    ("rater_scores", pa.list_(pa.float32())),
    ("scenario_cluster", pa.string()),
])


def _fixed_size_lists(rows: np.ndarray, width: int, valid: np.ndarray | None = None) -> pa.Array:
    """[N, width] float32 -> fixed_size_list<float32>[width], null where `valid` is False."""
    values = pa.array(np.ascontiguousarray(rows, dtype=np.float32).reshape(-1))
    mask = None if valid is None else pa.array(~valid)
    return pa.FixedSizeListArray.from_arrays(values, width, mask=mask)


def kinematics_table(frames: list[Frame], offsets: list[int], split: str, source_file: str,
                     clusters: dict[str, str]) -> pa.Table:
    """One shard's rows. `clusters` maps sequence id -> scenario cluster (val only; else empty)."""
    n = len(frames)
    past = np.stack([f.past_states for f in frames]) if n else np.zeros((0, schema.PAST_STEPS, 6))
    has_future = np.array([f.future_states is not None for f in frames], dtype=bool)
    future = np.zeros((n, schema.FUTURE_STEPS, 3), dtype=np.float32)
    for i in np.flatnonzero(has_future):
        future[i] = frames[i].future_states
    columns = {
        "frame_name": pa.array([f.name for f in frames], pa.string()),
        "sequence_id": pa.array([f.sequence_id for f in frames], pa.string()),
        "frame_index": pa.array([f.frame_index for f in frames], pa.int32()),
        "split": pa.array([split] * n, pa.string()),
        "source_file": pa.array([source_file] * n, pa.string()),
        "record_offset": pa.array(offsets, pa.int64()),
        "intent": pa.array([f.intent for f in frames], pa.int8()),
        "past_states": _fixed_size_lists(past, PAST_VALUES),
        "future_xy": _fixed_size_lists(future[:, :, :2], FUTURE_XY_VALUES, has_future),
        "future_z": _fixed_size_lists(future[:, :, 2], schema.FUTURE_STEPS, has_future),
        "initial_speed": pa.array(initial_speed(past).astype(np.float32)),
        "rater_trajectories": pa.array(
            [[t.reshape(-1).tolist() for t in f.rater_trajectories] for f in frames],
            pa.list_(pa.list_(pa.float32()))),
        "rater_scores": pa.array([f.rater_scores.tolist() for f in frames], pa.list_(pa.float32())),
        "scenario_cluster": pa.array([clusters.get(f.sequence_id) for f in frames], pa.string()),
    }
    return pa.table(columns, schema=KINEMATICS_SCHEMA)


def table_path(cache: str | os.PathLike, source_file: str) -> Path:
    return Path(cache) / KINEMATICS_DIR / f"{source_file}.parquet"


def write_kinematics(cache: str | os.PathLike, source_file: str, table: pa.Table) -> Path:
    """Write one shard's table atomically (temporary name in the same directory, then rename)."""
    final = table_path(cache, source_file)
    # The temporary's leading dot keeps it out of pyarrow.dataset's view of the directory.
    with atomic_file(final) as tmp:
        pq.write_table(table, tmp)
    return final


def read_kinematics(cache: str | os.PathLike, split: str | None = None,
                    columns: list[str] | None = None) -> pa.Table:
    """The kinematics rows of one split (or all), in shard-file then record order."""
    root = Path(cache) / KINEMATICS_DIR
    if not root.is_dir() or not any(root.glob("*.parquet")):
        raise UsageError(f"no kinematics in {root}: run {manifest.preprocess_hint(cache, '--stages kinematics')}")
    dataset = ds.dataset(root, format="parquet", schema=KINEMATICS_SCHEMA)
    table = dataset.to_table(columns=columns, filter=None if split is None else ds.field("split") == split)
    if split is not None and table.num_rows == 0:
        raise UsageError(f"no kinematics rows for split '{split}' in {root}: run "
                         f"{manifest.preprocess_hint(cache, f'--splits {split} --stages kinematics')}")
    return table
