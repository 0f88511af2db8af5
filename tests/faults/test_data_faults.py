"""Fault injection on the data side: damaged shards, a cache that records skips, a full or
read-only disk, paths and options that are not what they should be.

Each test is one row of the README's table "What it promises under faults". The promise: a
damaged record costs that record and says how many bytes and records were lost; a default run
never passes over a loss in silence; a mistake is one line naming the path and the cause, exit 1
or 2, with nothing already written lost.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import cli
from features import manifest
from features.kinematics import read_kinematics
from pipeline.stages.preprocess import PreprocessConfig, preprocess
from pipeline.wod_e2e.errors import BadInput
from pipeline.wod_e2e.shards import find_shards
from pipeline.wod_e2e.summary import summarize_shards
from pipeline.wod_e2e.tfrecord import FRAMING_BYTES, index_records


def _main(capsys, *args) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of the command line in this process; a traceback would raise here."""
    try:
        status = cli.main([str(a) for a in args])
    except SystemExit as exit_:
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _one_val_shard(synthetic_data, tmp_path) -> Path:
    """A data directory holding a copy of one val shard (and the side files); returns the shard."""
    data = tmp_path / "data"
    data.mkdir()
    for side in synthetic_data.iterdir():
        if side.suffix in (".json", ".txt"):
            shutil.copy(side, data)
    shard = find_shards(synthetic_data, ("val",))[0].path
    shutil.copy(shard, data)
    return data / shard.name


def _kinematics(data, cache, **overrides):
    config = {"data": data, "cache": cache, "stages": ("kinematics",), "workers": 0} | overrides
    return preprocess(PreprocessConfig(**config), progress=False)


def _flip(path: Path, position: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[position] ^= 0x10
    path.write_bytes(bytes(raw))


# Where in record 2 a bit is flipped: its length, its length CRC, its data (start, middle, end), its data CRC.
FLIPS = {"length": lambda length: 0, "length CRC": lambda length: 9, "first data byte": lambda length: 12,
         "middle of the data": lambda length: 12 + length // 2, "last data byte": lambda length: 12 + length - 1,
         "data CRC": lambda length: 12 + length + 2}


@pytest.mark.parametrize("where", FLIPS)
def test_a_flipped_bit_anywhere_in_a_record_costs_that_record_only(synthetic_data, tmp_path, capsys, where):
    shard = _one_val_shard(synthetic_data, tmp_path)
    records = list(index_records(shard))
    _, offset, length = records[2]
    _flip(shard, offset + FLIPS[where](length))
    with pytest.raises(BadInput) as caught:
        _kinematics(shard.parent, tmp_path / "fail")
    assert (caught.value.file, caught.value.record, caught.value.offset) == (str(shard), 2, offset)

    summary = _kinematics(shard.parent, tmp_path / "cache", on_error="skip")
    tally = summary["stages"]["kinematics"]
    assert tally["rows"] == len(records) - 1  # every record after the damaged one is read
    assert (tally["lost_frames"], tally["lost_frames_known"], tally["lost_bytes"]) == (1, True, length + FRAMING_BYTES)
    [skipped] = manifest.read_entry(tmp_path / "cache", "kinematics", shard.name)["skipped"]
    assert (skipped["record"], skipped["offset"], skipped["lost_records"], skipped["lost_bytes"]) == (
        2, offset, 1, length + FRAMING_BYTES)
    kept = read_kinematics(tmp_path / "cache", "val").column("record_offset").to_pylist()
    assert kept == [o for _, o, _ in records if o != offset]

    inspected = summarize_shards([shard], progress=False)
    assert inspected["frames"] == len(records) - 1 and len(inspected["problems"]) == 1
    assert inspected["lost"] == {"bytes": length + FRAMING_BYTES, "records": 1, "records_known": True}


@pytest.mark.parametrize("cut", ["in the last header", "in the last data", "in the last footer"])
def test_a_truncated_shard_fails_by_default_and_with_skip_loses_only_the_cut_record(synthetic_data, tmp_path,
                                                                                     capsys, cut):
    shard = _one_val_shard(synthetic_data, tmp_path)
    records = list(index_records(shard))
    _, last, length = records[-1]
    end = {"in the last header": last + 7, "in the last data": last + 12 + length // 3,
           "in the last footer": last + 12 + length + 2}[cut]
    shard.write_bytes(shard.read_bytes()[:end])
    status, _, err = _main(capsys, "preprocess", "--data", shard.parent, "--cache", tmp_path / "fail",
                           "--stages", "kinematics", "--workers", "0", "--quiet")
    assert status == 1 and len(err.splitlines()) == 1
    assert f"{shard}, record {len(records) - 1}, byte {last}: corrupt record: truncated" in err

    summary = _kinematics(shard.parent, tmp_path / "cache", on_error="skip")
    tally = summary["stages"]["kinematics"]
    assert tally["rows"] == len(records) - 1 and (tally["lost_frames"], tally["lost_bytes"]) == (1, end - last)


def test_an_empty_shard_fails_by_default_and_is_counted_as_skipped_with_skip(synthetic_data, tmp_path, capsys):
    shard = _one_val_shard(synthetic_data, tmp_path)
    empty = shard.with_name(shard.name.replace("-00000-of-", "-00001-of-"))
    empty.write_bytes(b"")
    status, _, err = _main(capsys, "preprocess", "--data", shard.parent, "--cache", tmp_path / "cache",
                           "--stages", "kinematics", "--workers", "0", "--quiet")
    assert status == 1 and err.strip() == (f"mtrvp preprocess: bad input: {empty}, byte 0: empty shard: "
                                           f"the file is empty (0 bytes): no records")
    summary = _kinematics(shard.parent, tmp_path / "cache", on_error="skip")
    assert summary["stages"]["kinematics"]["skipped"] == {"empty shard": 1}
    assert summary["stages"]["kinematics"]["lost_frames_known"] is False
    assert summarize_shards([shard.parent], progress=False)["problems"] == [
        f"{empty}, byte 0: empty shard: the file is empty (0 bytes): no records"]


def test_a_default_rerun_over_a_cache_with_skips_fails_naming_the_shards(synthetic_data, tmp_path, capsys):
    shard = _one_val_shard(synthetic_data, tmp_path)
    _, offset, length = list(index_records(shard))[1]
    _flip(shard, offset + 3)  # record 1's length: resync finds record 2
    cache = tmp_path / "cache"
    args = ("preprocess", "--data", shard.parent, "--cache", cache, "--stages", "kinematics", "--workers", "0",
            "--quiet")
    status, out, _ = _main(capsys, *args, "--on-error", "skip")
    assert status == 0
    assert f"skipped: 1 corrupt record (1 frames lost, {length + FRAMING_BYTES} bytes unreadable)" in out
    status, _, err = _main(capsys, *args)
    assert status == 1 and len(err.splitlines()) == 1
    assert f"of 1 shards were made with --on-error skip and lack 1 frames of bad input: {shard.name}" in err
    status, out, _ = _main(capsys, *args, "--on-error", "skip")
    assert status == 0 and "nothing to do" in out
