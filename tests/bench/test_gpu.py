from __future__ import annotations

import json

from bench import gpu


def test_the_gpu_check_runs_on_a_cpu_and_says_what_it_cannot_measure(synthetic_data, tmp_path, capsys):
    # --quick on the CPU: the same code as on a GPU, with tiny encoders and small frames, so that the
    # prepared check cannot rot before someone with a GPU runs it.
    results = gpu.run(gpu.GpuBench(quick=True, json=tmp_path / "gpu.json", device="cpu", workers=0,
                                    data=synthetic_data))
    printed = capsys.readouterr().out
    assert json.loads((tmp_path / "gpu.json").read_text())["stage1"]["runs"].keys() == results["stage1"]["runs"].keys()
    assert results["machine"]["device"] == gpu.NO_CUDA and results["precision"] == {"status": gpu.NO_CUDA}
    assert any(line.startswith("autocast vs CPU float32 embeddings") and line.rstrip().endswith(gpu.NO_CUDA)
               for line in printed.splitlines())

    runs = results["stage1"]["runs"]
    assert list(runs) == ["decode workers alone", "vit", "clip", "dino", "all three"]
    assert all(row["frames_per_s"] > 0 and row["workers"] == 0 for row in runs.values())
    assert results["stage1"]["bottleneck"] in ("decode workers", "encoders")
    trained = results["training"]
    assert trained["backend"] == "gloo" and trained["torchrun_one_process"]["samples_per_s"] > 0
    assert all(0 <= trained[key]["evaluation_share"] < 1 for key in ("one_process", "torchrun_one_process"))
    assert all(value > 0 for value in trained["step_ms"].values())
    # The same checkpoint scored and submitted twice on the CPU: the comparison must find nothing.
    checked = results["score_submit"]
    assert checked["metrics_compared"] > 20 and checked["max_metric_difference"] == 0.0
    assert checked["same_submitted_frames"] and checked["max_submitted_difference_m"] == 0.0
