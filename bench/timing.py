"""How the benchmarks time. `timed` is the one warm-up-then-time loop. A speed claim on a shared
machine uses the rest: one pinned core, the cases of a comparison interleaved in every repetition,
CPU time (user + sys) rather than wall time, and the claim the median of the repetitions' paired
ratios. Load that comes and goes then hits both sides of a pair alike, and a process waiting for the
core costs no CPU time.

A memory peak is measured in a fresh process, which reports its own: `in_child` runs a job of
bench/child.py (also under torchrun, for a DDP run).

A benchmark of several parts reports each as soon as it is done (`report`): its new rows printed,
the JSON copy and the Markdown table (`markdown_table`) rewritten, so a run cut off midway keeps
what it measured.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

from common.atomic import atomic_file, write_json

REPO = Path(__file__).resolve().parents[1]


def timed(run: Callable[[], object], repeats: int) -> list[float]:
    """Seconds of each of `repeats` calls of `run()`, after one untimed call that pays for what
    only a first call pays (allocations, lazy initialisation, the page cache)."""
    run()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        seconds.append(time.perf_counter() - start)
    return seconds


@contextlib.contextmanager
def one_core() -> Iterator[int]:
    """Pin this process to one core for the block (the last it may use: core 0 takes most of the
    machine's interrupts); yields the core."""
    allowed = os.sched_getaffinity(0)
    core = max(allowed)
    os.sched_setaffinity(0, {core})
    try:
        yield core
    finally:
        os.sched_setaffinity(0, allowed)


def interleaved(cases: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """CPU seconds of each case in each of `repeats` rounds, every round running every case once in
    turn, after one warm-up round (first-call allocations, the page cache)."""
    for run in cases.values():
        run()
    seconds = {name: [] for name in cases}
    for _ in range(repeats):
        for name, run in cases.items():
            start = time.process_time()
            run()
            seconds[name].append(time.process_time() - start)
    return seconds


def paired_ratio(numerator: list[float], denominator: list[float]) -> float:
    """The median over the rounds of numerator / denominator."""
    return statistics.median(a / b for a, b in zip(numerator, denominator, strict=True))


def in_child(job: str, *args: str, launcher: tuple[str, ...] = ()) -> dict:
    """What `python -m bench.child JOB ARGS` reports (bench/child.py): its figures and `peak_rss`, the
    fresh process's peak. `launcher`: the Python arguments of a program that runs it (torchrun's)."""
    with tempfile.TemporaryDirectory() as scratch:
        result = Path(scratch) / "result.json"
        finished = subprocess.run([sys.executable, *launcher, "-m", "bench.child", job, str(result), *args], cwd=REPO,
                                  env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True)
        if finished.returncode:
            raise RuntimeError(f"bench.child {job} failed:\n{finished.stderr[-3000:]}")
        return json.loads(result.read_text())


def markdown_table(rows: list[tuple[str, ...]], head: str = "") -> str:
    """The rows, the first the header, as a Markdown table after `head`."""
    lines = [f"| {' | '.join(row)} |" for row in rows]
    return head + "\n".join(lines[:1] + ["|" + "---|" * len(rows[0])] + lines[1:]) + "\n"


def report(rows: list[tuple[str, ...]], printed: int, results: dict, json_path: Path, markdown: Path | None = None,
           head: str = "") -> int:
    """Print the table's rows after the first `printed`, and rewrite `results` as JSON and, where
    asked for, the table as Markdown after `head`; returns the rows printed so far."""
    for row in rows[printed:]:
        print("  ".join(row), flush=True)
    write_json(json_path, results)
    if markdown is not None:
        with atomic_file(markdown) as tmp:
            tmp.write_text(markdown_table(rows, head))
    return len(rows)
