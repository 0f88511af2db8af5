"""The cache lock: one preprocess run per cache, or the tasks of one array job side by side."""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import os
import socket
from pathlib import Path

from common.errors import UsageError

LOCK_FILE = ".lock"


@contextlib.contextmanager
def cache_lock(cache: str | os.PathLike, part: tuple[int, int] = (0, 1)):
    """Hold the cache for one preprocess run; a second run on the same cache stops at once.

    A whole run takes the cache exclusively. A task of an array job (`part` = (index, count) with
    count > 1) takes it shared plus its own part exclusively, so the tasks of one job run side by
    side while a whole run, or a second copy of the same task, is refused. Uses flock(2), which
    some network filesystems do not honour: on those, give each job its own cache directory. A
    cache this process cannot write is not locked: nothing can be written into it from here, and
    the run refuses to go on if it has anything to write.
    """
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    if not os.access(cache, os.W_OK):
        yield
        return
    index, count = part
    whole = open(cache / LOCK_FILE, "a+")
    handles = [whole]
    try:
        _try_lock(whole, fcntl.LOCK_SH if count > 1 else fcntl.LOCK_EX, cache)
        if count > 1:
            own = open(cache / f"{LOCK_FILE}-part-{index}-of-{count}", "a+")
            handles.append(own)
            _try_lock(own, fcntl.LOCK_EX, cache)
        holder = handles[-1]  # the file this run holds exclusively says who holds it
        holder.truncate(0)
        holder.write(f"pid {os.getpid()} on {socket.gethostname()} since "
                     f"{datetime.datetime.now().isoformat(timespec='seconds')}")
        holder.flush()
        try:
            yield
        finally:  # a run that failed holds nothing either
            holder.truncate(0)
    finally:
        for handle in reversed(handles):
            handle.close()  # closing releases the flock


def _try_lock(handle, mode: int, cache: Path) -> None:
    try:
        fcntl.flock(handle, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        raise UsageError(f"cache {cache} is in use by another preprocess run ({holder}); "
                         f"wait for it to finish or use another --cache") from None
