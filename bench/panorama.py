"""What a front panorama costs on one core and how close it is to the definition: `front_panorama`
beside the naive full-resolution path (`reference_panorama`: OpenCV decode, stitch, one area resize),
the PSNR between their pictures, and where the time goes (decode at full size, at front_panorama's
DCT scale, and at 1/8, which is about the entropy decoding alone: the floor for any decoder of these
files).

Two kinds of frames, three 972x1079 cameras of about 330 KB each, like real ones: photographs
(bench/photographs.py: mosaics of sample photographs, the content the quality target is judged on)
and synthetic WOD-E2E renders (smoother, so every method scores higher on them). Timings follow
bench/timing.py: one pinned core, interleaved repetitions, medians of paired ratios.

    python -m bench.panorama [--frames 6] [--repeats 7]
"""

from __future__ import annotations

import dataclasses
import statistics

import cv2
import numpy as np
import torch

from bench.photographs import REAL_CAMERA_KB, photographic_frames
from bench.timing import interleaved, one_core, paired_ratio
from common.options import option, parse_config
from features.panorama import PANORAMA_SIZE, decode_camera, front_panorama, reference_panorama
from pipeline.synth.release import SynthConfig, synthesize_sequence
from wod_e2e.schema import PANORAMA_CAMERAS

NAIVE = "naive: full decode + stitch + area resize"
OURS = "front_panorama"
FLOOR = "decode only, 1/8 (entropy floor)"
QUALITY_TARGET_DB = 30.0  # minimum PSNR to the definition, on photographs
SPEED_TARGET = 2.5  # naive / front_panorama, one core


@dataclasses.dataclass
class PanoramaBench:
    frames: int = option(6, "frames of each kind, photographs and synthetic")
    repeats: int = option(7, "interleaved rounds")


def synthetic_frames(count: int) -> list[dict[int, bytes]]:
    """`count` frames' panorama cameras (camera id -> JPEG) at the real camera size; the
    generator's default JPEG quality gives cameras of about REAL_CAMERA_KB."""
    config = SynthConfig(image_scale=1.0, frames_per_sequence=count)
    sequence = synthesize_sequence(config, "training", 0)
    return [{camera: bytes(frame.images[camera]) for camera in PANORAMA_CAMERAS} for frame in sequence.frames]


def decode_all(frame: dict[int, bytes], min_width: int) -> None:
    for camera in PANORAMA_CAMERAS:
        decode_camera(frame[camera], camera, min_width)


def measure(frames: list[dict[int, bytes]], repeats: int) -> dict:
    """PSNR to the definition and paired timings of every case, on one core."""
    psnr = [cv2.PSNR(front_panorama(frame), reference_panorama(frame)) for frame in frames]
    columns = PANORAMA_SIZE // len(PANORAMA_CAMERAS)  # one camera's share
    cases = {
        NAIVE: reference_panorama,
        OURS: front_panorama,
        "decode only, full size": lambda frame: decode_all(frame, 10 ** 6),
        "decode only, front_panorama's scale": lambda frame: decode_all(frame, columns),
        FLOOR: lambda frame: decode_all(frame, 0),
    }
    with one_core():
        seconds = interleaved({name: (lambda run=run: [run(frame) for frame in frames])
                               for name, run in cases.items()}, repeats)
    ms = {name: 1e3 * statistics.median(values) / len(frames) for name, values in seconds.items()}
    return {"frames": len(frames),
            "camera_kb": float(np.mean([len(f[c]) for f in frames for c in PANORAMA_CAMERAS])) / 1e3,
            "psnr_min_db": min(psnr), "psnr_mean_db": statistics.mean(psnr),
            "naive_ms": ms[NAIVE], "front_panorama_ms": ms[OURS], "entropy_floor_ms": ms[FLOOR],
            "speedup": paired_ratio(seconds[NAIVE], seconds[OURS]),
            "floor_speedup": paired_ratio(seconds[NAIVE], seconds[FLOOR]), "timings_ms": ms}


def run(config: PanoramaBench) -> dict:
    cv2.setNumThreads(1)  # one thread, as each stage 1 worker process runs
    torch.set_num_threads(1)

    photographs, names = photographic_frames(config.frames)
    results = {"photographs": measure(photographs, config.repeats) | {"sources": names},
               "synthetic": measure(synthetic_frames(config.frames), config.repeats)}
    print(f"{config.frames} frames of each kind, 3 cameras 972x1079 (real: ~{REAL_CAMERA_KB} KB), panorama "
          f"{PANORAMA_SIZE}x{PANORAMA_SIZE}, one core, {config.repeats} interleaved rounds; photographs from "
          f"{', '.join(names)}")
    print(f"{'ms/frame, median':44}" + "".join(f"{kind:>13}" for kind in results))
    for name in results["photographs"]["timings_ms"]:
        print(f"{name:44}" + "".join(f"{r['timings_ms'][name]:13.2f}" for r in results.values()))
    for kind, r in results.items():
        print(f"{kind}: {r['camera_kb']:.0f} KB cameras; naive / front_panorama {r['speedup']:.2f}x (the floor "
              f"allows {r['floor_speedup']:.2f}x), PSNR to the definition {r['psnr_min_db']:.1f} dB min, "
              f"{r['psnr_mean_db']:.1f} dB mean")
    ours = results["photographs"]
    print(f"target on photographs: >= {SPEED_TARGET}x at >= {QUALITY_TARGET_DB:.0f} dB: "
          f"{'met' if ours['speedup'] >= SPEED_TARGET and ours['psnr_min_db'] >= QUALITY_TARGET_DB else 'MISSED'}")
    return results


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(PanoramaBench, argv, "python -m bench.panorama", __doc__))


if __name__ == "__main__":
    main()
