"""What `mtrvp slim` costs: MB/s of input turned into a checked front-only copy (rewrite, write,
read back with both CRCs, compare every frame through protobuf), in one process, beside the bare
read of the same shard (both CRCs checked) and a plain file copy, measured in alternation; and the
share of the bytes the copy keeps, on full-size synthetic frames (a real frame: 0.44).

    python -m bench.slim [--records 60] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from pipeline import slim
from pipeline.synth import release
from wod_e2e.tfrecord import read_records, write_records

REAL_FRONT_SHARE = 0.44  # the front three cameras' share of a real frame's bytes (WOD-E2E.md)
DISTINCT_FRAMES = 3  # full-size frames rendered; the shard repeats them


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


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.slim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--records", type=int, default=60, help="records in the shard")
    parser.add_argument("--repeats", type=int, default=3, help="alternating repetitions of each measurement")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        data = Path(scratch) / "data"
        data.mkdir()
        shard = _shard(data, args.records)
        megabytes = shard.stat().st_size / 1e6
        times = {"slim": [], "bare read": [], "file copy": []}
        for k in range(args.repeats):
            out = Path(scratch) / f"out{k}"
            config = slim.SlimConfig(data=data, out=out, workers=1)
            copy = Path(scratch) / f"copy{k}"
            times["slim"].append(_seconds(lambda config=config: slim.slim(config, progress=False)))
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


if __name__ == "__main__":
    main()
