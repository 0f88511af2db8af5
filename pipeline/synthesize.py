"""`mtrvp synth`: write a synthetic WOD-E2E with the generator (pipeline/synth/), and with --inspect
summarise the shards it wrote (pipeline/inspect.py).

The command stands beside the generator, not in it: the generator writes the format and stands on it
alone (tests/test_layers.py, rule 2), while the command also runs a stage of its own, the inspection.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from common.options import option
from pipeline.inspect import print_summary
from pipeline.synth.release import SynthConfig, default_workers, format_summary, generate


@dataclasses.dataclass
class SynthJob:
    """Where and how to write a dataset; none of it changes the files."""

    out: Path = option(help="directory to write the dataset into")
    workers: int = option(default_workers(), "processes making the sequences; the files are the same for any number")
    inspect: bool = option(False, "summarise the written shards afterwards")


CONFIGS = (SynthJob, SynthConfig)  # `mtrvp synth` (cli.py): its options, the fields of these


def command(job: SynthJob, config: SynthConfig, progress: bool) -> None:
    print(format_summary(generate(job.out, config, progress=progress, workers=job.workers)))
    if job.inspect:
        print_summary(sorted(p for p in Path(job.out).iterdir() if ".tfrecord-" in p.name), progress)
