"""Every benchmark in one run: one table of each figure beside its reference and target, and a
JSON copy of everything the benchmarks measured.

    python -m bench [--quick] [--json bench_results.json]      (or: python cli.py bench)
    python -m bench --gpu [--quick]                            the GPU check, bench/gpu.py

The table names the commit it measured and marks each figure that misses its target ("NO:
REGRESSED"). Figures are measured here and now, on this machine under its current load: the speed
claims are ratios of paired runs on one pinned core (bench/timing.py), which hold up under load;
absolute times do not, so compare those within one run only.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
from pathlib import Path

import torch

from bench import baselines, encoders, gpu, metrics, panorama, preprocess, scale, slim, synth, token_cost, train
from common.options import option, parse_config


def run_all(quick: bool) -> dict:
    """Each benchmark's own figures, keyed by benchmark."""
    return {
        "synth": synth.run(synth.SynthBench(quick=quick)),
        "preprocess": preprocess.run(preprocess.PreprocessBench(records=48 if quick else 120,
                                                                timing_records=48 if quick else 480,
                                                                repeats=3 if quick else 5)),
        "token_cost": token_cost.run(token_cost.TokenCostBench(records=24 if quick else 48,
                                                               repeats=2 if quick else 3)),
        "panorama": panorama.run(panorama.PanoramaBench(frames=3 if quick else 6, repeats=3 if quick else 7)),
        "encoders": encoders.run(encoders.EncodersBench()),
        "train": train.run(train.TrainBench(steps=50 if quick else 100, repeats=2 if quick else 5,
                                            frames_in_memory=0 if quick else 400_000)),
        "metrics": metrics.run(metrics.MetricsBench(frames=20_000 if quick else 100_000)),
        "slim": slim.run(slim.SlimBench(records=20 if quick else 60, repeats=2 if quick else 3)),
        "baselines": baselines.run(baselines.BaselinesBench(sequences=100 if quick else 300)),
    }


def table(results: dict) -> list[tuple[str, str, str, str, bool | None]]:
    """(figure, value, reference, target, met): `met` is whether the figure meets its target, None
    where it has none or the target is an absolute time (meaningless on a shared machine)."""
    syn, pre, pano, enc, tr, met = (results[k] for k in ("synth", "preprocess", "panorama", "encoders", "train",
                                                         "metrics"))
    rates = pre["records_per_s"]
    bare = rates[preprocess.BARE]
    demo, full, cameras = syn["demo"], syn["full_size"], syn["front_cameras"]
    rows = [
        (f"synth: demo dataset ({sum(demo['frames'].values())} frames, scale {syn['config']['image_scale']})",
         f"{demo['seconds']:.0f} s", f"{sum(demo['mb'].values()):.0f} MB", "about 2 minutes on 2 cores", None),
        ("synth: the three front cameras against all eight (1 core, paired)", f"{cameras['speedup']:.2f}x",
         f"{cameras['eight_s_per_sequence']:.3f} against {cameras['front_s_per_sequence']:.3f} CPU s a demo sequence",
         "faster: the demo renders only these", cameras["speedup"] > 1),
        ("synth: full-size frame", f"{full['frame_mb']:.2f} MB, {full['seconds_per_frame']:.2f} s",
         f"real frame {synth.REAL_FRAME_MB} MB", "realistic size: within 10 %",
         abs(full["frame_mb"] / synth.REAL_FRAME_MB - 1) <= 0.1),
        ("synth: ridge ADE@5s, states vs + thumbnail", f"{syn['vision']['ade_5s_states']:.2f} / "
         f"{syn['vision']['ade_5s_with_images']:.2f} m", f"{100 * syn['vision']['gain']:.1f} % lower", "images help",
         syn["vision"]["gain"] > 0),
        (f"read_records + parse_frame ({pre['record_mb']:.1f} MB frames, 1 core)",
         f"{rates[preprocess.OURS]:.0f} rec/s", f"bare read + protobuf parse {bare:.0f} rec/s",
         f">= 1.0x bare: {pre['ours_over_bare']:.2f}x", pre["ours_over_bare"] >= 1.0),
        ("stage 2 kinematics through preprocess (1 core)", f"{pre['stage2_frames_per_s']:.0f} frames/s",
         f"bare loop {bare:.0f} rec/s", f">= 1.8x bare: {pre['stage2_over_bare']:.2f}x", pre["stage2_over_bare"] >= 1.8),
        ("read_records alone, both CRCs, nothing parsed (1 core): stage 2's ceiling",
         f"{rates[preprocess.READ_ONLY]:.0f} rec/s", f"bare loop {bare:.0f} rec/s",
         f"{pre['over_bare'][preprocess.READ_ONLY]:.2f}x bare", None),
    ]
    for kind in ("photographs", "synthetic"):
        p = pano[kind]
        quality = f"{p['speedup']:.2f}x at {p['psnr_min_db']:.1f} dB"
        target, meets = ((f">= {panorama.SPEED_TARGET}x at >= {panorama.QUALITY_TARGET_DB:.0f} dB: {quality}",
                          p["speedup"] >= panorama.SPEED_TARGET and p["psnr_min_db"] >= panorama.QUALITY_TARGET_DB)
                         if kind == "photographs" else (quality, None))
        rows.append((f"front_panorama, {kind} (972x1079 JPEGs, 1 core)", f"{p['front_panorama_ms']:.1f} ms/frame",
                     f"naive {p['naive_ms']:.1f} ms (floor {p['entropy_floor_ms']:.1f})", target, meets))
    for name, rate in pre["stage1_frames_per_s"].items():
        rows.append((f"stage 1 {name} (tiny), decode worker + encoder", f"{rate:.1f} frames/s", "", "", None))
    tok = results["token_cost"]
    rows.append((f"stage 1 storing {tok['grid']} tokens, {len(tok['encoders'])} tiny encoders (1 core)",
                 f"{tok['frames_per_s']['tokens']:.1f} frames/s, +{tok['extra_bytes_per_frame']:,.0f} B/frame",
                 f"without tokens {tok['frames_per_s']['none']:.1f} frames/s",
                 f"near zero cost, >= {token_cost.TARGET}x: {tok['ratio']:.2f}x", tok["ratio"] >= token_cost.TARGET))
    for name, row in enc["encoders"].items():
        rows.append((f"encoder {name} ({enc['size']}) alone", f"{row['frames_per_s']:.0f} frames/s", "", "", None))
    for name, speedup in enc["resize_speedup"].items():
        if speedup is not None:
            rows.append((f"encoder {name}: its input resized on the CPU by the uint8 kernel (1 core, paired)",
                         f"{speedup:.1f}x", "the float passes a GPU runs", "faster", speedup > 1))
    memory = pre["peak_rss_mb"]
    for stage in ("kinematics", "images"):
        one, two = memory[stage + "_1x"], memory[stage + "_2x"]
        rows.append((f"stage {stage} peak RSS, shard 1x / 2x", f"{one:.0f} / {two:.0f} MB", "",
                     "no growth with shard size: 2x within 10 % of 1x", two <= 1.1 * one))
    rows.append((f"training loop ({tr['size']}, batch {tr['batch_size']}, {tr['device']})",
                 f"{tr['loop_samples_per_second']:.0f} samples/s", f"bare step {tr['bare_samples_per_second']:.0f}",
                 f">= 0.9x: {tr['ratio']:.2f}x", tr["ratio"] >= 0.9))
    if "image_tokens" in tr:
        it = tr["image_tokens"]
        figure = f"training step, {it['grid']} grid tokens ({tr['size']}, batch {tr['batch_size']}, 1 core, resident)"
        rows.append((figure, f"{it['samples_per_second']['grid']:.0f} samples/s",
                     f"single embedding {it['samples_per_second']['embedding']:.0f}",
                     f"no target: {it['ratio']:.2f}x (median of paired rounds)", None))
    if "memory" in tr:
        m = tr["memory"]
        rows.append((f"{m['frames']:,} frames in memory, 3 encoders", f"{m['peak_rss'] / 1e9:.2f} GB peak RSS",
                     f"{m['nbytes'] / m['frames']:.0f} B/frame", "a few GB: at most 4", m["peak_rss"] <= 4e9))
    rows.append((f"rater_feedback_score ({met['modes']} modes)",
                 f"{met['frames_per_s']['rater_feedback_score']:.0f} frames/s", "", "", None))
    sl = results["slim"]
    rows.append((f"slim to the front cameras ({sl['shard_mb']:.0f} MB shard, 1 process)",
                 f"{sl['mb_per_s']['slim']:.0f} MB/s, keeps {sl['kept_share']:.2f}",
                 f"bare read {sl['mb_per_s']['bare read']:.0f} MB/s, file copy {sl['mb_per_s']['file copy']:.0f}",
                 f"keeps about {slim.REAL_FRONT_SHARE} (real)", abs(sl["kept_share"] - slim.REAL_FRONT_SHARE) < 0.05))
    synthetic = results["baselines"]["results"]
    velocity, logged = synthetic["constant_velocity"], synthetic[baselines.LOGGED]
    (ade_lo, ade_hi), (rfs_lo, rfs_hi) = (baselines.REAL["constant_velocity"][k] for k in ("ade_5s_top1", "rfs"))
    log_lo, log_hi = baselines.REAL[baselines.LOGGED]["rfs"]
    rows.append(("synthetic val: constant velocity ADE@5s", f"{velocity['ade_5s_top1']:.2f} m",
                 f"real val {ade_lo}-{ade_hi} m", "in the real range", ade_lo <= velocity["ade_5s_top1"] <= ade_hi))
    rows.append(("synthetic val: constant velocity RFS", f"{velocity['rfs']:.2f}", f"real val {rfs_lo}-{rfs_hi}",
                 "below it: README, the synthetic data against the real", None))
    rows.append(("synthetic val: logged future RFS", f"{logged['rfs']:.2f}", f"real val {log_lo}-{log_hi}",
                 "in the real range", log_lo <= logged["rfs"] <= log_hi))
    return rows


def measured_commit() -> str:
    """The commit the benchmarks ran at, marked when the working tree differs from it."""
    root = Path(__file__).resolve().parents[1]
    git = lambda *args: subprocess.run(["git", *args], cwd=root, capture_output=True, text=True)
    head = git("rev-parse", "--short=12", "HEAD")
    if head.returncode:
        return "unknown (not a git checkout)"
    changed = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    return head.stdout.strip() + (" with uncommitted changes" if changed else "")


@dataclasses.dataclass
class BenchConfig:
    quick: bool = option(False, "smaller sizes, fewer repeats (a few minutes)")
    gpu: bool = option(False, "the GPU check instead (bench/gpu.py): stage 1, precision, training, score and "
                              "submit on this machine's GPU")
    scale: bool = option(False, "the real-size rehearsal instead (bench/scale.py): every stage at the release's "
                                "numbers of shards and frames, about half an hour and 10 GB of disk")
    json: Path | None = option(None, "where to write the JSON copy (default: bench_results.json, or "
                                     "gpu_results.json with --gpu, scale_results.json with --scale)")


def run(config: BenchConfig) -> dict:
    """Every benchmark, the table printed, the JSON copy written; returns what was measured."""
    if config.gpu:
        return gpu.run(gpu.GpuBench(quick=config.quick, json=config.json or Path("gpu_results.json")))
    if config.scale:
        return scale.run(scale.ScaleBench(quick=config.quick, json=config.json or Path("scale_results.json")))
    commit = measured_commit()
    results = run_all(config.quick)
    rows = table(results)
    header = ("figure", "value", "reference", "target", "meets it")
    cells = [row[:4] + ("" if row[4] is None else "yes" if row[4] else "NO: REGRESSED",) for row in rows]
    widths = [max(len(r[i]) for r in cells + [header]) for i in range(len(header))]
    print(f"\nmeasured at commit {commit}")
    for row in [header] + cells:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    missed = [row[0] for row in rows if row[4] is False]
    print(f"{len(missed)} figure(s) miss their target" + (": " + "; ".join(missed) if missed else ""))
    results["commit"] = commit
    results["table"] = [dict(zip(("figure", "value", "reference", "target", "meets"), row)) for row in rows]
    results["machine"] = {"platform": platform.platform(), "cpus": len(os.sched_getaffinity(0)),
                          "torch": torch.__version__}
    path = config.json or Path("bench_results.json")
    path.write_text(json.dumps(results, indent=1, default=str))
    print(f"\nJSON copy: {path}")
    return results


def main(argv: list[str] | None = None) -> dict:
    return run(parse_config(BenchConfig, argv, "python -m bench", __doc__))


CONFIGS = (BenchConfig,)  # `mtrvp bench` (cli.py): its options, the fields of these


def command(config: BenchConfig, progress: bool) -> None:
    run(config)


if __name__ == "__main__":
    main()
