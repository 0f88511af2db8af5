"""The WOD-E2E wire schema and the dataset's constants, each named once.

The protobuf messages are the subset of `waymo.open_dataset.E2EDFrame` (and of the challenge
submission) that this project reads or writes, with the real field numbers, built as descriptors in
code so that no TensorFlow, Waymo package or protoc step is needed. Fields we do not declare are
skipped by the parser as unknown fields, which is how a real frame's many other fields are handled.

Enum-typed fields of the real schema (camera names, intent, submission type) are declared `int32`:
the varint wire encoding is the same, and a value outside our enum would otherwise vanish into the
unknown fields of a proto2 closed enum instead of reaching our validation.
"""

from __future__ import annotations

import enum

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

# --- Timing and shapes --------------------------------------------------------------------------
FRAME_HZ = 10  # consecutive frame indices of a sequence are 0.1 s apart
STATE_HZ = 4  # past, future and rater trajectories are sampled at 4 Hz
PAST_STEPS = 16  # (-3.75 s .. 0 s], oldest first; the last position is the ego origin (0, 0)
FUTURE_STEPS = 20  # t = 0.25 s .. 5.0 s
PAST_COLUMNS = ("x", "y", "vx", "vy", "ax", "ay")
FUTURE_COLUMNS = ("x", "y", "z")
HORIZON_3S_STEPS = 3 * STATE_HZ  # waypoints up to 3 s: ADE@3s and the RFS 3 s check (index 11)
HORIZON_5S_STEPS = 5 * STATE_HZ  # waypoints up to 5 s: ADE@5s and the RFS 5 s check (index 19)
RATERS_PER_FRAME = 3
RATER_PLACEHOLDER_SCORE = -1.0  # unrated frames carry placeholders with this score
# --- The trust regions of the Rater Feedback Score (rater_feedback_utils.py's defaults) ----------
TRUST_REGION_LATERAL_M = (1.0, 1.8)  # half-width across the rater's heading at 3 s and 5 s
TRUST_REGION_LONGITUDINAL_RATIO = 4.0  # the half-length along it is 4x the half-width
SPEED_SCALE_MIN = 0.5  # both shrink to half at a low initial speed ...
SPEED_SCALE_LOW_MPS = 1.4  # ... at or below this speed ...
SPEED_SCALE_HIGH_MPS = 11.0  # ... and grow linearly to full size at this speed
SCORE_DECAY = 0.1  # the score falls 10x per threshold-width outside the trust region
MIN_SCORE_OUTSIDE_TRUST_REGION = 4.0  # a mode inside no single rater's regions at both horizons scores at least this
BEST_RATER_SCORE = 10.0  # raters score in [0, 10]

SPLITS = ("training", "val", "test")
CLUSTER_FILE = "val_sequence_name_to_scenario_cluster.json"
SUBMISSION_FRAMES_FILE = "test_sequence_frames_for_submission.json"  # {sequence id: frame index}
SUBMISSION_FRAMES_LIST_FILE = "test_sequence_frames_for_submission_as_list.txt"  # one frame name a line
SIDE_FILES = (CLUSTER_FILE, SUBMISSION_FRAMES_FILE, SUBMISSION_FRAMES_LIST_FILE)


class CameraName(enum.IntEnum):
    FRONT = 1
    FRONT_LEFT = 2
    FRONT_RIGHT = 3
    SIDE_LEFT = 4
    SIDE_RIGHT = 5
    REAR_LEFT = 6
    REAR = 7
    REAR_RIGHT = 8


# The cameras the planner sees, left to right as they are stitched into the panorama.
PANORAMA_CAMERAS = (CameraName.FRONT_LEFT, CameraName.FRONT, CameraName.FRONT_RIGHT)
# The side cameras, left to right as they are stitched into the side panorama (`preprocess --side-cameras`).
SIDE_PANORAMA_CAMERAS = (CameraName.SIDE_LEFT, CameraName.SIDE_RIGHT)

# (width, height) of each camera in the real data, before any synthetic image scale.
CAMERA_SIZES = {
    CameraName.FRONT: (972, 1079),
    CameraName.FRONT_LEFT: (972, 1079),
    CameraName.FRONT_RIGHT: (972, 1079),
    CameraName.SIDE_LEFT: (972, 1079),
    CameraName.SIDE_RIGHT: (972, 1079),
    CameraName.REAR_LEFT: (972, 587),
    CameraName.REAR: (972, 551),
    CameraName.REAR_RIGHT: (972, 587),
}


class Intent(enum.IntEnum):
    UNKNOWN = 0
    GO_STRAIGHT = 1
    GO_LEFT = 2
    GO_RIGHT = 3


SUBMISSION_TYPE_E2ED = 1

# --- Protobuf schema ----------------------------------------------------------------------------
_PACKAGE = "waymo.open_dataset"
_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "double": _F.TYPE_DOUBLE, "float": _F.TYPE_FLOAT, "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64, "bool": _F.TYPE_BOOL, "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# message name -> [(field name, number, type or message name, label, packed)]
# `packed` follows the real .proto files: proto2 repeated scalars are unpacked unless marked.
_MESSAGES = {
    "Transform": [("transform", 1, "double", "repeated", False)],
    "CameraCalibration": [
        ("name", 1, "int32", "optional", False),
        ("intrinsic", 2, "double", "repeated", False),
        ("extrinsic", 3, "Transform", "optional", False),
        ("width", 4, "int32", "optional", False),
        ("height", 5, "int32", "optional", False),
        ("rolling_shutter_direction", 6, "int32", "optional", False),
    ],
    "Context": [
        ("name", 1, "string", "optional", False),
        ("camera_calibrations", 2, "CameraCalibration", "repeated", False),
    ],
    "CameraImage": [
        ("name", 1, "int32", "optional", False),
        ("image", 2, "bytes", "optional", False),
        ("pose", 3, "Transform", "optional", False),
    ],
    "Frame": [
        ("context", 1, "Context", "optional", False),
        ("timestamp_micros", 2, "int64", "optional", False),
        ("pose", 3, "Transform", "optional", False),
        ("images", 4, "CameraImage", "repeated", False),
    ],
    "EgoTrajectoryStates": [
        ("pos_x", 1, "float", "repeated", True),
        ("pos_y", 2, "float", "repeated", True),
        ("pos_z", 3, "float", "repeated", True),
        ("vel_x", 4, "float", "repeated", True),
        ("vel_y", 5, "float", "repeated", True),
        ("accel_x", 6, "float", "repeated", True),
        ("accel_y", 7, "float", "repeated", True),
        ("preference_score", 8, "float", "optional", False),
    ],
    "E2EDFrame": [
        ("frame", 1, "Frame", "optional", False),
        ("future_states", 5, "EgoTrajectoryStates", "optional", False),
        ("past_states", 6, "EgoTrajectoryStates", "optional", False),
        ("intent", 7, "int32", "optional", False),
        ("preference_trajectories", 8, "EgoTrajectoryStates", "repeated", False),
    ],
    "TrajectoryPrediction": [
        ("pos_x", 1, "float", "repeated", True),
        ("pos_y", 2, "float", "repeated", True),
    ],
    "FrameTrajectoryPredictions": [
        ("frame_name", 1, "string", "optional", False),
        ("trajectory", 2, "TrajectoryPrediction", "optional", False),
    ],
    "E2EDChallengeSubmission": [
        ("predictions", 1, "FrameTrajectoryPredictions", "repeated", False),
        ("submission_type", 2, "int32", "optional", False),
        ("account_name", 3, "string", "optional", False),
        ("unique_method_name", 4, "string", "optional", False),
        ("authors", 5, "string", "repeated", False),
        ("affiliation", 6, "string", "optional", False),
        ("description", 7, "string", "optional", False),
        ("method_link", 8, "string", "optional", False),
        ("uses_public_model_pretraining", 11, "bool", "optional", False),
        ("num_model_parameters", 12, "string", "optional", False),
        ("public_model_names", 13, "string", "repeated", False),
    ],
}


def _build_messages() -> dict[str, type]:
    file_proto = descriptor_pb2.FileDescriptorProto(
        name="mtrvp/wod_e2e_subset.proto", package=_PACKAGE, syntax="proto2")
    for message_name, fields in _MESSAGES.items():
        message = file_proto.message_type.add(name=message_name)
        for field_name, number, type_name, label, packed in fields:
            field = message.field.add(name=field_name, number=number)
            field.label = _F.LABEL_REPEATED if label == "repeated" else _F.LABEL_OPTIONAL
            if type_name in _TYPES:
                field.type = _TYPES[type_name]
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{_PACKAGE}.{type_name}"
            if packed:
                field.options.packed = True
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_proto)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_PACKAGE}.{name}"))
            for name in _MESSAGES}


_CLASSES = _build_messages()
Transform = _CLASSES["Transform"]
CameraCalibration = _CLASSES["CameraCalibration"]
Context = _CLASSES["Context"]
CameraImage = _CLASSES["CameraImage"]
Frame = _CLASSES["Frame"]
EgoTrajectoryStates = _CLASSES["EgoTrajectoryStates"]
E2EDFrame = _CLASSES["E2EDFrame"]
TrajectoryPrediction = _CLASSES["TrajectoryPrediction"]
FrameTrajectoryPredictions = _CLASSES["FrameTrajectoryPredictions"]
E2EDChallengeSubmission = _CLASSES["E2EDChallengeSubmission"]

