"""`cli.py compare`: two scored runs on the same frames, each headline figure's difference with its
95 % interval (the bootstrap over sequences, as `score` draws it), in words: a difference only when
its interval excludes zero, "no measurable difference" otherwise.

It reads what `score` saved (RUN/score-SPLIT/frame_metrics.npz), so it needs no model and no
prediction: comparing two configurations is seconds once both are scored. A run trained with
`--seeds` compares as one row, its seeds resampled with the sequences: independently for runs trained
apart, together when both sides were scored from the same checkpoints (one run's predictions with and
without images, or scored twice with different `--select`), as their metrics.json say. Where
either run is tuned on val sequences (`mtrvp tune`), both are compared on the frames of the other
sequences only, the frames its score holds; two runs tuned on different sequences are not compared.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from common.atomic import write_json
from common.errors import UsageError
from common.options import option
from model import score
from model.evaluation.bootstrap import Interval, describe
from model.evaluation.metric_set import COMPARED_KEYS, ScoringTargets, bootstrap_for, compare
from model.tune import held_out_frames
from wod_e2e.schema import SPLITS

PREDICTION_SETS = ("model", "evaluated_blank")  # as `score` saves them: the run as trained, and blind


@dataclasses.dataclass
class CompareConfig:
    cache: Path = option(help="the preprocessed cache both runs were scored on", must_exist=True)
    a: Path = option(help="run A (RUN of `cli.py train --out RUN`, scored), or its score directory",
                     positional=True, must_exist=True, metavar="RUN_A")
    b: Path = option(help="run B, the same", positional=True, must_exist=True, metavar="RUN_B")
    split: str = option("val", "split both runs were scored on", choices=SPLITS)
    a_predictions: str = option("model", "which of A's scored predictions: the model, or the same "
                                          "checkpoint evaluated with blank images", choices=PREDICTION_SETS)
    b_predictions: str = option("model", "which of B's scored predictions", choices=PREDICTION_SETS)
    out: Path | None = option(None, "also write the comparison as JSON to this file")


def frame_metrics_path(run: Path, split: str) -> Path:
    """Where `score` put a run's per-frame values: RUN/score-SPLIT/, or the directory given."""
    for candidate in (Path(run) / score.FRAME_METRICS_FILE, Path(run) / f"score-{split}" / score.FRAME_METRICS_FILE):
        if candidate.is_file():
            return candidate
    raise UsageError(f"{run} has no scores on {split}: run `mtrvp score --cache CACHE --run {run} --split {split}` "
                     "first")


def scored_metrics(run: Path, split: str) -> dict:
    """The metrics.json beside a run's frame_metrics.npz on `split`; {} where there is none."""
    path = frame_metrics_path(run, split).with_name(score.METRICS_FILE)
    return json.loads(path.read_text()) if path.is_file() else {}


def scored_checkpoints(result: dict) -> dict[str, tuple[str, int]] | None:
    """{seed: (checkpoint, step)} that a run's scores came from (seed "" for a single run), from its
    `scored_metrics`; None where they do not say."""
    if "per_seed" in result:
        return {seed: (entry["checkpoint"], entry["step"]) for seed, entry in result["per_seed"].items()}
    return {"": (result["checkpoint"], result["step"])} if "checkpoint" in result else None


def tuned_sequences(a: Path, b: Path, metrics_a: dict, metrics_b: dict) -> list[str] | None:
    """The val sequences run A or B was tuned on (`mtrvp tune`), as their `scored_metrics` record
    them; None where neither was. UsageError where both were, on different sequences."""
    tuned_a, tuned_b = (metrics.get("tuning", {}).get("tuned_sequences") for metrics in (metrics_a, metrics_b))
    if tuned_a is not None and tuned_b is not None and tuned_a != tuned_b:
        raise UsageError(f"{a} and {b} were tuned on different val sequences, so no frames are held out from both "
                         "alike: compare each with its source run")
    return tuned_a if tuned_a is not None else tuned_b


def compare_scored(cache: str | Path, split: str, a: tuple[Path, str], b: tuple[Path, str],
                   paired_seeds: bool = False) -> dict[str, dict]:
    """model.evaluation.metric_set.compare of the scored predictions a = (run, set) and b, on the frames
    both were scored on (where one is tuned, `tuned_sequences`, those of the other sequences alone):
    {key: {"difference", "relative"}} (A minus B, A / B - 1), with "a" and "b" the figures themselves.
    Seeds are resampled independently unless paired_seeds (one checkpoint's two sets)."""
    tuned = tuned_sequences(a[0], b[0], scored_metrics(a[0], split), scored_metrics(b[0], split))
    return _compare_frames(cache, split, a, b, paired_seeds, tuned)


def _compare_frames(cache: str | Path, split: str, a: tuple[Path, str], b: tuple[Path, str], paired_seeds: bool,
                    tuned: list[str] | None) -> dict[str, dict]:
    """`compare_scored` with the tuned sequences already known."""
    sides = []
    for run, which in (a, b):
        names, sets = score.load_frame_metrics(frame_metrics_path(run, split))
        if which not in sets:
            raise UsageError(f"{run}: scores hold no '{which}' predictions (they hold {', '.join(sets)})")
        kept = held_out_frames(names, tuned) if tuned is not None else slice(None)  # [N]
        sides.append((list(names[kept]), {key: values[:, kept] for key, values in sets[which].items()}))
    (names, values_a), (names_b, values_b) = sides
    if names != names_b:
        raise UsageError(f"{a[0]} and {b[0]} were scored on different {split} frames "
                         f"({len(names)} and {len(names_b)}): score both on the same cache")
    targets = ScoringTargets.read(cache, split).select(names)
    bootstrap = bootstrap_for(targets)
    result = compare(values_a, values_b, targets, bootstrap, paired_seeds=paired_seeds)
    for key, comparison in result.items():
        clusters = targets.cluster if key == "rfs" else None
        comparison["a"] = bootstrap.interval(values_a[key], clusters).as_dict()
        comparison["b"] = bootstrap.interval(values_b[key], clusters).as_dict()
    return result


def compare_runs(config: CompareConfig) -> dict:
    same_scores = Path(config.a).resolve() == Path(config.b).resolve()
    if same_scores and config.a_predictions == config.b_predictions:
        raise UsageError(f"A and B are the same predictions of {config.a}: nothing to compare")
    metrics_a, metrics_b = scored_metrics(config.a, config.split), scored_metrics(config.b, config.split)
    checkpoints = scored_checkpoints(metrics_a)
    same_checkpoints = same_scores or (checkpoints is not None and checkpoints == scored_checkpoints(metrics_b))
    tuned = tuned_sequences(config.a, config.b, metrics_a, metrics_b)
    comparison = _compare_frames(config.cache, config.split, (config.a, config.a_predictions),
                                 (config.b, config.b_predictions), same_checkpoints, tuned)
    result = {"a": f"{config.a} ({config.a_predictions})", "b": f"{config.b} ({config.b_predictions})",
              "split": config.split, "paired_seeds": same_checkpoints, "comparison": comparison}
    if tuned is not None:
        result["tuned_sequences"] = len(tuned)
    if config.out is not None:
        write_json(config.out, result)
    return result


def format_comparison(result: dict) -> str:
    """One line per figure: A and B, then A's difference from B in words with its interval."""
    lines = [f"A = {result['a']}", f"B = {result['b']}"]
    if result["paired_seeds"]:
        lines.append("(A and B come from the same checkpoints: their seeds are resampled together)")
    if "tuned_sequences" in result:
        lines.append(f"(on the frames of the sequences held out from tuning only: {result['tuned_sequences']} val "
                     "sequences tuned on (`mtrvp tune`) are left out on both sides)")
    for key in COMPARED_KEYS:
        if key not in result["comparison"]:
            continue
        comparison, unit = result["comparison"][key], (" m" if key.startswith("ade") else "")
        relative = describe(Interval(**comparison["relative"]), percent=True)
        lines.append(f"{key}: A {comparison['a']['value']:.3f} vs B {comparison['b']['value']:.3f}{unit}; "
                     f"A - B {describe(Interval(**comparison['difference']), unit)}; A / B - 1 {relative}")
    lines.append(f"(95 % intervals: a bootstrap over {result['split']} sequences; "
                 "RFS is the mean over clusters, as the leaderboard's)")
    return "\n".join(lines)


CONFIGS = (CompareConfig,)  # `mtrvp compare` (cli.py): its options, the fields of these


def command(config: CompareConfig, progress: bool) -> None:
    print(format_comparison(compare_runs(config)))
