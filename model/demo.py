"""`cli.py demo`: the paper's table on synthetic WOD-E2E, end to end, on a CPU in minutes.

    synth (seeded) -> preprocess (tiny ViT, CLIP, DINOv2 and the thumbnail) -> train the variants and
    ablations -> score each on val (model, blank images, baselines) -> submission for test
    -> DIR/report.html

Every stage is incremental: a rerun reuses the dataset, the cache, finished runs and their scores,
and only redoes what is missing, so it takes seconds. The tiny encoders are random, not pretrained:
on this data the `thumbnail` feature is the honest test that vision works end to end.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from tqdm import tqdm

from model import report, score, submit, train
from pipeline import e2ed
from pipeline.errors import UsageError
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.preprocess import format_summary as preprocess_report
from pipeline.synth import SynthConfig, generate

DEMO_ENCODERS = ("vit", "clip", "dino", "thumbnail")
TINY = {"vit": "tiny", "clip": "tiny", "dino": "tiny"}
VISION_MARGIN = 0.20  # images must cut ADE@5s top-1 by at least this much against blank images
MARKER = "demo.json"  # records the demo settings an output directory was made with


@dataclasses.dataclass(frozen=True)
class DemoRun:
    name: str  # directory under DIR/runs
    label: str  # row label, as the paper's tables
    variant: str
    image_encoder: str = "vit"
    blank_images: bool = False
    modes: int = 20


DEMO_RUNS = (
    DemoRun("mtrvp", "MTR-VP", "mtrvp"),
    DemoRun("mtrvp-blank", "MTR-VP, blank images", "mtrvp", blank_images=True),
    DemoRun("mtrvp-single", "MTR-VP, single trajectory", "mtrvp", modes=1),
    DemoRun("fusion", "Vision Fusion", "fusion"),
    DemoRun("fusion-blank", "Vision Fusion, blank images", "fusion", blank_images=True),
    DemoRun("fusion-single", "Vision Fusion, single trajectory", "fusion", modes=1),
    DemoRun("clip-dino", "CLIP + DINOv2 query fusion", "clip_dino"),
    DemoRun("mtrvp-thumbnail", "MTR-VP, thumbnail feature", "mtrvp", image_encoder="thumbnail"),
    DemoRun("mtrvp-thumbnail-blank", "MTR-VP, thumbnail feature, blank images", "mtrvp",
            image_encoder="thumbnail", blank_images=True),
)
# (with images, without): the comparisons that show whether the model uses the cameras
VISION_PAIRS = (("mtrvp-thumbnail", "mtrvp-thumbnail-blank"), ("mtrvp", "mtrvp-blank"), ("fusion", "fusion-blank"))


@dataclasses.dataclass
class DemoConfig:
    out: Path = Path("demo")  # output directory: data, cache, runs, submission, report.html
    quick: bool = False  # a smaller dataset and shorter training (about 2 minutes)
    device: str = "cpu"  # where encoders and models run


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """How big the demo is: the synthetic dataset, and the training options every run shares."""

    synth: SynthConfig
    training: dict  # TrainConfig fields


FULL = DemoSettings(SynthConfig(), {"size": "compact", "epochs": 30})
QUICK = DemoSettings(
    dataclasses.replace(SynthConfig(), training_sequences=48, val_sequences=12, test_sequences=6,
                        frames_per_sequence=8, training_shards=2, val_shards=1, test_shards=1),
    {"size": "compact", "epochs": 20})


def train_config(run: DemoRun, cache: Path, runs: Path, settings: DemoSettings, device: str) -> train.TrainConfig:
    return train.TrainConfig(
        cache=str(cache), out=str(runs / run.name), variant=run.variant, image_encoder=run.image_encoder,
        modes=run.modes, blank_images=run.blank_images, device=device,
        resume=(runs / run.name / "checkpoints" / "last.pt").is_file(), **settings.training)


def _check_marker(out: Path, settings: dict) -> None:
    """One output directory holds one demo: refuse to mix a quick and a full one."""
    path = out / MARKER
    if path.is_file() and json.loads(path.read_text()) != settings:
        raise UsageError(f"{out} holds a demo made with other settings ({path}); use another --out")
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=1))


def _stage(message: str) -> None:
    tqdm.write(f"== {message}")


def run_demo(config: DemoConfig, settings: DemoSettings | None = None) -> dict:
    """Run (or finish) the demo in config.out; returns the results and the report's path."""
    started = time.perf_counter()
    out = Path(config.out)
    settings = settings or (QUICK if config.quick else FULL)
    synth = settings.synth
    _check_marker(out, {"synth": dataclasses.asdict(synth), "training": settings.training})
    data, cache, runs = out / "data", out / "cache", out / "runs"

    if not (data / e2ed.SUBMISSION_FRAMES_FILE).is_file():  # written last by the generator
        _stage(f"synthetic WOD-E2E -> {data}")
        generate(data, synth)
    _stage(f"preprocess -> {cache}")
    tqdm.write(preprocess_report(preprocess(PreprocessConfig(
        data=data, cache=cache, encoders=DEMO_ENCODERS, checkpoints=TINY, device=config.device))))

    results = {}
    for run in DEMO_RUNS:
        run_dir = runs / run.name
        metrics_path = run_dir / f"score-val/{score.METRICS_FILE}"
        best = run_dir / "checkpoints" / "best.pt"
        if not (metrics_path.is_file() and best.is_file() and metrics_path.stat().st_mtime > best.stat().st_mtime):
            _stage(f"train {run.label} -> {run_dir}")
            summary = train.train(train_config(run, cache, runs, settings, config.device))
            tqdm.write(train.format_summary(summary))
            score.score(score.ScoreConfig(cache=cache, run=run_dir, split="val", device=config.device))
        results[run.name] = json.loads(metrics_path.read_text())

    _stage("submission for the synthetic test split")
    submission = submit.submit(submit.SubmitConfig(
        cache=cache, run=runs / "mtrvp", out=out / "submission.tar.gz", method_name="MTR-VP-demo",
        account="demo@example.com", description="MTR-VP on synthetic WOD-E2E (tiny random encoders)",
        device=config.device))
    vision = vision_checks(results)
    path = write_demo_report(out, results, vision, submission)
    return {"report": str(path), "results": results, "vision": vision, "submission": submission,
            "seconds": time.perf_counter() - started}


def vision_checks(results: dict) -> list[dict]:
    """For each (images, blank) pair: ADE@5s top-1 of both and the relative gain from the images."""
    checks = []
    for with_images, blank in VISION_PAIRS:
        seen, unseen = results[with_images]["ade_5s_top1"], results[blank]["ade_5s_top1"]
        gain = 1.0 - seen / unseen
        checks.append({"run": with_images, "blank_run": blank, "ade_5s_top1": seen, "blank_ade_5s_top1": unseen,
                       "gain": gain, "passes": gain >= VISION_MARGIN})
    return checks


def paper_table(results: dict) -> tuple[list[str], dict[str, dict]]:
    """(clusters, rows) for the headline table: each run, then the kinematic baselines."""
    labels = {run.name: run.label for run in DEMO_RUNS}
    rows = {labels[name]: metrics for name, metrics in results.items()}
    first = results[DEMO_RUNS[0].name]
    rows.update({f"baseline: {name}": metrics for name, metrics in first["baselines"].items()})
    clusters = sorted({c for metrics in rows.values() for c in metrics.get("rfs_by_cluster", {})})
    return clusters, rows


def write_demo_report(out: Path, results: dict, vision: list[dict], submission: dict) -> Path:
    clusters, rows = paper_table(results)
    flat = {label: {**metrics, **{f"RFS {c}": metrics.get("rfs_by_cluster", {}).get(c, {}).get("rfs")
                                  for c in clusters}}
            for label, metrics in rows.items()}
    flat = {label: {k: v for k, v in metrics.items() if v is not None} for label, metrics in flat.items()}
    keys = ("ade_3s_top1", "ade_5s_top1", "ade_3s_top5", "ade_5s_top5", "ade_3s_top10", "ade_5s_top10", "rfs",
            *(f"RFS {c}" for c in clusters))
    vision_rows = "".join(
        f"<tr><td>{check['run']}</td><td>{check['ade_5s_top1']:.3f}</td><td>{check['blank_ade_5s_top1']:.3f}</td>"
        f"<td>{100 * check['gain']:.1f} %</td><td>{'yes' if check['passes'] else 'NO'}</td></tr>"
        for check in vision)
    links = "".join(f'<li><a href="runs/{run.name}/score-val/{score.REPORT_FILE}">{run.label}</a></li>'
                    for run in DEMO_RUNS)
    notes = [
        "The data is synthetic: a procedural world rendered through realistic camera calibrations, written "
        "in the exact WOD-E2E format (python cli.py synth). The numbers say whether the pipeline works, not "
        "how MTR-VP does on real roads.",
        "The ViT, CLIP and DINOv2 encoders are tiny, randomly initialised models of the real architectures "
        "(--vit tiny ...), not pretrained; the thumbnail feature is a weight-free 16x16 image.",
        "On the real dataset: python cli.py preprocess --data WOD_E2E_DIR --cache CACHE --device cuda, then "
        "python cli.py train --cache CACHE --out RUN --variant mtrvp, python cli.py score --cache CACHE "
        "--run RUN, python cli.py submit ... (see the README).",
    ]
    sections = [
        ("Results on the synthetic val split (paper table layout)", report.metrics_table(flat, keys)),
        ("Does the model use the cameras? ADE@5s top-1 with images and with blank images",
         "<table><tr><th>run</th><th>with images</th><th>blank images</th><th>gain</th>"
         f"<th>&ge; {100 * VISION_MARGIN:.0f} %</th></tr>{vision_rows}</table>"),
        ("Each run's report", f"<ul>{links}</ul>"),
        ("Submission", f"<p>{submission['path']}: {submission['frames']} test frames, "
                       f"num_model_parameters {submission['num_model_parameters']}.</p>"),
    ]
    return report.write_report(out / "report.html", "MTR-VP on synthetic WOD-E2E", notes, sections)


def headline(summary: dict) -> str:
    clusters, rows = paper_table(summary["results"])
    keys = ("ade_3s_top1", "ade_5s_top1", "ade_5s_top5", "ade_5s_top10", "rfs")
    lines = [f"{'':44}" + "".join(f"{k:>13}" for k in keys)]
    for label, metrics in rows.items():
        lines.append(f"{label:44}" + "".join(f"{metrics.get(k, float('nan')):13.3f}" for k in keys))
    for check in summary["vision"]:
        lines.append(f"images vs blank, {check['run']}: ADE@5s top-1 {check['ade_5s_top1']:.3f} vs "
                     f"{check['blank_ade_5s_top1']:.3f} m ({100 * check['gain']:.1f} % better)")
    lines.append(f"report: {summary['report']} ({summary['seconds']:.0f} s)")
    return "\n".join(lines)
