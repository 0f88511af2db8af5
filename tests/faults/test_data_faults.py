"""Fault injection on the data side: damaged shards, a cache that records skips, a full or
read-only disk, paths and options that are not what they should be.

Each test is one row of the table "What it promises under faults" (docs/faults.md). The promise: a
damaged record costs that record and says how many bytes and records were lost; a default run
never passes over a loss in silence; a mistake is one line naming the path and the cause, exit 1
or 2, with nothing already written lost.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import BadInput
from features import manifest
from features.kinematics import read_kinematics
from features.store import SIDE_TOKENS_GROUP, read_embeddings, shard_groups
from pipeline.inspect import summarize_shards
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.slim import FRONT_CAMERAS
from tests.faults.conftest import SMALL_FILESYSTEM_BYTES
from tests.support.cli import run_cli
from wod_e2e.frames import keep_cameras, parse_frame
from wod_e2e.schema import CameraName
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import FRAMING_BYTES, index_records, read_records, write_records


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
    status, _, err = run_cli(capsys, "preprocess", "--data", shard.parent, "--cache", tmp_path / "fail",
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
    status, _, err = run_cli(capsys, "preprocess", "--data", shard.parent, "--cache", tmp_path / "cache",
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
    status, out, _ = run_cli(capsys, *args, "--on-error", "skip")
    assert status == 0
    assert f"skipped: 1 corrupt record (1 frames lost, {length + FRAMING_BYTES} bytes unreadable)" in out
    status, _, err = run_cli(capsys, *args)
    assert status == 1 and len(err.splitlines()) == 1
    assert f"of 1 shards were made with --on-error skip and lack 1 frames of bad input: {shard.name}" in err
    status, out, _ = run_cli(capsys, *args, "--on-error", "skip")
    assert status == 0 and "nothing to do" in out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_full_disk_stops_preprocess_with_one_line_and_keeps_what_was_committed(synthetic_data, synthetic_cache,
                                                                                  small_filesystem, capsys):
    cache = small_filesystem / "cache"
    # Room for about half of this cache (tmpfs holds whole 4 KiB pages): the run fills the disk partway.
    (small_filesystem / "filler").write_bytes(b"\0" * (SMALL_FILESYSTEM_BYTES - 200_000))
    args = ("preprocess", "--data", synthetic_data, "--cache", cache, "--encoders", "thumbnail", "--token-grid", "none",
            "--workers", "0", "--quiet")  # without tokens: the whole cache fits the filesystem once emptied
    status, _, err = run_cli(capsys, *args)
    assert status == 1 and len(err.splitlines()) == 1, err
    assert err.startswith(f"mtrvp preprocess: error: {cache}/") and err.strip().endswith(": no space left on device")
    committed = manifest.entries(cache)
    assert 0 < len(committed) < 2 * len(find_shards(synthetic_data))
    assert all((cache / entry["output"]).exists() for entry in committed)
    assert not list(cache.rglob("*.tmp-*"))  # the unfinished output was removed

    (small_filesystem / "filler").unlink()
    status, out, _ = run_cli(capsys, *args)
    assert status == 0 and f"({len(committed)} already up to date)" in out
    for split in ("training", "val", "test"):
        assert read_kinematics(cache, split).equals(read_kinematics(synthetic_cache, split))
        a, b = read_embeddings(cache, "thumbnail", split), read_embeddings(synthetic_cache, "thumbnail", split)
        assert list(a[0]) == list(b[0]) and np.array_equal(a[1], b[1])


def test_a_read_only_cache_that_is_up_to_date_succeeds_and_one_with_work_is_refused(synthetic_data, tmp_path,
                                                                                    read_only, capsys):
    cache = tmp_path / "cache"
    args = ("preprocess", "--data", synthetic_data, "--cache", cache, "--workers", "0", "--quiet")
    assert run_cli(capsys, *args, "--stages", "kinematics")[0] == 0
    before = _files(cache)
    read_only(cache)
    status, out, _ = run_cli(capsys, *args, "--stages", "kinematics")
    assert status == 0 and "nothing to do" in out
    status, _, err = run_cli(capsys, *args, "--encoders", "thumbnail", "--token-grid", "none")
    assert status == 2 and err.strip() == (
        f"mtrvp preprocess: error: cache {cache} is read-only here, and {len(find_shards(synthetic_data))} outputs "
        f"of {len(find_shards(synthetic_data))} shards need writing: give a --cache this process can write")
    assert _files(cache) == before


@pytest.mark.parametrize("mistake, expected", [
    (("preprocess", "--cache", "{file}"), "--cache {file} is a file, not a directory"),
    (("preprocess", "--data", "{file}"), "data directory {file} is a file"),
    (("preprocess", "--device", "bogus"), "device 'bogus': choose cpu, cuda or cuda:N"),
    (("preprocess", "--device", "cpu:1"), "device 'cpu:1': choose cpu, cuda or cuda:N"),
    (("preprocess", "--batch-size", "0"), "--batch-size must be at least 1, got 0"),
    (("preprocess", "--workers", "-1"), "--workers must be 0 (in the main process) or more, got -1"),
    (("preprocess", "--token-grid", "none", "--side-cameras"),
     "--side-cameras stores tokens on the --token-grid's cells per camera: give a grid, not --token-grid none"),
    (("synth", "--out", "{file}"), "--out {file} is a file, not a directory"),
    (("slim", "--out", "{file}"), "--out {file} is a file, not a directory"),
    (("inspect", "{empty}"), ("no shards in {empty} (named like 'training_<stamp>.tfrecord-00000-of-00263', "
                              "or given by name)")),
])
def test_a_path_or_option_that_cannot_work_is_one_line_exit_2_and_writes_nothing(synthetic_data, tmp_path, capsys,
                                                                                  mistake, expected):
    file, empty, cache = tmp_path / "a_file", tmp_path / "empty", tmp_path / "cache"
    file.write_text("not a directory")
    empty.mkdir()
    assert run_cli(capsys, "preprocess", "--data", synthetic_data, "--cache", cache, "--stages", "kinematics",
                 "--workers", "0", "--quiet")[0] == 0
    before = _files(cache)
    command, *options = (part.format(file=file, empty=empty) for part in mistake)
    defaults = {"preprocess": ["--data", synthetic_data, "--cache", cache, "--stages", "kinematics"],
                "synth": [], "slim": ["--data", synthetic_data], "inspect": []}[command]
    given = dict(zip(options[::2], options[1::2])) if command != "inspect" else {}
    args = [a for k, v in zip(defaults[::2], defaults[1::2]) if k not in given for a in (k, v)] + options
    status, _, err = run_cli(capsys, command, *args, "--quiet")
    assert status == 2 and err.strip() == f"mtrvp {command}: error: {expected.format(file=file, empty=empty)}"
    assert _files(cache) == before and file.read_text() == "not a directory" and not any(empty.iterdir())


def test_a_frame_without_its_side_cameras_fails_the_side_tokens_in_one_line_or_only_they_skip_it(synthetic_data,
                                                                                                tmp_path, capsys):
    shard = _one_val_shard(synthetic_data, tmp_path)
    records = [payload for _, payload in read_records(shard)]
    records[2] = keep_cameras(records[2], frozenset(int(CameraName[name]) for name in FRONT_CAMERAS))  # a front3 frame
    write_records(shard, records)
    frame, offset = parse_frame(records[2]).name, list(index_records(shard))[2][1]
    status, _, err = run_cli(capsys, "preprocess", "--data", shard.parent, "--cache", tmp_path / "fail", "--encoders",
                           "thumbnail", "--side-cameras", "--workers", "0", "--quiet")
    (line,) = err.strip().splitlines()
    assert status == 1 and line.startswith(
        f"mtrvp preprocess: bad input: {shard}, record 2, byte {offset}, frame {frame}, field images[SIDE_LEFT]: "
        "missing camera: no image for SIDE_LEFT, SIDE_RIGHT (--side-cameras reads them"), line
    summary = preprocess(PreprocessConfig(data=shard.parent, cache=tmp_path / "skip", encoders=("thumbnail",),
                                          side_cameras=True, on_error="skip", workers=0), progress=False)
    skipped = {stage: tally["skipped"] for stage, tally in summary["stages"].items()}
    assert skipped == {"kinematics": {}, "images/thumbnail": {}, "tokens/thumbnail": {},
                       "side_tokens/thumbnail": {"missing camera": 1}}  # bad input for that output only
    group = shard_groups(tmp_path / "skip", "thumbnail", "val")[0]
    names, present = group["frame_names"][:], group[SIDE_TOKENS_GROUP]["present"][:]
    assert len(names) == len(records) and list(names[~present]) == [frame]
    (entry,) = manifest.read_entry(tmp_path / "skip", "side_tokens/thumbnail", shard.name)["skipped"]
    assert (entry["record"], entry["offset"], entry["frame"]) == (2, offset, frame)


def test_a_rerun_without_the_checkpoint_option_reuses_the_one_recorded_in_the_cache(synthetic_data, tmp_path,
                                                                                   capsys, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # a lookup of the default checkpoint would fail here
    shard = _one_val_shard(synthetic_data, tmp_path)
    args = ("preprocess", "--data", shard.parent, "--cache", tmp_path / "cache", "--stages", "images",
            "--encoders", "vit", "--token-grid", "none", "--workers", "0", "--quiet")
    assert run_cli(capsys, *args, "--vit", "tiny")[0] == 0
    assert manifest.read_checkpoints(tmp_path / "cache") == {"vit": "tiny"}
    status, out, err = run_cli(capsys, *args)
    assert status == 0, err
    assert out.splitlines() == ["preprocess: nothing to do: all 1 outputs of 1 shards are up to date",
                                "  checkpoints as recorded in the cache: vit tiny (give --vit to change)"]


def test_weights_that_are_nowhere_fail_at_once_with_one_line_saying_how_to_get_them(synthetic_data, tmp_path,
                                                                                    capsys, monkeypatch):
    import huggingface_hub

    from features import weights

    shard = _one_val_shard(synthetic_data, tmp_path)
    args = ("preprocess", "--data", shard.parent, "--cache", tmp_path / "cache", "--stages", "images",
            "--encoders", "vit", "--workers", "0", "--quiet", "--vit")
    status, _, err = run_cli(capsys, *args, tmp_path / "no" / "such" / "dir")
    assert status == 2 and err.strip() == (f"mtrvp preprocess: error: vit checkpoint directory "
                                           f"{tmp_path / 'no' / 'such' / 'dir'} does not exist (and it is not a "
                                           f"Hub name)")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    status, _, err = run_cli(capsys, *args, "mtrvp-tests/not-a-cached-model")
    assert status == 2 and len(err.splitlines()) == 1
    assert "not in the Hugging Face cache, and the Hub is off (HF_HUB_OFFLINE)" in err
    assert "run `hf download mtrvp-tests/not-a-cached-model`" in err
    # Online but unreachable (a port where nothing listens): one probe, then the same line.
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.setattr(huggingface_hub.constants, "ENDPOINT", "http://127.0.0.1:9")
    started = time.monotonic()
    status, _, err = run_cli(capsys, *args, "mtrvp-tests/not-a-cached-model")
    assert status == 2 and len(err.splitlines()) == 1 and "the Hub cannot be reached" in err
    assert time.monotonic() - started < weights.HUB_PROBE_S + 20  # loading torch included; no retries for minutes


def _val_and_test_shard(synthetic_data, directory: Path) -> Path:
    """A data directory holding one val and one test shard of the synthetic release."""
    directory.mkdir()
    for split in ("val", "test"):
        shutil.copy(find_shards(synthetic_data, (split,))[0].path, directory)
    return directory


def test_another_data_directory_is_refused_and_a_moved_copy_is_not(synthetic_data, tmp_path, capsys):
    first = _val_and_test_shard(synthetic_data, tmp_path / "first")
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(find_shards(synthetic_data, ("val",))[1].path, other)  # another shard: another dataset
    cache = tmp_path / "cache"
    args = ("--cache", cache, "--stages", "kinematics", "--workers", "0", "--quiet")
    assert run_cli(capsys, "preprocess", "--data", first, *args)[0] == 0
    before = _files(cache)
    status, _, err = run_cli(capsys, "preprocess", "--data", other, *args)
    assert status == 2 and len(err.splitlines()) == 1
    assert (f"cache {cache} holds the outputs of the shards in {first}, and {other} lacks 2 of them" in err
            and "give it a --cache of its own" in err)
    assert _files(cache) == before
    moved = tmp_path / "moved"
    shutil.copytree(first, moved)
    status, _, _ = run_cli(capsys, "preprocess", "--data", moved, *args)
    assert status == 0  # the same shards (names and sizes) elsewhere: the same dataset
    assert manifest.read_data(cache)["data_dir"] == str(moved)


def test_reading_a_cache_whose_outputs_are_of_an_older_shard_is_refused(synthetic_data, tmp_path, capsys):
    from common.errors import UsageError
    from features.dataset import load_split

    data = _val_and_test_shard(synthetic_data, tmp_path / "data")
    cache = tmp_path / "cache"
    args = ("--data", data, "--cache", cache, "--stages", "kinematics", "--workers", "0", "--quiet")
    assert run_cli(capsys, "preprocess", *args)[0] == 0
    load_split(cache, "test")
    val = find_shards(data, ("val",))[0].path
    _, last, _ = list(index_records(val))[-1]
    val.write_bytes(val.read_bytes()[:last])  # a new version of the val shard: one frame fewer
    assert run_cli(capsys, "preprocess", *args, "--splits", "test")[0] == 0  # the val outputs are now stale
    with pytest.raises(UsageError) as caught:
        load_split(cache, "test")
    assert str(caught.value) == (f"cache {cache} holds outputs of 1 shards that are not the shards of its data "
                                 f"directory {data} ({val.name}): rerun `cli.py preprocess --data {data} --cache "
                                 f"{cache}` to remake changed shards; outputs of another directory's shards must "
                                 f"be removed from the cache")
    assert run_cli(capsys, "preprocess", *args)[0] == 0  # the command it names
    assert len(load_split(cache, "val").frame_names) == len(list(index_records(val)))


def test_the_preprocess_command_a_missing_split_suggests_works_as_printed(synthetic_data, tmp_path, capsys):
    import shlex

    from common.errors import UsageError

    data = _val_and_test_shard(synthetic_data, tmp_path / "data")
    cache = tmp_path / "cache"
    assert run_cli(capsys, "preprocess", "--data", data, "--cache", cache, "--splits", "val", "--stages", "kinematics",
                 "--workers", "0", "--quiet")[0] == 0
    with pytest.raises(UsageError) as caught:
        read_kinematics(cache, "test")
    hint = str(caught.value).split("`")[1]
    assert hint == f"cli.py preprocess --data {data} --cache {cache} --splits test --stages kinematics"
    assert run_cli(capsys, *shlex.split(hint)[1:], "--workers", "0", "--quiet")[0] == 0
    assert read_kinematics(cache, "test").num_rows == len(list(index_records(find_shards(data, ("test",))[0].path)))


def test_synth_and_slim_into_a_read_only_folder_are_one_line(synthetic_data, tmp_path, read_only, capsys):
    out = tmp_path / "out"
    out.mkdir()
    read_only(out)
    status, _, err = run_cli(capsys, "synth", "--out", out, "--training-sequences", "2", "--val-sequences", "1",
                           "--test-sequences", "1", "--image-scale", "0.1", "--workers", "1", "--quiet")
    assert status == 1 and err.strip() == f"mtrvp synth: error: {out}: read-only file system"
    status, _, err = run_cli(capsys, "slim", "--data", synthetic_data, "--out", out, "--workers", "1", "--quiet")
    first = find_shards(synthetic_data)[0].name
    assert status == 1 and err.strip() == f"mtrvp slim: error: {out / first}: read-only file system"
    assert not any(out.iterdir())
