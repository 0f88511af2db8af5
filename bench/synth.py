"""What the synthetic WOD-E2E costs and holds: the demo dataset's generation time and bytes per
split (its three front cameras), a full-size (scale 1.0) frame's bytes and time (eight cameras), the
ridge check that its images carry what the past states do not (bench.vision_probe) on the demo's
training split, and what rendering only the three front cameras (`synth --cameras`, as the demo
does) saves: a paired ratio on one core.

    python -m bench.synth [--quick] [--keep DIR]

Generation uses one worker process per core (at most 8); other jobs on the machine slow it down,
so compare figures from the same run.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

from bench import vision_probe as synth_probe
from bench.timing import interleaved, one_core, paired_ratio
from common.options import option, parse_config
from model.demo import DEMO_SYNTH
from pipeline.synth import release
from wod_e2e.schema import CAMERA_SIZES, PANORAMA_CAMERAS, CameraName

REAL_FRAME_MB = 2.27  # a real WOD-E2E frame, eight JPEGs (WOD-E2E.md)
REAL_CAMERA_KB = 330  # a real 972x1079 camera JPEG
FULL_SIZE_FRAMES = 4  # frames of the scale-1.0 sequence (after one to warm the vehicle up)
CAMERA_RATIO_SEQUENCES = 8  # demo sequences per round of the camera ratio: two vehicles' worth


@dataclasses.dataclass
class SynthBench:
    quick: bool = option(False, "a quarter of the demo dataset")
    keep: Path | None = option(None, "generate into this (empty) directory and keep it")


def demo_dataset(config: release.SynthConfig, out: Path) -> dict:
    """Generate `config` into `out`: seconds, frames/s and MB per split."""
    summary = release.generate(out, config, progress=False)
    frames = sum(summary["frames"].values())
    return {"seconds": summary["seconds"], "frames_per_s": frames / summary["seconds"],
            "sequences": summary["sequences"], "frames": summary["frames"],
            "mb": {split: size / 1e6 for split, size in summary["bytes"].items()}}


def full_size_frame(seed: int) -> dict:
    """Bytes and seconds of frames at the real camera sizes. The first sequence pays for its
    vehicle's pixel rays; the second, on the same vehicle, shows the cost of a frame."""
    config = release.SynthConfig(seed=seed, image_scale=1.0, frames_per_sequence=FULL_SIZE_FRAMES)
    resources = release.Resources(config)
    start = time.perf_counter()
    release.synthesize_sequence(dataclasses.replace(config, frames_per_sequence=1), "training", 0, resources)
    first = time.perf_counter() - start
    start = time.perf_counter()
    sequence = release.synthesize_sequence(config, "training", 1, resources)
    per_frame = (time.perf_counter() - start) / FULL_SIZE_FRAMES
    payloads = [frame.encode() for frame in sequence.frames]
    cameras = {CameraName(c).name: statistics.mean(len(f.images[c]) for f in sequence.frames) / 1e3
               for c in CAMERA_SIZES}
    return {"first_sequence_s": first, "seconds_per_frame": per_frame,
            "frame_mb": statistics.mean(len(p) for p in payloads) / 1e6, "camera_kb": cameras,
            "lighting": sequence.lighting}


def front_cameras_ratio(config: release.SynthConfig, repeats: int) -> dict:
    """CPU seconds per demo sequence rendering all eight cameras and only the panorama's three,
    interleaved on one pinned core, and the median of their paired ratios."""
    front = dataclasses.replace(config, cameras=tuple(CameraName(c).name for c in PANORAMA_CAMERAS))

    def sequences(settings: release.SynthConfig):
        resources = release.Resources(settings)
        return lambda: [release.synthesize_sequence(settings, "training", index, resources)
                        for index in range(CAMERA_RATIO_SEQUENCES)]

    with one_core():
        seconds = interleaved({"eight": sequences(config), "front": sequences(front)}, repeats)
    return {"eight_s_per_sequence": statistics.median(seconds["eight"]) / CAMERA_RATIO_SEQUENCES,
            "front_s_per_sequence": statistics.median(seconds["front"]) / CAMERA_RATIO_SEQUENCES,
            "speedup": paired_ratio(seconds["eight"], seconds["front"])}


def run(config: SynthBench) -> dict:
    dataset = DEMO_SYNTH  # the demo's dataset: the three front cameras rendered
    if config.quick:
        dataset = dataclasses.replace(dataset, training_sequences=dataset.training_sequences // 4,
                                      val_sequences=dataset.val_sequences // 4,
                                      test_sequences=dataset.test_sequences // 4)
    with tempfile.TemporaryDirectory() as scratch:
        out = config.keep or Path(scratch) / "synth"
        results = {"config": dataclasses.asdict(dataset), "demo": demo_dataset(dataset, out)}
        results["vision"] = synth_probe.vision_gain(out)
    results["full_size"] = full_size_frame(dataset.seed)
    results["front_cameras"] = front_cameras_ratio(release.SynthConfig(), repeats=3 if config.quick else 7)

    demo, full, vision = results["demo"], results["full_size"], results["vision"]
    print(f"demo dataset: {sum(demo['sequences'].values())} sequences, {sum(demo['frames'].values())} frames "
          f"in {demo['seconds']:.1f} s ({demo['frames_per_s']:.1f} frames/s) at scale {dataset.image_scale}")
    for split in demo["mb"]:
        print(f"  {split:<9} {demo['sequences'][split]:4d} sequences {demo['frames'][split]:5d} frames "
              f"{demo['mb'][split]:8.1f} MB")
    print(f"full size (scale 1.0): {full['frame_mb']:.2f} MB/frame (real {REAL_FRAME_MB}), "
          f"{full['seconds_per_frame']:.2f} s/frame, first sequence of a vehicle {full['first_sequence_s']:.1f} s")
    print("  camera KB: " + ", ".join(f"{name} {kb:.0f}" for name, kb in full["camera_kb"].items())
          + f" (real 972x1079: ~{REAL_CAMERA_KB})")
    cameras = results["front_cameras"]
    print(f"front cameras only (--cameras, 1 core, median of paired ratios): {cameras['speedup']:.2f}x faster, "
          f"{cameras['front_s_per_sequence']:.3f} vs {cameras['eight_s_per_sequence']:.3f} CPU s/sequence")
    print(f"vision check on {vision['frames']} training frames: ridge ADE@5s {vision['ade_5s_states']:.3f} m "
          f"from states, {vision['ade_5s_with_images']:.3f} m with the thumbnail ({100 * vision['gain']:.1f} % lower)")
    return results


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(SynthBench, argv, "python -m bench.synth", __doc__))


if __name__ == "__main__":
    main()
