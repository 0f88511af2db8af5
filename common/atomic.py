"""Write files and directories so that a reader never sees a partial one.

Everything is written under a temporary name that says which host and process owns it, then renamed
into place. A process killed midway leaves only a temporary, which `remove_stale` deletes on the
next run once its owner is gone (only owners on this host can be checked, so only those are removed).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
from pathlib import Path

_OWNER = re.compile(r"\.tmp-(?P<host>.+)-(?P<pid>\d+)(-old)?$")


def _owner_suffix() -> str:
    return f".tmp-{socket.gethostname()}-{os.getpid()}"


def temporary_path(final: Path, directory: Path | None = None) -> Path:
    """Where to build `final`: a hidden sibling, or a name in `directory` (same filesystem)."""
    if directory is None:
        return final.with_name(f".{final.name}{_owner_suffix()}")
    return directory / f"{final.parent.name}-{final.name}{_owner_suffix()}"


def commit(tmp: Path, final: Path) -> None:
    """Rename a finished `tmp` (file or directory) onto `final`, replacing what was there."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if tmp.is_dir() and final.exists():
        # A directory cannot be renamed onto a non-empty one: move the old one aside first.
        old = tmp.with_name(tmp.name + "-old")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old)
    else:
        os.replace(tmp, final)


def discard(tmp: Path) -> None:
    if tmp.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp.exists():  # not unlink(missing_ok): on a read-only disk that fails, hiding why tmp is missing
        tmp.unlink()


@contextlib.contextmanager
def naming(path: str | os.PathLike, *aliases: str | os.PathLike):
    """Re-raise an OSError of the block as one naming `path`, where it names no file (a failed
    write on an open file object) or one of `aliases` (a temporary): a full disk says which file."""
    try:
        yield
    except OSError as error:
        if error.errno is None or (error.filename is not None and error.filename not in map(str, aliases)):
            raise
        # The system's words for the errno: pyarrow's strerror wraps them in its own detail.
        raise OSError(error.errno, os.strerror(error.errno), str(path)) from error


@contextlib.contextmanager
def atomic_file(final: str | os.PathLike):
    """Yield a temporary path to write; on success it replaces `final`, on failure it is removed
    (an OSError writing it names `final`, not the temporary)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(final)
    try:
        with naming(final, tmp):
            yield tmp
            commit(tmp, final)
    finally:
        discard(tmp)


def create_once(final: str | os.PathLike, text: str) -> bool:
    """Write `text` to `final` atomically unless `final` exists: of several processes doing so at
    once, exactly one writes it (hard-linking the finished temporary fails where a file is).
    Returns whether this call did."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(final)
    try:
        with naming(final, tmp):
            tmp.write_text(text)
            try:
                os.link(tmp, final)
            except FileExistsError:
                return False
        return True
    finally:
        discard(tmp)


def write_json(path: str | os.PathLike, obj) -> None:
    """`obj` as indented JSON at `path`, atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(root: str | os.PathLike) -> int:
    """Delete temporaries under `root` left by dead processes of this host; returns how many."""
    host, removed = socket.gethostname(), 0
    for path in Path(root).rglob("*.tmp-*") if Path(root).is_dir() else []:
        match = _OWNER.search(path.name)
        if match and match["host"] == host and not _alive(int(match["pid"])) and path.exists():
            discard(path)
            removed += 1
    return removed
