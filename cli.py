"""MTR-VP command line: `python cli.py <command>` or the installed `mtrvp <command>`.

Thin by design: a table of commands, each a module of the packages that declares its options and runs
the command (see COMMANDS); this file parses the arguments into that module's configs and calls it.
Mistakes in the call (a missing path, an option that does not fit) print one line and exit with
status 2; bad input data prints one line naming file, record and field and exits with status 1, and
so does a disk that is full or read-only (the path and the system's reason).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import os
import sys
from types import ModuleType
from typing import Callable

from common.errors import BadInput, UsageError
from common.options import add_options, config_from_args


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


# --- the commands: a table of modules -------------------------------------------------------------
# Each command is one module that declares `CONFIGS`, the config dataclasses whose `option()` fields are
# its options, and `command(*configs, progress)`, which runs it and prints what it prints. The table
# names each command's module by a function that imports it, called only when that command is parsed:
# `mtrvp --help` and a mistyped call answer at once instead of importing torch first.

def _module(name: str) -> Callable[[], ModuleType]:
    """A function that imports the module `name` (and returns it) when called."""
    return functools.partial(importlib.import_module, name)


@dataclasses.dataclass(frozen=True)
class Command:
    help: str  # one line, in `mtrvp --help`
    description: str  # the paragraph at the top of `mtrvp COMMAND --help`
    module: Callable[[], ModuleType]  # imports the command's module: its CONFIGS and command()


COMMANDS = {
    "synth": Command("write a synthetic WOD-E2E dataset in the real format",
                     "Write the three splits of a synthetic WOD-E2E, shards named and framed like the real "
                     "ones, plus the side JSON files.", _module("pipeline.synthesize")),
    "inspect": Command("summarise shards before a long job",
                       "Read, CRC-check and parse every record; report frames, sequences, splits, cameras, "
                       "intents, rated frames and problems.", _module("pipeline.inspect")),
    "slim": Command("copy a WOD-E2E directory keeping only some cameras (default: the three front ones)",
                    "Write every shard and side file of DATA into OUT under the same names, with only the "
                    "chosen cameras' images; each copy is checked against its input before it counts as done. "
                    "Incremental and safe to kill: a rerun copies only what is missing or stale.",
                    _module("pipeline.slim")),
    "preprocess": Command("shards -> cached kinematics (Parquet) and embeddings (Zarr)",
                          "Stage 2 writes CACHE/kinematics (Parquet), stage 1 CACHE/features (Zarr) with the "
                          "frozen encoders. Only missing or stale outputs are computed; safe to kill and rerun. "
                          "Under torchrun each rank takes its share of the shards and its own GPU.",
                          _module("pipeline.preprocess")),
    "train": Command("train an MTR-VP variant from the cache",
                     "Train from cached kinematics and embeddings (never a JPEG). For DDP run it under "
                     "torchrun: torchrun --nproc_per_node=G cli.py train ...", _module("model.train")),
    "tune": Command("fine-tune a run towards the raters on part of val, the rest held out",
                    "Fine-tune RUN on the rated frames of --fraction of the val sequences (split by sequence, "
                    "within each scenario cluster, by --seed), towards the rater trajectories weighted by their "
                    "scores; TUNED records the tuned sequences, and `score` and `compare` of it use only the "
                    "others. Its figures are not comparable with an untuned run's on all of val.",
                    _module("model.tune")),
    "score": Command("score a run (or a submission file) on a split",
                     "Predict the split; score the model, the model with blank images and the kinematic "
                     "baselines with the official RFS and ADE; write metrics.json, predictions.npz and "
                     "report.html.", _module("model.score")),
    "compare": Command("two scored runs: each headline figure's difference and its interval",
                       "Compare two runs scored on the same split (or one run's predictions with and without "
                       "images) with the bootstrap over sequences: a difference only when its interval excludes "
                       "zero, \"no measurable difference\" otherwise.", _module("model.compare")),
    "submit": Command("write a challenge submission for the test split",
                      "The top-1 trajectory of each listed test frame (--select: the most probable mode, the "
                      "minimum-Bayes-risk one, ...; --ensemble: chosen among several runs' modes) as "
                      "E2EDChallengeSubmission shards in one tar.gz.", _module("model.submission")),
    "demo": Command("the whole paper on synthetic WOD-E2E, end to end",
                    "Generate the synthetic dataset, preprocess it with tiny ViT/CLIP/DINOv2 and the "
                    "thumbnail feature, train MTR-VP, Vision Fusion, CLIP & DINOv2 and the ablations, score "
                    "them on val, write the test submission and DIR/report.html. A rerun reuses everything "
                    "finished.", _module("model.demo")),
    "bench": Command("run every benchmark and print one table",
                     "I/O, panorama, stage 2, stage 1 per encoder, peak memory, training data path and metric "
                     "speed, each beside its reference and target; --gpu: the GPU check (stage 1 fed from "
                     "realistic frames, autocast against float32, training with and without torchrun, score "
                     "and submit on the GPU against the CPU).", _module("bench.__main__")),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the options of `command` only (all commands are listed either way)."""
    parser = _Parser(prog="mtrvp", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, spec in COMMANDS.items():
        p = commands.add_parser(name, help=spec.help, description=spec.description)
        if name == command:
            for cls in spec.module().CONFIGS:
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
        # Parsing imports the command's module, which takes seconds: a Ctrl-C meanwhile is one line too.
        args = build_parser(command).parse_args(argv)
        module = COMMANDS[args.command].module()
        module.command(*(config_from_args(cls, args) for cls in module.CONFIGS), progress=not args.quiet)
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
