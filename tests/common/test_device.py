from __future__ import annotations

import pytest
import torch

from common.device import autocast_dtype, native_precision, precision_dtype, rank_device
from common.errors import UsageError
from common.processes import Processes, processes

TORCHRUN = {"RANK": "5", "LOCAL_RANK": "1", "WORLD_SIZE": "8", "LOCAL_WORLD_SIZE": "4"}


@pytest.fixture
def eight_gpus(monkeypatch) -> list:
    """torch believes in 8 GPUs; returns the devices set_device was called with."""
    current = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 8)
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    return current


def test_cuda_maps_the_local_rank_to_its_gpu_and_makes_it_current(eight_gpus):
    place = processes(TORCHRUN)  # local rank 1
    assert rank_device("cuda", place) == torch.device("cuda", 1)
    assert rank_device("cuda:4", place) == torch.device("cuda", 5)  # a job that starts at GPU 4
    assert rank_device(None, place) == torch.device("cuda", 1)  # the default where there is a GPU
    assert eight_gpus == [torch.device("cuda", 1), torch.device("cuda", 5), torch.device("cuda", 1)]
    assert rank_device("cuda:3", processes({})) == torch.device("cuda", 3)  # one process: exactly that GPU
    with pytest.raises(UsageError, match="'cuda:7' on local rank 1 is GPU 8, but this machine has 8"):
        rank_device("cuda:7", place)


def test_a_rank_that_sees_one_gpu_uses_it(eight_gpus, monkeypatch):
    # Slurm --gpus-per-task=1 or a pod per rank: every rank's CUDA_VISIBLE_DEVICES names one GPU.
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    for local_rank in range(4):
        place = Processes(rank=local_rank, local_rank=local_rank, world_size=4, local_world_size=4, launched=True)
        assert rank_device("cuda", place) == torch.device("cuda", 0)
        assert rank_device("cuda:0", place) == torch.device("cuda", 0)
    with pytest.raises(UsageError, match="'cuda:1' on local rank 1 is GPU 1, but this machine has 1"):
        rank_device("cuda:1", Processes(rank=1, local_rank=1, world_size=2, local_world_size=2, launched=True))


def test_cpu_and_bad_specs(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert rank_device(None, processes(TORCHRUN)) == torch.device("cpu")
    assert rank_device("cpu", processes(TORCHRUN)) == torch.device("cpu")
    for spec in ("bogus", "cpu:0", "cuda:x", "gpu"):
        with pytest.raises(UsageError, match="choose cpu, cuda or cuda:N"):
            rank_device(spec)
    with pytest.raises(UsageError, match="no CUDA device"):
        rank_device("cuda")


@pytest.mark.parametrize("capability, expected", [((6, 0), torch.float16), ((7, 0), torch.float16),
                                                  ((7, 5), torch.float16), ((8, 0), torch.bfloat16),
                                                  ((8, 9), torch.bfloat16), ((9, 0), torch.bfloat16)])
def test_bf16_only_where_the_gpu_computes_it_natively(monkeypatch, capability, expected):
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    # is_bf16_supported counts emulation (True on a V100 or T4): it must not decide.
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *args, **kwargs: True)
    assert autocast_dtype(torch.device("cuda", 0)) == expected
    assert autocast_dtype(torch.device("cpu")) is None


def test_bf16_is_refused_where_the_gpu_would_emulate_it(monkeypatch):
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (7, 0))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla V100-SXM2-16GB")
    gpu = torch.device("cuda", 0)
    with pytest.raises(UsageError, match=r"V100.*\(compute capability 7.0\) computes bfloat16 only by emulation.*"
                                         r"--precision float16"):
        precision_dtype("bfloat16", gpu)
    assert precision_dtype("float16", gpu) == torch.float16 and precision_dtype("float32", gpu) is None
    assert native_precision(gpu) == "float16" and native_precision(torch.device("cpu")) == "float32"
