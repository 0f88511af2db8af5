"""Fault injection: what the tool does when the cluster, the disk or the data misbehave.

Each test is one row of the README's table "What it promises under faults": a killed process, an
interrupt, a corrupt or truncated shard, a full or read-only disk, an option or a file that is not
what it should be. The promise is always the same: one line naming the path and the cause, exit
status 1 or 2, nothing already written lost, no process left behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROCESS_WAIT_S = 60  # how long a test waits for processes to appear or to go; never a timing claim


def _children(pid: int) -> list[int]:
    """The direct children of `pid` (Linux /proc)."""
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        return []


def _alive(pid: int) -> bool:
    """True while `pid` runs (a zombie waiting for its reaper counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + PROCESS_WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.05)


def _synth_with_workers(out: Path) -> subprocess.Popen:
    """`cli.py synth` with two workers, in its own session (as a terminal's foreground job is)."""
    command = [sys.executable, str(ROOT / "cli.py"), "synth", "--out", str(out), "--quiet", "--workers", "2",
               "--training-sequences", "40", "--val-sequences", "2", "--test-sequences", "2",
               "--image-scale", "0.15"]
    # SIGINT restored: a shell's background job (and so this test under some runners) ignores it.
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_workers_die_with_their_parent_on_kill_9(tmp_path):
    process = _synth_with_workers(tmp_path / "data")
    # the resource tracker and the two workers
    _wait_for(lambda: len(_children(process.pid)) >= 3 or process.poll() is not None, "the workers")
    workers = _children(process.pid)
    process.kill()
    process.communicate()
    _wait_for(lambda: not any(_alive(pid) for pid in workers), f"workers {workers} to exit after their parent")


def test_ctrl_c_prints_one_line_and_no_worker_traceback(tmp_path):
    process = _synth_with_workers(tmp_path / "data")
    # at once, while the workers are still importing: where their tracebacks used to come from
    _wait_for(lambda: len(_children(process.pid)) >= 2 or process.poll() is not None, "the workers")
    os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    _, stderr = process.communicate(timeout=PROCESS_WAIT_S)
    assert process.returncode == 130, stderr
    assert stderr.splitlines() == ["mtrvp synth: interrupted; finished outputs are kept, rerun to continue"]
