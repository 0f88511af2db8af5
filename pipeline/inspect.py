"""What a set of shards holds, read before a long job: `cli.py inspect SHARD...`.

Every record is read and CRC-checked and every frame parsed, so a corrupt record or a bad field
shows up here rather than hours into preprocessing. Each problem is one line naming the file, record,
byte offset, frame and field; the command exits 1 when there is any. What is checked:
- the framing (both CRCs, a truncated tail) and an empty (0-byte) shard; after a damaged record,
  reading resumes at the next intact one, and the bytes and records lost are counted;
- every frame's fields, as `parse_frame` validates them (names, intent, state arrays, raters);
- the cameras: every frame has the panorama cameras and every camera the shard's first frame has
  (a front-only copy, whose frames all lack the same five cameras, is fine, and so is one that keeps
  the side cameras too), and every image has a calibration;
- every JPEG's header (start and end markers, the size it declares against its calibration); the
  JPEGs of each shard's first frame (or, with `--decode all`, of every frame) are decoded in full.
Paths may be directories (their shards are read); side files that a glob such as `WOD_E2E/val_*`
also matches are set aside, not read as shards.
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from common.errors import BadInput, UsageError
from common.options import option
from common.progress import progress_bar
from wod_e2e import schema
from wod_e2e.frames import Frame, parse_frame
from wod_e2e.shards import split_of
from wod_e2e.tfrecord import FRAMING_BYTES, empty_shard_error, read_records

DECODE = ("first", "all")
SIDE_FILE_SUFFIXES = (".json", ".txt")  # the release's side files; never TFRecord shards
PROBLEMS_SHOWN = 20
MISSING_CAMERA, BAD_IMAGE = "missing camera", "bad image"
_SOI, _EOI, _SOS = b"\xff\xd8", b"\xff\xd9", 0xDA
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers (not DHT, JPG, DAC)
_STANDALONE_MARKERS = frozenset(range(0xD0, 0xD8)) | {0x01}  # markers without a length


@dataclasses.dataclass
class InspectConfig:
    shards: tuple[Path, ...] = option(help="TFRecord shards, or directories of them (side files are set aside)",
                                      positional=True, must_exist=True)
    decode: str = option("first", "which frames' JPEGs are decoded in full: the first of each shard, or all "
                         "(every JPEG's header is checked either way)", choices=DECODE)


def jpeg_size(data) -> tuple[int, int] | None:
    """(width, height) that a JPEG's frame header declares, or None if `data` is not a whole JPEG
    (no start or end marker, or no frame header before the scan)."""
    data = memoryview(data)
    if bytes(data[:2]) != _SOI or bytes(data[-2:]) != _EOI:
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _STANDALONE_MARKERS:
            pos += 2
            continue
        if marker == _SOS:
            return None
        length = data[pos + 2] << 8 | data[pos + 3]
        if marker in _SOF_MARKERS:
            if pos + 9 > len(data):
                return None
            return data[pos + 7] << 8 | data[pos + 8], data[pos + 5] << 8 | data[pos + 6]
        pos += 2 + length
    return None


def input_shards(paths) -> tuple[list[Path], list[Path]]:
    """(shards, set aside): directories give their shards, side files are set aside."""
    shards, aside = [], []
    for path in map(Path, paths):
        if path.is_dir():
            shards += sorted(p for p in path.iterdir() if p.is_file() and split_of(p.name))
        elif path.suffix in SIDE_FILE_SUFFIXES or path.name in schema.SIDE_FILES:
            aside.append(path)
        else:
            shards.append(path)
    return shards, aside


class _Tally:
    """What the frames of all shards hold, and every problem found, as one line each."""

    def __init__(self, decode: str):
        self.decode_all = decode == "all"
        self.splits, self.intents, self.jpeg_bytes = collections.Counter(), collections.Counter(), collections.Counter()
        self.with_camera = collections.Counter()
        self.sequences = set()
        self.frames = self.with_future = self.rated = 0
        self.calibrated, self.decoded = {}, {}
        self.problems: list[str] = []
        self.lost_bytes = self.lost_records = 0  # what damaged framing made unreadable
        self.lost_records_known = True  # False once a damaged span held an unknown number of records

    def problem(self, reason: str, detail: str, **where) -> None:
        self.problems.append(str(BadInput(reason, detail, **where)))

    def frame(self, frame: Frame, split: str, expected_cameras: set[int], decode: bool, **where) -> None:
        self.frames += 1
        self.splits[split] += 1
        self.sequences.add(frame.sequence_id)
        self.intents[schema.Intent(frame.intent).name] += 1
        self.with_future += frame.future_states is not None
        self.rated += len(frame.rater_trajectories) > 0
        where["frame"] = frame.name
        for camera in sorted((expected_cameras | set(schema.PANORAMA_CAMERAS)) - set(frame.images)):
            name = _camera_name(camera)
            self.problem(MISSING_CAMERA, f"no image for {name}", field=f"images[{name}]", **where)
        try:
            calibrations = frame.calibrations
        except BadInput as error:
            self.problems.append(str(error.located(**where)))
            calibrations = {}
        for camera, calibration in calibrations.items():
            self.calibrated.setdefault(camera, (calibration.width, calibration.height))
        for camera, jpeg in sorted(frame.images.items()):
            self.with_camera[camera] += 1
            self.jpeg_bytes[camera] += len(jpeg)
            self._image(camera, jpeg, calibrations.get(camera), decode, where)

    def _image(self, camera: int, jpeg, calibration, decode: bool, where: dict) -> None:
        field = f"images[{_camera_name(camera)}]"
        if calibration is None:
            self.problem(MISSING_CAMERA, f"no calibration for camera {_camera_name(camera)}",
                         field="context.camera_calibrations", **where)
            return
        expected = (calibration.width, calibration.height)
        declared = jpeg_size(jpeg)
        if declared is None:
            self.problem(BAD_IMAGE, f"not a whole JPEG ({len(jpeg)} bytes)", field=field, **where)
            return
        if declared != expected:
            self.problem(BAD_IMAGE, f"JPEG is {_size(declared)}, calibrated {_size(expected)}", field=field, **where)
        if decode:
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            size = None if image is None else (image.shape[1], image.shape[0])
            self.decoded.setdefault(camera, size)
            if size != declared:
                self.problem(BAD_IMAGE, "JPEG does not decode" if size is None else
                             f"JPEG decodes to {_size(size)}, its header says {_size(declared)}", field=field, **where)

    def shard(self, path: Path, bar) -> None:
        split = split_of(path.name) or "unknown"
        size = path.stat().st_size
        if size == 0:
            self.problems.append(str(empty_shard_error(path)))
            return
        done, index, expected_cameras = 0, 0, None

        def bad_record(error: BadInput) -> None:  # reading resumes after the damage (see read_records)
            nonlocal index
            self.problems.append(str(error))
            index += 1
            self.lost_bytes += error.lost_bytes
            self.lost_records += error.lost_records or 1
            self.lost_records_known &= error.lost_records is not None

        for offset, payload in read_records(path, on_bad=bad_record):
            record, index = index, index + 1
            end = offset + len(payload) + FRAMING_BYTES
            bar.update(end - done)
            done = end
            where = {"file": str(path), "record": record, "offset": offset}
            try:
                frame = parse_frame(payload)
            except BadInput as error:
                self.problems.append(str(error.located(**where)))
                continue
            first = expected_cameras is None
            if first:
                expected_cameras = set(frame.images)
            self.frame(frame, split, expected_cameras, first or self.decode_all, **where)
        bar.update(size - done)

    def summary(self, shards: list[Path], aside: list[Path], total: int) -> dict:
        cameras = sorted(set(self.calibrated) | set(self.with_camera))
        return {
            "shards": len(shards), "bytes": total, "frames": self.frames, "sequences": len(self.sequences),
            "splits": dict(self.splits), "intents": dict(self.intents), "frames_with_future": self.with_future,
            "rated_frames": self.rated,
            "cameras": {_camera_name(c): {"calibrated": self.calibrated.get(c), "decoded": self.decoded.get(c),
                                          "frames": self.with_camera[c],
                                          "mean_jpeg_kb": self.jpeg_bytes[c] / max(self.with_camera[c], 1) / 1024}
                        for c in cameras},
            "set_aside": [str(p) for p in aside],
            "lost": {"bytes": self.lost_bytes, "records": self.lost_records, "records_known": self.lost_records_known},
            "problems": self.problems,
        }


def summarize_shards(paths, progress: bool = True, decode: str = "first") -> dict:
    """Counts over all frames of the shards among `paths`; problems are collected, not raised."""
    shards, aside = input_shards(paths)
    if not shards:
        raise UsageError(f"no shards in {', '.join(map(str, paths))} (named like "
                         f"'training_<stamp>.tfrecord-00000-of-00263', or given by name)")
    tally = _Tally(decode)
    total = sum(p.stat().st_size for p in shards)
    with progress_bar(total=total, unit="B", unit_scale=True, desc="inspect", disable=not progress) as bar:
        for path in shards:
            tally.shard(path, bar)
    return tally.summary(shards, aside, total)


def format_summary(summary: dict) -> str:
    lines = [
        f"{summary['shards']} shards, {summary['bytes'] / 1e9:.3f} GB: {summary['frames']} frames of "
        f"{summary['sequences']} sequences",
        "splits: " + ", ".join(f"{s} {summary['splits'][s]}" for s in (*schema.SPLITS, "unknown")
                               if s in summary["splits"]),
        "intent: " + ", ".join(f"{name} {n} ({100 * n / max(summary['frames'], 1):.1f} %)"
                               for name, n in sorted(summary["intents"].items())),
        f"frames with a logged future: {summary['frames_with_future']}; rated frames: {summary['rated_frames']}",
        "cameras (calibrated / decoded size of the first frame, frames with an image, mean JPEG size):",
    ]
    for name, camera in summary["cameras"].items():
        lines.append(f"  {name:<12} {_size(camera['calibrated']):>10} / {_size(camera['decoded']):>10}  "
                     f"{camera['frames']:>8} frames  {camera['mean_jpeg_kb']:.0f} KB")
    if summary["set_aside"]:
        lines.append(f"set aside, not shards: {', '.join(Path(p).name for p in summary['set_aside'])}")
    lost = summary["lost"]
    if lost["bytes"]:
        lines.append(f"unreadable: {lost['bytes']} bytes of damaged records, "
                     f"{'' if lost['records_known'] else 'at least '}{lost['records']} records lost")
    problems = summary["problems"]
    lines.append(f"problems: {len(problems)}" + "".join(f"\n  {p}" for p in problems[:PROBLEMS_SHOWN])
                 + (f"\n  ... and {len(problems) - PROBLEMS_SHOWN} more" if len(problems) > PROBLEMS_SHOWN else ""))
    return "\n".join(lines)


def print_summary(paths, progress: bool, decode: str = "first") -> None:
    """Print the summary of the shards among `paths`; any problem makes the command fail (exit 1) after it."""
    result = summarize_shards(paths, progress=progress, decode=decode)
    print(format_summary(result))
    if result["problems"]:
        raise BadInput("problems found", f"{len(result['problems'])} in {result['shards']} shards, listed above")


def _camera_name(camera: int) -> str:
    return schema.CameraName(camera).name if camera in schema.CameraName._value2member_map_ else str(camera)


def _size(width_height: tuple[int, int] | None) -> str:
    return "missing" if width_height is None else f"{width_height[0]}x{width_height[1]}"


CONFIGS = (InspectConfig,)  # `mtrvp inspect` (cli.py): its options, the fields of these


def command(config: InspectConfig, progress: bool) -> None:
    print_summary(config.shards, progress, config.decode)
