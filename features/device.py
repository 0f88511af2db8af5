"""Where this process computes: its place in a torchrun job, its device, and its share of the cores.

Under torchrun each process finds RANK, LOCAL_RANK, WORLD_SIZE and LOCAL_WORLD_SIZE in its
environment; without them it is a job of one. A device SPEC is the same for every rank of a node
and is mapped to the rank's own device here:

    cpu       every rank on the CPU
    cuda      local rank r on GPU r
    cuda:N    local rank r on GPU N + r: a job that starts at GPU N (two 4-process jobs share an
              8-GPU node with --device cuda:0 and --device cuda:4)
    None      cuda when torch sees a GPU, else cpu

torch is imported inside the functions that need it: the kinematics stage never does.
"""

from __future__ import annotations

import dataclasses
import os
import re

from pipeline.wod_e2e.errors import UsageError

DEVICE_SPEC = re.compile(r"(cpu|cuda)(?::(\d+))?")
BF16_MIN_CAPABILITY = (8, 0)  # Ampere and later: bf16 tensor cores; older GPUs only emulate bf16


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


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def check_device_spec(spec: str) -> re.Match:
    """The parts of a device SPEC (see the module docstring), or a UsageError saying what fits."""
    match = DEVICE_SPEC.fullmatch(spec)
    if match is None or (match[1] == "cpu" and match[2] is not None):
        raise UsageError(f"device {spec!r}: choose cpu, cuda or cuda:N")
    return match


def rank_device(spec: str | None, place: Processes | None = None):
    """The torch.device of this rank for a device SPEC (see the module docstring); on CUDA it is
    also made the current device, so that NCCL and every library that uses the current device
    use this rank's GPU."""
    import torch

    place = place or processes()
    spec = spec or default_device()
    match = check_device_spec(spec)
    if match[1] == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UsageError(f"device {spec!r} asked for, but torch sees no CUDA device here")
    gpu = int(match[2] or 0) + place.local_rank
    count = torch.cuda.device_count()
    if gpu >= count:
        raise UsageError(f"device {spec!r} on local rank {place.local_rank} is GPU {gpu}, but this machine "
                         f"has {count} (GPUs 0-{count - 1})")
    device = torch.device("cuda", gpu)
    torch.cuda.set_device(device)
    return device


def autocast_dtype(device):
    """The reduced precision for autocast on `device`: bf16 where the GPU computes it natively
    (compute capability 8.0 and up), fp16 on older GPUs (where bf16 would be emulated), None (fp32)
    off CUDA."""
    import torch

    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.get_device_capability(device) >= BF16_MIN_CAPABILITY else torch.float16
