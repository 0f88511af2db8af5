from pathlib import Path

import cv2
import numpy as np
import pytest

import cli
from pipeline.inspect import format_summary, jpeg_size, summarize_shards
from wod_e2e import schema
from wod_e2e.frames import encode_frame, parse_frame
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import index_records, read_records, write_records

RECORDS = 4  # records of each test shard


def _messages(synthetic_data):
    shard = find_shards(synthetic_data, ("val",))[0]
    return [schema.E2EDFrame.FromString(payload) for _, payload in read_records(shard.path)][:RECORDS]


def _shard(directory, messages, name="val_202504211843.tfrecord-00000-of-00001"):
    path = directory / name
    write_records(path, [m if isinstance(m, bytes) else m.SerializeToString() for m in messages])
    return path


def _drop_camera(message, camera):
    kept = [image for image in message.frame.images if image.name != camera]
    del message.frame.images[:]
    message.frame.images.extend(kept)
    return message


def _inspect(capsys, *paths):
    code = cli.main(["inspect", *map(str, paths), "--quiet"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_a_clean_split_passes_and_side_files_matched_by_a_glob_are_set_aside(synthetic_data, capsys):
    paths = sorted(synthetic_data.glob("val_*")) + sorted(synthetic_data.glob("test_*"))
    assert any(p.suffix == ".json" for p in paths) and any(p.suffix == ".txt" for p in paths)
    code, out, _ = _inspect(capsys, *paths)
    assert code == 0 and "problems: 0" in out
    assert f"set aside, not shards: {schema.CLUSTER_FILE}" in out
    summary = summarize_shards(paths, progress=False)
    assert summary["shards"] == len(find_shards(synthetic_data, ("val", "test")))
    assert summarize_shards([synthetic_data], progress=False)["frames"] == sum(
        1 for shard in find_shards(synthetic_data) for _ in read_records(shard.path))


def test_a_front_only_copy_has_no_problem(synthetic_data, tmp_path, capsys):
    messages = _messages(synthetic_data)
    for message in messages:
        for camera in set(schema.CameraName) - set(schema.PANORAMA_CAMERAS):
            _drop_camera(message, camera)
    code, out, _ = _inspect(capsys, _shard(tmp_path, messages))
    assert code == 0 and "problems: 0" in out
    assert "SIDE_LEFT" in out  # still calibrated, with no image in any frame
    summary = summarize_shards([tmp_path], progress=False)
    assert {name: c["frames"] for name, c in summary["cameras"].items() if c["frames"]} == {
        camera.name: RECORDS for camera in schema.PANORAMA_CAMERAS}


def _wrong_size_jpeg():
    return cv2.imencode(".jpg", np.zeros((10, 12, 3), np.uint8))[1].tobytes()


def _image(message, camera):
    return next(image for image in message.frame.images if image.name == camera)


def _set_image(message, camera, jpeg):
    _image(message, camera).image = jpeg
    return message


def _short_past(message):
    message.past_states.pos_x.pop()
    return message


FAULTS = {
    # name: (how the record at index 2 is changed, reason, field)
    "missing panorama camera": (lambda m: _drop_camera(m, schema.CameraName.FRONT), "missing camera", "images[FRONT]"),
    "a camera the others have": (lambda m: _drop_camera(m, schema.CameraName.REAR), "missing camera", "images[REAR]"),
    "not a JPEG": (lambda m: _set_image(m, schema.CameraName.FRONT_LEFT, b"\xff\xd8 garbage"), "bad image",
                   "images[FRONT_LEFT]"),
    "truncated JPEG": (lambda m: _set_image(m, schema.CameraName.SIDE_RIGHT,
                                            _image(m, schema.CameraName.SIDE_RIGHT).image[:-100]),
                       "bad image", "images[SIDE_RIGHT]"),
    "JPEG of the wrong size": (lambda m: _set_image(m, schema.CameraName.REAR_LEFT, _wrong_size_jpeg()), "bad image",
                               "images[REAR_LEFT]"),
    "bad state array": (_short_past, "bad frame", "past_states.pos_x"),
}


@pytest.mark.parametrize("fault", FAULTS)
def test_each_problem_names_file_record_offset_frame_and_field_and_exits_1(synthetic_data, tmp_path, capsys, fault):
    change, reason, field = FAULTS[fault]
    messages = _messages(synthetic_data)
    messages[2] = change(messages[2])
    path = _shard(tmp_path, messages)
    offset = sum(len(m.SerializeToString()) + 16 for m in messages[:2])
    code, out, err = _inspect(capsys, path)
    assert code == 1 and "problems: 1" in out
    assert err.strip() == "mtrvp inspect: bad input: problems found: 1 in 1 shards, listed above"
    assert f"  {path}, record 2, byte {offset}, frame {messages[2].frame.context.name}, field {field}: {reason}: " in out


def test_framing_problems_empty_truncated_and_corrupt_shards(synthetic_data, tmp_path, capsys):
    payloads = [m.SerializeToString() for m in _messages(synthetic_data)]
    empty = tmp_path / "val_x.tfrecord-00000-of-00003"
    empty.write_bytes(b"")
    truncated = _shard(tmp_path, payloads, "val_x.tfrecord-00001-of-00003")
    truncated.write_bytes(truncated.read_bytes()[:-1000])
    corrupt = _shard(tmp_path, payloads, "val_x.tfrecord-00002-of-00003")
    data = bytearray(corrupt.read_bytes())
    data[100] ^= 0xFF  # inside record 0's data
    corrupt.write_bytes(bytes(data))
    code, out, _ = _inspect(capsys, empty, truncated, corrupt)
    assert code == 1 and "problems: 3" in out
    assert f"{empty}, byte 0: empty shard: the file is empty (0 bytes)" in out
    last = sum(len(p) + 16 for p in payloads[:-1])
    assert f"{truncated}, record {len(payloads) - 1}, byte {last}: corrupt record: truncated data" in out
    assert f"{corrupt}, record 0, byte 0: corrupt record: data CRC mismatch" in out
    summary = summarize_shards([empty, truncated, corrupt], progress=False)
    assert summary["frames"] == (len(payloads) - 1) + (len(payloads) - 1)  # what is readable is still counted


def test_decode_all_decodes_every_frame(synthetic_data, tmp_path):
    messages = _messages(synthetic_data)
    path = _shard(tmp_path, messages)
    first = summarize_shards([path], progress=False)
    every = summarize_shards([path], progress=False, decode="all")
    assert first["problems"] == every["problems"] == []
    assert every["cameras"] == first["cameras"]


@pytest.mark.parametrize("height, width", [(1079, 972), (587, 972), (8, 8), (13, 301)])
def test_jpeg_size_reads_what_opencv_decodes(height, width):
    rng = np.random.default_rng(height)
    for quality, progressive in ((95, 0), (40, 1)):
        ok, jpeg = cv2.imencode(".jpg", rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
                                [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_PROGRESSIVE, progressive])
        assert jpeg_size(jpeg.tobytes()) == (width, height)
        assert jpeg_size(jpeg.tobytes()[:-2]) is None  # no end marker


def _shard_with_problems(synthetic_data, directory: Path) -> tuple[Path, int, int]:
    """Five val frames; record 1's data CRC broken, record 3 parses but has 10 past states.
    Returns (path, record 1's offset, record 3's offset)."""
    payloads = [payload for _, payload in read_records(find_shards(synthetic_data, ("val",))[0].path)][:5]
    frame = parse_frame(payloads[3])
    payloads[3] = encode_frame(frame.name, frame.intent, frame.past_states[:10], frame.future_states,
                               frame.rater_trajectories, list(frame.rater_scores),
                               {c: bytes(v) for c, v in frame.images.items()}, frame.calibrations)
    path = directory / "val_202504211843.tfrecord-00000-of-00001"
    write_records(path, payloads)
    offsets = [offset for _, offset, _ in index_records(path)]
    raw = bytearray(path.read_bytes())
    raw[offsets[1] + 12 + 40] ^= 0xFF  # inside record 1's data: its data CRC no longer matches
    path.write_bytes(bytes(raw))
    return path, offsets[1], offsets[3]


def test_inspect_lists_every_corrupt_record_and_bad_frame(synthetic_data, tmp_path):
    path, corrupt_offset, bad_offset = _shard_with_problems(synthetic_data, tmp_path)
    summary = summarize_shards([path], progress=False)
    assert summary["frames"] == 3  # records 0, 2 and 4
    problems = summary["problems"]
    assert len(problems) == 2
    assert f"record 1, byte {corrupt_offset}" in problems[0] and "data CRC mismatch" in problems[0]
    assert f"record 3, byte {bad_offset}" in problems[1] and "past" in problems[1]
    assert all(str(path) in problem for problem in problems)
    assert "problems: 2" in format_summary(summary)


def test_inspect_reports_a_truncated_shard_and_counts_the_frames_before_the_cut(synthetic_data, tmp_path):
    shard = find_shards(synthetic_data, ("test",))[0].path
    records = list(index_records(shard))
    cut = tmp_path / shard.name
    cut.write_bytes(shard.read_bytes()[:records[-1][1] + 20])  # the last record loses its data
    summary = summarize_shards([cut], progress=False)
    assert summary["frames"] == len(records) - 1
    assert len(summary["problems"]) == 1 and "truncated" in summary["problems"][0]
