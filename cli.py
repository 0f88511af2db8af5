"""MTR-VP command line: `python cli.py <command>` or the installed `mtrvp <command>`.

Thin by design: it parses arguments and calls the packages. Mistakes in the call (a missing path, an
option that does not fit) print one line and exit with status 2; bad input data prints one line
naming file, record and field and exits with status 1, and so does a disk that is full or read-only
(the path and the system's reason).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys
from pathlib import Path
from typing import Callable

from common.errors import BadInput, UsageError
from common.options import add_options, config_from_args


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


# --- commands: each takes its config objects (in the order of its config classes) ---------------

def _synth(job, config, progress: bool) -> None:
    from pipeline.synth import release

    summary = release.generate(job.out, config, progress=progress, workers=job.workers)
    print(release.format_summary(summary))
    if job.inspect:
        _print_inspection(sorted(p for p in Path(job.out).iterdir() if ".tfrecord-" in p.name), progress)


def _inspect(config, progress: bool) -> None:
    _print_inspection(config.shards, progress, config.decode)


def _print_inspection(paths, progress: bool, decode: str = "first") -> None:
    """Print the summary; any problem makes the command fail (exit 1) after it."""
    from pipeline import inspect

    result = inspect.summarize_shards(paths, progress=progress, decode=decode)
    print(inspect.format_summary(result))
    if result["problems"]:
        raise BadInput("problems found", f"{len(result['problems'])} in {result['shards']} shards, listed above")


def _slim(config, progress: bool) -> None:
    from pipeline import slim

    print(slim.format_summary(slim.slim(config, progress=progress)))


def _preprocess(config, progress: bool) -> None:
    from pipeline import preprocess

    print(preprocess.format_summary(preprocess.preprocess(config, progress=progress)))


def _train(config, progress: bool) -> None:
    from model import train

    for summary in train.train_seeds(config, progress):
        if summary is not None:  # None on the ranks of a DDP job other than rank 0
            print(train.format_summary(summary))


def _score(config, progress: bool) -> None:
    from model import score

    if config.submission is not None:
        if config.select != "argmax":
            raise UsageError(f"--select {config.select} chooses among a run's modes; a submission holds one "
                             "trajectory per frame")
        result = score.score_submission(config.cache, config.submission, config.split, config.out)
    else:
        result = score.score(config)
    print(score.headline(result))


def _compare(config, progress: bool) -> None:
    from model import compare

    print(compare.format_comparison(compare.compare_runs(config)))


def _submit(config, progress: bool) -> None:
    from model import submission

    summary = submission.submit(config)
    missing = f", {len(summary['missing'])} listed frames missing" if summary["missing"] else ""
    print(f"wrote {summary['path']}: {summary['frames']} frames in {summary['shards']} shards{missing}; "
          f"num_model_parameters {summary['num_model_parameters']}, "
          f"uses_public_model_pretraining {summary['uses_public_model_pretraining']}")


def _demo(config, progress: bool) -> None:
    from model import demo

    print(demo.headline(demo.run_demo(config)))


def _bench(config, progress: bool) -> None:
    import bench.__main__

    bench.__main__.run(config)


def _classes(*names: str) -> Callable[[], tuple[type, ...]]:
    """The config classes ("module:Class") of a command, imported only when that command is parsed,
    so that `mtrvp --help` and a mistyped call answer at once instead of importing torch first."""
    def load() -> tuple[type, ...]:
        return tuple(getattr(importlib.import_module(module), name)
                     for module, name in (qualified.split(":") for qualified in names))
    return load


@dataclasses.dataclass(frozen=True)
class Command:
    help: str  # one line, in `mtrvp --help`
    description: str  # the paragraph at the top of `mtrvp COMMAND --help`
    configs: Callable[[], tuple[type, ...]]  # the config dataclasses whose fields are its options
    run: Callable  # run(*configs, progress)


COMMANDS = {
    "synth": Command("write a synthetic WOD-E2E dataset in the real format",
                     "Write the three splits of a synthetic WOD-E2E, shards named and framed like the real "
                     "ones, plus the side JSON files.", _classes("pipeline.synth.release:SynthJob", "pipeline.synth.release:SynthConfig"), _synth),
    "inspect": Command("summarise shards before a long job",
                       "Read, CRC-check and parse every record; report frames, sequences, splits, cameras, "
                       "intents, rated frames and problems.", _classes("pipeline.inspect:InspectConfig"), _inspect),
    "slim": Command("copy a WOD-E2E directory keeping only some cameras (default: the three front ones)",
                    "Write every shard and side file of DATA into OUT under the same names, with only the "
                    "chosen cameras' images; each copy is checked against its input before it counts as done. "
                    "Incremental and safe to kill: a rerun copies only what is missing or stale.",
                    _classes("pipeline.slim:SlimConfig"), _slim),
    "preprocess": Command("shards -> cached kinematics (Parquet) and embeddings (Zarr)",
                          "Stage 2 writes CACHE/kinematics (Parquet), stage 1 CACHE/features (Zarr) with the "
                          "frozen encoders. Only missing or stale outputs are computed; safe to kill and rerun. "
                          "Under torchrun each rank takes its share of the shards and its own GPU.",
                          _classes("pipeline.preprocess:PreprocessConfig"), _preprocess),
    "train": Command("train an MTR-VP variant from the cache",
                     "Train from cached kinematics and embeddings (never a JPEG). For DDP run it under "
                     "torchrun: torchrun --nproc_per_node=G cli.py train ...", _classes("model.train:TrainConfig"), _train),
    "score": Command("score a run (or a submission file) on a split",
                     "Predict the split; score the model, the model with blank images and the kinematic "
                     "baselines with the official RFS and ADE; write metrics.json, predictions.npz and "
                     "report.html.", _classes("model.score:ScoreConfig"), _score),
    "compare": Command("two scored runs: each headline figure's difference and its interval",
                       "Compare two runs scored on the same split (or one run's predictions with and without "
                       "images) with the bootstrap over sequences: a difference only when its interval excludes "
                       "zero, \"no measurable difference\" otherwise.", _classes("model.compare:CompareConfig"),
                       _compare),
    "submit": Command("write a challenge submission for the test split",
                      "The top-1 trajectory of each listed test frame (--select: the most probable mode, or the "
                      "minimum-Bayes-risk one) as E2EDChallengeSubmission shards in one tar.gz.", _classes("model.submission:SubmitConfig"), _submit),
    "demo": Command("the whole paper on synthetic WOD-E2E, end to end",
                    "Generate the synthetic dataset, preprocess it with tiny ViT/CLIP/DINOv2 and the "
                    "thumbnail feature, train MTR-VP, Vision Fusion, CLIP & DINOv2 and the ablations, score "
                    "them on val, write the test submission and DIR/report.html. A rerun reuses everything "
                    "finished.", _classes("model.demo:DemoConfig"), _demo),
    "bench": Command("run every benchmark and print one table",
                     "I/O, panorama, stage 2, stage 1 per encoder, peak memory, training data path and metric "
                     "speed, each beside its reference and target; --gpu: the GPU check (stage 1 fed from "
                     "realistic frames, autocast against float32, training with and without torchrun, score "
                     "and submit on the GPU against the CPU).", _classes("bench.__main__:BenchConfig"), _bench),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the options of `command` only (all commands are listed either way)."""
    parser = _Parser(prog="mtrvp", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, spec in COMMANDS.items():
        p = commands.add_parser(name, help=spec.help, description=spec.description)
        if name == command:
            for cls in spec.configs():
                add_options(p, cls)
            p.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def os_error_line(error: OSError) -> str:
    """'PATH: no space left on device': the path and the system's reason, without the errno."""
    reason = error.strerror or str(error)
    reason = reason[:1].lower() + reason[1:]
    return f"{error.filename}: {reason}" if error.filename is not None else reason


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)  # args.command once parsed
    try:
        # Parsing imports the command's modules, which takes seconds: a Ctrl-C meanwhile is one line too.
        args = build_parser(command).parse_args(argv)
        spec = COMMANDS[args.command]
        spec.run(*(config_from_args(cls, args) for cls in spec.configs()), progress=not args.quiet)
    except UsageError as error:
        print(f"mtrvp {command}: error: {error}", file=sys.stderr)
        return 2
    except BadInput as error:
        print(f"mtrvp {command}: bad input: {error}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader went away (`mtrvp inspect ... | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as error:  # the disk, not the data: full, read-only, a file where a folder belongs
        print(f"mtrvp {command}: error: {os_error_line(error)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"mtrvp {command}: interrupted; finished outputs are kept, rerun to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
