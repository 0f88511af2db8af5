"""The files of a WOD-E2E directory: TFRecord shards by split, and the side files.

Shards are named like the real release, `<split>_<stamp>.tfrecord-<index>-of-<count>`; the split is
the file-name prefix. Partitioning for array jobs is by position in the sorted list of all selected
shards, so every task of a job computes the same assignment without talking to the others.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import re
from pathlib import Path

from common.errors import UsageError
from wod_e2e import schema
from wod_e2e.frames import frame_key, frame_name

_SHARD_NAME = re.compile(r"^(?P<split>[a-z]+)_[^/]*\.tfrecord-(?P<index>\d+)-of-(?P<count>\d+)$")


@dataclasses.dataclass(frozen=True)
class Shard:
    path: Path
    split: str

    @property
    def name(self) -> str:
        return self.path.name

    def identity(self) -> dict:
        """What the manifest compares to decide whether outputs derived from this shard are stale."""
        stat = self.path.stat()
        return {"name": self.name, "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def split_of(file_name: str) -> str | None:
    """The split a shard file name belongs to, or None if it is not a shard name."""
    match = _SHARD_NAME.match(file_name)
    return match["split"] if match and match["split"] in schema.SPLITS else None


def find_shards(data_dir: str | os.PathLike, splits: tuple[str, ...] = schema.SPLITS) -> list[Shard]:
    """All shards of the given splits in `data_dir`, sorted by split order then name."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise UsageError(f"data directory {data_dir} {'is a file' if data_dir.exists() else 'does not exist'}")
    unknown = [s for s in splits if s not in schema.SPLITS]
    if unknown:
        raise UsageError(f"unknown split {unknown[0]!r}: choose from {', '.join(schema.SPLITS)}")
    shards = [Shard(path, split) for path in data_dir.iterdir()
              if path.is_file() and (split := split_of(path.name)) in splits]
    if not shards:
        raise UsageError(f"no {'/'.join(splits)} shards (named like "
                         f"'training_<stamp>.tfrecord-00000-of-00263') in {data_dir}")
    return sorted(shards, key=lambda s: (schema.SPLITS.index(s.split), s.name))


def partition(shards: list[Shard], index: int, count: int) -> list[Shard]:
    """The deterministic share of task `index` of `count`: every count-th shard from `index`."""
    if count < 1 or not 0 <= index < count:
        raise UsageError(f"--shard-index must be in [0, --num-shards), got {index} of {count}")
    return shards[index::count]


def load_clusters(data_dir: str | os.PathLike) -> dict[str, str]:
    """val sequence id -> scenario cluster name, from the side file (empty if absent)."""
    path = Path(data_dir) / schema.CLUSTER_FILE
    if not path.is_file():
        return {}
    try:
        entries = json.loads(path.read_text())
        return {sequence: entry["scenario_cluster"] for sequence, entry in entries.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise UsageError(f"{path}: expected {{sequence id: {{\"scenario_cluster\": name}}}}: {error}") from None


def load_submission_frames(data_dir: str | os.PathLike) -> list[tuple[str, int]]:
    """(sequence id, frame index) of each test frame a submission must cover, in the side file's order.

    Any of the side file's forms: the release's JSON object {sequence id: frame index}, the
    release's `_as_list.txt` (one frame name a line), or a JSON list of frame names. The JSON file is
    read when both exist. Frames are keys, not names, so `abc-8` and `abc-008` are the same frame.
    """
    directory = Path(data_dir)
    json_path = directory / schema.SUBMISSION_FRAMES_FILE
    list_path = directory / schema.SUBMISSION_FRAMES_LIST_FILE
    if json_path.is_file():
        try:
            content = json.loads(json_path.read_text())
        except ValueError as error:
            raise UsageError(f"{json_path}: not valid JSON: {error}") from None
        if isinstance(content, dict):
            keys = [_indexed_entry(json_path, sequence, index) for sequence, index in content.items()]
        elif isinstance(content, list):
            keys = [_named_entry(json_path, f"entry {k}", name) for k, name in enumerate(content)]
        else:
            raise UsageError(f"{json_path}: expected a JSON object {{sequence id: frame index}} or a list "
                             f"of frame names, got a {type(content).__name__}")
        source = json_path
    elif list_path.is_file():
        lines = list_path.read_text().splitlines()
        keys = [_named_entry(list_path, f"line {k + 1}", line.strip()) for k, line in enumerate(lines) if line.strip()]
        source = list_path
    else:
        raise UsageError(f"{directory} holds neither {schema.SUBMISSION_FRAMES_FILE} nor "
                         f"{schema.SUBMISSION_FRAMES_LIST_FILE}: they list the test frames a submission must cover")
    repeated = [key for key, count in collections.Counter(keys).items() if count > 1]
    if repeated:
        raise UsageError(f"{source}: frame {frame_name(*repeated[0])} is listed more than once")
    return keys


def _indexed_entry(path: Path, sequence, index) -> tuple[str, int]:
    # The release writes integers; a string of digits is accepted, a bool is not an index.
    if isinstance(index, str) and index.isascii() and index.isdigit():
        index = int(index)
    if not isinstance(sequence, str) or not sequence or isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise UsageError(f"{path}: entry {sequence!r}: expected sequence id -> frame index (an integer >= 0), "
                         f"got {index!r}")
    return sequence, index


def _named_entry(path: Path, where: str, name) -> tuple[str, int]:
    key = frame_key(name) if isinstance(name, str) else None
    if key is None:
        raise UsageError(f"{path}: {where}: {name!r} is not a frame name '<sequence id>-<frame index>'")
    return key
