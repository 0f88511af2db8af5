"""What the cache holds, from which input, under which config: one JSON entry per output.

    CACHE/manifest/<stage>/<input shard>.json      (stage: kinematics, images-<encoder>)
    {"stage", "output", "input": {"name", "size", "mtime_ns"}, "input_path", "config", "config_hash", "rows",
     "skipped": [{"record", "offset", "reason", "detail"}], "seconds", "finished"}

An entry is written (atomically) only after its output has been renamed into place, so an output
without an entry is treated as missing and recomputed. One file per output lets array-job tasks
that own different shards write into one cache without coordinating. The cache lock is here too.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import hashlib
import json
import os
import socket
from pathlib import Path

from pipeline.atomic import write_json
from pipeline.errors import UsageError

MANIFEST_DIR = "manifest"
LOCK_FILE = ".lock"


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def entry_path(cache: str | os.PathLike, stage: str, input_name: str) -> Path:
    # One directory per stage; "images/vit" is stored as "images-vit".
    return Path(cache) / MANIFEST_DIR / stage.replace("/", "-") / f"{input_name}.json"


def read_entry(cache: str | os.PathLike, stage: str, input_name: str) -> dict | None:
    path = entry_path(cache, stage, input_name)
    return json.loads(path.read_text()) if path.is_file() else None


def is_current(cache: str | os.PathLike, stage: str, input_identity: dict, config: dict,
               output: Path) -> bool:
    """True when `output` exists and was made from this very input under this config."""
    entry = read_entry(cache, stage, input_identity["name"])
    return (entry is not None and output.exists() and entry["input"] == input_identity
            and entry["config_hash"] == config_hash(config))


def write_entry(cache: str | os.PathLike, stage: str, input_path: Path, input_identity: dict,
                config: dict, output: Path, rows: int, skipped: list[dict], seconds: float) -> dict:
    entry = {
        "stage": stage,
        "output": str(output.relative_to(cache)),
        "input": input_identity,
        "input_path": str(Path(input_path).resolve()),
        "config": config,
        "config_hash": config_hash(config),
        "rows": rows,
        "skipped": skipped,
        "seconds": round(seconds, 3),
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    write_json(entry_path(cache, stage, input_identity["name"]), entry)
    return entry


def input_path(cache: str | os.PathLike, input_name: str) -> Path | None:
    """Where the shard an output came from was read, so that its frames can be read back."""
    for path in sorted((Path(cache) / MANIFEST_DIR).glob(f"*/{input_name}.json")):
        return Path(json.loads(path.read_text())["input_path"])
    return None


def entries(cache: str | os.PathLike) -> list[dict]:
    """Every manifest entry of the cache."""
    root = Path(cache) / MANIFEST_DIR
    return [json.loads(p.read_text()) for p in sorted(root.glob("*/*.json"))] if root.is_dir() else []


@contextlib.contextmanager
def cache_lock(cache: str | os.PathLike, part: tuple[int, int] = (0, 1)):
    """Hold the cache for one preprocess run; a second run on the same cache stops at once.

    A whole run takes the cache exclusively. A task of an array job (`part` = (index, count) with
    count > 1) takes it shared plus its own part exclusively, so the tasks of one job run side by
    side while a whole run, or a second copy of the same task, is refused. Uses flock(2), which
    some network filesystems do not honour: on those, give each job its own cache directory.
    """
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    index, count = part
    whole = open(cache / LOCK_FILE, "a+")
    handles = [whole]
    try:
        _try_lock(whole, fcntl.LOCK_SH if count > 1 else fcntl.LOCK_EX, cache)
        if count > 1:
            own = open(cache / f"{LOCK_FILE}-part-{index}-of-{count}", "a+")
            handles.append(own)
            _try_lock(own, fcntl.LOCK_EX, cache)
        holder = handles[-1]  # the file this run holds exclusively says who holds it
        holder.truncate(0)
        holder.write(f"pid {os.getpid()} on {socket.gethostname()} since "
                     f"{datetime.datetime.now().isoformat(timespec='seconds')}")
        holder.flush()
        yield
        holder.truncate(0)
    finally:
        for handle in reversed(handles):
            handle.close()  # closing releases the flock


def _try_lock(handle, mode: int, cache: Path) -> None:
    try:
        fcntl.flock(handle, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        raise UsageError(f"cache {cache} is in use by another preprocess run ({holder}); "
                         f"wait for it to finish or use another --cache") from None
