import struct

import crc32c
import pytest

from common.errors import BadInput
from wod_e2e import tfrecord

PAYLOADS = [b"first", b"", b"x" * 70_000, bytes(range(256)) * 3]


def _offsets(payloads):
    offsets, offset = [], 0
    for payload in payloads:
        offsets.append(offset)
        offset += 8 + 4 + len(payload) + 4
    return offsets


@pytest.fixture
def shard(tmp_path):
    path = tmp_path / "training_x.tfrecord-00000-of-00001"
    assert tfrecord.write_records(path, PAYLOADS) == len(PAYLOADS)
    return path


def test_masked_crc_matches_the_tfrecord_definition():
    # TensorFlow's mask: rotate right by 15 bits and add a constant, on the CRC32C of the data.
    crc = crc32c.crc32c(b"abc")
    assert tfrecord.masked_crc(b"abc") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_round_trip_yields_payloads_and_offsets(shard):
    records = list(tfrecord.read_records(shard))
    assert [payload for _, payload in records] == PAYLOADS
    assert [offset for offset, _ in records] == _offsets(PAYLOADS)


def test_framing_is_the_tfrecord_layout(shard):
    data = shard.read_bytes()
    length, length_crc = struct.unpack("<QI", data[:12])
    assert length == len(PAYLOADS[0])
    assert length_crc == tfrecord.masked_crc(data[:8])
    assert data[12:12 + length] == PAYLOADS[0]
    assert struct.unpack("<I", data[12 + length:16 + length])[0] == tfrecord.masked_crc(PAYLOADS[0])


def test_index_and_read_at_agree_with_a_scan(shard):
    index = list(tfrecord.index_records(shard))
    assert index == [(k, o, len(p)) for k, (o, p) in enumerate(zip(_offsets(PAYLOADS), PAYLOADS))]
    for k, offset, _ in index:
        assert tfrecord.read_record_at(shard, offset, k) == PAYLOADS[k]
    offset = index[2][1]
    assert [p for _, p in tfrecord.read_records(shard, start_offset=offset, start_index=2, count=1)] == [PAYLOADS[2]]


def _corrupt(path, position):
    data = bytearray(path.read_bytes())
    data[position] ^= 0x01
    path.write_bytes(bytes(data))


def test_flipped_data_byte_names_file_record_and_offset(shard):
    offset = _offsets(PAYLOADS)[2]
    _corrupt(shard, offset + 12 + 100)
    with pytest.raises(BadInput) as caught:
        list(tfrecord.read_records(shard))
    error = caught.value
    assert (error.file, error.record, error.offset) == (str(shard), 2, offset)
    assert "data CRC mismatch" in str(error) and str(shard) in str(error) and "record 2" in str(error)
    with pytest.raises(BadInput, match="data CRC"):
        tfrecord.read_record_at(shard, offset, 2)


def test_bad_data_crc_can_be_skipped_and_reading_goes_on(shard):
    _corrupt(shard, _offsets(PAYLOADS)[1] + 12 + 0)  # the empty payload: this hits its data CRC
    errors = []
    payloads = [p for _, p in tfrecord.read_records(shard, on_bad=errors.append)]
    assert payloads == [PAYLOADS[0], PAYLOADS[2], PAYLOADS[3]]
    assert [e.record for e in errors] == [1]


def test_flipped_length_byte_raises_or_is_passed_on_and_reading_resyncs(shard):
    offsets = _offsets(PAYLOADS)
    _corrupt(shard, offsets[2] + 1)
    with pytest.raises(BadInput, match="length CRC mismatch") as caught:
        list(tfrecord.read_records(shard))
    assert (caught.value.record, caught.value.offset) == (2, offsets[2])
    with pytest.raises(BadInput, match="length CRC mismatch"):
        list(tfrecord.index_records(shard))
    # Passed on: the next record is found by both CRCs, and the loss is exactly record 2's bytes.
    errors = []
    assert [p for _, p in tfrecord.read_records(shard, on_bad=errors.append)] == [PAYLOADS[k] for k in (0, 1, 3)]
    [error] = errors
    assert (error.record, error.offset, error.lost_bytes, error.lost_records) == (2, offsets[2],
                                                                                 offsets[3] - offsets[2], 1)
    assert f"{offsets[3] - offsets[2]} bytes unreadable up to byte {offsets[3]}" in str(error)
    indexed = []
    assert [(k, o) for k, o, _ in tfrecord.index_records(shard, on_bad=indexed.append)] == [
        (k, offsets[k]) for k in (0, 1, 3)]
    assert [(e.offset, e.lost_bytes) for e in indexed] == [(offsets[2], offsets[3] - offsets[2])]


def test_two_damaged_headers_in_a_row_lose_their_bytes_and_say_the_count_is_unknown(shard):
    offsets = _offsets(PAYLOADS)
    _corrupt(shard, offsets[1] + 9)  # record 1's length CRC
    _corrupt(shard, offsets[2] + 0)  # record 2's length
    errors = []
    assert [p for _, p in tfrecord.read_records(shard, on_bad=errors.append)] == [PAYLOADS[0], PAYLOADS[3]]
    [error] = errors
    assert (error.offset, error.lost_bytes, error.lost_records) == (offsets[1], offsets[3] - offsets[1], None)
    assert "at least 1 record lost" in str(error)


def test_a_damaged_last_header_loses_the_rest_of_the_file(shard):
    offsets = _offsets(PAYLOADS)
    _corrupt(shard, offsets[3] + 3)
    errors = []
    assert [p for _, p in tfrecord.read_records(shard, on_bad=errors.append)] == PAYLOADS[:3]
    [error] = errors
    assert (error.lost_bytes, error.lost_records) == (shard.stat().st_size - offsets[3], 1)
    assert "up to the end of the file" in str(error)


@pytest.mark.parametrize("cut", [5, 12 + 3, 16 + 3])
def test_truncated_tail_is_reported_after_the_good_records(shard, cut):
    last = _offsets(PAYLOADS)[3]
    shard.write_bytes(shard.read_bytes()[:last + cut])
    seen = []
    with pytest.raises(BadInput, match="truncated") as caught:
        for _, payload in tfrecord.read_records(shard):
            seen.append(payload)
    assert seen == PAYLOADS[:3]
    assert (caught.value.record, caught.value.offset) == (3, last)
    assert (caught.value.lost_bytes, caught.value.lost_records) == (cut, 1)
    with pytest.raises(BadInput, match="truncated"):
        list(tfrecord.index_records(shard))


def test_write_is_atomic(tmp_path):
    path = tmp_path / "shard"
    tfrecord.write_records(path, [b"old"])

    def failing():
        yield b"new"
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        tfrecord.write_records(path, failing())
    assert [p for _, p in tfrecord.read_records(path)] == [b"old"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard"]


def test_payloads_are_views_that_stay_valid_after_the_reader_moves_on(tmp_path):
    # Records of several pages each: the reader drops the pages behind it as it goes, and a kept
    # view must still read the record's bytes (the pages come back from the file).
    path = tmp_path / "shard"
    payloads = [bytes([k]) * (3 * 4096 + 17 * k) for k in range(6)]
    tfrecord.write_records(path, payloads)
    kept = [payload for _, payload in tfrecord.read_records(path)]
    assert all(isinstance(payload, memoryview) and payload.readonly for payload in kept)
    assert [bytes(payload) for payload in kept] == payloads


def test_empty_shard_has_no_records(tmp_path):
    path = tmp_path / "shard"
    assert tfrecord.write_records(path, []) == 0
    assert list(tfrecord.read_records(path)) == [] and list(tfrecord.index_records(path)) == []


def test_read_at_checks_only_its_own_record(shard):
    _corrupt(shard, _offsets(PAYLOADS)[2] + 12 + 100)
    offset = _offsets(PAYLOADS)[3]
    assert tfrecord.read_record_at(shard, offset, 3) == PAYLOADS[3]
    with pytest.raises(BadInput, match="no record at this offset"):
        tfrecord.read_record_at(shard, shard.stat().st_size)
