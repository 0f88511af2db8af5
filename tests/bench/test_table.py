import copy

from bench import preprocess
from bench.__main__ import measured_commit, table

PANORAMA = {"front_panorama_ms": 11.0, "naive_ms": 28.0, "entropy_floor_ms": 9.0, "speedup": 2.6, "psnr_min_db": 32.0}
RESULTS = {
    "synth": {"config": {"image_scale": 0.25}, "demo": {"frames": {"training": 9}, "seconds": 60.0, "mb": {"training": 1.0}},
              "full_size": {"frame_mb": 2.3, "seconds_per_frame": 0.2},
              "front_cameras": {"speedup": 1.5, "eight_s_per_sequence": 0.2, "front_s_per_sequence": 0.13},
              "vision": {"ade_5s_states": 2.9, "ade_5s_with_images": 2.3, "gain": 0.2}},
    "preprocess": {"records_per_s": {preprocess.OURS: 2000.0, preprocess.BARE: 1000.0,
                                     preprocess.READ_ONLY: 2500.0},
                   "over_bare": {preprocess.READ_ONLY: 2.5}, "record_mb": 2.1,
                   "ours_over_bare": 2.0, "stage2_frames_per_s": 1900.0, "stage2_over_bare": 1.9,
                   "stage1_frames_per_s": {"vit": 50.0},
                   "peak_rss_mb": {"kinematics_1x": 300, "kinematics_2x": 305, "images_1x": 800, "images_2x": 810}},
    "token_cost": {"grid": "6x2", "encoders": ["thumbnail", "vit", "clip", "dino"],
                   "frames_per_s": {"tokens": 24.0, "none": 24.5}, "ratio": 0.98, "extra_bytes_per_frame": 3840.0},
    "panorama": {"photographs": PANORAMA, "synthetic": PANORAMA},
    "encoders": {"size": "tiny", "encoders": {"vit": {"frames_per_s": 100.0}},
                 "resize_speedup": {"vit": None, "clip": 15.0}},
    "train": {"size": "compact", "batch_size": 64, "device": "cpu", "loop_samples_per_second": 1000.0,
              "bare_samples_per_second": 1000.0, "ratio": 1.0,
              "image_tokens": {"grid": "6x2", "samples_per_second": {"embedding": 1200.0, "grid": 660.0}, "ratio": 0.55}},
    "metrics": {"modes": 20, "frames_per_s": {"rater_feedback_score": 50000.0}},
    "slim": {"shard_mb": 120.0, "mb_per_s": {"slim": 100.0, "bare read": 400.0, "file copy": 350.0},
             "kept_share": 0.45},
    "baselines": {"results": {"constant_velocity": {"ade_5s_top1": 2.7, "rfs": 5.9},
                              "logged future": {"rfs": 8.15}}},
}


def verdicts(results):
    return {row[0]: row[4] for row in table(results)}


def test_figures_that_meet_their_targets_say_so():
    judged = {figure: met for figure, met in verdicts(RESULTS).items() if met is not None}
    assert judged and all(judged.values())


def test_a_figure_below_its_target_shows_as_regressed():
    slow = copy.deepcopy(RESULTS)
    slow["preprocess"]["stage2_over_bare"] = 1.5  # target >= 1.8
    slow["panorama"]["photographs"] = PANORAMA | {"psnr_min_db": 29.0}  # fast enough, not faithful enough
    slow["preprocess"]["peak_rss_mb"]["images_2x"] = 1600  # grows with the shard
    slow["token_cost"]["ratio"] = 0.9  # storing tokens costs stage 1 10 %
    slow["baselines"]["results"]["constant_velocity"]["ade_5s_top1"] = 5.2  # outside the real val's range
    missed = [figure for figure, met in verdicts(slow).items() if met is False]
    assert missed == ["stage 2 kinematics through preprocess (1 core)",
                      "front_panorama, photographs (972x1079 JPEGs, 1 core)",
                      "stage 1 storing 6x2 tokens, 4 tiny encoders (1 core)", "stage images peak RSS, shard 1x / 2x",
                      "synthetic val: constant velocity ADE@5s"]


def test_the_grid_tokens_training_row_has_no_target_and_is_absent_without_its_figures():
    training = "training step, 6x2 grid tokens (compact, batch 64, 1 core, resident)"
    rows = {row[0]: row for row in table(RESULTS)}
    assert rows[training][1:] == ("660 samples/s", "single embedding 1200", "no target: 0.55x (median of paired rounds)",
                                  None)
    on_a_gpu = copy.deepcopy(RESULTS)
    del on_a_gpu["train"]["image_tokens"]  # bench.train times it on the CPU only
    assert training not in verdicts(on_a_gpu)


def test_the_commit_is_named():
    commit = measured_commit()
    assert commit.split()[0].isalnum() and len(commit.split()[0]) == 12
