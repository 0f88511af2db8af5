"""What the cache holds, from which input, under which config: one JSON entry per output.

    CACHE/manifest/<stage>/<input shard>.json      (stage: kinematics, images-<encoder>)
    {"stage", "output", "input": {"name", "size", "mtime_ns"}, "input_path", "config", "config_hash", "rows",
     "skipped": [{"record", "offset", "frame", "reason", "detail", "lost_records", "lost_bytes"}], "seconds",
     "finished"}

An entry is written (atomically) only after its output has been renamed into place, so an output
without an entry is treated as missing and recomputed. One file per output lets array-job tasks
that own different shards write into one cache without coordinating.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

from common.atomic import create_once, write_json
from common.errors import UsageError

MANIFEST_DIR = "manifest"
CHECKPOINTS_FILE = "checkpoints.json"  # in MANIFEST_DIR: encoder -> the SPEC its arrays were last made with
DATA_FILE = "data.json"  # in MANIFEST_DIR: the data directory the cache describes, and its shards' sizes
PRECISION_FILE = "precision.json"  # in MANIFEST_DIR: the one precision all of the cache's embeddings are made in
SHARDS_NAMED = 3  # shards a message names before "..."


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def entry_path(cache: str | os.PathLike, stage: str, input_name: str) -> Path:
    # One directory per stage; "images/vit" is stored as "images-vit".
    return Path(cache) / MANIFEST_DIR / stage.replace("/", "-") / f"{input_name}.json"


def read_entry(cache: str | os.PathLike, stage: str, input_name: str) -> dict | None:
    path = entry_path(cache, stage, input_name)
    return json.loads(path.read_text()) if path.is_file() else None


def current_entry(cache: str | os.PathLike, stage: str, input_identity: dict, config: dict,
                  output: Path) -> dict | None:
    """The entry of `output` if it exists and was made from this very input under this config."""
    entry = read_entry(cache, stage, input_identity["name"])
    current = (entry is not None and output.exists() and entry["input"] == input_identity
               and entry["config_hash"] == config_hash(config))
    return entry if current else None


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


def output_key(cache: str | os.PathLike, stage: str, input_name: str, output: Path) -> str:
    """What one output's content is known by, without reading it: its entry's input identity, config
    hash, rows and skips; for an output the manifest does not know, its own size and mtime."""
    entry = read_entry(cache, stage, input_name)
    if entry is not None:
        known = [entry["input"], entry["config_hash"], entry["rows"], len(entry["skipped"])]
    else:
        stat = (output / "zarr.json" if output.is_dir() else output).stat()
        known = [input_name, stat.st_size, stat.st_mtime_ns]
    return config_hash({"stage": stage, "known": known})


def input_path(cache: str | os.PathLike, input_name: str) -> Path | None:
    """Where the shard an output came from was read, so that its frames can be read back."""
    for path in sorted((Path(cache) / MANIFEST_DIR).glob(f"*/{input_name}.json")):
        return Path(json.loads(path.read_text())["input_path"])
    return None


def read_checkpoints(cache: str | os.PathLike) -> dict[str, str]:
    """encoder -> the checkpoint SPEC that made its arrays in this cache (as last given)."""
    path = Path(cache) / MANIFEST_DIR / CHECKPOINTS_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def write_checkpoints(cache: str | os.PathLike, checkpoints: dict[str, str]) -> None:
    write_json(Path(cache) / MANIFEST_DIR / CHECKPOINTS_FILE, checkpoints)


def cache_precision(cache: str | os.PathLike, asked: str, native: Callable[[], str], writable: bool) -> str:
    """The precision this run's encoders compute in: one for the whole cache, whatever GPUs its
    shards are made on, so that their embeddings mix. The first run records it (`asked`, or with
    'auto' the one `native()` gives, asked only then; the first of several tasks of an array job to
    record it wins) and every later run takes it; asking for another is refused, before any work."""
    path = Path(cache) / MANIFEST_DIR / PRECISION_FILE
    recorded = json.loads(path.read_text())["precision"] if path.is_file() else None
    if recorded is None:
        recorded = native() if asked == "auto" else asked
        if writable and not create_once(path, json.dumps({"precision": recorded}) + "\n"):
            recorded = json.loads(path.read_text())["precision"]  # a task that recorded it first
    if asked not in ("auto", recorded):
        raise UsageError(f"the cache {cache} is made in {recorded} ({path}): --precision {asked} would make "
                         f"embeddings that do not mix with its others; give --precision {recorded} (or auto), or "
                         "another --cache")
    return recorded


def read_data(cache: str | os.PathLike) -> dict | None:
    """The data the cache describes: {"data_dir": resolved path, "shards": {name: size}}; for a cache
    made before it was recorded, what its entries say; None for an empty cache."""
    path = Path(cache) / MANIFEST_DIR / DATA_FILE
    if path.is_file():
        return json.loads(path.read_text())
    made = entries(cache)
    if not made:
        return None
    return {"data_dir": str(Path(made[0]["input_path"]).parent),
            "shards": {entry["input"]["name"]: entry["input"]["size"] for entry in made}}


def _named(names) -> str:
    names = sorted(names)
    return ", ".join(names[:SHARDS_NAMED]) + (" ..." if len(names) > SHARDS_NAMED else "")


def join_data(cache: str | os.PathLike, data_dir: str | os.PathLike, shards: dict[str, int]) -> dict:
    """The record of what the cache describes once `data_dir` (its shards: name -> size) is
    preprocessed into it. The same directory (by resolved path), or a copy of it elsewhere (every
    recorded shard there with the same size), joins; another directory's shards would mix with the
    cached ones, and are refused."""
    data_dir = str(Path(data_dir).resolve())
    record = read_data(cache)
    if record is None:
        return {"data_dir": data_dir, "shards": shards}
    other = [name for name, size in record["shards"].items() if shards.get(name) != size]
    if record["data_dir"] != data_dir and other:
        raise UsageError(f"cache {cache} holds the outputs of the shards in {record['data_dir']}, and {data_dir} "
                         f"lacks {len(other)} of them or holds other versions ({_named(other)}): preprocessing it "
                         f"here would mix two datasets; give it a --cache of its own")
    return {"data_dir": data_dir, "shards": record["shards"] | shards}


def write_data(cache: str | os.PathLike, record: dict) -> None:
    write_json(Path(cache) / MANIFEST_DIR / DATA_FILE, record)


def check_single_dataset(cache: str | os.PathLike) -> None:
    """Refuse a cache whose outputs are not all of the shards it describes (another directory's,
    or an older version of a shard than the one last seen there)."""
    record = read_data(cache)
    if record is None:
        return
    stale = {entry["input"]["name"] for entry in entries(cache)
             if record["shards"].get(entry["input"]["name"]) != entry["input"]["size"]}
    if stale:
        raise UsageError(f"cache {cache} holds outputs of {len(stale)} shards that are not the shards of its data "
                         f"directory {record['data_dir']} ({_named(stale)}): rerun `cli.py preprocess --data "
                         f"{record['data_dir']} --cache {cache}` to remake changed shards; outputs of another "
                         f"directory's shards must be removed from the cache")


def preprocess_hint(cache: str | os.PathLike, options: str) -> str:
    """The preprocess command that makes what `options` ask for in this cache, with its --data."""
    record = read_data(cache)
    data = record["data_dir"] if record is not None else "WOD_E2E_DIR"
    return f"`cli.py preprocess --data {data} --cache {cache} {options}`"


def entries(cache: str | os.PathLike) -> list[dict]:
    """Every manifest entry of the cache."""
    root = Path(cache) / MANIFEST_DIR
    return [json.loads(p.read_text()) for p in sorted(root.glob("*/*.json"))] if root.is_dir() else []
