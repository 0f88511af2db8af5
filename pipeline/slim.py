"""`cli.py slim`: a copy of a WOD-E2E directory that keeps only some cameras, for users short of disk.

By default the three front cameras stay, what MTR-VP reads (0.44 of the bytes of a real frame):
the same file names, the same format, every shard and side file. `--cameras` keeps others: with
SIDE_LEFT and SIDE_RIGHT too (`WITH_SIDE_CAMERAS`) the copy holds what `preprocess --side-cameras`
reads. Each record is rewritten at the
wire level (`frames.keep_cameras`): every field but the dropped cameras' images is copied byte for
byte, unknown fields included.

A shard counts as done only once its copy has been read back, both CRCs checked, and compared
record by record with its input through protobuf itself: each output frame must equal its input
frame with the dropped images removed (so the kept bytes are the input's) and no frame may be
missing. It is written under a temporary name, checked, then renamed, and its record is written
last: OUT/.slim/<shard>.json (the input's identity, the cameras kept, the output's identity,
frames and bytes). A rerun skips every shard whose record matches, so a killed run loses only the
shards in progress. Side files are copied and compared byte for byte.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from pathlib import Path

import crc32c
from tqdm import tqdm

from common import atomic
from common.errors import BadInput, UsageError
from common.options import option
from wod_e2e import schema
from wod_e2e.frames import keep_cameras
from wod_e2e.shards import Shard, find_shards
from wod_e2e.tfrecord import encode_record, read_records

RECORD_DIR = ".slim"  # hidden, so the copy's top level is laid out exactly like the release
SLIM_VERSION = 1  # bump when what a copy holds changes
FRONT_CAMERAS = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT")
WITH_SIDE_CAMERAS = (*FRONT_CAMERAS, *(schema.CameraName(c).name for c in schema.SIDE_PANORAMA_CAMERAS))


@dataclasses.dataclass
class SlimConfig:
    data: Path = option(help="WOD-E2E directory to copy", must_exist=True)
    out: Path = option(help="directory of the copy (created); it gets the same file names")
    cameras: tuple[str, ...] = option(FRONT_CAMERAS, f"cameras to keep; {','.join(WITH_SIDE_CAMERAS)} keeps those "
                                                     "`preprocess --side-cameras` reads too",
                                      choices=tuple(c.name for c in schema.CameraName))
    splits: tuple[str, ...] = option(schema.SPLITS, "splits to copy", choices=schema.SPLITS)
    workers: int = option(min(8, os.cpu_count() or 1), "processes, each copying one shard at a time "
                          "(1: in this process)")
    force: bool = option(False, "copy every shard again, even where the copy is current")

    def validate(self) -> None:
        if Path(self.out).resolve() == Path(self.data).resolve():
            raise UsageError(f"--out {self.out} is the input directory: the copy needs a directory of its own")
        if not self.cameras:
            raise UsageError("--cameras needs at least one camera")
        if self.workers < 1:
            raise UsageError(f"--workers must be >= 1, got {self.workers}")


def record_path(out: Path, shard_name: str) -> Path:
    return Path(out) / RECORD_DIR / f"{shard_name}.json"


def _output_identity(path: Path) -> dict:
    stat = path.stat()
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def is_current(out: Path, shard: Shard, cameras: list[str]) -> bool:
    """Whether the copy of `shard` in `out` was made from this very input with these cameras."""
    path, copy = record_path(out, shard.name), Path(out) / shard.name
    if not path.is_file() or not copy.is_file():
        return False
    record = json.loads(path.read_text())
    return (record.get("version") == SLIM_VERSION and record["input"] == shard.identity()
            and record["cameras"] == cameras and record["output"] == _output_identity(copy))


def _expected_digest(payload: bytes, cameras: frozenset[int]) -> tuple[int, int]:
    """What the copy of a record must be, computed by protobuf and not by `keep_cameras`: the
    input frame with the other cameras' images removed, serialized deterministically."""
    message = schema.E2EDFrame.FromString(payload)
    kept = [image for image in message.frame.images if image.name in cameras]
    del message.frame.images[:]
    message.frame.images.extend(kept)
    return _digest(message)


def _digest(message) -> tuple[int, int]:
    """(length, CRC-32C) of a frame's deterministic serialization: any difference of up to 32 bits
    in a row is caught, any other with probability 1 - 2**-32, at memory speed (a cryptographic
    hash would cost more than the copy)."""
    data = message.SerializeToString(deterministic=True)
    return len(data), crc32c.crc32c(data)


def copy_shard(shard: Shard, out: Path, cameras: list[str], progress=None) -> dict:
    """Write, check and commit the copy of one shard; returns its record. `progress(bytes)` is
    called as input bytes are read. Raises `BadInput` on a bad input record, leaving nothing."""
    started = time.perf_counter()
    kept = frozenset(int(schema.CameraName[name]) for name in cameras)
    final = Path(out) / shard.name
    expected, done = [], 0
    with atomic.atomic_file(final) as tmp:
        with open(tmp, "wb") as f:
            for offset, payload in read_records(shard.path):
                try:
                    f.write(encode_record(keep_cameras(payload, kept)))
                    expected.append(_expected_digest(payload, kept))
                except BadInput as error:
                    raise error.located(file=str(shard.path), record=len(expected), offset=offset) from None
                if progress is not None:
                    progress(offset + len(payload) + 16 - done)
                    done = offset + len(payload) + 16
            f.flush()
            os.fsync(f.fileno())
        _verify(tmp, shard, expected)
        size = tmp.stat().st_size
    record = {"version": SLIM_VERSION, "input": shard.identity(), "cameras": list(cameras),
              "output": _output_identity(final), "frames": len(expected),
              "input_bytes": shard.identity()["size"], "output_bytes": size,
              "seconds": round(time.perf_counter() - started, 3)}
    atomic.write_json(record_path(out, shard.name), record)
    return record


def _verify(copy: Path, shard: Shard, expected: list[tuple[int, int]]) -> None:
    """The copy, read back with both CRCs checked, holds exactly the expected frames in order."""
    count = 0
    for offset, payload in read_records(copy):
        if count >= len(expected) or _digest(schema.E2EDFrame.FromString(payload)) != expected[count]:
            raise BadInput("bad copy", f"record {count} of the copy at byte {offset} differs from the input's "
                           f"frame without the dropped cameras", file=str(shard.path), record=count)
        count += 1
    if count != len(expected):
        raise BadInput("bad copy", f"the copy holds {count} of the input's {len(expected)} records",
                       file=str(shard.path))


def _copy_side_file(source: Path, target: Path) -> bool:
    """Copy a side file unless an identical one is there; returns whether it was copied."""
    if target.is_file() and target.read_bytes() == source.read_bytes():
        return False
    with atomic.atomic_file(target) as tmp:
        shutil.copyfile(source, tmp)
        if tmp.read_bytes() != source.read_bytes():
            raise BadInput("bad copy", f"the copy of {source.name} differs from it", file=str(source))
    return True


def slim(config: SlimConfig, progress: bool = True) -> dict:
    """Copy `config.data` into `config.out` with only `config.cameras`; returns a summary."""
    config.validate()
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a directory")
    shards = find_shards(config.data, tuple(config.splits))
    cameras = [name for name in schema.CameraName.__members__ if name in config.cameras]  # camera-id order
    out.mkdir(parents=True, exist_ok=True)
    atomic.remove_stale(out)
    todo = [s for s in shards if config.force or not is_current(out, s, cameras)]
    started = time.perf_counter()
    records = []
    total = sum(s.identity()["size"] for s in todo)
    with tqdm(total=total, unit="B", unit_scale=True, desc="slim", disable=not progress) as bar:
        if config.workers == 1 or len(todo) <= 1:
            records = [copy_shard(s, out, cameras, bar.update) for s in todo]
        else:
            context = multiprocessing.get_context("spawn")  # no fork of a parent that may hold threads
            with concurrent.futures.ProcessPoolExecutor(min(config.workers, len(todo)), mp_context=context) as pool:
                futures = [pool.submit(copy_shard, s, out, cameras) for s in todo]
                try:
                    for future in concurrent.futures.as_completed(futures):
                        records.append(future.result())
                        bar.update(records[-1]["input_bytes"])
                finally:  # on an error or an interrupt, stop without copying the remaining shards
                    for future in futures:
                        future.cancel()
    side_files = [name for name in schema.SIDE_FILES if (Path(config.data) / name).is_file()]
    copied = [name for name in side_files if _copy_side_file(Path(config.data) / name, out / name)]
    bytes_in = sum(r["input_bytes"] for r in records)
    bytes_out = sum(r["output_bytes"] for r in records)
    return {"out": str(out), "cameras": cameras, "shards": len(shards), "written": len(records),
            "current": len(shards) - len(todo), "frames": sum(r["frames"] for r in records),
            "input_bytes": bytes_in, "output_bytes": bytes_out, "saved_bytes": bytes_in - bytes_out,
            "side_files": side_files, "side_files_copied": copied,
            "seconds": round(time.perf_counter() - started, 2)}


def format_summary(summary: dict) -> str:
    if not summary["written"] and not summary["side_files_copied"]:
        return f"slim: nothing to do: {summary['shards']} shards in {summary['out']} are current"
    share = summary["output_bytes"] / max(summary["input_bytes"], 1)
    mb_per_s = summary["input_bytes"] / 1e6 / max(summary["seconds"], 1e-9)
    return (f"slim: {summary['written']} shards copied ({summary['current']} already current), "
            f"{summary['frames']} frames with {', '.join(summary['cameras'])}: "
            f"{summary['input_bytes'] / 1e9:.3f} GB -> {summary['output_bytes'] / 1e9:.3f} GB "
            f"({100 * share:.0f} %), {summary['saved_bytes'] / 1e9:.3f} GB saved, {mb_per_s:.0f} MB/s; "
            f"side files {', '.join(summary['side_files']) or 'none'} -> {summary['out']}")


CONFIGS = (SlimConfig,)  # `mtrvp slim` (cli.py): its options, the fields of these


def command(config: SlimConfig, progress: bool) -> None:
    print(format_summary(slim(config, progress=progress)))
