from __future__ import annotations

from bench import scale
from bench.timing import markdown_table
from bench.train import write_simulated_cache
from features import outputs


def _results(peaks: tuple[int, int]) -> dict:
    mb = 2**20
    return {"preprocess": {"shards": 622, "frames": 1_500, "synth_seconds": 30.0, "per_shard": 48,
                           "first": {"seconds": 40.0, "peak_rss": 700 * mb},
                           "rerun": {"seconds": 2.0, "peak_rss": 300 * mb},
                           "peak_by_shards": {"2": peaks[0] * mb, "16": peaks[1] * mb},
                           "peak_growth": peaks[1] / peaks[0] - 1}}


def test_the_table_says_whether_preprocess_memory_stays_flat_with_the_shards():
    flat = {row[0]: row for row in scale.table(_results((900, 930)))}
    grown = {row[0]: row for row in scale.table(_results((900, 1_100)))}
    name = next(name for name in flat if name.startswith("preprocess peak over 2 and 16 shards"))
    assert flat[name][1] == "900 MB / 930 MB: +3.3 %" and flat[name][2].endswith("(yes)")
    assert grown[name][2].endswith("(NO)")
    assert markdown_table(scale.table(_results((900, 930)))).startswith("| figure | value | how |\n|---|---|---|\n")


def test_a_simulated_cache_has_the_shards_it_is_asked_for(tmp_path):
    # 9 frames in 4 shards: as ceil(9 / ceil(9 / 4)) they would have been 3
    assert write_simulated_cache(tmp_path, 9, {"vit": 4}, shards=4) == 4
    for stage in ("kinematics", "images/vit"):
        names = outputs.split_inputs(tmp_path, "training", stage)
        assert len(names) == 4 and names[-1].endswith("-00003-of-00004")
