"""Stage 1 encoder throughput: frames/s of `encode` (preprocessing included) on ready panoramas, per
encoder, on one device. By default the tiny random models the tests use; with --base, the real
architectures (ViT-B/16-384, CLIP ViT-B/32, DINOv2-B/14) with random weights built from their configs,
which cost what the pretrained checkpoints cost, so users can see the price of stage 1 on a CPU.

    python -m bench.encoders [--base] [--batch 8] [--batches 3] [--threads 1] [--device cpu]
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
import transformers

from bench.timing import interleaved, one_core, paired_ratio, timed
from common.options import option, parse_config
from features.encoder_names import ENCODERS, TINY
from features.encoders import PretrainedEncoder, load_encoder
from features.panorama import PANORAMA_SIZE
from features.weights import save_random_checkpoint

SEED = 0


@dataclasses.dataclass
class EncodersBench:
    base: bool = option(False, "real-size architectures with random weights")
    batch: int = option(8, "panoramas a batch")
    batches: int = option(3, "timed batches, after one untimed")
    threads: int = option(1, "torch CPU threads")
    device: str = option("cpu", "where the encoders run: cpu, cuda, cuda:N")


def frames_per_second(run, frames: int, batches: int) -> tuple[float, float]:
    """(median, best) frames/s over `batches` calls of `run()` on a batch of `frames`, after a warm-up
    call. `encode` returns host arrays, so a GPU's work is done when it returns."""
    seconds = timed(run, batches)
    return frames / statistics.median(seconds), frames / min(seconds)


def build(name: str, size: str, scratch: Path, device: str):
    """The encoder `name`, with a random checkpoint of `size` saved under `scratch` (HF encoders)."""
    if name == "thumbnail":
        return load_encoder(name)
    return load_encoder(name, str(save_random_checkpoint(name, scratch / name, size=size)), device=device)


def measure(encoder, panoramas: np.ndarray, batches: int) -> dict:
    """frames/s of `encode`, and the milliseconds per frame of its preprocessing alone."""
    median, best = frames_per_second(lambda: encoder.encode(panoramas), len(panoramas), batches)
    row = {"frames_per_s": median, "best_frames_per_s": best, "dim": encoder.dim,
           "dtype": encoder.metadata["dtype"], "parameters": 0, "preprocess_ms": 0.0}
    if isinstance(encoder, PretrainedEncoder):
        pixels = torch.from_numpy(panoramas).to(encoder.device)
        with torch.inference_mode():
            preprocess, _ = frames_per_second(lambda: encoder.preprocessing(pixels).cpu(), len(panoramas), batches)
        row.update(parameters=sum(p.numel() for p in encoder.model.parameters()), preprocess_ms=1e3 / preprocess)
    return row


def resize_speedup(encoder: PretrainedEncoder, panoramas: np.ndarray, repeats: int) -> float | None:
    """How many times faster the CPU's uint8 resize is than the float passes a GPU runs, on one pinned
    core (bench/timing.py); None for an encoder that takes the panorama at its size."""
    pixels = torch.from_numpy(panoramas).permute(0, 3, 1, 2)  # [B, 3, S, S] uint8
    height, width = encoder.preprocessing.resized_shape(*pixels.shape[2:])
    if (height, width) == tuple(pixels.shape[2:]):
        return None
    with one_core(), torch.inference_mode():
        seconds = interleaved({"float": lambda: encoder.preprocessing.float_resize(pixels.float(), height, width),
                               "uint8": lambda: encoder.preprocessing.uint8_resize(pixels, height, width)}, repeats)
    return paired_ratio(seconds["float"], seconds["uint8"])


def run(config: EncodersBench) -> dict:
    torch.set_num_threads(config.threads)
    transformers.utils.logging.disable_progress_bar()  # keep the table readable
    size = "base" if config.base else TINY

    # Throughput does not depend on the pictures; random panoramas keep the benchmark self-contained.
    panoramas = np.random.default_rng(SEED).integers(
        0, 256, (config.batch, PANORAMA_SIZE, PANORAMA_SIZE, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as scratch:
        encoders = {name: build(name, size, Path(scratch), config.device) for name in ENCODERS}
        results = {name: measure(encoder, panoramas, config.batches) for name, encoder in encoders.items()}
    resizes = {name: resize_speedup(encoder, panoramas, 2 * config.batches + 1) for name, encoder in encoders.items()
               if isinstance(encoder, PretrainedEncoder)} if config.device == "cpu" else {}

    print(f"{size} encoders on {config.device} ({config.threads} torch threads), batches of {config.batch} "
          f"{PANORAMA_SIZE}x{PANORAMA_SIZE} panoramas, {config.batches} timed batches")
    print(f"{'encoder':10} {'params':>12} {'dim':>5} {'dtype':>9} {'frames/s median':>16} {'best':>9} "
          f"{'ms/frame':>9} {'of which preprocessing':>23}")
    for name, row in results.items():
        print(f"{name:10} {row['parameters']:12,} {row['dim']:5} {row['dtype']:>9} {row['frames_per_s']:16.1f} "
              f"{row['best_frames_per_s']:9.1f} {1e3 / row['frames_per_s']:9.1f} {row['preprocess_ms']:23.1f}")
    for name, speedup in resizes.items():
        print(f"{name}: the CPU's uint8 resize of its input, against the float passes (1 core, paired): "
              + ("none, it takes the panorama at its size" if speedup is None else f"{speedup:.1f}x"))
    return {"size": size, "device": config.device, "threads": config.threads, "batch": config.batch,
            "encoders": results, "resize_speedup": resizes}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(EncodersBench, argv, "python -m bench.encoders", __doc__))


if __name__ == "__main__":
    main()
