"""`cli.py score`: predict a split with a trained run, score it, and write metrics.json and report.html.

Next to the model's own metrics it scores, with the same code, the same checkpoint fed blank-image
embeddings (how much the model relies on vision) and the kinematic baselines (what the past states
alone achieve). The predictions are saved, so the scores can be recomputed without the model.
`score_submission` scores any challenge-format file the same way.

A run trained with `--seeds` is one row, each figure the mean over its seeds; with `--ensemble` the
runs given (several `--run`, a `--seeds` run's seeds, or both) predict as one ensemble instead
(model/ensemble.py), its top-1 chosen among all of their modes, and metrics.json says so under
`ensemble` (its members, their checkpoints and modes, the selection, the temperatures).
A run tuned on val's rated frames (`cli.py tune`, model/tune.py) is scored on val's other
sequences only, and says so.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from common.atomic import atomic_file, write_json
from common.device import default_device
from common.errors import BadInput, UsageError
from common.options import option
from features.dataset import load_split
from model.checkpoint import SEED_DIR, seed_runs
from model.ensemble import Ensemble, ensemble_members, load_predictors, run_paths
from model.evaluation.baselines import BASELINES
from model.evaluation.bootstrap import Interval, describe
from model.evaluation.metric_set import ScoringTargets, bootstrap_for, compare, frame_metrics, metric_set, summarize
from model.evaluation.metrics import rated_frames
from model.evaluation.select import CALIBRATED_SELECTIONS, SELECTIONS, select_modes
from model.report import html, plots
from model.submission import SELECTIONS_HELP, check_predictions, read_submission
from model.tune import TUNED_SPLIT, held_out, held_out_note, shared_tuning
from wod_e2e.schema import SPLITS

PREDICTIONS_FILE = "predictions.npz"
METRICS_FILE = "metrics.json"
REPORT_FILE = "report.html"
FRAME_METRICS_FILE = "frame_metrics.npz"  # per-frame values, to compare runs on the same frames
# The three ways a model meets the cameras, as metrics.json and the reports label them. The paper's
# blank-image rows are the second: one checkpoint, evaluated again with blank images.
WITH_IMAGES = "trained and evaluated with images"
EVALUATED_BLANK = "trained with images, evaluated blank"
TRAINED_BLANK = "trained and evaluated blank"
# What makes the figures differ from the leaderboard's: the terminal shows each as a WARNING line.
WARNINGS = ("partial_coverage", "rfs_clusters_missing", "tuned_on_val")
# What the terminal and the report say in a line: a figure that cannot be had, or what the split's
# rated frames are (the release has a val sequence without one and one with two).
NOTES = ("ade_unavailable", "rfs_unavailable", "rated_frames_per_sequence")
HEADLINE_KEYS = ("ade_3s_top1", "ade_5s_top1", "ade_5s_top5", "ade_5s_rater", "rfs", "trust_region_rate")
ENSEMBLE = "ensemble"  # the one predictor of `score --ensemble`
ENSEMBLE_DIR = "score-{}-ensemble"  # where `score --ensemble` of one --seeds run writes: RUN/score-SPLIT-ensemble


@dataclasses.dataclass
class ScoreConfig:
    cache: Path = option(help="the preprocessed cache (`cli.py preprocess`)", must_exist=True)
    run: tuple[Path, ...] = option((), "training run directory (RUN of `cli.py train --out RUN`); several "
                                       "(--run A --run B) with --ensemble", must_exist=True)
    submission: Path | None = option(None, "score this challenge tar.gz instead of a run", must_exist=True)
    split: str = option("val", "split to score", choices=SPLITS)
    checkpoint: str = option("best", "best, last, or a checkpoint file")
    out: Path | None = option(None, "output directory (default: RUN/score-SPLIT, RUN/score-SPLIT-ensemble for "
                                    "--ensemble of one --seeds run, or FILE-score-SPLIT beside a --submission "
                                    "FILE.tar.gz)")
    device: str | None = option(None, "where the model predicts: cpu, cuda, cuda:N (default: cuda when available)")
    ensemble: bool = option(False, "the runs given (a run of `train --seeds`: its seeds) predict as one "
                                   "ensemble, all their modes pooled, and the top-1 is chosen among them "
                                   "(without it, a --seeds run is one row, the mean over its seeds)")
    select: str = option("argmax", f"which mode of each frame is its top-1 (the one the leaderboard scores): "
                                   f"{SELECTIONS_HELP}", choices=tuple(SELECTIONS))
    report: bool = option(True, "write report.html with plots")
    report_frames: int = option(html.SAMPLE_FRAMES, "frames report.html draws from above and through the cameras")

    def __post_init__(self):
        self.run = run_paths(self.run)


def _save_predictions(path: Path, frame_names, trajectories: np.ndarray, probabilities: np.ndarray,
                      mode_scores: np.ndarray | None) -> None:
    scored = {} if mode_scores is None else {"mode_scores": mode_scores}
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, frame_names=np.asarray(frame_names, dtype=str), trajectories=trajectories,
                            probabilities=probabilities, **scored)


def load_predictions(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame_names [N], trajectories [N, K, 20, 2], probabilities [N, K]) saved by `score` (a run with a
    mode scorer saves its scores [N, K] too, as `mode_scores`)."""
    with np.load(path) as saved:
        return saved["frame_names"].astype(object), saved["trajectories"], saved["probabilities"]


def save_frame_metrics(path: Path, frame_names, sets: dict[str, dict[str, np.ndarray]]) -> None:
    """Per-frame metric values of named prediction sets ({set: {key: [S, N]}}), to compare runs later."""
    arrays = {f"{name}/{key}": values for name, keys in sets.items() for key, values in keys.items()}
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, frame_names=np.asarray(frame_names, dtype=str), **arrays)


def load_frame_metrics(path: str | Path) -> tuple[np.ndarray, dict[str, dict[str, np.ndarray]]]:
    """(frame_names [N], {set: {key: [S, N]}}) as `score` saved them in FRAME_METRICS_FILE."""
    sets: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path) as saved:
        for name in saved.files:
            if "/" in name:
                group, key = name.split("/", 1)
                sets.setdefault(group, {})[key] = saved[name]
        return saved["frame_names"].astype(object), sets


def _stack(per_seed: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """[S] of {key: [N]} -> {key: [S, N]}."""
    return {key: np.stack([values[key] for values in per_seed]) for key in per_seed[0]}


def _predictors(config: ScoreConfig, device: str) -> dict[int | str | None, Ensemble]:
    """What predicts, each its own row of figures: {seed: its run} of a --seeds run, {None: the run}
    of one run, or {ENSEMBLE: all of them} with --ensemble; each calibrated where the selection asks."""
    if config.ensemble:
        groups = {ENSEMBLE: ensemble_members(config.run, ensemble=True)}
    else:
        (run,) = ensemble_members(config.run, ensemble=False)
        groups = {seed: [path] for seed, path in (seed_runs(run) or {None: run}).items()}
    return load_predictors(groups, config.checkpoint, device, config.select, config.cache)


def _default_out(config: ScoreConfig) -> Path:
    if config.ensemble and len(config.run) > 1:
        raise UsageError("an ensemble of several --run has no one run directory to write into: give --out DIR")
    return Path(config.run[0]) / (ENSEMBLE_DIR if config.ensemble else "score-{}").format(config.split)


def score(config: ScoreConfig) -> dict:
    """Predict, score (model, blank images, baselines) and write the outputs; returns metrics.

    A run trained with `train --seeds` (RUN/seed-N/) is scored as one row: every seed predicts the
    split, and each figure is the mean over seeds with an interval over seeds and sequences. With
    --ensemble all the runs given predict as one (model/ensemble.py): one row, its interval over
    sequences."""
    if not config.run:
        raise UsageError("give --run RUN (a training run) or --submission FILE.tar.gz")
    out = Path(config.out) if config.out is not None else _default_out(config)
    predictors = _predictors(config, config.device or default_device())
    first = next(iter(predictors.values()))
    data = load_split(config.cache, config.split, first.encoders, first.token_encoders,
                      first.side_token_encoders)
    targets_all = ScoringTargets.read(config.cache, config.split)
    without_embeddings = len(targets_all.frame_names) - len(data)
    runs = [run for predictor in predictors.values() for run in predictor.members]
    tuning = shared_tuning(runs) if config.split == TUNED_SPLIT else None
    if tuning is not None:  # tuned on some val sequences (model/tune.py): scored on the others alone
        sequences, data = len(data.sequence_ids), held_out(data, tuning["tuned_sequences"])
    targets = targets_all.select(data.frame_names)

    def selected_metrics(trajectories: np.ndarray, probabilities: np.ndarray,
                         mode_scores: np.ndarray | None) -> tuple[np.ndarray, dict]:
        selected = select_modes(trajectories, probabilities, targets.initial_speed, config.select, mode_scores)  # [N]
        return selected, frame_metrics(trajectories, probabilities, targets, selected)

    model_values, blank_values, shown = [], [], None
    for seed, predictor in predictors.items():
        trajectories, probabilities, mode_scores = predictor.predict(data, mode_scores=True)  # scores None without one
        where = out / SEED_DIR.format(seed) if isinstance(seed, int) else out
        _save_predictions(where / PREDICTIONS_FILE, data.frame_names, trajectories, probabilities, mode_scores)
        selected, values = selected_metrics(trajectories, probabilities, mode_scores)
        shown = shown or (trajectories, probabilities, selected)  # the report draws the first seed's frames
        model_values.append(values)
        blank_values.append(selected_metrics(*predictor.predict(data, blank_images=True, mode_scores=True))[1])
    model, blank = _stack(model_values), _stack(blank_values)
    save_frame_metrics(out / FRAME_METRICS_FILE, data.frame_names, {"model": model, "evaluated_blank": blank})

    bootstrap = bootstrap_for(targets)
    result = summarize(model, targets, bootstrap)
    result.update(protocol=TRAINED_BLANK if first.blank_images else WITH_IMAGES, split=config.split, select=config.select,
                  n_frames_without_embeddings=without_embeddings)
    if tuning is not None:
        result.update(tuning=tuning, tuned_on_val=held_out_note(tuning, sequences, len(data.sequence_ids)))
    if config.ensemble:
        members = first.describe()
        result["ensemble"] = {"members": members, "modes": sum(member["modes"] for member in members),
                              "selection": config.select}
    elif predictors.keys() == {None}:
        result.update(checkpoint=str(first.members[0].checkpoint), step=first.members[0].step)
    else:
        result["seeds"] = list(predictors)
        result["per_seed"] = {
            str(seed): {"checkpoint": str(predictor.members[0].checkpoint), "step": predictor.members[0].step,
                        **{key: value for key, value in summarize(values, targets, bootstrap).items()
                           if isinstance(value, float)}}
            for (seed, predictor), values in zip(predictors.items(), model_values)}
    if config.select in CALIBRATED_SELECTIONS:
        result["temperatures"] = {member["run"]: member["temperature"]
                                  for predictor in predictors.values() for member in predictor.describe()}
    result["blank_images"] = {"protocol": TRAINED_BLANK if first.blank_images else EVALUATED_BLANK,
                              **summarize(blank, targets, bootstrap)}
    if not first.blank_images:  # the same checkpoints with and without the cameras: paired seeds
        result["images_vs_blank"] = compare(model, blank, targets, bootstrap, paired_seeds=True)
    past = data.past.numpy()
    single = np.ones((len(past), 1))
    result["baselines"] = {name: metric_set(baseline(past)[:, None], single, targets)
                           for name, baseline in BASELINES.items()}
    write_json(out / METRICS_FILE, result)
    if config.report:
        _write_run_report(out / REPORT_FILE, config, first, result, data, targets, *shown)
    return result


def model_label(result: dict) -> str:
    """The row label of a scored run: its protocol, and its seeds or ensemble members when it has several."""
    seeds, ensemble = result.get("seeds"), result.get("ensemble")
    many = f" ({len(seeds)} seeds)" if seeds else f" (an ensemble of {len(ensemble['members'])})" if ensemble else ""
    return f"model, {result['protocol']}{many}"


def _write_run_report(path: Path, config: ScoreConfig, predictor: Ensemble, result: dict, data,
                      targets: ScoringTargets, trajectories: np.ndarray, probabilities: np.ndarray,
                      selected: np.ndarray) -> None:
    run, run_dir = predictor.members[0], predictor.run_dirs[0]
    several = "seeds" in result or "ensemble" in result
    rows = {model_label(result): result}
    if "images_vs_blank" in result:
        rows[f"the same checkpoint{'s' if several else ''}, {EVALUATED_BLANK}"] = result["blank_images"]
    rows.update({f"baseline: {name}": metrics for name, metrics in result["baselines"].items()})
    notes = []
    untrained = [name for name, meta in predictor.encoder_metadata.items() if not meta.get("pretrained")]
    if untrained:
        notes.append(f"Image encoders not pretrained: {', '.join(untrained)} (random or weight-free "
                     f"features; see their metadata in the cache).")
    if "seeds" in result:
        notes.append(f"{len(result['seeds'])} training seeds ({', '.join(map(str, result['seeds']))}): each figure "
                     "is their mean, its interval over seeds and sequences. The frames below are seed "
                     f"{result['seeds'][0]}'s.")
    if "ensemble" in result:
        members = result["ensemble"]["members"]
        notes.append(f"An ensemble of {len(members)} runs ({', '.join(member['run'] for member in members)}): each "
                     f"frame's {result['ensemble']['modes']} modes are all of theirs, and the top-1 is chosen among "
                     "them; the intervals are over sequences. The frames below draw every member's modes; the "
                     f"training curves are {run_dir}'s.")
    if result["select"] != "argmax":
        notes.append(f"Top-1 is each frame's mode chosen by --select {result['select']}, not its most probable one.")
    notes.extend(result[reason] for reason in (*NOTES, *WARNINGS) if reason in result)
    sections = html.results_sections(rows)
    if "images_vs_blank" in result:
        sections.append(("Does the model use the cameras?", html.comparisons_table(
            {f"{WITH_IMAGES} vs {EVALUATED_BLANK}": result["images_vs_blank"]})))
    log = html.read_training_log(run_dir)
    if log:
        sections.append(("Training", html.image_html(plots.training_curves(log), "training curves")))
    model_config = run.model_config
    attention = None if len(predictor.members) > 1 else html.AttentionSource(  # one member's modes, one decoder
        of_rows=lambda rows: run.attention(data, rows, selected[rows]),  # the drawn top-1's query
        layout=model_config.token_layouts[model_config.image_encoder] if model_config.image_tokens == "grid" else None,
        mode_queries=model_config.decoder == "modes", blank_images=run.blank_images)
    sections.append(("Frames (rated first, worst RFS first)",
                     html.frame_figures(config.cache, targets, trajectories, probabilities,
                                       config.report_frames, selected, attention)))
    if "ensemble" in result:
        title = f"an ensemble of {len(predictor.members)} runs on {config.split} ({Path(run.checkpoint).name})"
    else:
        title = f"{Path(config.run[0]).name} on {config.split} ({Path(run.checkpoint).name}, step {run.step})"
    html.write_report(path, title, notes, sections)


def submission_scores_dir(submission: str | Path, split: str) -> Path:
    """Where `score --submission FILE` writes without --out: FILE-score-SPLIT/ beside the file."""
    submission = Path(submission)
    return submission.with_name(f"{submission.name.removesuffix('.tar.gz').removesuffix('.tgz')}-score-{split}")


def score_submission(cache: str | Path, submission: str | Path, split: str = "val",
                     out: str | Path | None = None) -> dict:
    """Score a challenge-format tar.gz against a split's labels with the same metric code, into
    OUT/metrics.json (default `submission_scores_dir`). Refuses (BadInput naming the file and a frame)
    non-finite trajectories, duplicate frames and frames not in the split; a submission covering
    only some of the split's frames is scored on those, with `partial_coverage` saying so."""
    names, trajectories, _ = read_submission(submission)
    if not names:
        raise UsageError(f"{submission} holds no predictions")
    targets_all = ScoringTargets.read(cache, split)
    try:
        check_predictions(names, trajectories, expected=None)
        targets = targets_all.select(names)
    except UsageError as error:
        raise BadInput("bad submission", str(error), file=str(submission)) from None
    result = metric_set(trajectories[:, None], np.ones((len(names), 1)), targets)
    missing = len(targets_all.frame_names) - len(names)
    result.update(submission=str(submission), split=split, n_split_frames_not_submitted=missing)
    if missing:
        rated = "" if "rfs" not in result else (
            f", {result['n_rated_frames']} of {int(rated_frames(targets_all.rater_scores).sum())} rated frames")
        result["partial_coverage"] = (f"{len(names)} of {len(targets_all.frame_names)} {split} frames submitted"
                                      f"{rated}: these figures are over the submitted frames only, not the "
                                      "leaderboard's")
    write_json(Path(out if out is not None else submission_scores_dir(submission, split)) / METRICS_FILE, result)
    return result


def headline(result: dict) -> str:
    """A few lines for the terminal: the model against its blank self and the baselines, each figure
    with its 95 % interval."""
    rows = {"model": result}
    if "images_vs_blank" in result:
        rows["evaluated blank"] = result["blank_images"]
    for name, metrics in result.get("baselines", {}).items():
        rows[name] = metrics
    keys = [k for k in HEADLINE_KEYS if k in result]
    lines = [f"{'':<22}" + "".join(f"{k:>22}" for k in keys)]
    for label, metrics in rows.items():
        cells = []
        for key in keys:
            low, high = metrics.get("intervals", {}).get(key, (float("nan"), float("nan")))
            cells.append(f"{metrics.get(key, float('nan')):.3f} ({low:.2f}-{high:.2f})")
        lines.append(f"{label:<22}" + "".join(f"{cell:>22}" for cell in cells))
    if "seeds" in result:
        lines.append(f"model: the mean of seeds {', '.join(map(str, result['seeds']))}")
    if "ensemble" in result:
        ensemble = result["ensemble"]
        lines.append(f"model: an ensemble of {len(ensemble['members'])} runs, {ensemble['modes']} modes, "
                     f"its top-1 by --select {ensemble['selection']}")
    if "temperatures" in result:
        temperatures = result["temperatures"].items()
        lines.append("temperatures: " + ", ".join(f"{run} {value:.3g}" for run, value in temperatures))
    for key, comparison in result.get("images_vs_blank", {}).items():
        if key in ("ade_5s_top1", "rfs"):
            unit = " m" if key.startswith("ade") else ""
            lines.append(f"images vs evaluated blank, {key}: {describe(Interval(**comparison['difference']), unit)}")
    lines.append("(in brackets: 95 % intervals, a bootstrap over sequences)")
    for reason in NOTES:
        if reason in result:
            lines.append(f"note: {result[reason]}")
    for reason in WARNINGS:
        if reason in result:
            lines.append(f"WARNING: {result[reason]}")
    return "\n".join(lines)


CONFIGS = (ScoreConfig,)  # `mtrvp score` (cli.py): its options, the fields of these


def command(config: ScoreConfig, progress: bool) -> None:
    if config.submission is not None:
        if config.select != "argmax" or config.ensemble:
            asked = "--ensemble pools runs' modes" if config.ensemble else f"--select {config.select} chooses among " \
                                                                          "a run's modes"
            raise UsageError(f"{asked}; a submission holds one trajectory per frame")
        result = score_submission(config.cache, config.submission, config.split, config.out)
    else:
        result = score(config)
    print(headline(result))
