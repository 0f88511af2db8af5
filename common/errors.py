"""The two kinds of error a user sees as one line: bad input data, and a bad request.

`BadInput` carries where the problem is (file, record index, byte offset, frame, field) so that the
message names it however deep in the stack it was raised; the code that knows the location adds it
with `located`. `UsageError` is a mistake in how the tool was called (a missing path, an option that
does not fit); the command line prints it and exits with status 2.
"""

from __future__ import annotations

import dataclasses


class UsageError(Exception):
    """The user asked for something that cannot be done as asked (exit status 2)."""


@dataclasses.dataclass(eq=False)
class BadInput(ValueError):
    """A record, frame or image that cannot be used as it is.

    `reason` is a short category used to count skips (for example "corrupt record" or "bad image");
    `detail` says exactly what is wrong. A damaged shard also says what it costs: `lost_bytes`
    cannot be read, and they held `lost_records` records (None: at least one, how many is unknown).
    """

    reason: str
    detail: str
    file: str | None = None
    record: int | None = None
    offset: int | None = None
    frame: str | None = None
    field: str | None = None
    lost_bytes: int | None = None
    lost_records: int | None = None

    def located(self, *, file=None, record=None, offset=None, frame=None) -> "BadInput":
        """The same error with the location filled in where it was not known yet."""
        return dataclasses.replace(
            self,
            file=self.file if self.file is not None else file,
            record=self.record if self.record is not None else record,
            offset=self.offset if self.offset is not None else offset,
            frame=self.frame if self.frame is not None else frame)

    def __str__(self) -> str:
        where = []
        if self.file is not None:
            where.append(f"{self.file}")
        if self.record is not None:
            where.append(f"record {self.record}")
        if self.offset is not None:
            where.append(f"byte {self.offset}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.field is not None:
            where.append(f"field {self.field}")
        return f"{', '.join(where)}: {self.reason}: {self.detail}" if where else f"{self.reason}: {self.detail}"

    def __reduce__(self):
        # Worker processes send these back to the parent; dataclass exceptions need explicit pickling.
        return (_rebuild_bad_input, (dataclasses.asdict(self),))


def _rebuild_bad_input(fields: dict) -> BadInput:
    return BadInput(**fields)
