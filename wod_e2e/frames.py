"""Parse one serialized `E2EDFrame` into a typed, validated `Frame`.

A frame is ~2.3 MB, almost all of it the eight camera JPEGs. Handing the whole payload to protobuf
would copy those bytes into the message and again into Python objects, only to read a few kilobytes
of states. So the two outer messages (E2EDFrame and Frame) are walked here at the wire-format level,
which protobuf's Python API cannot do without copying, and every small submessage (states, context,
calibrations) is parsed by protobuf itself. The JPEGs come out as zero-copy `memoryview`s into the
payload. Unknown fields, groups (wire types 3 and 4) included, are skipped at every level and no
field or image order is assumed; a non-repeated message field that appears more than once is
merged, as protobuf would. A record that is not an E2EDFrame at all is one error that says so.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from google.protobuf.message import DecodeError

from common.errors import BadInput
from wod_e2e import schema

BAD_FRAME = "bad frame"
FRAME_INDEX_DIGITS = 3  # the release's readers spell a frame's index zero-padded: `<sequence id>-008`

_VARINT, _FIXED64, _LENGTH_DELIMITED, _START_GROUP, _END_GROUP, _FIXED32 = 0, 1, 2, 3, 4, 5
NOT_A_FRAME = "not an E2EDFrame"  # what a wire-format error in a record means


def _number(message_class, field_name: str) -> int:
    return message_class.DESCRIPTOR.fields_by_name[field_name].number


_E2ED_FRAME = _number(schema.E2EDFrame, "frame")
_E2ED_FUTURE = _number(schema.E2EDFrame, "future_states")
_E2ED_PAST = _number(schema.E2EDFrame, "past_states")
_E2ED_INTENT = _number(schema.E2EDFrame, "intent")
_E2ED_PREFERENCE = _number(schema.E2EDFrame, "preference_trajectories")
_FRAME_CONTEXT = _number(schema.Frame, "context")
_FRAME_IMAGES = _number(schema.Frame, "images")
_IMAGE_NAME = _number(schema.CameraImage, "name")
_IMAGE_BYTES = _number(schema.CameraImage, "image")

_PAST_FIELDS = ("pos_x", "pos_y", "vel_x", "vel_y", "accel_x", "accel_y")  # = schema.PAST_COLUMNS
_FUTURE_FIELDS = ("pos_x", "pos_y", "pos_z")  # = schema.FUTURE_COLUMNS
_VX, _VY = schema.PAST_COLUMNS.index("vx"), schema.PAST_COLUMNS.index("vy")


def initial_speed(past_states: np.ndarray) -> np.ndarray:
    """[...] the norm of the last past velocity of past_states [..., 16, 6]: the speed that the
    RFS trust regions scale with."""
    last = past_states[..., -1, :]
    return np.hypot(last[..., _VX], last[..., _VY])


@dataclasses.dataclass(frozen=True)
class Calibration:
    """One camera's calibration: intrinsics f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 (9,) and the
    camera-to-vehicle extrinsic (4, 4); Waymo camera axes are x forward, y left, z up."""

    intrinsics: np.ndarray
    extrinsic: np.ndarray
    width: int
    height: int


@dataclasses.dataclass(eq=False)
class Frame:
    """One WOD-E2E frame. Arrays are float32 in the ego frame at t=0 (+x forward, +y left).

    past_states: (16, 6) columns x, y, vx, vy, ax, ay, oldest first.
    future_states: (20, 3) columns x, y, z for t = 0.25 .. 5 s, or None where the split has none.
    rater_trajectories / rater_scores: only the entries scored >= 0, each trajectory (n, 2).
    images: camera id -> JPEG as a read-only memoryview into the record (bytes(...) copies it).
    """

    name: str
    sequence_id: str
    frame_index: int
    intent: int
    past_states: np.ndarray
    future_states: np.ndarray | None
    rater_trajectories: list[np.ndarray]
    rater_scores: np.ndarray
    images: dict[int, memoryview]
    _context: object = dataclasses.field(repr=False)

    @property
    def initial_speed(self) -> float:
        """Norm of the last past velocity: the speed the RFS thresholds scale with."""
        return float(initial_speed(self.past_states))

    @functools.cached_property
    def calibrations(self) -> dict[int, Calibration]:
        """camera id -> Calibration, parsed on first use (stage 2 never needs them)."""
        result = {}
        for calibration in self._context.camera_calibrations:
            field = f"context.camera_calibrations[{calibration.name}]"
            intrinsics = np.asarray(calibration.intrinsic, dtype=np.float64)
            extrinsic = np.asarray(calibration.extrinsic.transform, dtype=np.float64)
            if intrinsics.shape != (9,) or extrinsic.shape != (16,):
                raise _bad(self.name, field, f"expected 9 intrinsics and 16 extrinsic values, got "
                           f"{intrinsics.size} and {extrinsic.size}")
            if not (np.isfinite(intrinsics).all() and np.isfinite(extrinsic).all()):
                raise _bad(self.name, field, "non-finite calibration values")
            result[calibration.name] = Calibration(
                intrinsics, extrinsic.reshape(4, 4), int(calibration.width), int(calibration.height))
        return result


def frame_key(name: str) -> tuple[str, int] | None:
    """(sequence id, integer frame index) of a name `<sequence id>-<frame index>`, or None if it is not
    one. This is a frame's identity: `abc-8` and `abc-008` are the same frame, so code that matches
    frames (side files, clusters, submissions) compares keys, never the spelling of the name."""
    sequence_id, dash, index_text = name.rpartition("-")
    if not dash or not sequence_id or not (index_text.isascii() and index_text.isdigit()):
        return None
    return sequence_id, int(index_text)


def frame_name(sequence_id: str, index: int) -> str:
    """The release's spelling of a frame's name."""
    return f"{sequence_id}-{index:0{FRAME_INDEX_DIGITS}d}"


def _bad(frame: str | None, field: str, detail: str) -> BadInput:
    return BadInput(BAD_FRAME, detail, frame=frame, field=field)


def _wire_error(where: str, detail: str) -> BadInput:
    return _bad(None, where, f"{NOT_A_FRAME}: {detail}")


def _varint(buf: memoryview, pos: int, where: str) -> tuple[int, int]:
    if pos < len(buf):
        byte = buf[pos]
        if byte < 0x80:  # one byte: every key, and values below 128
            return byte, pos + 1
    result, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise _wire_error(where, f"a varint runs past the end of the message (byte {pos})")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise _wire_error(where, f"a varint longer than 10 bytes at byte {pos - 10}")


def _value_end(buf: memoryview, key_start: int, pos: int, number: int, wire_type: int, where: str) -> int:
    """Where the value of a non-group field whose key spans `key_start` .. `pos` ends."""
    if wire_type == _VARINT:
        return _varint(buf, pos, where)[1]
    if wire_type == _LENGTH_DELIMITED:
        size, pos = _varint(buf, pos, where)
        end = pos + size
    elif wire_type == _FIXED64:
        end = pos + 8
    elif wire_type == _FIXED32:
        end = pos + 4
    else:
        raise _wire_error(where, f"invalid wire type {wire_type} for field {number} at byte {key_start}")
    if end > len(buf):
        raise _wire_error(where, f"field {number} at byte {key_start} runs past the end of the message")
    return end


def _group_end(buf: memoryview, pos: int, number: int, where: str) -> int:
    """Where the group `number` whose start-group tag ends at `pos` ends: after its end-group tag.
    Its fields, nested groups included, are skipped, as protobuf skips an unknown group."""
    open_groups = [number]
    while open_groups:
        if pos >= len(buf):
            raise _wire_error(where, f"group (field {open_groups[-1]}) has no end-group tag")
        key_start = pos
        key, pos = _varint(buf, pos, where)
        inner, wire_type = key >> 3, key & 7
        if wire_type == _START_GROUP:
            open_groups.append(inner)
        elif wire_type == _END_GROUP:
            if inner != open_groups.pop():
                raise _wire_error(where, f"end-group tag of field {inner} closes the group of another field")
        else:
            pos = _value_end(buf, key_start, pos, inner, wire_type, where)
    return pos


def _walk(buf: memoryview, where: str):
    """Yield (field number, wire type, value, start, end) over one message: value is an int for
    varints, a memoryview slice for length-delimited fields, None for fixed-width fields and groups;
    start/end delimit the whole field, key included. A group (wire types 3 .. 4) is one field,
    whatever it holds, as protobuf skips an unknown one; a byte string that is no message at all
    raises `BadInput` saying so. `where` names the message for errors."""
    pos, end = 0, len(buf)
    while pos < end:
        start = pos
        key, pos = _varint(buf, pos, where)
        number, wire_type = key >> 3, key & 7
        if number == 0:
            raise _wire_error(where, f"field number 0 at byte {start}")
        if wire_type == _START_GROUP:
            pos = _group_end(buf, pos, number, where)
            yield number, wire_type, None, start, pos
            continue
        if wire_type == _END_GROUP:
            raise _wire_error(where, f"end-group tag of field {number} at byte {start} without a start-group tag")
        if wire_type == _VARINT:
            value, pos = _varint(buf, pos, where)
        else:
            value_start = pos
            if wire_type == _LENGTH_DELIMITED:
                value_start = _varint(buf, pos, where)[1]
            pos = _value_end(buf, start, pos, number, wire_type, where)
            value = buf[value_start:pos] if wire_type == _LENGTH_DELIMITED else None
        yield number, wire_type, value, start, pos


def _message(message_class, chunks: list[memoryview], where: str):
    """Parse a submessage; several occurrences of one field are merged, as protobuf does."""
    data = chunks[0] if len(chunks) == 1 else b"".join(chunks)
    try:
        return message_class.FromString(data)
    except DecodeError as error:
        raise _wire_error(where, f"not a {message_class.DESCRIPTOR.name} message ({error})") from None


def _states(name: str, field: str, message, columns: tuple[str, ...], steps: int) -> np.ndarray:
    """(steps, len(columns)) float32 from the named repeated fields, each of exactly `steps` values."""
    # list() converts a repeated field in C; numpy would read it one element at a time (twice as slow)
    values = [list(getattr(message, column)) for column in columns]
    for column, column_values in zip(columns, values):
        if len(column_values) != steps:
            raise _bad(name, f"{field}.{column}", f"expected {steps} values, got {len(column_values)}")
    out = np.ascontiguousarray(np.array(values, dtype=np.float32).T)  # (steps, len(columns))
    if not np.isfinite(out).all():
        raise _bad(name, field, "non-finite values")
    return out


def parse_frame(payload: bytes, images: bool = True) -> Frame:
    """Parse and validate one E2EDFrame record; raises `BadInput` naming the frame and field.

    With `images=False` the camera images are not looked into, and the frame's `images` is empty:
    stage 2 reads none, and walking the eight images' fields was a third of its parsing time."""
    buf = memoryview(payload)
    frame_chunks, future_chunks, past_chunks, preference_chunks = [], [], [], []
    intent = 0
    for number, wire_type, value, _, _ in _walk(buf, "(record)"):
        if wire_type == _LENGTH_DELIMITED:
            if number == _E2ED_FRAME:
                frame_chunks.append(value)
            elif number == _E2ED_FUTURE:
                future_chunks.append(value)
            elif number == _E2ED_PAST:
                past_chunks.append(value)
            elif number == _E2ED_PREFERENCE:
                preference_chunks.append(value)
        elif wire_type == _VARINT and number == _E2ED_INTENT:
            intent = value - (1 << 64) if value >= 1 << 63 else value

    context_chunks, jpegs = [], {}
    for chunk in frame_chunks:
        for number, wire_type, value, _, _ in _walk(chunk, "frame"):
            if wire_type != _LENGTH_DELIMITED:
                continue
            if number == _FRAME_CONTEXT:
                context_chunks.append(value)
            elif number == _FRAME_IMAGES and images:
                camera, jpeg = None, None
                for image_number, image_wire, image_value, _, _ in _walk(value, "frame.images"):
                    if image_number == _IMAGE_NAME and image_wire == _VARINT:
                        camera = image_value
                    elif image_number == _IMAGE_BYTES and image_wire == _LENGTH_DELIMITED:
                        jpeg = image_value
                if camera is not None and jpeg is not None:
                    jpegs[camera] = jpeg

    if not context_chunks:
        raise _bad(None, "frame.context", f"missing: the record holds no frame context ({NOT_A_FRAME}?)")
    context = _message(schema.Context, context_chunks, "frame.context")
    name = context.name
    key = frame_key(name)
    if key is None:
        detail = f"{name!r} is not '<sequence id>-<frame index>'"
        if not past_chunks:  # no name and no past states: some other kind of record
            detail += f" and there are no past_states: {NOT_A_FRAME}"
        raise _bad(name or None, "frame.context.name", detail)
    if intent not in schema.Intent._value2member_map_:
        raise _bad(name, "intent", f"{intent} is not one of {[int(i) for i in schema.Intent]}")
    if not past_chunks:
        raise _bad(name, "past_states", "missing")
    past = _states(name, "past_states", _message(schema.EgoTrajectoryStates, past_chunks, "past_states"),
                   _PAST_FIELDS, schema.PAST_STEPS)

    future = None
    if future_chunks:
        future_message = _message(schema.EgoTrajectoryStates, future_chunks, "future_states")
        if any(len(getattr(future_message, column)) for column in _FUTURE_FIELDS):
            future = _states(name, "future_states", future_message, _FUTURE_FIELDS, schema.FUTURE_STEPS)

    rater_trajectories, rater_scores = [], []
    for k, chunk in enumerate(preference_chunks):
        field = f"preference_trajectories[{k}]"
        rated = _message(schema.EgoTrajectoryStates, [chunk], field)
        if not np.isfinite(rated.preference_score):
            raise _bad(name, f"{field}.preference_score", "non-finite score")
        if rated.preference_score < 0:
            continue  # an unrated placeholder
        n = len(rated.pos_x)
        if n == 0 or len(rated.pos_y) != n:
            raise _bad(name, field, f"pos_x and pos_y must have the same non-zero length, got "
                       f"{n} and {len(rated.pos_y)}")
        trajectory = np.ascontiguousarray(np.array([list(rated.pos_x), list(rated.pos_y)], dtype=np.float32).T)
        if not np.isfinite(trajectory).all():
            raise _bad(name, field, "non-finite positions")
        rater_trajectories.append(trajectory)
        rater_scores.append(rated.preference_score)

    return Frame(
        name=name, sequence_id=key[0], frame_index=key[1], intent=intent,
        past_states=past, future_states=future, rater_trajectories=rater_trajectories,
        rater_scores=np.asarray(rater_scores, dtype=np.float32), images=jpegs, _context=context)


def _key_and_length(number: int, length: int) -> bytes:
    """The key of length-delimited field `number` and its length, as varints."""
    out = bytearray()
    for value in (number << 3 | _LENGTH_DELIMITED, length):
        while value >= 0x80:
            out.append(value & 0x7F | 0x80)
            value >>= 7
        out.append(value)
    return bytes(out)


def _image_camera(image: memoryview) -> int | None:
    for number, wire_type, value, _, _ in _walk(image, "frame.images"):
        if number == _IMAGE_NAME and wire_type == _VARINT:
            return value
    return None


def keep_cameras(payload: bytes, cameras: frozenset[int]) -> bytes:
    """The record without the `Frame.images` of cameras not in `cameras`: every other field,
    unknown ones included, is copied byte for byte, in its order (what a front-only copy holds)."""
    buf = memoryview(payload)
    pieces = []
    for number, wire_type, value, start, end in _walk(buf, "(record)"):
        if number != _E2ED_FRAME or wire_type != _LENGTH_DELIMITED:
            pieces.append(buf[start:end])
            continue
        frame = b"".join(value[field_start:field_end] for field, field_wire, image, field_start, field_end
                         in _walk(value, "frame")
                         if field != _FRAME_IMAGES or field_wire != _LENGTH_DELIMITED
                         or _image_camera(image) in cameras)
        pieces += [_key_and_length(number, len(frame)), frame]
    return b"".join(pieces)


def encode_frame(name: str, intent: int, past_states: np.ndarray, future_states: np.ndarray | None,
                 rater_trajectories: list[np.ndarray], rater_scores, images: dict[int, bytes],
                 calibrations: dict[int, Calibration], timestamp_micros: int = 0) -> bytes:
    """Serialize a frame the way WOD-E2E stores it: the inverse of `parse_frame`.

    `rater_trajectories` / `rater_scores` are written as given, placeholders (score -1) included.
    Images and calibrations are written in camera-id order; camera poses are identity, timing zero.
    """
    identity = np.eye(4).ravel().tolist()
    message = schema.E2EDFrame(intent=intent)
    frame = message.frame
    frame.context.name = name
    frame.timestamp_micros = timestamp_micros
    frame.pose.transform.extend(identity)
    for camera in sorted(calibrations):
        calibration = calibrations[camera]
        proto = frame.context.camera_calibrations.add(
            name=camera, width=calibration.width, height=calibration.height)
        proto.intrinsic.extend(np.asarray(calibration.intrinsics, dtype=np.float64).tolist())
        proto.extrinsic.transform.extend(np.asarray(calibration.extrinsic, dtype=np.float64).ravel().tolist())
    for camera in sorted(images):
        image = frame.images.add(name=camera, image=bytes(images[camera]))
        image.pose.transform.extend(identity)
    for j, column in enumerate(_PAST_FIELDS):
        getattr(message.past_states, column).extend(np.asarray(past_states)[:, j].tolist())
    if future_states is not None:
        for j, column in enumerate(_FUTURE_FIELDS):
            getattr(message.future_states, column).extend(np.asarray(future_states)[:, j].tolist())
    for trajectory, score in zip(rater_trajectories, rater_scores):
        rated = message.preference_trajectories.add(preference_score=float(score))
        trajectory = np.asarray(trajectory).reshape(-1, 2)
        rated.pos_x.extend(trajectory[:, 0].tolist())
        rated.pos_y.extend(trajectory[:, 1].tolist())
    return message.SerializeToString()
