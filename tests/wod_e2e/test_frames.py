import numpy as np
import pytest

from common.errors import BadInput
from wod_e2e import schema
from wod_e2e.frames import Calibration, encode_frame, parse_frame

RNG = np.random.default_rng(7)
PAST = RNG.normal(size=(16, 6)).astype(np.float32)
FUTURE = RNG.normal(size=(20, 3)).astype(np.float32)
IMAGES = {int(c): bytes(RNG.integers(0, 256, 50 + c, dtype=np.uint8)) for c in schema.CameraName}
CALIBRATIONS = {int(c): Calibration(np.arange(9.0) + c, np.eye(4) * c, 972, 1079) for c in schema.CameraName}
RATERS = [RNG.normal(size=(21, 2)).astype(np.float32), np.zeros((0, 2)), RNG.normal(size=(7, 2)).astype(np.float32)]
SCORES = [8.5, -1.0, 3.0]


def _payload(**overrides):
    fields = dict(name="0a1b2c-3d-042", intent=schema.Intent.GO_LEFT, past_states=PAST, future_states=FUTURE,
                  rater_trajectories=RATERS, rater_scores=SCORES, images=IMAGES, calibrations=CALIBRATIONS)
    fields.update(overrides)
    return encode_frame(**fields)


def _varint(value):
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number, wire_type, body=b""):
    key = _varint(number << 3 | wire_type)
    if wire_type == 2:
        return key + _varint(len(body)) + body
    return key + body


def test_round_trip_of_every_field():
    payload = _payload()
    frame = parse_frame(payload)
    assert (frame.name, frame.sequence_id, frame.frame_index) == ("0a1b2c-3d-042", "0a1b2c-3d", 42)
    assert frame.intent == schema.Intent.GO_LEFT
    np.testing.assert_array_equal(frame.past_states, PAST)
    np.testing.assert_array_equal(frame.future_states, FUTURE)
    assert frame.past_states.dtype == np.float32 and frame.future_states.shape == (20, 3)
    # Only entries scored >= 0 are kept, in order.
    assert len(frame.rater_trajectories) == 2
    np.testing.assert_array_equal(frame.rater_trajectories[0], RATERS[0])
    np.testing.assert_array_equal(frame.rater_trajectories[1], RATERS[2])
    np.testing.assert_array_equal(frame.rater_scores, np.float32([8.5, 3.0]))
    assert {c: bytes(v) for c, v in frame.images.items()} == IMAGES
    for camera, calibration in CALIBRATIONS.items():
        parsed = frame.calibrations[camera]
        np.testing.assert_array_equal(parsed.intrinsics, calibration.intrinsics)
        np.testing.assert_array_equal(parsed.extrinsic, calibration.extrinsic)
        assert (parsed.width, parsed.height) == (972, 1079)
    assert frame.initial_speed == pytest.approx(np.hypot(PAST[-1, 2], PAST[-1, 3]))


def test_without_images_a_frame_is_the_same_but_for_its_images():
    # stage 2 parses so: it reads no JPEG, and the images' fields are not even walked
    full, bare = parse_frame(_payload()), parse_frame(_payload(), images=False)
    assert bare.images == {} and len(full.images) == len(IMAGES)
    assert (bare.name, bare.intent, bare.frame_index) == (full.name, full.intent, full.frame_index)
    for name in ("past_states", "future_states", "rater_scores"):
        np.testing.assert_array_equal(getattr(bare, name), getattr(full, name))
        assert getattr(bare, name).flags.c_contiguous
    for got, expected in zip(bare.rater_trajectories, full.rater_trajectories, strict=True):
        np.testing.assert_array_equal(got, expected)
    assert bare.calibrations.keys() == full.calibrations.keys()


def test_images_are_views_into_the_payload_not_copies():
    payload = _payload()
    frame = parse_frame(payload)
    assert all(view.obj is payload for view in frame.images.values())


def test_test_split_frames_have_no_future():
    assert parse_frame(_payload(future_states=None)).future_states is None


def test_unknown_fields_at_every_level_are_skipped():
    # Real frames carry Frame fields up to 11, Context 3-4 and CameraImage 4-10 that we never read,
    # of every wire type. Appending serialized fields to a message merges them into it.
    unknown = (_field(9, 0, _varint(300)) + _field(10, 1, b"\x00" * 8) + _field(11, 5, b"\x00" * 4)
               + _field(12, 2, b"opaque"))
    image = _field(1, 0, _varint(int(schema.CameraName.FRONT))) + _field(2, 2, b"JPEG") + unknown
    context = _field(3, 2, b"stats") + _field(4, 2, b"laser calibration")
    frame = _field(1, 2, context) + _field(5, 2, b"lasers") + _field(4, 2, image) + _field(11, 0, _varint(1))
    payload = _payload(images={}) + _field(1, 2, frame) + _field(3, 0, _varint(5)) + _field(20, 2, b"?")
    parsed = parse_frame(payload)
    assert bytes(parsed.images[schema.CameraName.FRONT]) == b"JPEG"
    assert parsed.name == "0a1b2c-3d-042"
    np.testing.assert_array_equal(parsed.past_states, PAST)


def _group(number, body=b""):
    """An unknown protobuf group: start-group tag, fields, end-group tag."""
    return _field(number, 3) + body + _field(number, 4)


# A group holding fields of every wire type, a length-delimited field whose bytes look like tags
# (an end-group of field 15 among them), and a nested group.
GROUP = _group(15, _field(1, 0, _varint(7)) + _field(2, 1, b"\x00" * 8) + _field(3, 5, b"\x00" * 4)
               + _field(4, 2, _field(15, 4) + b"\xff\x01") + _group(16, _field(1, 0, _varint(1))))


def test_unknown_groups_at_every_level_are_skipped_as_protobuf_skips_them():
    image = _field(1, 0, _varint(int(schema.CameraName.FRONT))) + GROUP + _field(2, 2, b"JPEG")
    frame = GROUP + _field(4, 2, image) + _group(9)
    payload = GROUP + _payload(images={}) + _field(1, 2, frame) + _group(30, GROUP)
    schema.E2EDFrame.FromString(payload)  # protobuf itself accepts it: a valid message
    parsed = parse_frame(payload)
    assert {c: bytes(v) for c, v in parsed.images.items()} == {int(schema.CameraName.FRONT): b"JPEG"}
    reference = parse_frame(_payload())
    assert parsed.name == reference.name and parsed.intent == reference.intent
    np.testing.assert_array_equal(parsed.past_states, reference.past_states)
    np.testing.assert_array_equal(parsed.rater_scores, reference.rater_scores)


# A tf.train.Example record (features { feature { key: "x" value { int64_list { value: 1 } } } }),
# a JPEG, an unterminated group, a stray end-group, a mismatched end-group, wire type 7.
EXAMPLE = _field(1, 2, _field(1, 2, _field(1, 2, b"x") + _field(2, 2, _field(3, 2, _field(1, 0, b"\x01")))))
NOT_FRAMES = [EXAMPLE, b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", _field(15, 3) + _field(1, 0, b"\x01"),
              _field(13, 4), _field(15, 3) + _field(16, 4), _field(2, 7) + b"\x00"]


@pytest.mark.parametrize("payload", NOT_FRAMES, ids=["tf.Example", "JPEG", "unterminated group", "stray end-group",
                                                     "mismatched end-group", "wire type 7"])
def test_a_record_that_is_not_an_e2ed_frame_is_one_line_saying_so(payload):
    with pytest.raises(BadInput) as caught:
        parse_frame(payload)
    message = str(caught.value)
    assert "not an E2EDFrame" in message and "\n" not in message and "field " in message


def test_field_and_image_order_do_not_matter():
    message = schema.E2EDFrame.FromString(_payload())
    pieces = [_field(number, 2, getattr(message, name).SerializeToString())
              for number, name in ((6, "past_states"), (5, "future_states"))]
    images = [_field(4, 2, image.SerializeToString()) for image in reversed(message.frame.images)]
    context = _field(1, 2, message.frame.context.SerializeToString())
    reordered = b"".join(pieces) + _field(7, 0, _varint(message.intent)) + _field(1, 2, b"".join(images) + context)
    for rated in reversed(message.preference_trajectories):
        reordered += _field(8, 2, rated.SerializeToString())
    parsed = parse_frame(reordered)
    assert {c: bytes(v) for c, v in parsed.images.items()} == IMAGES
    np.testing.assert_array_equal(parsed.past_states, PAST)
    np.testing.assert_array_equal(parsed.rater_scores, np.float32([3.0, 8.5]))


@pytest.mark.parametrize("overrides, field, detail", [
    (dict(past_states=PAST[:15]), "past_states.pos_x", "expected 16 values, got 15"),
    (dict(future_states=FUTURE[:19]), "future_states.pos_x", "expected 20 values, got 19"),
    (dict(past_states=np.where(np.arange(96).reshape(16, 6) == 50, np.nan, PAST)), "past_states", "non-finite"),
    (dict(future_states=np.full((20, 3), np.inf)), "future_states", "non-finite"),
    (dict(intent=9), "intent", "9 is not one of"),
    (dict(name="noindex"), "frame.context.name", "is not '<sequence id>-<frame index>'"),
    (dict(rater_trajectories=[np.full((21, 2), np.nan)], rater_scores=[7.0]), "preference_trajectories[0]",
     "non-finite"),
])
def test_bad_fields_name_the_frame_and_field(overrides, field, detail):
    with pytest.raises(BadInput) as caught:
        parse_frame(_payload(**overrides))
    assert caught.value.field == field
    assert detail in str(caught.value)
    if field != "frame.context.name":
        assert caught.value.frame == "0a1b2c-3d-042"


def test_rater_with_unequal_coordinates_is_rejected():
    message = schema.E2EDFrame.FromString(_payload())
    message.preference_trajectories[0].pos_y.append(1.0)
    with pytest.raises(BadInput, match="same non-zero length"):
        parse_frame(message.SerializeToString())


def test_truncated_message_is_a_clear_error():
    with pytest.raises(BadInput, match="runs past the end"):
        parse_frame(_payload()[:-3])


def test_located_error_names_file_record_and_offset():
    with pytest.raises(BadInput) as caught:
        parse_frame(_payload(past_states=PAST[:3]))
    message = str(caught.value.located(file="val_x.tfrecord-00001-of-00002", record=7, offset=1234))
    assert message.startswith("val_x.tfrecord-00001-of-00002, record 7, byte 1234, frame 0a1b2c-3d-042, "
                              "field past_states.pos_x: bad frame: expected 16 values, got 3")
