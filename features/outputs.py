"""The outputs of a split in the cache, stage by stage: which exist, where, and what they are known by.

    stage          output of each input shard
    kinematics     CACHE/kinematics/<shard>.parquet
    images/<e>     CACHE/features/<e>/<shard>/            (a Zarr group: embeddings, frame names)
    tokens/<e>     CACHE/features/<e>/<shard>/grid_tokens/
    side_tokens/<e>  CACHE/features/<e>/<shard>/side_tokens/  (`preprocess --side-cameras`)

What a run reads of a split is known by `fingerprint`, from the manifest (manifest.output_key), so
that a resumed run can tell its data without reading the values.
"""

from __future__ import annotations

import os
from pathlib import Path

from features import manifest
from features.kinematics import KINEMATICS_DIR, table_path
from features.store import TOKEN_GROUPS, group_path, shard_groups, tokens_path
from wod_e2e.shards import split_of


def output_path(cache: str | os.PathLike, stage: str, input_name: str) -> Path:
    kind, _, encoder = stage.partition("/")
    if kind == "kinematics":
        return table_path(cache, input_name)
    if kind in TOKEN_GROUPS:
        return tokens_path(cache, encoder, input_name, TOKEN_GROUPS[kind])
    return group_path(cache, encoder, input_name)


def split_inputs(cache: str | os.PathLike, split: str, stage: str) -> list[str]:
    """The input shards of `split` that `stage` has an output of, sorted."""
    kind, _, encoder = stage.partition("/")
    if kind == "kinematics":
        names = [path.name.removesuffix(".parquet") for path in (Path(cache) / KINEMATICS_DIR).glob("*.parquet")]
    else:
        names = [group.attrs["source_file"] for group in shard_groups(cache, encoder, split)
                 if kind == "images" or TOKEN_GROUPS[kind] in group]
    return sorted(name for name in names if split_of(name) == split)


def fingerprint(cache: str | os.PathLike, split: str, stages: list[str]) -> str:
    """A short hash of the outputs of `stages` of the split's shards, each by `manifest.output_key`:
    the same for the same cache wherever it lives; another for another version of any output (a shard
    made again, another encoder or grid, a skip)."""
    return manifest.config_hash({"split": split, "outputs": {
        stage: [manifest.output_key(cache, stage, name, output_path(cache, stage, name))
                for name in split_inputs(cache, split, stage)] for stage in sorted(stages)}})
