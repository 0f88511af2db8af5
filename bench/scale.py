"""The real release's sizes, rehearsed: every stage at WOD-E2E's numbers of shards, frames and bytes,
reduced only where this machine cannot hold them (then the table gives the formula it is
extrapolated by), so that memory flat in the data and start-up independent of it are measured.

    python -m bench.scale [--quick] [--work DIR] [--json scale_results.json] [--markdown FILE]
    (or: mtrvp bench --scale)

1. preprocess over a synthetic release with the real numbers of shards (263 training, 93 val, 266
   test) of tiny frames, the release's quirks included (clips of other lengths, a val sequence
   without a rated frame and one with two, a sequence's frames in many shards): the run, and a rerun
   that has nothing to do (the planning of 622 shards); then the peak memory of preprocess over 2
   and over 16 shards of the same size (it must not grow with the shards: within 10 %).
2. train on a simulated cache of the real training split: 414,000 frames in 263 shards with ViT-B's
   embeddings and its 6x2 tokens of 768 values (7.6 GB), written through the real writers as
   preprocess leaves them: time to the first step, the host's peak, and samples/s with the tokens
   resident (in host memory, on this CPU) and streamed from the cache (`--image-tokens cells`).
3. score on a simulated val split of the real size (479 sequences of 222 frames, 106,338 frames, 93
   shards, the rated frames' quirks) and submit a simulated test split (205,000 frames, 266 shards)
   for its 1,505 listed frames: the time and the peak of each.
docs/benchmarks.md turns these into what one 8-GPU node would take for the release end to end.

Each part runs in a fresh process where its peak memory is measured (bench/child.py). It writes
about 10 GB under --work (default: a temporary directory), and takes about half an hour on a
2-core machine; `--quick` runs it at a fiftieth of the frames, the shard counts as they are.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

from bench.timing import in_child, report
from bench.train import SIMULATED_DIMS, write_simulated_cache
from common.atomic import write_json
from common.options import option, parse_config
from features.token_grid import DEFAULT_TOKEN_GRID, TokenGrid
from pipeline.synth.release import SynthConfig, generate
from wod_e2e import schema

# The release (docs/dataset.md): shards and frames per split, and what the test submission lists.
RELEASE_SHARDS = {"training": 263, "val": 93, "test": 266}
RELEASE_FRAMES = {"training": 414_000, "val": 106_338, "test": 205_000}
VAL_SEQUENCES, TEST_SEQUENCES = 479, 1_505
MEMORY_SHARDS = (2, 16)  # preprocess's peak over this many shards of one size must not grow
MEMORY_TOLERANCE = 0.10
GRID = TokenGrid.parse(DEFAULT_TOKEN_GRID)
PARTS = ("preprocess", "train", "evaluate")


@dataclasses.dataclass
class ScaleBench:
    quick: bool = option(False, "a fiftieth of the frames (the shard counts as they are): a few minutes")
    work: Path | None = option(None, "where to write the rehearsal's data and caches (about 10 GB; default: a "
                                     "temporary directory, removed after)")
    json: Path = option(Path("scale_results.json"), "where to write the JSON copy")
    markdown: Path | None = option(None, "also write the table as Markdown to this file (for docs/benchmarks.md)")
    workers: int = option(2, "preprocess's decode workers")
    parts: tuple[str, ...] = option(PARTS, "the parts to run: preprocess, train, evaluate", choices=PARTS)
    steps: int = option(200, "training steps of each samples/s run")


def _frames(split: str, quick: bool) -> int:
    return RELEASE_FRAMES[split] // (50 if quick else 1)


def preprocess_at_the_release_shards(work: Path, config: ScaleBench) -> dict:
    """Part 1: the release's shard counts, tiny frames, two passes; then the peak against shards."""
    # About 11 frames a shard, so that none is empty: the generator deals a sequence's frames over
    # consecutive shards from a random first one, and an empty shard is bad input (the release has none).
    synth = SynthConfig(training_sequences=240, val_sequences=90, test_sequences=250, frames_per_sequence=12,
                        length_spread=2, unrated_val_sequences=1, twice_rated_val_sequences=1, image_scale=0.05,
                        training_shards=RELEASE_SHARDS["training"], val_shards=RELEASE_SHARDS["val"],
                        test_shards=RELEASE_SHARDS["test"],
                        cameras=tuple(schema.CameraName(c).name for c in schema.PANORAMA_CAMERAS))
    data, cache = work / "release", work / "release-cache"
    started = time.perf_counter()
    made = generate(data, synth, progress=False, workers=config.workers)
    synth_seconds = time.perf_counter() - started
    options = ["--data", str(data), "--cache", str(cache), "--encoders", "thumbnail", "vit", "--vit", "tiny",
               "--workers", str(config.workers)]
    first = in_child("preprocess", *options)
    again = in_child("preprocess", *options)
    peaks = {}
    per_shard = 48 if config.quick else 240  # real shards hold 750-1,600 frames: the run must pass its start-up
    for shards in MEMORY_SHARDS:
        release = SynthConfig(training_sequences=per_shard // 6 * shards, val_sequences=1, test_sequences=1,
                              frames_per_sequence=6, training_shards=shards, val_shards=1, test_shards=1,
                              image_scale=0.1, cameras=synth.cameras)  # per_shard frames a shard, whatever their number
        generate(work / f"shards-{shards}", release, progress=False, workers=config.workers)
        peaks[shards] = in_child("preprocess", "--data", str(work / f"shards-{shards}"), "--cache",
                                 str(work / f"shards-{shards}-cache"), "--splits", "training", "--encoders", "vit",
                                 "--vit", "tiny", "--token-grid", "24x8", "--workers",
                                 str(config.workers))["peak_rss"]
    return {"shards": sum(made["shards"].values()), "frames": sum(made["frames"].values()), "per_shard": per_shard,
            "synth_seconds": synth_seconds, "first": first, "rerun": again,
            "peak_by_shards": {str(shards): peak for shards, peak in peaks.items()},
            "peak_growth": peaks[MEMORY_SHARDS[1]] / peaks[MEMORY_SHARDS[0]] - 1}


def train_at_the_release_size(work: Path, config: ScaleBench) -> dict:
    """Part 2: the simulated training split, written once; two fresh training processes (streamed, resident)."""
    cache = work / "training-cache"
    frames = _frames("training", config.quick)
    started = time.perf_counter()
    shards = write_simulated_cache(cache, frames, {"vit": SIMULATED_DIMS["vit"]}, grid=GRID,
                                   shards=RELEASE_SHARDS["training"])
    written = time.perf_counter() - started
    base = dict(cache=str(cache), image_tokens="cells", size="compact", batch_size=64, device="cpu",
                steps=config.steps, eval_every=config.steps, holdout=0.2)
    runs = {}
    for placement in ("stream", "device"):
        summary = in_child("train", json.dumps({**base, "out": str(work / f"run-{placement}"),
                                                "token_placement": placement}))
        runs[placement] = {key: summary[key] for key in ("startup_seconds", "samples_per_second", "peak_rss")}
    return {"frames": frames, "shards": shards, "write_seconds": written,
            "cache_bytes": sum(p.stat().st_size for p in cache.rglob("*") if p.is_file()), "runs": runs,
            "streamed_over_resident": runs["stream"]["samples_per_second"] / runs["device"]["samples_per_second"]}


def score_and_submit_at_the_release_size(work: Path, config: ScaleBench) -> dict:
    """Part 3: simulated val and test splits of the real size, a short run to score and submit."""
    cache = work / "evaluation-cache"
    val = _frames("val", config.quick)
    val_per_sequence = max(3, val // VAL_SEQUENCES)
    write_simulated_cache(cache, val_per_sequence * VAL_SEQUENCES, {"vit": SIMULATED_DIMS["vit"]}, split="val",
                          frames_per_sequence=val_per_sequence, shards=RELEASE_SHARDS["val"])
    test = _frames("test", config.quick)
    test_per_sequence = max(1, test // TEST_SEQUENCES)
    write_simulated_cache(cache, test_per_sequence * TEST_SEQUENCES, {"vit": SIMULATED_DIMS["vit"]}, split="test",
                          frames_per_sequence=test_per_sequence, shards=RELEASE_SHARDS["test"])
    write_simulated_cache(cache, 20_000, {"vit": SIMULATED_DIMS["vit"]})  # what the run is trained on
    side = work / "side-files"  # the release's test list: each sequence's last frame
    write_json(side / schema.SUBMISSION_FRAMES_FILE,
               {f"seq{sequence:06d}": test_per_sequence - 1 for sequence in range(TEST_SEQUENCES)})
    run = work / "evaluated-run"
    in_child("train", json.dumps(dict(cache=str(cache), out=str(run), size="compact", batch_size=64, device="cpu",
                                      steps=20, eval_every=20)))
    scored = in_child("score", str(cache), str(run), str(work / "score-val"), "cpu")
    submitted = in_child("submit", str(cache), str(run), str(work / "submission.tar.gz"), str(side), "cpu")
    return {"val_frames": val_per_sequence * VAL_SEQUENCES, "test_frames": test_per_sequence * TEST_SEQUENCES,
            "score": scored, "submit": submitted}


def table(results: dict) -> list[tuple[str, str, str]]:
    """(figure, value, how it was had) rows."""
    rows = [("figure", "value", "how")]
    if "preprocess" in results:
        pre = results["preprocess"]
        rows += [
            (f"synth: a release of {pre['shards']} shards, {pre['frames']:,} tiny frames",
             f"{pre['synth_seconds']:.0f} s", "measured"),
            (f"preprocess of {pre['shards']} shards (kinematics, thumbnail, tiny ViT)",
             f"{pre['first']['seconds']:.0f} s, peak {pre['first']['peak_rss'] / 2**20:,.0f} MB", "measured"),
            (f"rerun with nothing to do: the planning of {pre['shards']} shards",
             f"{pre['rerun']['seconds']:.1f} s, peak {pre['rerun']['peak_rss'] / 2**20:,.0f} MB", "measured"),
            (f"preprocess peak over {MEMORY_SHARDS[0]} and {MEMORY_SHARDS[1]} shards of {pre['per_shard']} frames "
             "(tiny ViT, 24x8 tokens)",
             " / ".join(f"{peak / 2**20:,.0f} MB" for peak in pre["peak_by_shards"].values())
             + f": {100 * pre['peak_growth']:+.1f} %",
             f"measured; flat: within {100 * MEMORY_TOLERANCE:.0f} % "
             + ("(yes)" if abs(pre["peak_growth"]) <= MEMORY_TOLERANCE else "(NO)"))]
    if "train" in results:
        tr = results["train"]
        scale = RELEASE_FRAMES["training"] / tr["frames"]
        scaled = "" if scale == 1 else f" (x{scale:.0f} for the release)"
        rows += [(f"simulated training split: {tr['frames']:,} frames, {tr['shards']} shards, "
                  "ViT-B + 6x2x768 tokens",
                  f"{tr['cache_bytes'] / 1e9:.1f} GB written in {tr['write_seconds']:.0f} s", "measured" + scaled)]
        for placement, label in (("stream", "streamed from the cache"), ("device", "resident in host memory")):
            run = tr["runs"][placement]
            rows.append((f"train --image-tokens cells (compact, batch 64), tokens {label}",
                         f"first step after {run['startup_seconds']:.1f} s; {run['samples_per_second']:,.0f} "
                         f"samples/s; peak {run['peak_rss'] / 2**30:.2f} GB", "measured, one fresh process"))
        rows.append(("streamed against resident samples/s", f"{tr['streamed_over_resident']:.2f}x", "measured"))
    if "evaluate" in results:
        ev = results["evaluate"]
        rows += [(f"score val: {ev['val_frames']:,} frames of {VAL_SEQUENCES} sequences",
                  f"{ev['score']['seconds']:.0f} s, peak {ev['score']['peak_rss'] / 2**30:.2f} GB", "measured"),
                 (f"submit the test split's {TEST_SEQUENCES:,} listed frames of {ev['test_frames']:,}",
                  f"{ev['submit']['seconds']:.0f} s, peak {ev['submit']['peak_rss'] / 2**30:.2f} GB", "measured")]
    return rows


def run(config: ScaleBench) -> dict:
    """Every part; its rows printed and the JSON copy rewritten as each ends. Returns the figures."""
    results: dict = {"quick": config.quick}
    work_dir = config.work or Path(tempfile.mkdtemp(prefix="mtrvp-scale-"))
    printed = 1
    try:
        parts = {"preprocess": preprocess_at_the_release_shards, "train": train_at_the_release_size,
                 "evaluate": score_and_submit_at_the_release_size}
        for name, part in ((name, parts[name]) for name in PARTS if name in config.parts):
            (work_dir / name).mkdir(parents=True, exist_ok=True)
            results[name] = part(work_dir / name, config)
            printed = report(table(results), printed, results, config.json, config.markdown)
    finally:
        if config.work is None:
            shutil.rmtree(work_dir, ignore_errors=True)
    return results


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(ScaleBench, argv, "python -m bench.scale", __doc__))


if __name__ == "__main__":
    main()
