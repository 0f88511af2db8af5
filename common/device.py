"""Where this process computes: its device, from a device SPEC and its place in its job.

A device SPEC is the same for every rank of a node and is mapped to the rank's own device here
(the rank's place is common/processes.py):

    cpu       every rank on the CPU
    cuda      local rank r on GPU r; every rank on GPU 0 where each sees only one GPU (Slurm's
              --gpus-per-task=1, a Kubernetes pod per rank: CUDA_VISIBLE_DEVICES names its own)
    cuda:N    local rank r on GPU N + r: a job that starts at GPU N (two 4-process jobs share an
              8-GPU node with --device cuda:0 and --device cuda:4)
    None      cuda when torch sees a GPU, else cpu

Several runs of one command (`train --seeds`, the demo's runs) take one device each where a
process launched alone may use several (`run_devices`).

torch is imported inside the functions that need it: the kinematics stage never does.
"""

from __future__ import annotations

import re

from common.errors import UsageError
from common.processes import Processes, processes

DEVICE_SPEC = re.compile(r"(cpu|cuda)(?::(\d+))?")
BF16_MIN_CAPABILITY = (8, 0)  # Ampere and later: bf16 tensor cores; older GPUs only emulate bf16
# The arithmetic the frozen encoders run in (`preprocess --precision`): the device's own (auto), or one
# named; float32 is no autocast at all.
PRECISIONS = ("auto", "bfloat16", "float16", "float32")


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def check_device_spec(spec: str) -> re.Match:
    """The parts of a device SPEC (see the module docstring), or a UsageError saying what fits."""
    match = DEVICE_SPEC.fullmatch(spec)
    if match is None or (match[1] == "cpu" and match[2] is not None):
        raise UsageError(f"device {spec!r}: choose cpu, cuda or cuda:N")
    return match


def run_devices(spec: str | None) -> list[str]:
    """The devices that runs of one command may each take one of, for a device SPEC on a process
    launched alone: every GPU for `cuda` (or no SPEC where there is one), else the one asked for."""
    import torch

    spec = spec or default_device()
    match = check_device_spec(spec)
    if match[1] == "cuda" and match[2] is None and torch.cuda.is_available():
        return [f"cuda:{gpu}" for gpu in range(torch.cuda.device_count())]
    return [spec]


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
    first, count = int(match[2] or 0), torch.cuda.device_count()
    gpu = first if count == 1 else first + place.local_rank  # one visible GPU: this rank's own
    if gpu >= count:
        raise UsageError(f"device {spec!r} on local rank {place.local_rank} is GPU {gpu}, but this machine "
                         f"has {count} (GPUs 0-{count - 1})")
    device = torch.device("cuda", gpu)
    torch.cuda.set_device(device)
    return device


def native_precision(device) -> str:
    """The precision `device` computes fastest and well: `autocast_dtype`'s, by name."""
    dtype = autocast_dtype(device)
    return "float32" if dtype is None else str(dtype).removeprefix("torch.")


def precision_dtype(precision: str, device):
    """The autocast dtype of a named precision on `device` (None: float32, no autocast); refuses
    bf16 on a GPU that would only emulate it, naming the GPU and what to do instead."""
    import torch

    if precision not in PRECISIONS[1:]:
        raise UsageError(f"precision must be one of {', '.join(PRECISIONS[1:])}, got {precision!r}")
    if (precision == "bfloat16" and device.type == "cuda"
            and torch.cuda.get_device_capability(device) < BF16_MIN_CAPABILITY):
        raise UsageError(f"{torch.cuda.get_device_name(device)} (compute capability "
                         f"{'.'.join(map(str, torch.cuda.get_device_capability(device)))}) computes bfloat16 only "
                         "by emulation: run this cache's shards on an Ampere or newer GPU, or make the cache with "
                         "--precision float16 (or float32), which every GPU computes")
    return None if precision == "float32" else getattr(torch, precision)


def autocast_dtype(device):
    """The reduced precision for autocast on `device`: bf16 where the GPU computes it natively
    (compute capability 8.0 and up), fp16 on older GPUs (where bf16 would be emulated), None (fp32)
    off CUDA."""
    import torch

    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.get_device_capability(device) >= BF16_MIN_CAPABILITY else torch.float16
