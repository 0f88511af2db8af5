"""`cli.py demo`: the paper's table on synthetic WOD-E2E, end to end, on a CPU in minutes.

    synth (seeded) -> preprocess (tiny ViT, CLIP, DINOv2 and the thumbnail) -> train the variants and
    ablations -> score each on val (model, blank images, baselines) -> submission for test
    -> DIR/report.html

Every stage is incremental: a rerun reuses the dataset, the cache, finished runs and their scores,
and only redoes what is missing, so it takes seconds. The tiny encoders are random, not pretrained:
on this data the `thumbnail` feature is the honest test that vision works end to end.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import time
from html import escape
from pathlib import Path

import torch
from tqdm import tqdm

from common.atomic import write_json
from common.device import default_device, run_devices
from common.errors import UsageError
from common.options import option
from common.progress import progress_bar
from common.workers import SPAWN, claimed_device, device_pool
from features.encoder_names import ENCODERS, TINY_CHECKPOINTS
from model import score, submission, train
from model.checkpoint import SEED_DIR, checkpoint_path
from model.compare import compare_scored
from model.evaluation.bootstrap import Interval, describe
from model.report import html
from pipeline.preprocess import PreprocessConfig, preprocess
from pipeline.preprocess import format_summary as preprocess_report
from pipeline.synth.release import SynthConfig, generate
from pipeline.synth.release import format_summary as synth_summary
from wod_e2e import schema

VISION_MARGIN = 0.20  # images must cut ADE@5s top-1 by at least this much against blank images
MAX_PARALLEL_RUNS = 4  # at most this many runs at once on a CPU, one per core
MARKER = "demo.json"  # records the demo settings an output directory was made with


@dataclasses.dataclass(frozen=True)
class DemoRun:
    name: str  # directory under DIR/runs
    label: str  # row label, as the paper's tables
    variant: str
    image_encoder: str = "vit"
    blank_images: bool = False
    modes: int = 20
    image_tokens: str = "embedding"  # train --image-tokens
    seeds: tuple[int, ...] = ()  # several: trained as one run per seed, scored as one row


HEADLINE_SEEDS = (0, 1, 2)  # the thumbnail pair, the demo's one judged comparison, is trained with these
DEMO_RUNS = (
    DemoRun("mtrvp", "MTR-VP", "mtrvp"),
    DemoRun("mtrvp-blank", f"MTR-VP, {score.TRAINED_BLANK}", "mtrvp", blank_images=True),
    DemoRun("mtrvp-single", "MTR-VP, single trajectory", "mtrvp", modes=1),
    DemoRun("fusion", "Vision Fusion", "fusion"),
    DemoRun("fusion-blank", f"Vision Fusion, {score.TRAINED_BLANK}", "fusion", blank_images=True),
    DemoRun("fusion-single", "Vision Fusion, single trajectory", "fusion", modes=1),
    DemoRun("clip-dino", "CLIP + DINOv2 query fusion", "clip_dino"),
    # Beyond the paper: the tiny ViT's cached 6x2 tokens as one image token (README, "Image tokens in
    # the model"), the best of this project's additions on this data
    DemoRun("mtrvp-cells", "MTR-VP, tiny ViT's tokens as cells", "mtrvp", image_tokens="cells"),
    DemoRun("mtrvp-thumbnail", "MTR-VP, thumbnail feature", "mtrvp", image_encoder="thumbnail",
            seeds=HEADLINE_SEEDS),
    DemoRun("mtrvp-thumbnail-blank", f"MTR-VP, thumbnail feature, {score.TRAINED_BLANK}", "mtrvp",
            image_encoder="thumbnail", blank_images=True, seeds=HEADLINE_SEEDS),
)
# (with images, without, judged): the comparisons that show whether the model uses the cameras.
# Only the thumbnail pair is held to VISION_MARGIN: the demo's ViT is random, so its pairs show
# what an encoder without pretraining gives, with nothing to pass.
VISION_PAIRS = (("mtrvp-thumbnail", "mtrvp-thumbnail-blank", True), ("mtrvp", "mtrvp-blank", False),
                ("fusion", "fusion-blank", False))


@dataclasses.dataclass
class DemoConfig:
    out: Path | None = option(None, "output directory: data, cache, runs, submission, report.html "
                                    "(default: demo, or demo-quick with --quick)")
    quick: bool = option(False, "a smaller dataset and shorter training, that only checks that everything runs")
    device: str | None = option(None, "where encoders and models run: cpu, cuda, cuda:N (default: cuda when available)")


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """How big the demo is: the synthetic dataset, and the training options every run shares."""

    synth: SynthConfig
    training: dict  # TrainConfig fields
    quick: bool = False  # a check that everything runs: too little data to judge the vision check
    report_frames: int = html.SAMPLE_FRAMES  # frames each run's report draws


# Evaluate at fixed steps rather than by the time they take (train's default), so that the demo's
# numbers are the same on every machine.
EVAL_EVERY = 200
# Only the cameras the planner reads are rendered: the shards are byte for byte what `mtrvp slim`
# makes of the eight-camera release (tests/pipeline/test_slim.py), at a fraction of the time.
DEMO_SYNTH = SynthConfig(cameras=tuple(schema.CameraName(c).name for c in schema.PANORAMA_CAMERAS))
FULL = DemoSettings(DEMO_SYNTH, {"size": "compact", "epochs": 20, "lr": 2e-3})
QUICK = DemoSettings(
    dataclasses.replace(DEMO_SYNTH, training_sequences=96, val_sequences=24, test_sequences=6,
                        training_shards=2, val_shards=1, test_shards=1),
    FULL.training, quick=True)


def train_config(run: DemoRun, cache: Path, runs: Path, settings: DemoSettings, device: str) -> train.TrainConfig:
    # Several seeds resume each seed that has a checkpoint (train.train_seeds); one run, if it has one.
    resume = bool(run.seeds) or checkpoint_path(runs / run.name, "last").is_file()
    return train.TrainConfig(
        cache=str(cache), out=str(runs / run.name), variant=run.variant, image_encoder=run.image_encoder,
        modes=run.modes, image_tokens=run.image_tokens, blank_images=run.blank_images, seeds=run.seeds,
        device=device, resume=resume,
        **{"eval_every": EVAL_EVERY, **settings.training})


def _check_marker(out: Path, settings: dict) -> None:
    """One output directory holds one demo: refuse to mix a quick and a full one."""
    path = out / MARKER
    settings = json.loads(json.dumps(settings))  # as the file holds them: a tuple comes back a list
    if path.is_file() and json.loads(path.read_text()) != settings:
        raise UsageError(f"{out} holds a demo made with other settings ({path}); use another --out")
    write_json(path, settings)


def _stage(message: str) -> None:
    tqdm.write(f"== {message}")


def _finished(run: DemoRun, runs: Path) -> bool:
    """Whether the run (every seed of it) is trained and scored, the score newer than each checkpoint."""
    metrics = runs / run.name / f"score-val/{score.METRICS_FILE}"
    trained = [runs / run.name / SEED_DIR.format(seed) for seed in run.seeds] or [runs / run.name]
    best = [checkpoint_path(path, "best") for path in trained]
    return metrics.is_file() and all(b.is_file() and metrics.stat().st_mtime > b.stat().st_mtime for b in best)


def _init_worker(lock, slots, threads: int) -> None:
    tqdm.set_lock(lock)
    os.environ["TQDM_POSITION"] = str(slots.get())  # each worker's training bar on its own line
    torch.set_num_threads(threads)


def _train_and_score(run: DemoRun, cache: Path, runs: Path, settings: DemoSettings, device: str | None = None) -> str:
    """Train and score one run, on `device`, or in a worker of `device_pool` on the one it holds."""
    device = device or claimed_device()
    summaries = train.train_seeds(train_config(run, cache, runs, settings, device))
    score.score(score.ScoreConfig(cache=cache, run=runs / run.name, split="val", device=device,
                                  report_frames=settings.report_frames))
    return "\n".join(map(train.format_summary, summaries))


def _train_and_score_all(cache: Path, runs: Path, settings: DemoSettings, config: DemoConfig) -> dict:
    """Train and score every unfinished run; returns run name -> its val metrics.

    The compact networks are too small for a CPU's threads or for DDP to speed up one run, so the
    runs go to worker processes: one per core on a CPU (at most MAX_PARALLEL_RUNS), one per GPU on a
    machine with several."""
    # The runs of several seeds first: started last, they would finish long after the rest.
    todo = sorted((run for run in DEMO_RUNS if not _finished(run, runs)), key=lambda run: -len(run.seeds))
    cores = os.cpu_count() or 1
    devices = (["cpu"] * max(1, min(cores, MAX_PARALLEL_RUNS, len(todo))) if config.device == "cpu"
               else run_devices(config.device)[:max(1, len(todo))])
    if todo:
        _stage(f"train and score {len(todo)} runs ({len(devices)} at a time) -> {runs}")
    if len(devices) == 1:
        for run in todo:
            tqdm.write(_train_and_score(run, cache, runs, settings, config.device))
    elif todo:
        lock = SPAWN.RLock()  # the bars' lock, shared with the workers (tqdm's own is fork-made)
        tqdm.set_lock(lock)
        slots = SPAWN.Queue()
        for slot in range(len(devices)):
            slots.put(slot + 1)
        # a failed run stops the demo without training the runs still waiting
        with (device_pool(devices, _init_worker, (lock, slots, max(1, cores // len(devices)))) as pool,
              progress_bar(total=len(todo), desc="demo runs", unit="run", position=0) as bar):
            jobs = [pool.submit(_train_and_score, run, cache, runs, settings) for run in todo]
            for job in concurrent.futures.as_completed(jobs):
                tqdm.write(job.result())
                bar.update()
    return {run.name: json.loads((runs / run.name / f"score-val/{score.METRICS_FILE}").read_text())
            for run in DEMO_RUNS}


def run_demo(config: DemoConfig, settings: DemoSettings | None = None) -> dict:
    """Run (or finish) the demo in config.out; returns the results and the report's path."""
    started = time.perf_counter()
    config = dataclasses.replace(config, out=Path(config.out or ("demo-quick" if config.quick else "demo")),
                                 device=config.device or default_device())
    out = config.out
    settings = settings or (QUICK if config.quick else FULL)
    synth = settings.synth
    _check_marker(out, {"synth": dataclasses.asdict(synth), "training": settings.training})
    data, cache, runs = out / "data", out / "cache", out / "runs"

    if not (data / schema.SUBMISSION_FRAMES_FILE).is_file():  # written last by the generator
        _stage(f"synthetic WOD-E2E -> {data}")
        tqdm.write(synth_summary(generate(data, synth)))
    _stage(f"preprocess -> {cache}")
    tqdm.write(preprocess_report(preprocess(PreprocessConfig(
        data=data, cache=cache, encoders=ENCODERS, **TINY_CHECKPOINTS, device=config.device))))

    results = _train_and_score_all(cache, runs, settings, config)

    _stage("submission for the synthetic test split")
    summary = submission.submit(submission.SubmitConfig(
        cache=cache, run=runs / "mtrvp", out=out / "submission.tar.gz", method_name="MTR-VP-demo",
        account="demo@example.com", description="MTR-VP on synthetic WOD-E2E (tiny random encoders)",
        device=config.device))
    comparisons = compare_pairs(cache, runs)
    vision = vision_checks(results, comparisons, settings.quick)
    path = write_demo_report(out, results, comparisons, vision, summary, quick=settings.quick)
    return {"report": str(path), "results": results, "comparisons": comparisons, "vision": vision,
            "submission": summary,
            "seconds": time.perf_counter() - started}


# What the thumbnail's gain does and does not show, wherever the figure appears.
VISION_CLAIM = ("The synthetic world is built so that the cameras show what the past states do not (junctions, "
                "crossings, lead vehicles ahead), and the thumbnail is a weight-free 768-value image: its gain "
                "shows that the pipeline carries an informative image vector end to end, from the shards "
                "through the cache into the model, not that MTR-VP's vision works on real roads.")
DEMO_TABLE_KEYS = ("ade_3s_top1", "ade_5s_top1", "ade_3s_top5", "ade_5s_top5", "ade_3s_top10", "ade_5s_top10",
                   "rfs")


def compare_pairs(cache: Path, runs: Path) -> dict[str, dict]:
    """{run with images: {protocol: model.compare.compare_scored(with images, blank)}} for each pair
    of VISION_PAIRS, under both blank protocols, on the val frames both were scored on."""
    return {with_images: {
        score.TRAINED_BLANK: compare_scored(cache, "val", (runs / with_images, "model"), (runs / blank, "model")),
        score.EVALUATED_BLANK: compare_scored(cache, "val", (runs / with_images, "model"),
                                              (runs / with_images, "evaluated_blank"), paired_seeds=True)}
        for with_images, blank, _ in VISION_PAIRS}


def vision_checks(results: dict, comparisons: dict, quick: bool = False) -> list[dict]:
    """For each (images, blank) pair: ADE@5s top-1 of both, the relative gain from the images with its
    95 % interval, whether it reaches VISION_MARGIN with an interval above zero (None where not judged:
    a random encoder, or the --quick demo's dataset, too small to learn from images), that verdict
    and the difference in words ("no measurable difference" when the interval includes zero)."""
    checks = []
    for with_images, blank, judged in VISION_PAIRS:
        relative = comparisons[with_images][score.TRAINED_BLANK]["ade_5s_top1"]["relative"]
        gain = Interval(-relative["value"], -relative["high"], -relative["low"])  # 1 - seen / unseen
        if not judged:
            passes, verdict = None, "not judged (random encoder)"
        elif quick:
            passes, verdict = None, "not judged (--quick: too little data)"
        else:
            passes = gain.value >= VISION_MARGIN and gain.low > 0
            verdict = "yes" if passes else "NO"
        checks.append({"run": with_images, "blank_run": blank, "ade_5s_top1": results[with_images]["ade_5s_top1"],
                       "blank_ade_5s_top1": results[blank]["ade_5s_top1"], "gain": gain.value,
                       "gain_interval": [gain.low, gain.high], "passes": passes, "verdict": verdict,
                       "difference": describe(Interval(**relative), percent=True)})
    return checks


def _row_label(run: DemoRun, protocol: str | None = None) -> str:
    seeds = f" ({len(run.seeds)} seeds)" if run.seeds else ""
    return f"{run.label}{f', {protocol}' if protocol else ''}{seeds}"


def paper_table(results: dict) -> dict[str, dict]:
    """The headline table's rows: each run (those with a blank twin also evaluated blank), then the
    kinematic baselines."""
    with_twin = {with_images for with_images, _, _ in VISION_PAIRS}
    rows = {}
    for run in DEMO_RUNS:
        rows[_row_label(run)] = results[run.name]
        if run.name in with_twin:
            rows[_row_label(run, score.EVALUATED_BLANK)] = results[run.name]["blank_images"]
    first = results[DEMO_RUNS[0].name]
    rows.update({f"baseline: {name}": metrics for name, metrics in first["baselines"].items()})
    return rows


def _vision_table(vision: list[dict]) -> str:
    labels = {run.name: _row_label(run) for run in DEMO_RUNS}
    head = ("<tr><th>trained with images</th><th>ADE@5s top-1 (m)</th><th>trained and evaluated blank (m)"
            f"</th><th>change</th><th>&ge; {100 * VISION_MARGIN:.0f} % lower, interval above zero</th></tr>")
    body = "".join(
        f"<tr><td>{escape(labels[check['run']])}</td><td>{check['ade_5s_top1']:.3f}</td><td>{check['blank_ade_5s_top1']:.3f}</td>"
        f"<td>{check['difference']}</td><td>{check['verdict']}</td></tr>" for check in vision)
    return f"<table>{head}{body}</table>"


def write_demo_report(out: Path, results: dict, comparisons: dict, vision: list[dict], submission: dict,
                      quick: bool = False) -> Path:
    """DIR/report.html and DIR/metrics.json (the table's rows, both blank protocols' comparisons, the
    vision checks and the bootstrap's settings)."""
    rows = paper_table(results)
    write_json(out / score.METRICS_FILE, {
        "bootstrap": results[DEMO_RUNS[0].name]["bootstrap"],
        "rows": {label: {k: v for k, v in metrics.items() if k not in ("baselines", "blank_images")}
                 for label, metrics in rows.items()},
        "comparisons": comparisons, "vision": vision})
    labels = {run.name: _row_label(run) for run in DEMO_RUNS}
    links = "".join(f'<li><a href="runs/{run.name}/score-val/{score.REPORT_FILE}">{labels[run.name]}</a></li>'
                    for run in DEMO_RUNS)
    notes = [
        "The data is synthetic: a procedural world rendered through realistic camera calibrations, written "
        "in the exact WOD-E2E format (python cli.py synth), with the three front cameras' images only, as `mtrvp "
        "slim` leaves a copy of the release. The numbers say whether the pipeline works, not "
        "how MTR-VP does on real roads.",
        "The ViT, CLIP and DINOv2 encoders are tiny, randomly initialised models of the real architectures "
        "(--vit tiny ...), not pretrained; the thumbnail feature is a weight-free 16x16 image.",
        "On the real dataset: python cli.py preprocess --data WOD_E2E_DIR --cache CACHE --device cuda, then "
        "python cli.py train --cache CACHE --out RUN --variant mtrvp, python cli.py score --cache CACHE "
        "--run RUN, python cli.py submit ... (see the README).",
    ]
    if quick:
        notes.append("This is the --quick demo: a small dataset and short training that check that "
                     "everything runs. The images-versus-blank comparison needs the full demo's dataset.")
    protocols = {f"{labels[name]}: with images vs {protocol}": comparison
                 for name, by_protocol in comparisons.items() for protocol, comparison in by_protocol.items()}
    sections = [
        *html.results_sections(rows, DEMO_TABLE_KEYS),
        ("Does the model use the cameras? ADE@5s top-1 with images and trained and evaluated blank",
         _vision_table(vision) + f"<p>{escape(VISION_CLAIM)}</p>"),
        ("Images against blank images, both protocols",
         html.comparisons_table(protocols) + "<p>Trained with images, evaluated blank: the same checkpoint fed "
         "the blank-panorama embedding (the paper's protocol). Trained and evaluated blank: a model that "
         "never saw an image. A change is a change only where its interval excludes zero.</p>"),
        ("Each run's report", f"<ul>{links}</ul>"),
        ("Submission", f"<p>{submission['path']}: {submission['frames']} test frames, "
                       f"num_model_parameters {submission['num_model_parameters']}.</p>"),
    ]
    return html.write_report(out / "report.html", "MTR-VP on synthetic WOD-E2E", notes, sections)


def headline(summary: dict) -> str:
    rows = paper_table(summary["results"])
    keys = ("ade_3s_top1", "ade_5s_top1", "ade_5s_top5", "ade_5s_top10", "rfs")
    lines = [f"{'':78}" + "".join(f"{k:>13}" for k in keys)]
    for label, metrics in rows.items():
        lines.append(f"{label:78}" + "".join(f"{metrics.get(k, float('nan')):13.3f}" for k in keys))
    for check in summary["vision"]:
        lines.append(f"images vs trained blank, {check['run']}: ADE@5s top-1 {check['ade_5s_top1']:.3f} vs "
                     f"{check['blank_ade_5s_top1']:.3f} m, {check['difference']}; "
                     + (check["verdict"] if check["passes"] is None else
                        f"the check asks for {100 * VISION_MARGIN:.0f} % lower: {check['verdict']}"))
    lines.append(VISION_CLAIM)
    lines.append(f"report: {summary['report']} ({summary['seconds']:.0f} s)")
    return "\n".join(lines)


CONFIGS = (DemoConfig,)  # `mtrvp demo` (cli.py): its options, the fields of these


def command(config: DemoConfig, progress: bool) -> None:
    print(headline(run_demo(config)))
