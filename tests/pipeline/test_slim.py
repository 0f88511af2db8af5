import dataclasses
import shutil

import numpy as np
import pytest

from common.errors import BadInput
from features.kinematics import read_kinematics
from features.store import read_embeddings
from pipeline import slim
from pipeline.inspect import summarize_shards
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.synth.release import generate
from wod_e2e import schema
from wod_e2e.frames import parse_frame
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import read_records, write_records

FRONT = {int(schema.CameraName[name]) for name in slim.FRONT_CAMERAS}


def _frames(path):
    return [parse_frame(payload) for _, payload in read_records(path)]


@pytest.fixture(scope="module")
def front_only(synthetic_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("front3")
    summary = slim.slim(slim.SlimConfig(data=synthetic_data, out=out, workers=1), progress=False)
    return out, summary


def test_the_copy_is_the_release_layout_with_the_front_cameras_only(synthetic_data, front_only):
    out, summary = front_only
    names = sorted(p.name for p in synthetic_data.iterdir())
    assert sorted(p.name for p in out.iterdir() if p.name != slim.RECORD_DIR) == names
    for name in schema.SIDE_FILES:
        assert (out / name).read_bytes() == (synthetic_data / name).read_bytes()
    for shard in find_shards(synthetic_data):
        originals, copies = _frames(shard.path), _frames(out / shard.name)
        assert [f.name for f in copies] == [f.name for f in originals]
        for original, copy in zip(originals, copies):
            assert {c: bytes(v) for c, v in copy.images.items()} == {
                c: bytes(v) for c, v in original.images.items() if c in FRONT}
            np.testing.assert_array_equal(copy.past_states, original.past_states)
            np.testing.assert_array_equal(copy.future_states, original.future_states)
            assert copy.intent == original.intent and copy.calibrations.keys() == original.calibrations.keys()
            for a, b in zip(copy.rater_trajectories, original.rater_trajectories):
                np.testing.assert_array_equal(a, b)
    sizes_in = sum(s.path.stat().st_size for s in find_shards(synthetic_data))
    sizes_out = sum(s.path.stat().st_size for s in find_shards(out))
    assert (summary["input_bytes"], summary["output_bytes"]) == (sizes_in, sizes_out)
    assert summary["saved_bytes"] == sizes_in - sizes_out > 0
    assert summarize_shards([out], progress=False)["problems"] == []
    assert "GB saved" in slim.format_summary(summary)


def test_synth_rendering_only_the_front_cameras_writes_the_slim_copy_byte_for_byte(front_only, tmp_path):
    """What `synth --cameras` skips is only the work: the shards are those `slim` makes of a full synth."""
    from tests.support.synthetic import SMALL_SYNTH

    out, _ = front_only
    generate(tmp_path, dataclasses.replace(SMALL_SYNTH, cameras=slim.FRONT_CAMERAS), progress=False, workers=1)
    shards = find_shards(tmp_path)
    assert [s.name for s in shards] == [s.name for s in find_shards(out)]
    for shard in shards:
        assert shard.path.read_bytes() == (out / shard.name).read_bytes(), shard.name


def test_every_stage_reads_the_copy_as_it_reads_the_original(synthetic_data, front_only, tmp_path):
    """The planner sees only the front cameras: its kinematics and embeddings are the same."""
    out, _ = front_only
    caches = {}
    for label, data in (("original", synthetic_data), ("copy", out)):
        caches[label] = tmp_path / label
        preprocess(PreprocessConfig(data=data, cache=caches[label], splits=("val",), encoders=("thumbnail",),
                                    workers=0), progress=False)
    columns = ["frame_name", "past_states", "future_xy", "rater_trajectories", "scenario_cluster"]
    assert (read_kinematics(caches["copy"], "val", columns) == read_kinematics(caches["original"], "val", columns))
    names, embeddings = read_embeddings(caches["copy"], "thumbnail", "val")
    original_names, original_embeddings = read_embeddings(caches["original"], "thumbnail", "val")
    assert list(names) == list(original_names)
    np.testing.assert_array_equal(embeddings, original_embeddings)


def _small_copy(synthetic_data, tmp_path):
    """A data directory of two val shards and the side files, to change and copy."""
    data = tmp_path / "data"
    data.mkdir()
    for shard in find_shards(synthetic_data, ("val",)):
        shutil.copy2(shard.path, data / shard.name)
    for name in schema.SIDE_FILES:
        shutil.copy2(synthetic_data / name, data / name)
    return data


def test_a_rerun_copies_only_what_changed(synthetic_data, tmp_path):
    data, out = _small_copy(synthetic_data, tmp_path), tmp_path / "out"
    config = slim.SlimConfig(data=data, out=out, workers=1)
    first = slim.slim(config, progress=False)
    assert first["written"] == 2 and first["current"] == 0
    again = slim.slim(config, progress=False)
    assert again["written"] == 0 and again["current"] == 2 and "nothing to do" in slim.format_summary(again)
    changed = find_shards(data)[1].path
    write_records(changed, [payload for _, payload in read_records(changed)][:2])
    third = slim.slim(config, progress=False)
    assert third["written"] == 1 and third["frames"] == 2
    assert len(_frames(out / changed.name)) == 2
    other = slim.slim(slim.SlimConfig(data=data, out=out, workers=1, cameras=("FRONT",)), progress=False)
    assert other["written"] == 2  # other cameras: every shard again
    assert all(set(f.images) == {int(schema.CameraName.FRONT)} for f in _frames(out / changed.name))


def test_a_copy_with_the_side_cameras_keeps_those_five_and_inspects_clean(synthetic_data, tmp_path):
    data, out = _small_copy(synthetic_data, tmp_path), tmp_path / "out"
    summary = slim.slim(slim.SlimConfig(data=data, out=out, workers=1, cameras=slim.WITH_SIDE_CAMERAS), progress=False)
    assert summary["cameras"] == ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"]
    five = {int(schema.CameraName[name]) for name in slim.WITH_SIDE_CAMERAS}
    for shard in find_shards(out):
        assert all(set(frame.images) == five for frame in _frames(shard.path))
    inspected = summarize_shards([out], progress=False)
    assert inspected["problems"] == [] and inspected["frames"] == sum(len(_frames(s.path)) for s in find_shards(data))


def test_workers_give_the_same_bytes(synthetic_data, tmp_path):
    data = _small_copy(synthetic_data, tmp_path)
    for workers in (1, 2):
        slim.slim(slim.SlimConfig(data=data, out=tmp_path / f"w{workers}", workers=workers), progress=False)
    for shard in find_shards(data):
        assert (tmp_path / "w1" / shard.name).read_bytes() == (tmp_path / "w2" / shard.name).read_bytes()


def test_a_copy_that_differs_from_its_input_never_counts_as_done(synthetic_data, tmp_path, monkeypatch):
    data, out = _small_copy(synthetic_data, tmp_path), tmp_path / "out"
    original = slim.keep_cameras
    monkeypatch.setattr(slim, "keep_cameras", lambda payload, cameras: original(payload, cameras - {1}))
    with pytest.raises(BadInput, match="bad copy: record 0 of the copy at byte 0 differs"):
        slim.slim(slim.SlimConfig(data=data, out=out, workers=1), progress=False)
    assert not any(p.name.startswith("val_") for p in out.iterdir())
    assert not (out / slim.RECORD_DIR).exists()


def test_a_bad_input_record_stops_with_one_line_and_keeps_finished_shards(synthetic_data, tmp_path):
    data, out = _small_copy(synthetic_data, tmp_path), tmp_path / "out"
    bad = find_shards(data)[-1].path  # copied last
    raw = bytearray(bad.read_bytes())
    raw[200] ^= 0xFF
    bad.write_bytes(bytes(raw))
    with pytest.raises(BadInput, match=f"{bad}, record 0, byte 0: corrupt record: data CRC mismatch"):
        slim.slim(slim.SlimConfig(data=data, out=out, workers=1), progress=False)
    good = find_shards(data)[0]
    assert slim.is_current(out, good, list(slim.FRONT_CAMERAS)) and not (out / bad.name).exists()
    assert [p for p in out.rglob("*") if ".tmp-" in p.name] == []
