"""What `mtrvp slim` costs: MB/s of input turned into a checked front-only copy (rewrite, write,
read back with both CRCs, compare every frame through protobuf), in one process, beside the bare
read of the same shard (both CRCs checked) and a plain file copy, measured in alternation; and the
share of the bytes the copy keeps, on full-size synthetic frames (a real frame: 0.44).

    python -m bench.slim [--records 60] [--repeats 3]
"""

from __future__ import annotations

import dataclasses
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from common.options import option, parse_config
from pipeline import slim
from pipeline.synth import release
from wod_e2e.tfrecord import read_records, write_records

REAL_FRONT_SHARE = 0.44  # the front three cameras' share of a real frame's bytes (WOD-E2E.md)
DISTINCT_FRAMES = 3  # full-size frames rendered; the shard repeats them


@dataclasses.dataclass
class SlimBench:
    records: int = option(60, "records in the shard")
    repeats: int = option(3, "alternating repetitions of each measurement")


def _shard(directory: Path, records: int) -> Path:
    config = dataclasses.replace(release.SynthConfig(seed=0), image_scale=1.0, frames_per_sequence=DISTINCT_FRAMES)
    frames = release.synthesize_sequence(config, "val", 0).frames
    path = release.shard_path(directory, "val", 0, 1)
    write_records(path, (frames[k % len(frames)].encode() for k in range(records)))
    return path


def _seconds(work) -> float:
    start = time.perf_counter()
    work()
    return time.perf_counter() - start


def run(config: SlimBench) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        data = Path(scratch) / "data"
        data.mkdir()
        shard = _shard(data, config.records)
        megabytes = shard.stat().st_size / 1e6
        times = {"slim": [], "bare read": [], "file copy": []}
        for k in range(config.repeats):
            out = Path(scratch) / f"out{k}"
            copy_config = slim.SlimConfig(data=data, out=out, workers=1)
            copy = Path(scratch) / f"copy{k}"
            times["slim"].append(_seconds(lambda copy_config=copy_config: slim.slim(copy_config, progress=False)))
            times["bare read"].append(_seconds(lambda: sum(len(p) for _, p in read_records(shard))))
            times["file copy"].append(_seconds(lambda copy=copy: shutil.copyfile(shard, copy)))
        kept = (out / shard.name).stat().st_size / shard.stat().st_size
    rates = {name: megabytes / statistics.median(seconds) for name, seconds in times.items()}
    ratio = statistics.median(b / s for s, b in zip(times["slim"], times["bare read"]))
    print(f"slim a {megabytes:.0f} MB shard of full-size frames to the front cameras, 1 process:")
    for name, rate in rates.items():
        print(f"  {name:<10} {rate:7.0f} MB/s")
    print(f"  slim / bare read: {ratio:.2f}x (median of paired runs); the copy keeps {kept:.3f} of the bytes "
          f"(real frames: {REAL_FRONT_SHARE})")
    return {"shard_mb": megabytes, "mb_per_s": rates, "slim_over_bare_read": ratio, "kept_share": kept}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(SlimBench, argv, "python -m bench.slim", __doc__))


if __name__ == "__main__":
    main()
