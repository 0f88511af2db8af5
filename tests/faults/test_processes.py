"""Fault injection: what the tool does when the cluster, the disk or the data misbehave.

Each test is one row of the table "What it promises under faults" (docs/faults.md): a killed process, an
interrupt, a corrupt or truncated shard, a full or read-only disk, an option or a file that is not
what it should be. The promise is always the same: one line naming the path and the cause, exit
status 1 or 2, nothing already written lost, no process left behind.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cli
from features import manifest
from features.kinematics import read_kinematics
from features.store import TMP_DIR, TOKENS_GROUP, read_embeddings, shard_groups
from pipeline.lock import LOCK_FILE
from pipeline.preprocess import PreprocessConfig, preprocess
from wod_e2e.shards import find_shards

ROOT = Path(__file__).resolve().parents[2]
PROCESS_WAIT_S = 60  # how long a test waits for processes to appear or to go; never a timing claim


def _children(pid: int) -> list[int]:
    """The direct children of `pid`, started by any of its threads (Linux /proc)."""
    try:
        return [int(p) for task in Path(f"/proc/{pid}/task").iterdir() for p in (task / "children").read_text().split()]
    except FileNotFoundError:  # it exited, or one of its threads did while being read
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


def _foreground(arguments: list[str]) -> subprocess.Popen:
    """`cli.py ARGUMENTS` in its own session (as a terminal's foreground job is)."""
    # SIGINT restored: a shell's background job (and so this test under some runners) ignores it.
    return subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *arguments], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _synth_with_workers(out: Path) -> subprocess.Popen:
    return _foreground(["synth", "--out", str(out), "--quiet", "--workers", "2", "--training-sequences", "40",
                        "--val-sequences", "2", "--test-sequences", "2", "--image-scale", "0.15"])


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


def test_ctrl_c_while_the_command_loads_is_one_line(monkeypatch, capsys):
    def interrupted():  # Ctrl-C while the command's module is imported, as a real one lands
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.COMMANDS, "preprocess", dataclasses.replace(cli.COMMANDS["preprocess"],
                                                                        module=interrupted))
    try:
        status = cli.main(["preprocess", "--data", "DATA", "--cache", "CACHE"])
    except KeyboardInterrupt:  # caught here: escaping, it would stop the whole test session
        pytest.fail("the Ctrl-C escaped cli.main: a traceback")
    assert status == 130
    assert capsys.readouterr().err.splitlines() == [
        "mtrvp preprocess: interrupted; finished outputs are kept, rerun to continue"]


# `cli.py preprocess` that SIGKILLs itself, workers and all, the Nth time the run reaches POINT:
#   result  a chunk's frames come back from a worker (nothing written yet)
#   array   a Zarr array is about to be created (its group half-written under CACHE/tmp)
#   rename  an output is complete under its temporary name, about to be renamed into place
#   entry   a manifest entry has just been renamed into place
# First it writes its children's pids to CHILDREN, for the test to see them go.
# argv: POINT N CHILDREN preprocess ...
KILLED_PREPROCESS = """
import os, signal, sys
from pathlib import Path
import zarr
import cli
from pipeline import preprocess

point, at, children = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
reached = 0

def reach():
    global reached
    reached += 1
    if reached == at:
        tasks = Path(f"/proc/{os.getpid()}/task").iterdir()
        children.write_text(" ".join((task / "children").read_text() for task in tasks))
        os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no flush: as an OOM kill or a cluster's kill -9

def count(owner, name, when, after=False):
    original = getattr(owner, name)
    def counted(*args, **kwargs):
        if not after and when(*args):
            reach()
        result = original(*args, **kwargs)
        if after and when(*args):
            reach()
        return result
    setattr(owner, name, counted)

always = lambda *args: True
def is_output(source, target):  # CACHE/kinematics/... or CACHE/features/..., not CACHE/manifest/kinematics/...
    parts = set(Path(target).parts)
    return ".tmp-" in str(source) and bool({"kinematics", "features"} & parts) and "manifest" not in parts
is_entry = lambda source, target: Path(target).parent.parent.name == "manifest"
{"result": lambda: count(preprocess.ShardRun, "add", always),
 "array": lambda: count(zarr.Group, "create_array", always),
 "rename": lambda: count(os, "replace", is_output),
 "entry": lambda: count(os, "replace", is_entry, after=True)}[point]()
sys.exit(cli.main(sys.argv[4:]))
"""


KILLED_SPLIT = "val"  # two shards of 18 frames: the tiny ViT's forward passes are most of the time
KILLED_ENCODERS = ("thumbnail", "vit")  # one computed in the workers, one in the main process
OUTPUTS_PER_SHARD = 1 + 2 * len(KILLED_ENCODERS)  # kinematics; embeddings and tokens per encoder


def _preprocess_options(data: Path, cache: Path, splits: tuple[str, ...] = (KILLED_SPLIT,)) -> list[str]:
    return ["preprocess", "--data", str(data), "--cache", str(cache), "--encoders", *KILLED_ENCODERS,
            "--vit", "tiny", "--splits", *splits, "--workers", "2", "--quiet"]


@pytest.mark.parametrize("point, at, entries_left, temporaries_left", [
    ("result", 1, 0, 0),  # while the workers decode the first chunk
    ("array", 15, 7, 1),  # the second shard's vit group: embeddings written, frame names not
    ("rename", 9, 8, 1),  # the second shard's thumbnail tokens, complete but not yet renamed
    ("entry", 3, 3, 0),  # just after the first shard's vit entry, before its tokens
])
def test_preprocess_killed_at_any_point_resumes_to_the_uninterrupted_cache(synthetic_data, synthetic_cache, tmp_path,
                                                                           point, at, entries_left,
                                                                           temporaries_left):
    cache, children, log = tmp_path / "cache", tmp_path / "children", tmp_path / "log"
    with log.open("w") as output:  # a file, not a pipe: leaked workers holding a pipe would block the wait
        killed = subprocess.run([sys.executable, "-c", KILLED_PREPROCESS, point, str(at), str(children),
                                 *_preprocess_options(synthetic_data, cache)],
                                check=False, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=output,
                                stderr=subprocess.STDOUT, timeout=PROCESS_WAIT_S * 5)
    assert killed.returncode == -signal.SIGKILL, log.read_text()
    workers = [int(pid) for pid in children.read_text().split()]
    assert len(workers) >= 2  # the two workers (and the resource tracker)
    _wait_for(lambda: not any(_alive(pid) for pid in workers), f"workers {workers} to exit after their parent")
    # Where it died: what the manifest records, and the one unfinished output under its temporary name.
    assert len(manifest.entries(cache)) == entries_left
    assert len(list(cache.rglob("*.tmp-*"))) == temporaries_left

    resumed = preprocess(PreprocessConfig(data=synthetic_data, cache=cache, splits=(KILLED_SPLIT,),
                                          encoders=KILLED_ENCODERS, vit="tiny", workers=2), progress=False)
    total = OUTPUTS_PER_SHARD * len(find_shards(synthetic_data, (KILLED_SPLIT,)))
    assert (resumed["outputs_written"], resumed["outputs_up_to_date"]) == (total - entries_left, entries_left)
    assert len(manifest.entries(cache)) == total
    assert not list(cache.rglob("*.tmp-*")) and not any((cache / TMP_DIR).iterdir())
    # The session cache is an uninterrupted run over the same data (inline, one batch a shard):
    # kinematics equal, arrays equal up to the float rounding of batches blocked otherwise (see
    # tests/pipeline/test_preprocess.py, the worker stream against the inline path).
    assert read_kinematics(cache, KILLED_SPLIT).equals(read_kinematics(synthetic_cache, KILLED_SPLIT))
    for encoder in KILLED_ENCODERS:
        ours, reference = (read_embeddings(c, encoder, KILLED_SPLIT) for c in (cache, synthetic_cache))
        assert list(ours[0]) == list(reference[0]), encoder
        np.testing.assert_allclose(ours[1].astype(np.float32), reference[1].astype(np.float32), rtol=1e-2, atol=1e-3,
                                   err_msg=encoder)
        for group, reference_group in zip(*(shard_groups(c, encoder, KILLED_SPLIT) for c in (cache, synthetic_cache)),
                                          strict=True):
            np.testing.assert_allclose(group[TOKENS_GROUP]["tokens"][:].astype(np.float32),
                                       reference_group[TOKENS_GROUP]["tokens"][:].astype(np.float32),
                                       rtol=1e-2, atol=1e-3, err_msg=f"{encoder} tokens")
    again = preprocess(PreprocessConfig(data=synthetic_data, cache=cache, splits=(KILLED_SPLIT,),
                                        encoders=KILLED_ENCODERS, vit="tiny", workers=0), progress=False)
    assert again["outputs_written"] == 0  # the manifest says complete


def test_ctrl_c_of_preprocess_keeps_the_finished_outputs_and_a_rerun_does_the_rest(synthetic_data, tmp_path):
    cache = tmp_path / "cache"
    splits = ("val", "test")  # three shards: after the first, a second or more of the tiny ViT's work is left
    process = _foreground(_preprocess_options(synthetic_data, cache, splits))
    # Once the first shard's outputs are recorded, the workers are busy with the next ones.
    _wait_for(lambda: manifest.entries(cache) or process.poll() is not None, "the first manifest entry")
    workers = _children(process.pid)
    os.killpg(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=PROCESS_WAIT_S)
    assert (process.returncode, stderr.splitlines()) == (
        130, ["mtrvp preprocess: interrupted; finished outputs are kept, rerun to continue"])
    _wait_for(lambda: not any(_alive(pid) for pid in workers), f"workers {workers} to exit")
    finished = manifest.entries(cache)
    assert finished and all((cache / entry["output"]).exists() for entry in finished)
    assert not list(cache.rglob("*.tmp-*")) and (cache / LOCK_FILE).read_text() == ""
    resumed = preprocess(PreprocessConfig(data=synthetic_data, cache=cache, splits=splits, encoders=KILLED_ENCODERS,
                                          vit="tiny", workers=0), progress=False)
    total = OUTPUTS_PER_SHARD * len(find_shards(synthetic_data, splits))
    assert (resumed["outputs_written"], resumed["outputs_up_to_date"]) == (total - len(finished), len(finished))
