"""This process's place in its job: alone, or one rank of a torchrun job, and its share of the cores.

Under torchrun each process finds RANK, LOCAL_RANK, WORLD_SIZE and LOCAL_WORLD_SIZE in its
environment; without them it is a job of one. Preprocess and train read their place here; the
device a rank computes on follows from it (common/device.py).
"""

from __future__ import annotations

import dataclasses
import os

from common.errors import UsageError


@dataclasses.dataclass(frozen=True)
class Processes:
    """This process's place in its job: rank r of world_size, local rank of local_world_size on
    its node; `launched` when a launcher (torchrun) set them."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    local_world_size: int = 1
    launched: bool = False


def processes(environ: dict | None = None) -> Processes:
    """This process's place, from the launcher's environment variables (torchrun's names)."""
    environ = os.environ if environ is None else environ
    if "WORLD_SIZE" not in environ:
        return Processes()

    def number(name: str, default: int) -> int:
        text = environ.get(name, str(default))
        if not text.isdigit():
            raise UsageError(f"environment variable {name}={text!r} is not a non-negative integer")
        return int(text)

    world_size = number("WORLD_SIZE", 1)
    place = Processes(rank=number("RANK", 0), local_rank=number("LOCAL_RANK", 0), world_size=world_size,
                      local_world_size=number("LOCAL_WORLD_SIZE", 1), launched=True)
    if not (place.rank < world_size and place.local_rank < place.local_world_size <= world_size):
        raise UsageError(f"inconsistent launcher environment: {place}")
    return place


def cores_per_rank(place: Processes | None = None) -> int:
    """The cores this process may use: its CPU affinity shared evenly by the ranks of its node."""
    place = place or processes()
    return max(1, len(os.sched_getaffinity(0)) // place.local_world_size)
