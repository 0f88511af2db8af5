"""What reading and preprocessing WOD-E2E costs, on realistic ~2.5 MB frames (full-size cameras):

1. `read_records` + `parse_frame` on one core, beside a bare loop of reading plus a full protobuf
   parse of the same file (target: at least as fast), with and without the CRC checks in the bare loop.
2. Stage 2 (kinematics) through `preprocess` on one core (index, read, parse, the table, Parquet
   and the manifest) beside that bare loop (target: >= 1.8x), and `read_records` alone (the data
   and length CRCs over the mapped shard, nothing parsed): the ceiling of any reader that checks them.
3. Stage 1 frames/s per encoder on this CPU (a worker decodes, the main process encodes).
4. Peak memory of both stages on a shard and on one twice as long (streaming: it must not grow).

The shard repeats a few distinct synthetic frames under distinct names; parsing and decoding cost
the same whatever the content, and the file is read from the page cache after a warm-up pass. 1 and 2
follow bench/timing.py: one pinned core, interleaved repetitions, medians of paired ratios.

    python -m bench.preprocess [--records 120] [--timing-records 480] [--distinct 6] [--repeats 5]
"""

from __future__ import annotations

import dataclasses
import statistics
import struct
import tempfile
from pathlib import Path

from bench.timing import in_child, interleaved, one_core, paired_ratio
from common.errors import UsageError
from common.options import option, parse_config
from features.encoder_names import TINY_CHECKPOINTS
from features.manifest import entries
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.synth.release import SHARD_STAMPS, SynthConfig, synthesize_sequence
from wod_e2e import schema
from wod_e2e.frames import parse_frame
from wod_e2e.tfrecord import masked_crc, read_records, write_records

OURS = "read_records + parse_frame"
BARE = "bare loop: read + full protobuf parse, CRCs checked"
BARE_NO_CRC = "bare loop: read + full protobuf parse, no CRCs"
STAGE2 = "stage 2 through preprocess (kinematics, Parquet)"
READ_ONLY = "read_records alone: both CRCs, no parse"  # the most any reader that checks them can reach
ENCODERS = ("thumbnail", "vit", "clip", "dino")


@dataclasses.dataclass
class PreprocessBench:
    records: int = option(120, "records of each shard stage 1 and the memory part read")
    timing_records: int = option(480, "records of the shard that 1 and 2 time: real shards hold 750-1,600 frames, "
                                      "and preprocess's fixed cost a shard (about 7 ms) weighs on a short one")
    distinct: int = option(6, "distinct synthetic frames the shards cycle through")
    repeats: int = option(5, "interleaved rounds of 1 and 2")

    def __post_init__(self):
        for name in ("records", "timing_records", "distinct", "repeats"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")


def realistic_shards(directory: Path, records: int, distinct: int, shards: int = 2,
                     image_scale: float = 1.0) -> list[Path]:
    """`shards` identical training shards of `records` full-size frames (at `image_scale` 1.0),
    cycling through `distinct` synthetic ones (timings are taken on the last shard, after worker
    start-up and warm-up)."""
    # The generator's defaults at scale 1.0 give real-sized frames (~2.3 MB, ~330 KB per front camera).
    config = SynthConfig(image_scale=image_scale, frames_per_sequence=distinct)
    messages = [schema.E2EDFrame.FromString(frame.encode())
                for frame in synthesize_sequence(config, "training", 0).frames]

    def payloads():
        for k in range(records):
            message = messages[k % distinct]
            message.frame.context.name = f"bench{k // distinct:04d}-{k % distinct}"
            yield message.SerializeToString()

    paths = [directory / f"training_{SHARD_STAMPS['training']}.tfrecord-{k:05d}-of-{shards:05d}"
             for k in range(shards)]
    write_records(paths[0], payloads())
    for path in paths[1:]:
        path.write_bytes(paths[0].read_bytes())
    return paths


def bare_loop(path: Path, check_crc: bool) -> int:
    """Read the framing by hand and parse every record fully with protobuf."""
    count = 0
    with open(path, "rb") as f:
        while header := f.read(12):
            (length,) = struct.unpack("<Q", header[:8])
            data, footer = f.read(length), f.read(4)
            if check_crc and (masked_crc(header[:8]) != struct.unpack("<I", header[8:])[0]
                              or masked_crc(data) != struct.unpack("<I", footer)[0]):
                raise ValueError("CRC mismatch")
            schema.E2EDFrame.FromString(data)
            count += 1
    return count


def read_only(path: Path) -> int:
    return sum(1 for _ in read_records(path))


def ours(path: Path) -> int:
    count = 0
    for _, payload in read_records(path):
        parse_frame(payload)
        count += 1
    return count


def _stage_rate(data: Path, cache: Path, **overrides) -> float:
    """frames/s of the last shard of a preprocess run, from its manifest entry (forced, so it really
    does the work; the last shard's time excludes loading encoders and starting workers)."""
    preprocess(PreprocessConfig(data=data, cache=cache, force=True, **overrides), progress=False)
    last = sorted(entries(cache), key=lambda e: e["input"]["name"])[-1]
    return last["rows"] / last["seconds"]


def peak_rss_mb(data: Path, cache: Path, stages: str, encoders: str) -> float:
    """Peak resident memory of a preprocess run in a fresh process (everything in that process)."""
    arguments = ("--data", str(data), "--cache", str(cache), "--stages", stages, "--encoders", encoders,
                 "--workers", "0", "--force", "--vit", "tiny", "--device", "cpu")
    return in_child("preprocess", *arguments)["peak_rss"] / 2**20


def run(config: PreprocessBench) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "data"
        data.mkdir()
        realistic_shards(data, config.records, config.distinct)
        timing = tmp / "timing"  # one shard, read by 1 and 2
        timing.mkdir()
        shard = realistic_shards(timing, config.timing_records, config.distinct, shards=1)[0]
        megabytes = shard.stat().st_size / 1e6
        stage2_config = PreprocessConfig(data=timing, cache=tmp / "cache2", stages=("kinematics",), workers=0,
                                         force=True)
        with one_core():
            seconds = interleaved({
                OURS: lambda: ours(shard),
                BARE: lambda: bare_loop(shard, True),
                BARE_NO_CRC: lambda: bare_loop(shard, False),
                STAGE2: lambda: preprocess(stage2_config, progress=False),
                READ_ONLY: lambda: read_only(shard),
            }, config.repeats)
        stage1 = {name: _stage_rate(data, tmp / f"cache1-{name}", stages=("images",), encoders=(name,),
                                    **TINY_CHECKPOINTS, workers=1) for name in ENCODERS}

        long = tmp / "long"
        long.mkdir()
        realistic_shards(long, 2 * config.records, config.distinct, shards=1)
        memory = {(stage, size): peak_rss_mb(directory, tmp / f"mem-{stage}-{size}", stage, "thumbnail,vit")
                  for stage in ("kinematics", "images") for size, directory in (("1x", data), ("2x", long))}

    rates = {name: config.timing_records / statistics.median(values) for name, values in seconds.items()}
    ratios = {name: paired_ratio(seconds[BARE], values) for name, values in seconds.items()}
    print(f"{config.timing_records} records, {megabytes / config.timing_records:.2f} MB each ({megabytes:.0f} MB), "
          f"one core, {config.repeats} interleaved rounds")
    print(f"{'':56} {'records/s':>10} {'MB/s':>8} {'/ bare':>7}")
    for name, rate in rates.items():
        print(f"{name:56} {rate:10.1f} {rate * megabytes / config.timing_records:8.0f} {ratios[name]:7.2f}")
    print(f"read_records + parse_frame / bare loop with CRCs: {ratios[OURS]:.2f}x (target >= 1.0)")
    print(f"stage 2 (kinematics) through preprocess / bare loop with CRCs: {ratios[STAGE2]:.2f}x (target >= 1.8)")
    print("stage 1 frames/s on this CPU (one decoding worker + the encoder in the main process, tiny models):")
    for name, rate in stage1.items():
        print(f"  {name:10} {rate:8.1f}")
    print("peak RSS (MB) of a run in one process, shard of 1x and 2x the records:")
    for stage in ("kinematics", "images"):
        print(f"  {stage:10} {memory[(stage, '1x')]:8.0f} {memory[(stage, '2x')]:8.0f}")
    return {"record_mb": megabytes / config.timing_records, "timing_records": config.timing_records,
            "records_per_s": rates, "over_bare": ratios,
            "ours_over_bare": ratios[OURS], "stage2_frames_per_s": rates[STAGE2],
            "stage2_over_bare": ratios[STAGE2], "stage1_frames_per_s": stage1,
            "peak_rss_mb": {f"{stage}_{size}": mb for (stage, size), mb in memory.items()}}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(PreprocessBench, argv, "python -m bench.preprocess", __doc__))


if __name__ == "__main__":
    main()
