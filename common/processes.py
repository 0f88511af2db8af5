"""This process's place in its job: alone, or one rank of a torchrun job; its share of the cores,
its process group and its RNG states.

Under torchrun each process finds RANK, LOCAL_RANK, WORLD_SIZE and LOCAL_WORLD_SIZE in its
environment; without them it is a job of one. Preprocess and train read their place here; the
device a rank computes on follows from it (common/device.py). A command launched by torchrun
starts the job's process group when it begins and ends it when it ends (`start_process_group`,
`end_process_group`); every rank's RNG states are gathered into a checkpoint and each rank's
restored from it (`rng_states`, `restore_rng_state`).

torch is imported inside the functions that need it: the kinematics stage never does.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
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

    @property
    def master(self) -> bool:
        """Rank 0: the one process that writes what the job writes once (logs, checkpoints)."""
        return self.rank == 0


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


def return_freed_memory() -> None:
    """Hand the memory this process has freed back to the system (glibc's `malloc_trim`), so that a
    long stream of shards, each one's arrays freed when it is written, holds no more than one
    shard's worth; nothing where the C library has no such call."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is not None:
        trim(0)


@functools.cache
def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None)


def start_process_group(place: Processes, device) -> bool:
    """Under torchrun (`place.launched`), start the job's process group on this rank, NCCL between
    GPUs and gloo between CPUs, unless one is running already (a script that runs several commands
    in one group ends its own). True where this call started it: the command ends it when it ends
    (`end_process_group`)."""
    import torch.distributed as dist

    started = place.launched and not dist.is_initialized()
    if started:
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return started


def end_process_group(started: bool) -> None:
    """End the process group that `start_process_group` started (`started`), at the command's end."""
    if started:
        import torch.distributed as dist

        dist.destroy_process_group()


def rng_states(place: Processes) -> list[dict]:
    """Every rank's RNG states (the CPU's, and the current GPU's where CUDA has been initialised), in
    rank order: a collective, which all ranks call together."""
    import torch
    import torch.distributed as dist

    state = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    if place.world_size == 1:
        return [state]
    states = [None] * place.world_size
    dist.all_gather_object(states, state)
    return states


def rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """The seed of rank `rank`'s random stream (its dropout) from `step` on, a function of the run's
    seed: each rank draws its own, and rank 0's at step 0 is the one a single process uses."""
    import numpy as np

    return int(np.random.SeedSequence((seed, rank) if step == 0 else (seed, rank, step)).generate_state(1)[0])


def restore_rng_state(states: list[dict], place: Processes, device, new_seed: int) -> None:
    """Restore this rank's RNG states from every rank's (`rng_states`); its GPU's where it computes
    on one. Saved by another number of processes (a run resumed on other GPUs), rank 0 takes the
    saved rank 0's and each other rank starts a stream of its own from `new_seed`: the run goes on
    reproducibly, though not bit for bit as it would have on the old number."""
    import torch

    if len(states) != place.world_size and place.rank > 0:
        torch.manual_seed(new_seed)
        return
    rng = states[place.rank]
    torch.set_rng_state(rng["cpu"])
    if "cuda" in rng and device.type == "cuda":
        torch.cuda.set_rng_state(rng["cuda"], device)


def barrier(place: Processes) -> None:
    """Wait for every rank of a torchrun job here (nothing alone)."""
    if place.launched:
        import torch.distributed as dist

        dist.barrier()
