from __future__ import annotations

import pytest
import torch
import torch.distributed as dist

from common.errors import UsageError
from common.processes import (
    Processes,
    cores_per_rank,
    end_process_group,
    processes,
    restore_rng_state,
    rng_states,
    start_process_group,
)

TORCHRUN = {"RANK": "5", "LOCAL_RANK": "1", "WORLD_SIZE": "8", "LOCAL_WORLD_SIZE": "4"}


def test_the_launcher_environment_is_read_once_into_a_place():
    assert processes({}) == Processes(rank=0, local_rank=0, world_size=1, local_world_size=1, launched=False)
    assert processes(TORCHRUN) == Processes(rank=5, local_rank=1, world_size=8, local_world_size=4, launched=True)
    with pytest.raises(UsageError, match="LOCAL_RANK='x'"):
        processes({**TORCHRUN, "LOCAL_RANK": "x"})
    with pytest.raises(UsageError, match="inconsistent"):
        processes({**TORCHRUN, "RANK": "8"})


def test_each_rank_of_a_node_gets_its_share_of_the_cores(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(16)))
    assert cores_per_rank(processes({})) == 16
    assert cores_per_rank(processes(TORCHRUN)) == 4  # 16 cores, 4 ranks on this node
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2})
    assert cores_per_rank(processes(TORCHRUN)) == 1  # never none


def test_a_launched_command_starts_the_process_group_and_ends_it_unless_its_caller_holds_one(monkeypatch, tmp_path):
    cpu = torch.device("cpu")
    assert not start_process_group(processes({}), cpu) and not dist.is_initialized()  # alone: no group
    for name, value in {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "0", "RANK": "0", "WORLD_SIZE": "1"}.items():
        monkeypatch.setenv(name, value)
    place = processes({"WORLD_SIZE": "1"})
    started = start_process_group(place, cpu)
    assert started and dist.is_initialized() and dist.get_backend() == "gloo"
    assert not start_process_group(place, cpu)  # the caller's group: not this command's to end
    end_process_group(started)
    assert not dist.is_initialized()
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        assert not start_process_group(place, cpu)
        end_process_group(False)
        assert dist.is_initialized()  # the group a caller started outlives the command
    finally:
        dist.destroy_process_group()


def test_a_rank_restores_its_own_rng_state():
    place = Processes()
    torch.manual_seed(7)
    states = rng_states(place)
    expected = torch.rand(3)
    torch.manual_seed(8)
    restore_rng_state(states, place, torch.device("cpu"), new_seed=0)
    assert torch.equal(torch.rand(3), expected)
    other = [rng_states(place)[0], {"cpu": states[0]["cpu"]}]  # rank 1 holds the state of seed 7
    torch.rand(5)
    restore_rng_state(other, Processes(rank=1, world_size=2, local_rank=1, local_world_size=2), torch.device("cpu"),
                      new_seed=0)
    assert torch.equal(torch.rand(3), expected)
