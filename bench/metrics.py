"""How fast the official Rater Feedback Score runs: frames/s of `rater_feedback_score` on random
frames with many modes, and of the ragged-rater padding alone, plus the peak memory of one call.

    python -m bench.metrics [--frames 100000] [--modes 20] [--repeats 3]
"""

from __future__ import annotations

import dataclasses
import statistics
import tracemalloc

import numpy as np

from bench.timing import timed
from common.options import option, parse_config
from model.evaluation.metrics import pad_raters, rater_feedback_score
from wod_e2e.schema import FUTURE_STEPS, RATERS_PER_FRAME, STATE_HZ

SEED = 0
RATER_LENGTHS = (7, 21)  # real raters have 7 to 21 waypoints, mostly 21


@dataclasses.dataclass
class MetricsBench:
    frames: int = option(100_000, "random frames")
    modes: int = option(20, "predicted trajectories a frame")
    repeats: int = option(3, "timed runs, after one untimed")


def random_frames(num_frames: int, num_modes: int, rng: np.random.Generator):
    """Predictions [B, I, 20, 2], probabilities [B, I], ragged raters and scores, speeds [B]."""
    times = np.arange(1, FUTURE_STEPS + 1) / STATE_HZ
    speeds = rng.uniform(0, 20, num_frames)  # [B]
    headings = rng.normal(0, 0.3, (num_frames, num_modes))  # [B, I]
    directions = np.stack([np.cos(headings), np.sin(headings)], axis=-1)  # [B, I, 2]
    predictions = speeds[:, None, None, None] * times[:, None] * directions[:, :, None]
    probabilities = rng.dirichlet(np.ones(num_modes), num_frames)  # [B, I]
    lengths = rng.choice(RATER_LENGTHS, size=(num_frames, RATERS_PER_FRAME), p=(0.1, 0.9))
    raters = [[predictions[b, p, :n] for p, n in enumerate(frame_lengths)]
              for b, frame_lengths in enumerate(lengths)]
    scores = list(rng.uniform(0, 10, (num_frames, RATERS_PER_FRAME)))
    return predictions, probabilities, raters, scores, speeds


def run(config: MetricsBench) -> dict:
    predictions, probabilities, raters, scores, speeds = random_frames(
        config.frames, config.modes, np.random.default_rng(SEED))
    rates = {}
    for name, call in (("pad_raters", lambda: pad_raters(raters, scores)),
                       ("rater_feedback_score", lambda: rater_feedback_score(
                           predictions, probabilities, raters, scores, speeds))):
        seconds = timed(call, config.repeats)
        rates[name] = config.frames / statistics.median(seconds)
        print(f"{name:>22}: {config.frames / statistics.median(seconds):>12,.0f} frames/s median, "
              f"{config.frames / min(seconds):>12,.0f} best ({config.frames} frames, {config.modes} modes, "
              f"{config.repeats} runs)")
    tracemalloc.start()
    rater_feedback_score(predictions, probabilities, raters, scores, speeds)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"{'peak memory':>22}: {peak / 2**20:,.0f} MiB in one rater_feedback_score call")
    return {"frames": config.frames, "modes": config.modes, "frames_per_s": rates, "peak_mib": peak / 2**20}


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(MetricsBench, argv, "python -m bench.metrics", __doc__))


if __name__ == "__main__":
    main()
