from __future__ import annotations

import dataclasses
import json
import re

import cv2
import numpy as np
import pytest

from bench import vision_probe as synth_probe
from common.errors import UsageError
from pipeline.synth import release
from pipeline.synth.scenarios import SCENARIO_CLUSTERS
from wod_e2e import schema
from wod_e2e.camera import project_to_image
from wod_e2e.frames import parse_frame
from wod_e2e.shards import find_shards, split_of
from wod_e2e.tfrecord import read_records

SMALL = release.SynthConfig(seed=3, training_sequences=8, val_sequences=4, test_sequences=3, frames_per_sequence=6,
                          frame_stride=4, training_shards=3, val_shards=2, test_shards=2, image_scale=0.1)


def _read_split(directory, split):
    """shard name -> [(raw E2EDFrame, parsed Frame)] in file order."""
    return {shard.name: [(schema.E2EDFrame.FromString(payload), parse_frame(payload))
                         for _, payload in read_records(shard.path)]
            for shard in find_shards(directory, (split,))}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    directory = tmp_path_factory.mktemp("synth")
    summary = release.generate(directory, SMALL, progress=False)
    shards = {split: _read_split(directory, split) for split in schema.SPLITS}
    frames = {split: [parsed for records in shards[split].values() for _, parsed in records] for split in schema.SPLITS}
    return directory, summary, shards, frames


def test_summary_counts_what_was_written(small):
    directory, summary, _, frames = small
    for split in schema.SPLITS:
        assert summary["sequences"][split] == SMALL.sequences(split)
        assert summary["frames"][split] == len(frames[split]) == SMALL.sequences(split) * SMALL.frames_per_sequence
        assert summary["bytes"][split] == sum((directory / f).stat().st_size for f in summary["files"]
                                              if split_of(f) == split)
    assert sorted(summary["files"]) == sorted(p.name for p in directory.iterdir())
    assert "training" in release.format_summary(summary)


def test_round_trip_equals_the_generated_frames(small):
    """Regenerate sequences from the generator's own objects: parse_frame must give them back exactly."""
    _, _, _, frames = small
    parsed = {frame.name: frame for split in schema.SPLITS for frame in frames[split]}
    for split, index in (("training", 0), ("training", 5), ("val", 1), ("test", 2)):
        sequence = release.synthesize_sequence(SMALL, split, index)
        for expected in sequence.frames:
            frame = parsed[expected.name]
            assert frame.intent == expected.intent
            np.testing.assert_array_equal(frame.past_states, expected.past_states)
            if split == "test":
                assert expected.future_states is None and frame.future_states is None
            else:
                np.testing.assert_array_equal(frame.future_states, expected.future_states)
            rated = [(t, s) for t, s in zip(expected.rater_trajectories, expected.rater_scores) if s >= 0]
            assert len(frame.rater_trajectories) == len(rated)
            for got, (trajectory, score) in zip(frame.rater_trajectories, rated):
                np.testing.assert_array_equal(got, trajectory)
            np.testing.assert_array_equal(frame.rater_scores, np.float32([s for _, s in rated]))
            assert {camera: bytes(jpeg) for camera, jpeg in frame.images.items()} == expected.images
            assert frame.calibrations.keys() == expected.calibrations.keys()
            for camera, calibration in expected.calibrations.items():
                np.testing.assert_array_equal(frame.calibrations[camera].intrinsics, calibration.intrinsics)
                np.testing.assert_array_equal(frame.calibrations[camera].extrinsic, calibration.extrinsic)
                assert (frame.calibrations[camera].width, frame.calibrations[camera].height) == (
                    calibration.width, calibration.height)


def test_same_seed_same_bytes_for_any_number_of_workers_other_seed_other_data(tmp_path):
    tiny = dataclasses.replace(SMALL, training_sequences=5, val_sequences=1, test_sequences=1, frames_per_sequence=2,
                               training_shards=2, val_shards=1, test_shards=1)
    runs = {}
    for name, config, workers in (("a", tiny, 1), ("b", tiny, 2), ("c", dataclasses.replace(tiny, seed=4), 1)):
        release.generate(tmp_path / name, config, progress=False, workers=workers)
        runs[name] = {p.name: p.read_bytes() for p in sorted((tmp_path / name).iterdir())}
    assert runs["a"] == runs["b"]
    assert runs["a"].keys() == runs["c"].keys()
    assert all(runs["a"][name] != runs["c"][name] for name in runs["a"])


def test_shards_are_named_like_the_real_ones_and_hold_their_split(small):
    directory, _, shards, frames = small
    for split in schema.SPLITS:
        count = SMALL.shards(split)
        expected = {f"{split}_{release.SHARD_STAMPS[split]}.tfrecord-{k:05d}-of-{count:05d}" for k in range(count)}
        assert set(shards[split]) == expected
        assert all(re.fullmatch(r"[0-9a-f]{16}-\d+", frame.name) for frame in frames[split])
    sequences = {split: {frame.sequence_id for frame in frames[split]} for split in schema.SPLITS}
    assert all(len(ids) == SMALL.sequences(split) for split, ids in sequences.items())
    assert not (sequences["training"] & sequences["val"] or sequences["training"] & sequences["test"]
                or sequences["val"] & sequences["test"])


def test_frames_of_a_sequence_are_spread_over_shards_and_shuffled(small):
    _, _, shards, _ = small
    for split in schema.SPLITS:
        homes = {}
        for shard, records in shards[split].items():
            for _, frame in records:
                homes.setdefault(frame.sequence_id, set()).add(shard)
            # Shuffled: not in generation order (sequence by sequence, frame by frame).
            order = [(frame.sequence_id, frame.frame_index) for _, frame in records]
            assert order != sorted(order, key=lambda key: (key[0], key[1]))
        assert all(len(names) == SMALL.shards(split) for names in homes.values())


def test_frame_indices_are_strided_from_zero(small):
    _, _, _, frames = small
    by_sequence = {}
    for frame in frames["training"]:
        by_sequence.setdefault(frame.sequence_id, []).append(frame.frame_index)
    expected = [SMALL.frame_stride * k for k in range(SMALL.frames_per_sequence)]
    assert all(sorted(indices) == expected for indices in by_sequence.values())


def test_side_files_and_names_are_the_releases(small):
    directory, _, _, frames = small
    clusters = json.loads((directory / schema.CLUSTER_FILE).read_text())
    assert set(clusters) == {frame.sequence_id for frame in frames["val"]}
    assert all(set(entry) == {"scenario_cluster"} and entry["scenario_cluster"] in SCENARIO_CLUSTERS
               for entry in clusters.values())
    last = {}
    for frame in frames["test"]:
        last[frame.sequence_id] = max(last.get(frame.sequence_id, -1), frame.frame_index)
    # The release's forms: a JSON object {sequence id: integer frame index}, and the same frames as
    # names, one a line, spelled as the release's readers spell them: the index padded to 3 digits.
    assert json.loads((directory / schema.SUBMISSION_FRAMES_FILE).read_text()) == last
    listed = (directory / schema.SUBMISSION_FRAMES_LIST_FILE).read_text().splitlines()
    assert sorted(listed) == sorted(f"{sequence}-{index:03d}" for sequence, index in last.items())
    assert all(frame.name == f"{frame.sequence_id}-{frame.frame_index:03d}"
               for split in schema.SPLITS for frame in frames[split])


def test_val_has_one_rated_frame_per_sequence_and_placeholders_elsewhere(small):
    _, _, shards, _ = small
    rated = {}
    for records in shards["val"].values():
        for raw, frame in records:
            scores = [t.preference_score for t in raw.preference_trajectories]
            assert len(scores) == schema.RATERS_PER_FRAME
            if scores == [schema.RATER_PLACEHOLDER_SCORE] * schema.RATERS_PER_FRAME:
                assert all(len(t.pos_x) == 0 for t in raw.preference_trajectories)
                continue
            rated[frame.sequence_id] = rated.get(frame.sequence_id, 0) + 1
            assert max(scores) > 6 and all(0 <= score <= 10 for score in scores)
            for trajectory in frame.rater_trajectories:
                assert release.SHORT_RATER_POINTS[0] <= len(trajectory) <= release.RATER_POINTS
    assert rated == {sequence: 1 for sequence in rated} and len(rated) == SMALL.val_sequences
    for split in ("training", "test"):
        assert all(not raw.preference_trajectories for records in shards[split].values() for raw, _ in records)


QUIRKS = dataclasses.replace(SMALL, training_sequences=2, test_sequences=3, val_sequences=5, length_spread=4,
                             unrated_val_sequences=1, twice_rated_val_sequences=1, image_scale=0.05)


def test_the_releases_quirks_a_sequence_without_a_rated_frame_one_with_two_and_clips_of_other_lengths(tmp_path):
    summary = release.generate(tmp_path, QUIRKS, progress=False)
    frames = {split: [parse_frame(payload) for shard in find_shards(tmp_path, (split,))
                      for _, payload in read_records(shard.path)] for split in schema.SPLITS}
    lengths = {split: {} for split in schema.SPLITS}
    for split, parsed in frames.items():
        for frame in parsed:
            lengths[split][frame.sequence_id] = lengths[split].get(frame.sequence_id, 0) + 1
        assert summary["frames"][split] == len(parsed)
    every = [length for by_sequence in lengths.values() for length in by_sequence.values()]
    assert min(every) >= QUIRKS.frames_per_sequence - QUIRKS.length_spread and len(set(every)) > 1
    rated = {sequence: 0 for sequence in lengths["val"]}
    for frame in frames["val"]:
        rated[frame.sequence_id] += bool(len(frame.rater_scores))
    assert sorted(rated.values()) == [0, 1, 1, 1, 2]
    # the test split's listed frame is each sequence's last, whatever its length
    listed = json.loads((tmp_path / schema.SUBMISSION_FRAMES_FILE).read_text())
    assert listed == {sequence: QUIRKS.frame_stride * (length - 1) for sequence, length in lengths["test"].items()}


RATED = dataclasses.replace(SMALL, seed=5, val_sequences=40, frames_per_sequence=1, image_scale=0.05)


def test_raters_are_plausible_as_in_the_release():
    """Near the log but not on it, disagreeing, scored high, some cut short."""
    nearest, moving, spread, best, best_is_nearest, lengths = [], [], [], [], [], []
    resources = release.Resources(RATED)
    for index in range(RATED.val_sequences):
        frame = release.synthesize_sequence(RATED, "val", index, resources).frames[0]  # the rated frame
        log = frame.future_states[:, :2]
        ends = []
        distances = []  # each rater's mean distance to the log over the points both have
        for trajectory in frame.rater_trajectories:
            n = min(len(trajectory), schema.FUTURE_STEPS)
            distances.append(np.linalg.norm(trajectory[:n] - log[:n], axis=1).mean())
            ends.append(trajectory[n - 1])
            lengths.append(len(trajectory))
        nearest.append(min(distances))
        moving.append(np.linalg.norm(log[-1]) > 1.0)  # a standing ego that stays: every rater stays
        spread.append(max(np.linalg.norm(a - b) for a in ends for b in ends))
        best.append(max(frame.rater_scores))
        best_is_nearest.append(np.argmax(frame.rater_scores) == np.argmin(distances))
    nearest, moving, spread = np.array(nearest), np.array(moving), np.array(spread)
    assert moving.mean() > 0.8 and nearest[moving].min() > 0  # never the log itself ...
    assert 0.05 < np.median(nearest) < 1.0  # ... but close to it
    assert np.median(spread) > 3.0  # the three raters drive differently
    assert 7.5 < np.mean(best) < 9.5 and min(best) > 6  # high, with at least one above 6 on every frame
    assert 0.5 < np.mean(best_is_nearest) < 1.0  # usually the log-like one is liked best, not always
    assert min(lengths) >= release.SHORT_RATER_POINTS[0] and max(lengths) == release.RATER_POINTS
    assert 0.05 < np.mean(np.array(lengths) < release.RATER_POINTS) < 0.3  # some cut short


def test_futures_and_past_state_quirks(small):
    _, _, _, frames = small
    for split in schema.SPLITS:
        for frame in frames[split]:
            past = frame.past_states
            assert past.shape == (schema.PAST_STEPS, len(schema.PAST_COLUMNS))
            assert tuple(past[-1, :2]) == (0.0, 0.0)
            np.testing.assert_array_equal(past[-1, 2:], past[-2, 2:])  # the repeated last vel/accel
            if split == "test":
                assert frame.future_states is None
            else:
                assert frame.future_states.shape == (schema.FUTURE_STEPS, 3)
                assert np.all(frame.future_states[:, 2] == 0.0)
                # Positions follow from the logged velocities: the first step is about v * 0.25 s.
                step = np.linalg.norm(frame.future_states[0, :2])
                assert step == pytest.approx(frame.initial_speed / schema.STATE_HZ, abs=0.6)


def test_every_image_decodes_at_its_calibrated_size(small):
    _, _, _, frames = small
    for split in schema.SPLITS:
        for frame in frames[split]:
            assert set(frame.images) == {int(c) for c in schema.CameraName}
            for camera, jpeg in frame.images.items():
                image = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
                calibration = frame.calibrations[camera]
                assert image.shape == (calibration.height, calibration.width, 3)
                assert (calibration.width, calibration.height) == tuple(
                    round(side * SMALL.image_scale) for side in schema.CAMERA_SIZES[camera])


def _road_coloured(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(N,) whether the 3x3 median around each pixel looks like asphalt in daylight: grey (no green
    grass, no blue sky) and darker than sidewalks and markings."""
    h, w = image.shape[:2]
    out = []
    for u, v in np.round(pixels).astype(int):
        patch = image[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].reshape(-1, 3)
        b, g, r = np.median(patch, axis=0)
        out.append(max(b, g, r) - min(b, g, r) < 22 and max(b, g, r) < 130)
    return np.array(out, dtype=bool)


def test_future_projected_through_the_front_camera_lands_on_the_road(tmp_path):
    """The renderer and the trajectories share one camera model: near waypoints seen through FRONT
    are asphalt, while the same points moved 15 m sideways are not."""
    config = dataclasses.replace(SMALL, training_sequences=12, val_sequences=0, test_sequences=0, image_scale=0.25)
    on_road, off_road = [], []
    for index in range(config.training_sequences):
        sequence = release.synthesize_sequence(config, "training", index)
        if sequence.lighting != "day":
            continue
        for frame in sequence.frames:
            calibration = frame.calibrations[schema.CameraName.FRONT]
            image = cv2.imdecode(np.frombuffer(frame.images[schema.CameraName.FRONT], np.uint8), cv2.IMREAD_COLOR)
            future = frame.future_states.astype(np.float64)
            near = future[(future[:, 0] > 6.0) & (future[:, 0] < 25.0)]
            for shift, hits in ((0.0, on_road), (15.0, off_road)):
                for side in ((1.0,) if shift == 0 else (1.0, -1.0)):
                    points = near + (0.0, side * shift, 0.0)
                    pixels, inside = project_to_image(points, calibration)
                    hits.extend(_road_coloured(image, pixels[inside]))
    assert len(on_road) > 100
    assert np.mean(on_road) > 0.85
    assert np.mean(off_road) < 0.5


def test_intent_follows_the_route():
    """GO_LEFT / GO_RIGHT come from the route turning that way by about 90 degrees at a junction;
    futures never bend the other way, and some already turn within the 5 s horizon."""
    config = dataclasses.replace(SMALL, training_sequences=40, val_sequences=0, test_sequences=0,
                                 frames_per_sequence=8, frame_stride=10, image_scale=0.05)
    resources = release.Resources(config)
    turning = {schema.Intent.GO_LEFT: [], schema.Intent.GO_RIGHT: []}
    for index in range(config.training_sequences):
        sequence = release.synthesize_sequence(config, "training", index, resources)
        route = sequence.world.route
        headings = np.unwrap(route.headings)
        turn = headings[route.index(sequence.world.turn_end_s)] - headings[0]  # the route's turn, radians
        for frame in sequence.frames:
            assert frame.intent != schema.Intent.UNKNOWN
            if frame.intent == schema.Intent.GO_STRAIGHT:
                continue
            sign = 1.0 if frame.intent == schema.Intent.GO_LEFT else -1.0
            assert sequence.world.turn == frame.intent
            assert sign * turn == pytest.approx(np.pi / 2, abs=0.2)
            end_y = float(frame.future_states[-1, 1])
            assert sign * end_y > -1.0
            turning[schema.Intent(frame.intent)].append(sign * end_y)
    assert all(values and max(values) > 1.5 for values in turning.values())


VISION = dataclasses.replace(SMALL, seed=0, training_sequences=150, val_sequences=0, test_sequences=0,
                             frames_per_sequence=8, frame_stride=7, training_shards=2, image_scale=0.05)
# Below the gain that these settings give across seeds (docs/dataset.md, "The synthetic data against the
# real"): a cue the thumbnail cannot see fails the test, an unlucky seed does not.
VISION_MIN_GAIN = 0.06


def test_the_cameras_tell_what_the_past_states_do_not(tmp_path):
    """Ridge regression from past states + intent, and from the same plus the front-panorama
    thumbnail, to the future: on held-out sequences the images must clearly help."""
    release.generate(tmp_path, VISION, progress=False)
    check = synth_probe.vision_gain(tmp_path)
    assert check["frames"] == VISION.training_sequences * VISION.frames_per_sequence
    states_only, with_images = check["ade_5s_states"], check["ade_5s_with_images"]
    assert with_images < (1 - VISION_MIN_GAIN) * states_only, (states_only, with_images)


@pytest.mark.parametrize("change, message", [
    (dict(training_shards=0), "training shards"), (dict(val_sequences=-1), "val sequences"),
    (dict(frames_per_sequence=0), "frames per sequence"), (dict(image_scale=2.0), "image scale"),
    (dict(jpeg_quality=0), "JPEG quality")])
def test_bad_options_are_usage_errors(tmp_path, change, message):
    with pytest.raises(UsageError, match=message):
        release.generate(tmp_path, dataclasses.replace(SMALL, **change), progress=False)


def test_refuses_a_directory_that_already_holds_shards(small):
    directory = small[0]
    with pytest.raises(UsageError, match="already holds"):
        release.generate(directory, SMALL, progress=False)
