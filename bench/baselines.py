"""The synthetic data against the real: the kinematic baselines and the logged future itself, scored
on a synthetic val split with the official metric, beside the published figures for the real val.

    python -m bench.baselines [--sequences 300] [--seed 0]

Only the kinematics matter here, so the split is generated at the smallest image scale and read
straight from its shards (no encoders, no cache). RFS is the leaderboard's (per cluster, then the
mean over clusters); ADE@5s is against the logged future, as the real figures are.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa

from common.options import option, parse_config
from features.kinematics import kinematics_table
from model.evaluation.baselines import BASELINES
from model.evaluation.metric_set import ScoringTargets, metric_set
from pipeline.synth import release
from wod_e2e.frames import parse_frame
from wod_e2e.shards import find_shards, load_clusters
from wod_e2e.tfrecord import read_records

# The real val split (WOD-E2E.md): constant-velocity style extrapolation and the logged future.
REAL = {"constant_velocity": {"ade_5s_top1": (2.5, 2.8), "rfs": (7.0, 7.2)}, "logged future": {"rfs": (8.1, 8.2)}}
LOGGED = "logged future"


@dataclasses.dataclass
class BaselinesBench:
    sequences: int = option(300, "val sequences (one rated frame each)")
    seed: int = option(0, "seed of the synthetic val split")


def synthetic_val(sequences: int, seed: int, out: Path) -> ScoringTargets:
    """Generate a val-only synthetic dataset into `out` and read its scoring targets and past states."""
    config = dataclasses.replace(release.SynthConfig(seed=seed), training_sequences=0, test_sequences=0,
                                 val_sequences=sequences, image_scale=0.05)
    release.generate(out, config, progress=False)
    clusters = load_clusters(out)
    tables = []
    for shard in find_shards(out, ("val",)):
        offsets, frames = zip(*((offset, parse_frame(payload)) for offset, payload in read_records(shard.path)))
        tables.append(kinematics_table(list(frames), list(offsets), "val", shard.name, clusters))
    return pa.concat_tables(tables)


def score_baselines(table: pa.Table) -> dict[str, dict]:
    """metric_set of each kinematic baseline and of the logged future, on one split's kinematics."""
    targets = ScoringTargets.from_kinematics(table)
    past = table.column("past_states").combine_chunks().flatten().to_numpy().reshape(len(targets.frame_names), 16, 6)
    single = np.ones((len(past), 1))
    results = {name: metric_set(baseline(past)[:, None], single, targets) for name, baseline in BASELINES.items()}
    results[LOGGED] = metric_set(targets.future[:, None], single, targets)
    return results


def run(config: BaselinesBench) -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        table = synthetic_val(config.sequences, config.seed, Path(scratch) / "synth")
    results = score_baselines(table)
    print(f"synthetic val, seed {config.seed}: {table.num_rows} frames of {config.sequences} sequences")
    print(f"{'':<24}{'ADE@3s':>8}{'ADE@5s':>8}{'ADE@5s rater':>14}{'RFS':>7}{'RFS frames':>12}{'in region':>11}"
          f"   real val")
    for name, m in results.items():
        real = ", ".join(f"{key.split('_')[0].upper()}{'@5s' if 'ade' in key else ''} {lo}-{hi}"
                         for key, (lo, hi) in REAL.get(name, {}).items())
        print(f"{name:<24}{m['ade_3s_top1']:8.3f}{m['ade_5s_top1']:8.3f}{m['ade_5s_rater']:14.3f}{m['rfs']:7.3f}"
              f"{m['rfs_frame_mean']:12.3f}{m['trust_region_rate']:11.2f}   {real}")
    return {"sequences": config.sequences, "seed": config.seed, "frames": table.num_rows,
            "results": {name: {k: v for k, v in m.items() if not isinstance(v, dict)} for name, m in results.items()}}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(BaselinesBench, argv, "python -m bench.baselines", __doc__))


if __name__ == "__main__":
    main()
