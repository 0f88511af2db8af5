"""Worker processes, started one way for every part of the project: spawned, never forked.

The generator, the preprocess stages and the demo run work in processes while the parent may hold
torch or OpenCV threads, whose locks a forked child would inherit mid-use; a spawned worker starts
fresh and imports only what it runs. It sits on the ground floor so that all of them can use it.

The workers also
- die with their parent: on Linux the kernel kills them when the parent dies (prctl
  PR_SET_PDEATHSIG), so an OOM kill or a cluster's kill -9 of the parent does not leave them blocked
  on a pipe, holding their memory, with parent 1;
- never see Ctrl-C: SIGINT goes to the whole foreground process group, and the parent alone turns
  it into one line and stops the pool, where each worker would print its own traceback (even while
  it is still importing). A worker is started with SIGINT blocked, which stays blocked across exec.
  The parent's own Ctrl-C is held back until `submit` has finished (the pool starts workers
  there): raised halfway through starting one, it would leave a worker the pool does not know, and
  the pool's shutdown would wait for it forever.

`submitted_ahead` feeds any executor from a lazy stream with a bounded number of submissions in
flight, handing the results out in order.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import ctypes
import itertools
import multiprocessing.context
import os
import signal
import sys
import threading
from typing import Callable, Iterable, Iterator, TypeVar

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
T = TypeVar("T")


class _WorkerProcess(multiprocessing.context.SpawnProcess):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.parent_pid = os.getpid()

    def run(self) -> None:
        if sys.platform.startswith("linux"):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != self.parent_pid:  # the parent died before the signal was asked for
            os._exit(1)
        super().run()


class _SpawnContext(multiprocessing.context.SpawnContext):
    Process = _WorkerProcess


SPAWN = _SpawnContext()  # also for the locks and queues shared with the workers


@contextlib.contextmanager
def _interrupt_held_back():
    """SIGINT blocked in this thread (processes started here inherit that) and, in the main thread,
    a Ctrl-C that arrives meanwhile raised only on leaving."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    handler = signal.signal(signal.SIGINT, lambda number, frame: caught.append((number, frame)))
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        signal.signal(signal.SIGINT, handler)
    if caught and callable(handler):
        handler(*caught[0])


class _Pool(concurrent.futures.ProcessPoolExecutor):
    def submit(self, fn, /, *args, **kwargs):
        with _interrupt_held_back():
            return super().submit(fn, *args, **kwargs)


@contextlib.contextmanager
def process_pool(workers: int, initializer: Callable | None = None,
                 initargs: tuple = ()) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """`workers` spawned processes, each first calling `initializer(*initargs)`. On leaving, an
    error or an interrupt included, the work still queued is cancelled instead of run."""
    pool = _Pool(workers, mp_context=SPAWN, initializer=initializer, initargs=initargs)
    try:
        yield pool
    finally:
        pool.shutdown(cancel_futures=True)


def submitted_ahead(items: Iterable[T], submit: Callable[[T], concurrent.futures.Future],
                    window: int) -> Iterator[tuple[T, object]]:
    """(item, submit(item).result()) for each of `items`, in order, with `window` of them submitted
    ahead: `items` is read lazily, the next one taken and submitted as each result is handed out
    (after it is ready, before it is yielded). On leaving early, an error included, the submissions
    not handed out are cancelled and those already running waited for."""
    remaining, pending = iter(items), collections.deque()
    try:
        for item in itertools.islice(remaining, window):
            pending.append((item, submit(item)))
        while pending:
            item, future = pending.popleft()
            result = future.result()
            for following in itertools.islice(remaining, 1):
                pending.append((following, submit(following)))
            yield item, result
    finally:
        for _, future in pending:
            future.cancel()
        concurrent.futures.wait([future for _, future in pending])


_claimed_device: str | None = None  # in a worker of `device_pool`: the device it holds


def _claim(devices, initializer: Callable | None, initargs: tuple) -> None:
    global _claimed_device
    _claimed_device = devices.get()
    if initializer is not None:
        initializer(*initargs)


def claimed_device() -> str:
    """In a worker of `device_pool`, the device it holds."""
    if _claimed_device is None:
        raise RuntimeError("claimed_device() outside a device_pool worker")
    return _claimed_device


@contextlib.contextmanager
def device_pool(devices: list[str], initializer: Callable | None = None,
                initargs: tuple = ()) -> Iterator[concurrent.futures.ProcessPoolExecutor]:
    """One spawned worker per device of `devices` (a device may be named more than once), each
    holding its own for all the jobs it runs (`claimed_device`), then calling `initializer(*initargs)`."""
    free = SPAWN.Queue()
    for device in devices:
        free.put(device)
    with process_pool(len(devices), _claim, (free, initializer, initargs)) as pool:
        yield pool
