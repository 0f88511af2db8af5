from __future__ import annotations

import json

import pytest
import torch

from bench import gpu


def test_the_gpu_check_runs_on_a_cpu_and_says_what_it_cannot_measure(synthetic_data, tmp_path, capsys):
    # --quick on the CPU: the same code as on a GPU, with tiny encoders and small frames, so that the
    # prepared check cannot rot before someone with a GPU runs it.
    results = gpu.run(gpu.GpuBench(quick=True, json=tmp_path / "gpu.json", device="cpu", workers=0,
                                    data=synthetic_data, markdown=tmp_path / "gpu.md"))
    printed = capsys.readouterr().out
    assert json.loads((tmp_path / "gpu.json").read_text())["stage1"]["runs"].keys() == results["stage1"]["runs"].keys()
    assert results["machine"]["device"] == gpu.NO_CUDA and results["precision"] == {"status": gpu.NO_CUDA}
    assert any(line.startswith("autocast vs CPU float32 embeddings") and line.rstrip().endswith(gpu.NO_CUDA)
               for line in printed.splitlines())

    runs = results["stage1"]["runs"]
    assert list(runs) == ["decode workers alone", "transfer alone", "vit", "clip", "dino", "all three"]
    assert all(row["frames_per_s"] > 0 and row["workers"] == 0 for row in runs.values())
    assert results["stage1"]["bottleneck"].startswith(("decode workers", "encoders", "main process / transfer"))
    table = (tmp_path / "gpu.md").read_text()
    assert table.startswith(f"GPU check on {gpu.NO_CUDA}") and "| stage 1, tiny transfer alone |" in table
    trained = results["training"]
    assert trained["backend"] == "gloo" and trained["torchrun_one_process"]["samples_per_s"] > 0
    assert all(0 <= trained[key]["evaluation_share"] < 1 for key in ("one_process", "torchrun_one_process"))
    assert all(value > 0 for value in trained["step_ms"].values())
    # The same checkpoint scored and submitted twice on the CPU: the comparison must find nothing.
    checked = results["score_submit"]
    assert checked["metrics_compared"] > 20 and checked["max_metric_difference"] == 0.0
    assert checked["same_submitted_frames"] and checked["max_submitted_difference_m"] == 0.0
    assert checked["max_fresh_process_difference_m"] == 0.0


def test_without_a_working_gpu_the_full_check_stops_at_once_saying_what_torch_sees(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)
    monkeypatch.setattr(gpu, "stage1", lambda *args: pytest.fail("work began"))
    with pytest.raises(SystemExit) as exit_:
        gpu.main(["--json", str(tmp_path / "gpu.json")])
    assert exit_.value.code == 2
    line = capsys.readouterr().err.strip()
    assert "needs a working GPU" in line and "sees 0 CUDA devices" in line and "--device cpu" in line
    assert len(line.splitlines()) == 1 and not (tmp_path / "gpu.json").exists()


def test_a_check_cut_off_midway_keeps_what_it_measured(synthetic_data, tmp_path, monkeypatch):
    monkeypatch.setattr(gpu, "training", lambda *args: (_ for _ in ()).throw(KeyboardInterrupt))  # the slot ends
    with pytest.raises(KeyboardInterrupt):
        gpu.run(gpu.GpuBench(quick=True, json=tmp_path / "gpu.json", device="cpu", workers=0, data=synthetic_data))
    saved = json.loads((tmp_path / "gpu.json").read_text())
    assert {"stage1", "score_submit", "precision"} <= set(saved) and "training" not in saved


def test_an_nvml_that_does_not_load_gives_no_figure_and_no_abort(monkeypatch):
    def broken(device=None):
        raise RuntimeError("NVML Shared Library Not Found")

    monkeypatch.setattr(torch.cuda, "utilization", broken)
    with gpu.GpuBusy(torch.device("cuda", 0)) as busy:
        pass
    assert busy.fraction is None and "NVML does not load: RuntimeError: NVML Shared Library Not Found" in busy.unavailable


@pytest.mark.parametrize("achieved, decode, transfer, encode, verdict", [
    (90, 100, 95, 400, "decode workers"), (180, 400, 350, 200, "encoders"),
    (60, 400, 70, 300, "main process / transfer"),
    (60, 400, 500, 300, "main process / transfer (its ceiling alone is higher")])
def test_the_bottleneck_is_named_from_the_ceilings(achieved, decode, transfer, encode, verdict):
    assert gpu.bottleneck(achieved, decode, transfer, encode).startswith(verdict)
