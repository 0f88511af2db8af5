"""A synthetic WOD-E2E, written in exactly the real format, for tests and the demo.

Why: the real dataset is 1.65 TB and licensed. Everything downstream (reader, preprocessing,
training, scoring, submission) runs on these files as it would on the real shards: same shard names,
same protobuf records, same side files, same quirks.

What a sequence contains (see `pipeline.synth.scenarios`, `.driver`, `.world` and `.render`):
- A flat world with a road that runs straight or bends (once or in an S), single- or multi-lane,
  urban (curbs, sidewalks, a continuous row of buildings) or rural (grass, a continuous tree line),
  sometimes meeting a crossing road at a junction with a stop line, a stop sign, crosswalks and a
  yellow signal gantry across the road.
- One event that makes the ego react: a bend to follow, a stop and a turn at the junction, a
  construction zone (cones, barriers, arrow board) or debris to get around, a pedestrian or cyclist
  crossing, a queue or a lead vehicle braking, a cut-in, a stopped truck or a special vehicle.
  Oncoming traffic and waiting cars add clutter.
- The ego, a kinematic bicycle model, follows its route (the route decides the intent: left/right
  only for a turn at a junction) and reacts: brakes to a stop, swerves, changes lanes, turns.
- Eight cameras with realistic calibrations (one vehicle logs `SEQUENCES_PER_VEHICLE` consecutive
  sequences), rendered through those calibrations in day, dusk or night light, JPEG encoded.

Why vision matters: at a frame's time the past states show steady driving while the cameras already
show what comes: the bend 5-40 m ahead, the junction where the intent says turn, the barrier, the
crosswalk, the stopped truck. Event distances, speeds (2.5-11 m/s), road widths and light vary, so
only the images tell where and whether the ego must react; what no camera could show (how hard this
driver brakes, how long it waits at a stop line) varies little. The cues are big enough for a 16x16
thumbnail of the front panorama: the walls along the road make a bend ahead a large change in
where the sky shows, and a gantry spans the sky before every junction and crosswalk, since stop
lines alone vanish at 16x16. `bench.vision_probe` checks it: a ridge regression on past states and
intent gets clearly better with the thumbnail (tests/pipeline/synth/test_synth.py asks for a margin;
`python -m bench.synth` prints the gain on the demo dataset). An event may come after a frame's
5 s future (`scenarios.EVENT_LATE_S`), as in most real frames, and speeds are urban, so that the
kinematic baselines score near the real val's figures (`python -m bench.baselines`).

What a frame holds, as WOD-E2E.md describes the real data: a name `<sequence id>-<frame index>` with
frame index i at t = i / FRAME_HZ; 16 past states at 4 Hz for (-3.75 s .. 0 s] in the ego frame at
t = 0 (x forward, y left, origin the middle of the rear axle) with the last position (0, 0) and the
last velocity/acceleration repeating the one before it; 20 future positions (x, y, z = 0) at
0.25 .. 5 s, empty on the test split; the intent; on one val frame per sequence three rated
trajectories, three placeholders scored -1 on the other val frames. Frames of many sequences are
shuffled across each split's shards; names spell the index as the release's readers do (`-008`).

The raters, as in the release, are not the log: each rated trajectory re-simulates the ego from
the rated frame's state. The preferred one drives like the logged driver but a little differently
(cruise speed x0.9-1.06, braking x0.8-1.25, up to 0.4 m off the lane centre), so it is close to
the log without equalling it; an alternative is clearly more cautious or more assertive and up to
0.8 m off centre; a poor one ignores the event, goes the wrong way at a turn and drifts out of its
lane. Scores cluster high and the raters disagree: preferred 6-10 (mean 8.3), alternative 3-9
(mean 6, sometimes above the preferred), poor 0-4 (mean 1.7); 21 points at 0.25 .. 5.25 s, 15 % of
them cut to 7-20 points. With these, the logged future itself scores an RFS in the release's range,
where raters that copy the log put it well above (README, "The synthetic data against the real").
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from common.atomic import atomic_file, discard, naming, temporary_path, write_json
from common.errors import UsageError
from common.options import option
from common.progress import progress_bar
from common.workers import process_pool
from pipeline.synth import render
from pipeline.synth.driver import drive
from pipeline.synth.scenarios import build_world
from pipeline.synth.world import LEAD_IN_S, SIM_DT_S, DriverStyle, Track, World, rotation
from wod_e2e import schema
from wod_e2e.frames import Calibration, encode_frame, frame_name
from wod_e2e.shards import split_of
from wod_e2e.tfrecord import encode_record, read_records, write_records

# The release stamps of the real shard names, e.g. `val_202504211843.tfrecord-00000-of-00093`.
SHARD_STAMPS = {"training": "202504031202_202504151040", "val": "202504211843",
                "test": "202504211836-202504220845"}
RATER_POINTS = schema.FUTURE_STEPS + 1  # 0.25 .. 5.25 s; the metric truncates to the first 20
SHORT_RATER_POINTS = (7, 20)  # range of lengths of the truncated rater trajectories
SHORT_RATER_SHARE = 0.15
# Rater scores: low + (high - low) * Beta(a, b) per kind. They cluster high, as in the release: the
# preferred one is in [6, 10] (mean 8.3, so every rated frame has one above 6), the alternative in
# [3, 9] (mean 6; now and then the raters like it better than the one nearest the log), the poor one
# in [0, 4] (mean 1.7).
RATER_SCORES = {"preferred": (6.0, 10.0, 2.0, 1.5), "alternative": (3.0, 9.0, 2.0, 2.0), "poor": (0.0, 4.0, 1.5, 2.0)}
PREFERRED_SPEED = (0.9, 1.06)  # the preferred rater's cruise speed relative to the logged driver's
PREFERRED_BRAKING = (0.8, 1.25)  # ... its planned braking deceleration relative to the driver's
PREFERRED_LATERAL_M = 0.4  # ... and its offset from the route, up to this either way
LENGTH_STREAM = 2  # the random stream a sequence's length is drawn from, apart from its world's
SEQUENCES_PER_VEHICLE = 4  # consecutive sequences of a split are logged by one vehicle (one calibration)
_STEPS_PER_STATE = round(1.0 / (schema.STATE_HZ * SIM_DT_S))
_STEPS_PER_FRAME = round(1.0 / (schema.FRAME_HZ * SIM_DT_S))


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """What to generate. The defaults make the demo's dataset."""

    seed: int = option(0, "seeds everything: the same seed and options give byte-identical files")
    # Many short sequences rather than a few long ones: what the model learns to see comes from the
    # number of distinct scenes, and neighbouring frames of one sequence are near-duplicates.
    training_sequences: int = option(900, "sequences in the training split")
    val_sequences: int = option(100, "sequences in the val split (one rated frame each)")
    test_sequences: int = option(24, "sequences in the test split (futures withheld)")
    frames_per_sequence: int = option(3, "frames kept per sequence (its longest, with --length-spread)")
    length_spread: int = option(0, "sequences keep from frames-per-sequence minus this many frames to "
                                   "frames-per-sequence, as the release's clips differ in length")
    frame_stride: int = option(10, "frame indices kept: 0, stride, 2 * stride, ... (the real data has every index)")
    training_shards: int = option(4, "TFRecord shards of the training split")
    val_shards: int = option(2, "TFRecord shards of the val split")
    test_shards: int = option(2, "TFRecord shards of the test split")
    unrated_val_sequences: int = option(0, "val sequences without a rated frame (the release has one)")
    twice_rated_val_sequences: int = option(0, "val sequences with two rated frames (the release has one)")
    image_scale: float = option(0.25, "camera image size relative to the real one (1.0 = 972x1079 front cameras)")
    jpeg_quality: int = option(95, "JPEG quality of the camera images (1-100)")
    cameras: tuple[str, ...] = option(tuple(c.name for c in schema.CameraName),
                                      "cameras whose images are rendered; every frame keeps all eight calibrations, "
                                      "as `mtrvp slim` leaves them, and a camera's image is the same whichever others "
                                      "are rendered", choices=tuple(c.name for c in schema.CameraName))

    def sequences(self, split: str) -> int:
        return {"training": self.training_sequences, "val": self.val_sequences,
                "test": self.test_sequences}[split]

    def shards(self, split: str) -> int:
        return {"training": self.training_shards, "val": self.val_shards, "test": self.test_shards}[split]

    def frames_of(self, split: str, index: int) -> int:
        """How many frames sequence `index` of `split` keeps: frames_per_sequence, or with a length
        spread a draw of its own (so that the other draws, and the default data, stay the same)."""
        if not self.length_spread:
            return self.frames_per_sequence
        rng = np.random.default_rng([self.seed, schema.SPLITS.index(split), index, LENGTH_STREAM])
        return self.frames_per_sequence - int(rng.integers(self.length_spread + 1))

    def rated_frames_of(self, index: int) -> int:
        """How many rated frames val sequence `index` has: none for the first unrated_val_sequences,
        two for the next twice_rated_val_sequences, one for the rest."""
        if index < self.unrated_val_sequences:
            return 0
        return 2 if index < self.unrated_val_sequences + self.twice_rated_val_sequences else 1

    @property
    def frames_span_s(self) -> float:
        """Time from a sequence's first kept frame to its last."""
        return (self.frames_per_sequence - 1) * self.frame_stride / schema.FRAME_HZ

    def validate(self) -> None:
        for split in schema.SPLITS:
            if self.sequences(split) < 0:
                raise UsageError(f"{split} sequences must be >= 0, got {self.sequences(split)}")
            if self.shards(split) < 1:
                raise UsageError(f"{split} shards must be >= 1, got {self.shards(split)}")
        if self.frames_per_sequence < 1 or self.frame_stride < 1:
            raise UsageError(f"frames per sequence and frame stride must be >= 1, got "
                             f"{self.frames_per_sequence} and {self.frame_stride}")
        if not 0 <= self.length_spread < self.frames_per_sequence:
            raise UsageError(f"--length-spread must be in [0, frames per sequence), got {self.length_spread}")
        if self.twice_rated_val_sequences and self.frames_per_sequence - self.length_spread < 2:
            raise UsageError("a sequence rated twice needs at least two frames: raise --frames-per-sequence")
        if min(self.unrated_val_sequences, self.twice_rated_val_sequences) < 0 or (
                self.unrated_val_sequences + self.twice_rated_val_sequences > self.val_sequences):
            raise UsageError("unrated and twice-rated val sequences must be >= 0 and at most --val-sequences together")
        if not 0.05 <= self.image_scale <= 1.0:
            raise UsageError(f"image scale must be in [0.05, 1], got {self.image_scale}")
        if not 1 <= self.jpeg_quality <= 100:
            raise UsageError(f"JPEG quality must be in [1, 100], got {self.jpeg_quality}")
        if not self.cameras:
            raise UsageError("--cameras needs at least one camera")


@dataclasses.dataclass
class SynthFrame:
    """One frame as the generator made it: exactly what `encode_frame` writes and `parse_frame`
    reads back. Arrays are float32 in the ego frame at the frame's time."""

    name: str
    intent: int
    past_states: np.ndarray  # (16, 6) x, y, vx, vy, ax, ay
    future_states: np.ndarray | None  # (20, 3) x, y, z; None on the test split
    rater_trajectories: list[np.ndarray]  # (n, 2) each; placeholders are empty (0, 2)
    rater_scores: list[float]
    images: dict[int, bytes]  # camera id -> JPEG
    calibrations: dict[int, Calibration]

    def encode(self) -> bytes:
        return encode_frame(self.name, self.intent, self.past_states, self.future_states,
                            self.rater_trajectories, self.rater_scores, self.images, self.calibrations)


@dataclasses.dataclass
class SynthSequence:
    sequence_id: str
    scenario: str
    cluster: str
    lighting: str
    frames: list[SynthFrame]
    world: World
    track: Track


def past_states(track: Track, step: int) -> np.ndarray:
    """(16, 6) float32: x, y, vx, vy, ax, ay at 4 Hz up to `step`, in its ego frame, with the real
    data's quirk: the last velocity and acceleration repeat the ones before them."""
    to_ego = rotation(track.yaw[step])
    steps = step - _STEPS_PER_STATE * np.arange(schema.PAST_STEPS - 1, -1, -1)
    past = np.concatenate([(track.xy[steps] - track.xy[step]) @ to_ego, track.velocity[steps] @ to_ego,
                           track.acceleration[steps] @ to_ego], axis=1)
    past[-1, :2] = 0.0  # exactly the origin, not a rounding error away from it
    past[-1, 2:] = past[-2, 2:]
    return past.astype(np.float32)


def future_positions(track: Track, step: int, points: int = schema.FUTURE_STEPS, first_step: int = 0) -> np.ndarray:
    """(points, 2) world positions at 0.25 s, 0.5 s, ... after clock step `step`; `first_step` is the
    clock step of the track's first row (a rater re-simulation starts at its frame)."""
    steps = step - first_step + _STEPS_PER_STATE * np.arange(1, points + 1)
    return track.xy[steps]


def _to_ego(points: np.ndarray, track: Track, step: int) -> np.ndarray:
    """World points (N, 2) in the ego frame of `track` at `step`."""
    return (points - track.xy[step]) @ rotation(track.yaw[step])


def _intent(world: World, track: Track, step: int) -> int:
    """The route's turn until the ego has completed it, straight otherwise."""
    if world.turn != schema.Intent.GO_STRAIGHT and track.s[step] < world.turn_end_s:
        return int(world.turn)
    return int(schema.Intent.GO_STRAIGHT)


def _rater_styles(style: DriverStyle, rng: np.random.Generator) -> dict[str, DriverStyle]:
    """What each rater drives: `preferred` like the logged driver but not exactly (speed, braking
    and lane position a little off), `alternative` distinctly more cautious or more assertive and off
    the lane centre, `poor` ignoring the event, too fast and drifting out of its lane."""
    preferred = dataclasses.replace(
        style, cruise_speed=style.cruise_speed * rng.uniform(*PREFERRED_SPEED),
        brake_decel=style.brake_decel * rng.uniform(*PREFERRED_BRAKING),
        lateral_bias=rng.uniform(-PREFERRED_LATERAL_M, PREFERRED_LATERAL_M))
    if rng.random() < 0.5:  # cautious: slower, brakes earlier and softer
        alternative = dataclasses.replace(style, cruise_speed=style.cruise_speed * rng.uniform(0.7, 0.85),
                                          brake_decel=style.brake_decel * rng.uniform(0.6, 0.8))
    else:  # assertive: faster, brakes later and harder
        alternative = dataclasses.replace(style, cruise_speed=style.cruise_speed * rng.uniform(1.1, 1.25),
                                          brake_decel=style.brake_decel * rng.uniform(1.2, 1.5))
    alternative = dataclasses.replace(alternative, lateral_bias=rng.uniform(-0.8, 0.8))
    poor = dataclasses.replace(style, ignore_events=True, cruise_speed=style.cruise_speed * 1.3 + 2.0,
                               lateral_bias=rng.choice([-1.0, 1.0]) * rng.uniform(1.8, 2.8))
    return {"preferred": preferred, "alternative": alternative, "poor": poor}


def _rater_trajectories(world: World, track: Track, step: int,
                        rng: np.random.Generator) -> tuple[list[np.ndarray], list[float]]:
    """Three rated trajectories from the frame at `step`, in shuffled order, each a re-simulation
    of the ego from its state there in one of `_rater_styles` (the poor one on the wrong route),
    scored from `RATER_SCORES`; some are cut short (`SHORT_RATER_SHARE`)."""
    heading = np.array([math.cos(track.yaw[step]), math.sin(track.yaw[step])])
    start = (*track.xy[step], track.yaw[step], float(np.linalg.norm(track.velocity[step])),
             float(track.acceleration[step] @ heading))
    steps = _STEPS_PER_STATE * RATER_POINTS + 1
    styles = _rater_styles(world.style, rng)
    trajectories, scores = [], []
    for kind in rng.permutation(list(styles)):
        route = world.wrong_route if kind == "poor" else world.route
        rated = drive(world, styles[kind], route, step, steps, start)
        points = _to_ego(future_positions(rated, step, RATER_POINTS, first_step=step), track, step)
        points = points.astype(np.float32)
        if rng.random() < SHORT_RATER_SHARE:
            points = points[:rng.integers(SHORT_RATER_POINTS[0], SHORT_RATER_POINTS[1] + 1)]
        low, high, a, b = RATER_SCORES[kind]
        trajectories.append(points)
        scores.append(float(np.float32(low + (high - low) * rng.beta(a, b))))
    return trajectories, scores


def _placeholders() -> tuple[list[np.ndarray], list[float]]:
    return ([np.zeros((0, 2), dtype=np.float32)] * schema.RATERS_PER_FRAME,
            [schema.RATER_PLACEHOLDER_SCORE] * schema.RATERS_PER_FRAME)


class Resources:
    """What many sequences of a dataset share: the sensor-noise bank every image draws its window
    from, and the vehicle (calibrations and pixel rays) of the sequences being made. Both are
    functions of the config, so a sequence comes out the same with or without a shared Resources."""

    def __init__(self, config: SynthConfig):
        self.config = config
        self.noise_bank = render.noise_bank(np.random.default_rng([config.seed, len(schema.SPLITS)]),
                                                  config.image_scale)
        self._vehicle_key, self._vehicle = None, None

    def vehicle(self, split: str, index: int) -> render.Vehicle:
        key = (split, index // SEQUENCES_PER_VEHICLE)
        if key != self._vehicle_key:
            rng = np.random.default_rng([self.config.seed, schema.SPLITS.index(split), len(schema.SPLITS), key[1]])
            rendered = tuple(int(schema.CameraName[name]) for name in self.config.cameras)
            self._vehicle_key, self._vehicle = key, render.make_vehicle(rng, self.config.image_scale, rendered)
        return self._vehicle


def synthesize_sequence(config: SynthConfig, split: str, index: int,
                        resources: Resources | None = None) -> SynthSequence:
    """Sequence `index` of `split`: a function of the seed, split and index only (`resources` only
    saves recomputing what consecutive sequences share)."""
    resources = resources or Resources(config)
    rng = np.random.default_rng([config.seed, schema.SPLITS.index(split), index])
    sequence_id = rng.bytes(8).hex()
    world = build_world(rng, config.frames_span_s)
    track = drive(world, world.style, world.route, 0, len(world.clock))
    vehicle = resources.vehicle(split, index)
    lighting = render.random_lighting(rng)
    kept = config.frames_of(split, index)
    frame_indices = config.frame_stride * np.arange(kept)
    steps = round(LEAD_IN_S / SIM_DT_S) + _STEPS_PER_FRAME * frame_indices
    renderer = render.Renderer(world, vehicle, lighting, track.xy[steps], rng, resources.noise_bank,
                                     config.jpeg_quality)
    # the val frames with rater trajectories: the middle one (and the one after it, or none)
    rated = set(range(kept // 2, kept // 2 + config.rated_frames_of(index))) if split == "val" else set()
    frames = []
    for k, (frame_index, step) in enumerate(zip(frame_indices, steps)):
        future = None
        if split != "test":
            future = np.zeros((schema.FUTURE_STEPS, 3), dtype=np.float32)
            future[:, :2] = _to_ego(future_positions(track, step), track, step)
        raters, scores = [], []
        if split == "val":
            raters, scores = _rater_trajectories(world, track, step, rng) if k in rated else _placeholders()
        pose = (float(track.xy[step, 0]), float(track.xy[step, 1]), float(track.yaw[step]))
        images = renderer.encode(renderer.render(step, pose))
        frames.append(SynthFrame(frame_name(sequence_id, int(frame_index)), _intent(world, track, step),
                                 past_states(track, step), future, raters, scores, images, vehicle.calibrations))
    return SynthSequence(sequence_id, world.scenario, world.cluster, lighting.name, frames, world, track)


def shard_path(out_dir: Path, split: str, shard: int, shards: int) -> Path:
    return out_dir / f"{split}_{SHARD_STAMPS[split]}.tfrecord-{shard:05d}-of-{shards:05d}"


@dataclasses.dataclass(frozen=True)
class _SequenceRecords:
    """What the writer needs of one synthesized sequence: its records, encoded, and its labels."""

    sequence_id: str
    scenario: str
    cluster: str
    records: list[bytes]  # TFRecord-framed frames, in frame order
    last_frame_index: int


_worker_resources: Resources | None = None  # one per process: consecutive sequences share it


def _sequence_records(config: SynthConfig, split: str, index: int) -> _SequenceRecords:
    global _worker_resources
    if _worker_resources is None or _worker_resources.config != config:
        _worker_resources = Resources(config)
    sequence = synthesize_sequence(config, split, index, _worker_resources)
    return _SequenceRecords(sequence.sequence_id, sequence.scenario, sequence.cluster,
                            [encode_record(frame.encode()) for frame in sequence.frames],
                            config.frame_stride * (len(sequence.frames) - 1))


def _synthesized(config: SynthConfig, tasks: list[tuple[str, int]], workers: int) -> Iterator[_SequenceRecords]:
    """The sequences of `tasks` in order, made by `workers` processes. Each sequence depends only on
    the seed, split and index, so the files do not depend on the number of workers."""
    if workers <= 1:
        yield from (_sequence_records(config, split, index) for split, index in tasks)
        return
    with process_pool(workers) as pool:
        # consecutive sequences share a vehicle: hand them to one worker together
        yield from pool.map(_sequence_records, itertools.repeat(config), *zip(*tasks),
                            chunksize=SEQUENCES_PER_VEHICLE)


def default_workers() -> int:
    return min(os.cpu_count() or 1, 8)


def generate(out_dir: str | os.PathLike, config: SynthConfig = SynthConfig(), progress: bool = True,
             workers: int | None = None) -> dict:
    """Write the three splits and the two side files into `out_dir` (created; must hold no shards).

    `workers` processes (default: one per core, at most 8) make the sequences; the files are the
    same for any number. Frames are spooled to one temporary file per shard as they come, each
    sequence's frames dealt round-robin over its split's shards from a random first shard, then
    every shard is shuffled into its final file, so memory holds one shard at a time. Returns a
    summary: files written, frames, sequences and bytes per split, scenarios, seconds.
    """
    config.validate()
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise UsageError(f"workers must be >= 1, got {workers}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir} is a file, not a directory")
    if out_dir.exists() and any(split_of(p.name) for p in out_dir.iterdir()):
        raise UsageError(f"{out_dir} already holds WOD-E2E shards: generate into an empty directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    summary = {"out_dir": str(out_dir), "files": [], "frames": {}, "sequences": {}, "shards": {},
               "bytes": {}, "scenarios": {}}
    clusters, submission = {}, {}
    spools = {(split, shard): temporary_path(shard_path(out_dir, split, shard, config.shards(split)))
              for split in schema.SPLITS for shard in range(config.shards(split))}
    tasks = [(split, index) for split in schema.SPLITS for index in range(config.sequences(split))]
    with naming(out_dir, *spools.values()):  # a read-only --out names itself, not a temporary
        files = {key: open(path, "wb") for key, path in spools.items()}
    try:
        dealers = {split: np.random.default_rng([config.seed, schema.SPLITS.index(split), 1 << 20])
                   for split in schema.SPLITS}
        sequences = _synthesized(config, tasks, workers)
        for (split, _), sequence in progress_bar(zip(tasks, sequences), total=len(tasks), desc="synth", unit="seq",
                                         disable=not progress):
            shards = config.shards(split)
            first = int(dealers[split].integers(shards))
            for k, record in enumerate(sequence.records):
                files[split, (first + k) % shards].write(record)
            if split == "val":
                clusters[sequence.sequence_id] = {"scenario_cluster": sequence.cluster}
            if split == "test":
                submission[sequence.sequence_id] = sequence.last_frame_index
            summary["scenarios"][sequence.scenario] = summary["scenarios"].get(sequence.scenario, 0) + 1
            summary["frames"][split] = summary["frames"].get(split, 0) + len(sequence.records)
        for f in files.values():
            f.close()
        for split in schema.SPLITS:
            shards = config.shards(split)
            summary["sequences"][split] = config.sequences(split)
            summary["shards"][split] = shards
            summary["frames"].setdefault(split, 0)
            summary["bytes"][split] = 0
            for shard in range(shards):
                # Copies, not views of the mapped spool: the spool is the final file's temporary
                # name, which write_records truncates before writing.
                payloads = [bytes(payload) for _, payload in read_records(spools[split, shard])]
                order = dealers[split].permutation(len(payloads))
                path = shard_path(out_dir, split, shard, shards)
                write_records(path, (payloads[i] for i in order))
                discard(spools[split, shard])
                summary["files"].append(path.name)
                summary["bytes"][split] += path.stat().st_size
    finally:
        for f in files.values():
            f.close()
        for spool in spools.values():
            discard(spool)
    # The side files in the release's forms; the submission JSON comes last: it marks a finished dataset.
    write_json(out_dir / schema.CLUSTER_FILE, clusters)
    with atomic_file(out_dir / schema.SUBMISSION_FRAMES_LIST_FILE) as tmp:
        tmp.write_text("".join(f"{frame_name(sequence, index)}\n" for sequence, index in submission.items()))
    write_json(out_dir / schema.SUBMISSION_FRAMES_FILE, submission)
    summary["files"] += schema.SIDE_FILES
    summary["seconds"] = round(time.perf_counter() - started, 2)
    return summary


def format_summary(summary: dict) -> str:
    """A few lines for the command line: what was written where, per split, and the scenario mix."""
    megabytes = sum(summary["bytes"].values()) / 1e6
    lines = [f"synth: {sum(summary['sequences'].values())} sequences, {sum(summary['frames'].values())} frames, "
             f"{megabytes:.1f} MB in {summary['seconds']:.1f} s -> {summary['out_dir']}"]
    for split in schema.SPLITS:
        lines.append(f"  {split:<9} {summary['sequences'][split]:5d} sequences {summary['frames'][split]:6d} frames "
                     f"{summary['shards'][split]:4d} shards {summary['bytes'][split] / 1e6:9.1f} MB")
    mix = ", ".join(f"{name} {count}" for name, count in sorted(summary["scenarios"].items(), key=lambda kv: -kv[1]))
    lines.append(f"  scenarios: {mix}")
    return "\n".join(lines)
