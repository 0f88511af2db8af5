"""What storing image tokens costs stage 1: frames/s of `preprocess --stages images` with the default
`--token-grid` against `--token-grid none`, on the same full-size synthetic shard with the same tiny
encoders (all four, as a default run has them: the thumbnail stores its cells, the tiny ViT, CLIP
and DINOv2 their pooled patch tokens), and the bytes per frame the tokens add to the cache.

Timed as bench/timing.py says: one pinned core, decoding in the process (`--workers 0`, so that the
CPU time is all of it), both grids interleaved in every round, CPU time. Each round runs both grids
on a shard of R records and on one of 2R: the difference is what R more frames cost, without what a
run pays once (loading the encoders, their blank panoramas, creating the groups), i.e. the rate on
a long shard. The ratio is the median over the rounds of that cost without tokens over with
(target >= TARGET: near zero cost). The bytes are measured the same way, by the difference of the
two shards, which leaves out what a shard's tokens cost once (its Zarr shard index and attributes);
what they cost once, in CPU time and bytes, is reported beside.

    python -m bench.token_cost [--records 48] [--repeats 3]
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
from pathlib import Path

from bench.preprocess import ENCODERS, realistic_shards
from bench.timing import interleaved, one_core, paired_ratio
from common.options import option, parse_config
from features.encoder_names import TINY_CHECKPOINTS
from features.store import token_groups
from features.token_grid import DEFAULT_TOKEN_GRID, NO_TOKENS
from pipeline.preprocess import PreprocessConfig, preprocess

TARGET = 0.95  # stage 1's frames/s with tokens over without
GRIDS = (DEFAULT_TOKEN_GRID, NO_TOKENS)


@dataclasses.dataclass
class TokenCostBench:
    records: int = option(48, "R: the short shard's records (the long one: 2R)")
    distinct: int = option(6, "distinct synthetic frames the shards cycle through")
    repeats: int = option(3, "interleaved rounds")


def cache_bytes(cache: Path) -> int:
    """Bytes of every file in the cache."""
    return sum(path.stat().st_size for path in cache.rglob("*") if path.is_file())


def token_bytes_per_frame(cache: Path) -> int:
    """What one frame's tokens hold, summed over the encoders: T x C float16 each."""
    groups = [token_groups(cache, name, "training")[0] for name in ENCODERS]
    return sum(2 * len(group.attrs["camera"]) * group.attrs["dimension"] for group in groups)


def run(config: TokenCostBench) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        lengths = {"short": config.records, "long": 2 * config.records}
        caches = {(grid, length): tmp / f"cache-{grid}-{length}" for grid in GRIDS for length in lengths}
        for length, records in lengths.items():
            (tmp / length).mkdir()
            realistic_shards(tmp / length, records, config.distinct, shards=1)
        configs = {(grid, length): PreprocessConfig(data=tmp / length, cache=cache, stages=("images",),
                                                    encoders=ENCODERS, **TINY_CHECKPOINTS, token_grid=grid,
                                                    workers=0, force=True)
                   for (grid, length), cache in caches.items()}
        with one_core():
            seconds = interleaved({key: lambda stage1=stage1: preprocess(stage1, progress=False)
                                   for key, stage1 in configs.items()}, config.repeats)
        written = {key: cache_bytes(cache) for key, cache in caches.items()}
        payload = token_bytes_per_frame(caches[DEFAULT_TOKEN_GRID, "long"])

    # CPU seconds of R more frames, per round
    marginal = {grid: [long - short for long, short in zip(seconds[grid, "long"], seconds[grid, "short"])]
                for grid in GRIDS}
    rates = {grid: config.records / statistics.median(values) for grid, values in marginal.items()}
    ratio = paired_ratio(marginal[NO_TOKENS], marginal[DEFAULT_TOKEN_GRID])
    extra = {length: written[DEFAULT_TOKEN_GRID, length] - written[NO_TOKENS, length] for length in lengths}
    per_frame = (extra["long"] - extra["short"]) / config.records
    per_shard = extra["short"] - config.records * per_frame
    # CPU seconds the tokens cost once a run and shard (their groups, the blank panorama's tokens)
    once = statistics.median(
        (seconds[DEFAULT_TOKEN_GRID, "short"][k] - marginal[DEFAULT_TOKEN_GRID][k])
        - (seconds[NO_TOKENS, "short"][k] - marginal[NO_TOKENS][k]) for k in range(config.repeats))
    print(f"stage 1, encoders {', '.join(ENCODERS)} (tiny), one core, shards of {config.records} and "
          f"{2 * config.records} full-size frames, {config.repeats} interleaved rounds")
    for grid in GRIDS:
        print(f"  --token-grid {grid:5} {rates[grid]:8.1f} frames/s  (CPU s of {config.records} more frames: "
              + " ".join(f"{s:.2f}" for s in marginal[grid]) + ")")
    print(f"  with tokens / without: {ratio:.3f}x (target >= {TARGET}: near zero cost); once a shard: "
          f"{once:+.2f} CPU s")
    print(f"  the tokens add {per_frame:,.0f} B a frame (their values: {payload:,} B) and {per_shard:,.0f} B a shard")
    return {"records": config.records, "repeats": config.repeats, "encoders": list(ENCODERS),
            "grid": DEFAULT_TOKEN_GRID, "frames_per_s": {"tokens": rates[DEFAULT_TOKEN_GRID], "none": rates[NO_TOKENS]},
            "ratio": ratio, "extra_seconds_per_shard": once, "extra_bytes_per_frame": per_frame,
            "token_bytes_per_frame": payload, "extra_bytes_per_shard": per_shard}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(TokenCostBench, argv, "python -m bench.token_cost", __doc__))


if __name__ == "__main__":
    main()
