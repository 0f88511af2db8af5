"""Progress bars that read well both on a terminal and in a log file.

On a terminal, `progress_bar` is tqdm as usual. When stderr is not a terminal (a log file, a pipe, a batch
job's output), tqdm's carriage-return redraws would pile up into one endless line, so there a bar
prints a whole line at most every LOG_INTERVAL_S seconds, and a last one when it closes.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


class _LogLines(tqdm):
    """A tqdm that writes whole lines, never carriage returns or cursor moves."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        kwargs.setdefault("ascii", True)
        self._last_line = -float("inf")
        super().__init__(*args, **kwargs)

    def display(self, msg=None, pos=None) -> bool:
        if msg == "":  # tqdm clearing its line: there is none to clear
            return False
        self.fp.write((self.__str__() if msg is None else msg) + "\n")
        self.fp.flush()
        self._last_line = time.time()
        return True

    def clear(self, nolock=False) -> None:
        """Nothing to erase: lines stay in the log."""

    def refresh(self, nolock=False, lock_args=None) -> bool:
        # Explicit refreshes (a new postfix, the redraw after tqdm.write) keep to the interval too.
        if self.disable or time.time() - self._last_line < self.mininterval:
            return False
        return super().refresh(nolock=nolock, lock_args=lock_args)

    def close(self) -> None:
        if not self.disable:
            self.display()  # the final count
        self.leave = False  # tqdm would redraw it
        super().close()


def progress_bar(*args, **kwargs) -> tqdm:
    """tqdm(*args, **kwargs) on a terminal, whole lines at intervals elsewhere."""
    stream = kwargs.get("file") or sys.stderr
    return tqdm(*args, **kwargs) if stream.isatty() else _LogLines(*args, **kwargs)
