"""The Zarr (v3) feature store: cached image embeddings, one group per encoder and input shard.

    CACHE/features/<encoder>/<input shard file name>/   a Zarr group, attributes = metadata
        embeddings       [N, D] float16   one row per frame, in shard order
        frame_names      [N]    string    the frames' context names
        blank_embedding  [D]    float16   the encoder's embedding of an all-black panorama
        grid_tokens/                      a Zarr group, optional: the image tokens (features/encoders.py)
            tokens       [N, T, C] float16  the same frames' tokens, in the same order
            blank        [T, C]    float16  an all-black panorama's
          attributes: grid, dimension, and per token its camera, row and column (lists of T ints)
        side_tokens/                      optional (`preprocess --side-cameras`): as grid_tokens, of the
                                          side panorama (SIDE_LEFT | SIDE_RIGHT), and
            present      [N]       bool     whether the frame had its side cameras; where not, its row
                                            holds the blank tokens and is never read (a front-only frame)

A group is written under `CACHE/tmp/` and renamed into place when complete, so a group that exists
is whole. Its attributes hold the encoder metadata (checkpoint, revision, dimension, pretrained,
preprocessing, identity), the split and the source shard. `grid_tokens` (and `side_tokens`) is
renamed into its shard's group the same way, so a cache made before tokens existed gains them
without rewriting the rest.

Tokens are read a batch of frames at a time, for training sets too big for memory: `tokens` keeps
each frame in its own chunk, gathered into shards (files) of ROWS_PER_CHUNK frames by Zarr's
sharding codec, uncompressed, so that reading frame i reads its T x C x 2 bytes at a known offset.
`token_files` finds those bytes in each shard file, once it has checked in the shard's own index
(its crc32c included) that the chunks lie there in row order, uncompressed: gathering 64 random
frames is then one read of each frame's bytes (about 1 ms), where Zarr's reader, which handles
every chunk on its own, takes about 35 ms (`python -m bench.scale` measures both).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterator

import crc32c
import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ShardingCodecIndexLocation

from common.atomic import commit, discard, naming, temporary_path
from common.errors import BadInput, UsageError
from features import manifest

FEATURES_DIR = "features"
TMP_DIR = "tmp"
ROWS_PER_CHUNK = 4096
EMBEDDING_DTYPE = np.float16
TOKENS_GROUP = "grid_tokens"
SIDE_TOKENS_GROUP = "side_tokens"
# a tokens output's kind (its manifest stage's first part) -> its group, and the preprocess options making it
TOKEN_GROUPS = {"tokens": TOKENS_GROUP, "side_tokens": SIDE_TOKENS_GROUP}
_TOKEN_OPTIONS = {TOKENS_GROUP: "", SIDE_TOKENS_GROUP: " --side-cameras"}


def group_path(cache: str | os.PathLike, encoder: str, source_file: str) -> Path:
    return Path(cache) / FEATURES_DIR / encoder / source_file


def write_embeddings(cache: str | os.PathLike, encoder: str, source_file: str, split: str,
                     frame_names: list[str], embeddings: np.ndarray, blank_embedding: np.ndarray,
                     metadata: dict) -> Path:
    """Write one shard's embeddings [N, D] atomically (replacing an older group); returns its path."""
    embeddings = np.asarray(embeddings, dtype=EMBEDDING_DTYPE).reshape(len(frame_names), len(blank_embedding))
    final = group_path(cache, encoder, source_file)
    # Built outside the encoder's directory, where a reader listing its groups would see it.
    tmp = temporary_path(final, Path(cache) / TMP_DIR)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        with naming(final, tmp):
            _write_group(tmp, split, source_file, frame_names, embeddings, blank_embedding, metadata)
            commit(tmp, final)
    finally:
        discard(tmp)
    return final


def _write_group(path: Path, split: str, source_file: str, frame_names: list[str],
                 embeddings: np.ndarray, blank_embedding: np.ndarray, metadata: dict) -> None:
    group = zarr.open_group(path, mode="w")
    group.attrs.update({**metadata, "split": split, "source_file": source_file, "rows": len(frame_names)})
    dim = embeddings.shape[1]
    array = group.create_array("embeddings", shape=(len(frame_names), dim), dtype=EMBEDDING_DTYPE,
                               chunks=(ROWS_PER_CHUNK, dim))
    if len(frame_names):
        array[:] = embeddings
    names = group.create_array("frame_names", shape=(len(frame_names),), dtype=str,
                               chunks=(ROWS_PER_CHUNK,))
    if len(frame_names):
        names[:] = np.asarray(frame_names, dtype=str)
    blank = group.create_array("blank_embedding", shape=(dim,), dtype=EMBEDDING_DTYPE)
    blank[:] = np.asarray(blank_embedding, dtype=EMBEDDING_DTYPE)


def tokens_path(cache: str | os.PathLike, encoder: str, source_file: str, group: str = TOKENS_GROUP) -> Path:
    return group_path(cache, encoder, source_file) / group


def write_tokens(cache: str | os.PathLike, encoder: str, source_file: str, frame_names: list[str],
                 tokens: np.ndarray, blank_tokens: np.ndarray, layout: dict, group: str = TOKENS_GROUP,
                 present: np.ndarray | None = None) -> Path:
    """Write one shard's tokens [N, T, C] into its (existing) embeddings group as `group`, atomically;
    the frames must be the group's, in its order (with `present` [N] bool, those of the side tokens'
    frames that had their cameras). Returns the tokens group's path."""
    parent = group_path(cache, encoder, source_file)
    if not (parent / "zarr.json").is_file():
        raise UsageError(f"{parent} does not exist: the tokens go beside its embeddings, written first")
    stored = zarr.open_group(parent, mode="r")["frame_names"][:]
    if list(stored) != list(frame_names):
        raise UsageError(f"{parent}: its {len(stored)} frames are not the {len(frame_names)} frames read now "
                         f"(another --on-error?): rerun preprocess with --force")
    tokens = np.asarray(tokens, dtype=EMBEDDING_DTYPE)
    count, dim = len(layout["camera"]), layout["dimension"]
    if tokens.shape != (len(frame_names), count, dim):
        raise ValueError(f"tokens {tokens.shape} do not fit {len(frame_names)} frames of {count} x {dim}")
    final = parent / group
    tmp = temporary_path(final, Path(cache) / TMP_DIR)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        with naming(final, tmp):
            written = zarr.open_group(tmp, mode="w")
            written.attrs.update({**layout, "rows": len(frame_names)})
            array = written.create_array("tokens", shape=tokens.shape, dtype=EMBEDDING_DTYPE, chunks=(1, count, dim),
                                         shards=(ROWS_PER_CHUNK, count, dim), compressors=None)
            if len(tokens):
                array[:] = tokens
            blank = written.create_array("blank", shape=(count, dim), dtype=EMBEDDING_DTYPE)
            blank[:] = np.asarray(blank_tokens, dtype=EMBEDDING_DTYPE)
            if present is not None:
                mask = written.create_array("present", shape=(len(frame_names),), dtype=bool,
                                            chunks=(ROWS_PER_CHUNK,))
                if len(frame_names):
                    mask[:] = np.asarray(present, dtype=bool)
            commit(tmp, final)
    finally:
        discard(tmp)
    return final


def token_groups(cache: str | os.PathLike, encoder: str, split: str, group: str = TOKENS_GROUP,
                 shards: list[zarr.Group] | None = None) -> list[zarr.Group]:
    """The split's tokens groups (`group`: the front panorama's or the side cameras'), one per shard
    group of `shard_groups` (`shards`, where the caller has listed them) and in its order; refuses a
    split whose shards lack them or hold different grids."""
    groups = shard_groups(cache, encoder, split) if shards is None else shards
    lacking = [shard for shard in groups if group not in shard]
    if not groups or lacking:
        what = "side-camera image tokens" if group == SIDE_TOKENS_GROUP else "image tokens"
        options = f"--splits {split} --stages images --encoders {encoder}{_TOKEN_OPTIONS[group]}"
        raise UsageError(
            f"no '{encoder}' {what} for split '{split}'"
            f"{f' in {lacking[0].store_path}' if lacking else ''}: run "
            f"{manifest.preprocess_hint(cache, options)} (it adds only the tokens)")
    tokens = [shard[group] for shard in groups]
    layouts = {_layout_key(t.attrs) for t in tokens}
    if len(layouts) > 1:
        raise UsageError(f"{Path(cache) / FEATURES_DIR / encoder} mixes token grids ({len(layouts)}); rerun "
                         "preprocess with one --token-grid and --force")
    return tokens


@dataclasses.dataclass(frozen=True)
class TokenFile:
    """One shard file of a tokens array, whose chunks (one frame each) lie uncompressed in row order
    from `offset`: frame r's T x C float16 values are the `row_bytes` at offset + r * row_bytes."""

    path: Path
    offset: int
    rows: int
    row_shape: tuple[int, ...]  # (T, C)

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.row_shape)) * np.dtype(EMBEDDING_DTYPE).itemsize

    def read(self, rows: np.ndarray) -> np.ndarray:
        """[B, T, C] float16 of the rows [B] (sorted reads are sequential): one open, a pread a row."""
        out = np.empty((len(rows), *self.row_shape), dtype=EMBEDDING_DTYPE)
        flat = out.reshape(len(rows), -1).view(np.uint8)
        fd = os.open(self.path, os.O_RDONLY)
        try:
            for i, row in enumerate(rows.tolist()):
                read = os.preadv(fd, [flat[i]], self.offset + row * self.row_bytes) if 0 <= row < self.rows else 0
                if read != self.row_bytes:
                    raise BadInput("bad tokens file", f"row {row} of {self.rows} cannot be read whole",
                                   file=str(self.path))
        finally:
            os.close(fd)
        return out


def token_files(tokens: zarr.Array) -> list[TokenFile] | None:
    """A tokens array [n, T, C] as its shard files (rows ROWS_PER_CHUNK * k onwards in file k), or None
    where they do not hold the chunks as `write_tokens` lays them out (uncompressed, contiguous, in
    row order, checked against each shard's own index and its crc32c; a local store): then it is
    read through Zarr."""
    codecs = tokens.metadata.codecs
    sharding = codecs[0] if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec) else None
    if (sharding is None or sharding.index_location != ShardingCodecIndexLocation.end
            or [type(c) for c in sharding.codecs] != [BytesCodec]
            or [type(c) for c in sharding.index_codecs] != [BytesCodec, Crc32cCodec]
            or not isinstance(tokens.store, zarr.storage.LocalStore) or tokens.dtype != EMBEDDING_DTYPE
            or tokens.chunks != (1, *tokens.shape[1:])):
        return None
    per_shard, row_shape = tokens.shards[0], tuple(tokens.shape[1:])
    row_bytes = int(np.prod(row_shape)) * np.dtype(EMBEDDING_DTYPE).itemsize
    index_bytes = per_shard * 16 + 4  # (offset, length) uint64 per chunk, then the index's crc32c
    root = Path(tokens.store.root) / tokens.path
    files = []
    for first in range(0, tokens.shape[0], per_shard):
        rows = min(per_shard, tokens.shape[0] - first)
        path = root / tokens.metadata.chunk_key_encoding.encode_chunk_key((first // per_shard, 0, 0))
        size = path.stat().st_size if path.is_file() else 0
        if size < index_bytes:
            return None
        with open(path, "rb") as f:
            f.seek(size - index_bytes)
            raw = f.read(index_bytes)
        if crc32c.crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            return None
        index = np.frombuffer(raw[:-4], dtype="<u8").reshape(per_shard, 2)[:rows]  # [rows, (offset, length)]
        start = int(index[0, 0])
        if not ((index[:, 1] == row_bytes).all() and (index[:, 0] == start + row_bytes * np.arange(rows)).all()):
            return None
        files.append(TokenFile(path, start, rows, row_shape))
    return files


def _layout_key(attributes) -> str:
    """A token group's layout as one comparable string (grid, dimension, camera, row, column)."""
    return repr({key: attributes[key] for key in ("grid", "dimension", "camera", "row", "column")})


def _group_paths(cache: str | os.PathLike, encoder: str) -> Iterator[Path]:
    """The encoder's shard group directories, sorted by source file name, none opened."""
    root = Path(cache) / FEATURES_DIR / encoder
    return (path for path in (sorted(root.iterdir()) if root.is_dir() else []) if (path / "zarr.json").is_file())


def shard_groups(cache: str | os.PathLike, encoder: str, split: str | None = None) -> list[zarr.Group]:
    """The encoder's shard groups (of one split, if given), sorted by source file name."""
    groups = (zarr.open_group(path, mode="r") for path in _group_paths(cache, encoder))
    return [group for group in groups if split is None or group.attrs.get("split") == split]


def first_shard_group(cache: str | os.PathLike, encoder: str) -> zarr.Group | None:
    """The encoder's first shard group alone (what every group of it shares, without opening them
    all), None where it has none."""
    path = next(_group_paths(cache, encoder), None)
    return None if path is None else zarr.open_group(path, mode="r")


def _missing(cache, encoder: str, split: str) -> UsageError:
    return UsageError(
        f"no '{encoder}' embeddings for split '{split}' in {Path(cache) / FEATURES_DIR}: run "
        f"{manifest.preprocess_hint(cache, f'--splits {split} --stages images --encoders {encoder}')}")


def encoder_metadata(cache: str | os.PathLike, encoder: str, split: str,
                     shards: list[zarr.Group] | None = None) -> dict:
    """The metadata shared by all of a split's groups (`shards`, where the caller has listed them with
    `shard_groups`); refuses groups made by different checkpoints."""
    groups = shard_groups(cache, encoder, split) if shards is None else shards
    if not groups:
        raise _missing(cache, encoder, split)
    identities = {group.attrs.get("identity") for group in groups}
    if len(identities) > 1:
        raise UsageError(f"{Path(cache) / FEATURES_DIR / encoder} mixes embeddings of different encoder "
                         f"configurations ({len(identities)}); rerun preprocess with one configuration")
    return {k: v for k, v in groups[0].attrs.items() if k not in ("split", "source_file", "rows")}


def read_embeddings(cache: str | os.PathLike, encoder: str, split: str,
                    shards: list[zarr.Group] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(frame_names [N] object array of str, embeddings [N, D] float16) of every cached frame of a split
    (of its groups `shards`, where the caller has listed them with `shard_groups`)."""
    groups = shard_groups(cache, encoder, split) if shards is None else shards
    encoder_metadata(cache, encoder, split, groups)  # fails clearly when absent or mixed
    names = np.concatenate([group["frame_names"][:].astype(object) for group in groups])
    embeddings = np.concatenate([group["embeddings"][:] for group in groups])
    return names, embeddings


def read_blank_embedding(cache: str | os.PathLike, encoder: str, split: str,
                         shards: list[zarr.Group] | None = None) -> np.ndarray:
    """[D] float16: the encoder's embedding of an all-black panorama (the blank-image ablation); of the
    split's groups `shards`, where the caller has listed them with `shard_groups`."""
    groups = shard_groups(cache, encoder, split) if shards is None else shards
    encoder_metadata(cache, encoder, split, groups)
    return groups[0]["blank_embedding"][:]
