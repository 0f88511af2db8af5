"""Fault fixtures: a filesystem that fills up and a directory that cannot be written.

Both need mount(8), so root (CI here runs as root); elsewhere the tests that use them are skipped
with the reason, never passed silently."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

SMALL_FILESYSTEM_BYTES = 1 << 20  # room for a few records and a checkpoint header, not for a whole stage


def _mount(*args: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs or a read-only bind needs root")
    result = subprocess.run(["mount", *args], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"mount {' '.join(args)} failed: {result.stderr.strip()}")


@pytest.fixture
def small_filesystem(tmp_path):
    """A directory on a tmpfs of SMALL_FILESYSTEM_BYTES: writing more fails with ENOSPC."""
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    _mount("-t", "tmpfs", "-o", f"size={SMALL_FILESYSTEM_BYTES}", "tmpfs", str(mount_point))
    yield mount_point
    subprocess.run(["umount", "-l", str(mount_point)], check=True)


@pytest.fixture
def read_only():
    """`read_only(path)` makes the existing directory `path` read-only (a bind mount) until the test ends."""
    mounted: list[Path] = []

    def make_read_only(path: Path) -> Path:
        _mount("--bind", str(path), str(path))
        mounted.append(path)
        _mount("-o", "remount,bind,ro", str(path))
        return path

    yield make_read_only
    for path in reversed(mounted):
        subprocess.run(["umount", "-l", str(path)], check=True)
