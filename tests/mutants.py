"""The mutation check: plant known bugs one at a time and see whether the tests notice each.

    python -m tests.mutants                      # every mutant, the tests that should catch it
    python -m tests.mutants --list               # what each mutant breaks
    python -m tests.mutants ade_3s_window by_intent_mean --jobs 2

Each mutant replaces one snippet of one source file by a wrong version, in a copy of the working
tree (the tree itself is never touched), and runs the tests meant to catch it. A mutant whose tests
pass is a hole in the suite: a bug of that kind would ship. Run it before a release; CI does not
(it runs a few dozen focused pytest sessions). The snippets are exact text of the code: when the
code changes, `tests/test_mutants.py` fails until the mutant here is updated to match.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 900  # one mutant's test run
TRAIN = "tests/model/test_train.py"
CHECKPOINT = "tests/model/test_checkpoint.py"
PREPROCESS = "tests/pipeline/test_preprocess.py"
SCORE = "tests/model/test_score.py"
MODE_SCORER = "tests/model/test_mode_scorer.py"
PLANNER_UNCHANGED_TEST = "test_the_planner_trains_bit_for_bit_as_without_the_mode_scorer"
TUNE = "tests/model/test_tune.py"
SUBMISSION_TEST = "test_the_submission_counts_the_frozen_encoders_and_names_the_pretrained_ones"
ENSEMBLE = "tests/model/test_ensemble.py"
ENSEMBLE_MODES_TEST = "test_an_ensembles_modes_are_its_members_modes_each_weighed_by_one_over_the_members"
CALIBRATION_TEST = "test_score_of_several_runs_calibrated_records_each_members_holdout_temperature"
NORMALIZATION_TEST = "tests/model/network/test_normalization.py"
WEIGHT_DECAY_TEST = "test_adamw_decays_matrices_and_embeddings_by_lr_times_weight_decay_and_nothing_else"


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    bug: str  # what goes wrong, in words
    path: str  # the source file, relative to the repository root
    original: str  # exact text, found exactly once in the file
    mutated: str
    tests: tuple[str, ...]  # pytest node ids or files that must fail


MUTANTS = [
    # --- metrics -------------------------------------------------------------------------------
    Mutant("ade_3s_window", "ADE@3s averages 11 waypoints instead of 12", "model/evaluation/metrics.py",
           'ADE_HORIZONS = {"3s": HORIZON_3S_STEPS,', 'ADE_HORIZONS = {"3s": HORIZON_3S_STEPS - 1,',
           ("tests/model/evaluation/test_metrics.py",)),
    Mutant("miss_beside_the_first_rater", "a miss is said across or along the first rater, not the nearest",
           "model/evaluation/metrics.py", "nearest = normalised.max(axis=3).argmin(axis=1)[:, None, :, None]",
           "nearest = np.zeros_like(normalised.max(axis=3).argmin(axis=1))[:, None, :, None]",
           ("tests/model/evaluation/test_metrics.py",)),
    Mutant("by_intent_mean", "ADE by intent averaged over all frames instead of each intent's",
           "model/evaluation/metric_set.py", "np.where(intents == intent, values[key], np.nan)",
           "np.where(logged, values[key], np.nan)",
           ("tests/model/evaluation/test_metric_set.py",)),
    Mutant("rfs_floor", "the score outside every trust region floored at 3 instead of 4",
           "wod_e2e/schema.py", "MIN_SCORE_OUTSIDE_TRUST_REGION = 4.0",
           "MIN_SCORE_OUTSIDE_TRUST_REGION = 3.0", ("tests/model/evaluation/test_metrics.py",)),
    Mutant("rfs_decay", "the score decays 5x per threshold instead of 10x", "wod_e2e/schema.py",
           "SCORE_DECAY = 0.1", "SCORE_DECAY = 0.2", ("tests/model/evaluation/test_metrics.py",)),
    Mutant("rfs_thresholds_swapped", "the 3 s and 5 s lateral thresholds swapped", "wod_e2e/schema.py",
           "TRUST_REGION_LATERAL_M = (1.0, 1.8)", "TRUST_REGION_LATERAL_M = (1.8, 1.0)",
           ("tests/model/evaluation/test_metrics.py",)),
    Mutant("top_k_least_probable", "top-k ADE takes the k least probable modes", "model/evaluation/metrics.py",
           "np.argsort(-np.asarray(probabilities), axis=1", "np.argsort(np.asarray(probabilities), axis=1",
           ("tests/model/evaluation/test_metrics.py",)),
    Mutant("leaderboard_frame_mean", "RFS averaged over frames instead of per cluster first",
           "model/evaluation/metric_set.py", 'put("rfs", bootstrap.interval(values["rfs"], targets.cluster))',
           'put("rfs", bootstrap.interval(values["rfs"]))', ("tests/model/evaluation/test_metric_set.py",)),
    # --- the network ---------------------------------------------------------------------------
    Mutant("embedding_normalisation_skipped", "the embedding normalisation is skipped inside the model",
           "model/network/normalization.py", "return self._normalised(\"embedding\", name, values)  # [B, D] float32",
           "return values.float()  # [B, D] float32", (NORMALIZATION_TEST,)),
    Mutant("past_normalisation_skipped", "the past-state normalisation is skipped", "model/network/normalization.py",
           "return (past - self.past_mean) / self.past_std", "return past", (NORMALIZATION_TEST,)),
    Mutant("future_not_denormalised", "the waypoints are returned in normalised units, not metres",
           "model/network/normalization.py", "return normalised * self.future_std + self.future_mean",
           "return normalised", (NORMALIZATION_TEST,)),
    Mutant("winner_is_the_worst_mode", "winner-takes-all regresses the farthest mode", "model/network/loss.py",
           "winner = errors.argmin(dim=1)", "winner = errors.argmax(dim=1)", ("tests/model/network/test_loss.py",)),
    Mutant("scorer_target_without_floor", "the mode scorer's target is not floored at 4.0 outside the trust region",
           "model/network/loss.py", "score.clamp(min=MIN_SCORE_OUTSIDE_TRUST_REGION)", "score",
           ("tests/model/network/test_loss.py::test_the_scorers_target_is_pinned_to_the_metric_on_random_frames",)),
    Mutant("scorer_reads_the_planners_graph", "the mode scorer's loss trains the planner through its inputs",
           "model/network/scorer.py", "torch.cat([features.detach(), trajectories.detach().flatten(2),",
           "torch.cat([features, trajectories.flatten(2),",
           ("tests/model/network/test_scorer.py::test_the_scorers_loss_reaches_its_own_weights_only",
            f"{MODE_SCORER}::{PLANNER_UNCHANGED_TEST}")),
    Mutant("cells_share_their_weights", "the cells token sees every cell as their mean: where a cell is is lost",
           "model/network/inputs.py",
           "return self.project(tokens.flatten(-2))[..., None, :]  # [..., T C] -> [..., 1, width]",
           "return self.project(tokens.mean(-2, keepdim=True).expand_as(tokens).flatten(-2))[..., None, :]",
           ("tests/model/network/test_inputs.py::"
            "test_cells_make_one_image_token_in_which_every_cell_has_its_own_weights",)),
    Mutant("uint8_resize_bilinear", "the CPU's uint8 resize is bilinear whatever the checkpoint's processor says",
           "features/preprocessing.py",
           "return F.interpolate(x, size=(height, width), mode=self.resample, antialias=True).float()",
           'return F.interpolate(x, size=(height, width), mode="bilinear", antialias=True).float()',
           ("tests/features/test_encoders.py::test_preprocessing_matches_the_hugging_face_processor",)),
    # --- training ------------------------------------------------------------------------------
    Mutant("normalisation_of_another_split", "the normalisation statistics are another split's than the one trained on",
           "model/train.py", "cache_normalization(config.cache, config.split, network",
           'cache_normalization(config.cache, "val", network',
           (f"{TRAIN}::test_a_runs_normalisation_is_its_splits_every_frame_as_the_cache_records_it",)),
    Mutant("statistics_of_one_shard", "a split's statistics are those of its last shard, not of all of them",
           "features/statistics.py", "total[field] = total[field] + sums if field in total else sums",
           "total[field] = sums", ("tests/features/test_statistics.py::test_a_splits_moments_are_those_of_all_its_values",)),
    Mutant("best_is_worst", "the best checkpoint is the one with the worst holdout ADE", "model/train.py",
           "record[BEST_METRIC] < best[BEST_METRIC]", "record[BEST_METRIC] > best[BEST_METRIC]",
           (f"{TRAIN}::test_the_best_checkpoint_has_the_lowest_holdout_ade_of_all_evaluations",)),
    Mutant("adamw_is_adam", "--optimizer adamw runs Adam (L2 decay through the gradient)", "model/train.py",
           "return torch.optim.AdamW(groups", "return torch.optim.Adam(groups", (f"{TRAIN}::{WEIGHT_DECAY_TEST}",)),
    Mutant("biases_decay", "weight decay applied to biases and norm gains too", "model/train.py",
           '{"params": no_decay, "weight_decay": 0.0}', '{"params": no_decay, "weight_decay": config.weight_decay}',
           (f"{TRAIN}::{WEIGHT_DECAY_TEST}",)),
    Mutant("no_grad_clip", "--grad-clip is never applied", "model/train.py", "if config.grad_clip > 0:",
           "if config.grad_clip < 0:", (f"{TRAIN}::test_gradients_are_clipped_to_the_global_norm",)),
    Mutant("scorer_in_the_planners_clip", "the mode scorer's gradient enters the planner's clipping norm",
           "model/train.py", "clip_groups = raw_model.clipping_groups()",
           "clip_groups = [list(raw_model.parameters())]", (f"{MODE_SCORER}::{PLANNER_UNCHANGED_TEST}",)),
    Mutant("epochs_as_steps", "--epochs is taken as a number of steps", "model/train.py",
           "config.steps or (config.epochs or DEFAULT_EPOCHS) * steps_per_epoch",
           "config.steps or config.epochs or DEFAULT_EPOCHS * steps_per_epoch",
           (f"{TRAIN}::test_epochs_are_whole_passes_over_the_training_frames",)),
    Mutant("compile_ignored", "--compile is ignored", "model/train.py",
           "return torch.compile(model) if compile else model", "return model",
           (f"{TRAIN}::test_compile_trains_the_model_it_checkpoints",)),
    Mutant("tensorboard_loss_only", "only the loss reaches TensorBoard", "model/train.py",
           'if key != "step":', 'if key == "loss":',
           (f"{TRAIN}::test_tensorboard_receives_every_logged_scalar_at_its_step",)),
    Mutant("blank_images_not_trained", "--blank-images trains on the real embeddings", "model/train.py",
           "data = data.with_blank_images()", "data = data",
           (f"{TRAIN}::test_blank_images_replace_the_embeddings_in_training_and_prediction",)),
    Mutant("resume_without_rng", "a resumed run does not restore the RNG state", "common/processes.py",
           'torch.set_rng_state(rng["cpu"])', "torch.get_rng_state()",
           (f"{CHECKPOINT}::test_a_run_killed_at_a_random_point_and_resumed_ends_bit_exact_like_an_uninterrupted_one",)),
    Mutant("ddp_same_share", "every DDP rank trains on the same share of the batch", "model/train.py",
           "+ place.rank * share", "+ 0 * share",
           (f"{TRAIN}::test_ddp_on_two_cpu_processes_matches_one_process",)),
    # --- the stage runner and the cache -----------------------------------------------------------
    Mutant("manifest_before_output", "the manifest entry is written before the output is renamed into place",
           "pipeline/preprocess.py",
           """        write_kinematics(config.cache, shard.name, table)
        manifest.write_entry(config.cache, "kinematics", shard.path, run.identity, output.config, output.path,
                             table.num_rows, run.skipped_kinematics, seconds)
""", """        manifest.write_entry(config.cache, "kinematics", shard.path, run.identity, output.config, output.path,
                             table.num_rows, run.skipped_kinematics, seconds)
        write_kinematics(config.cache, shard.name, table)
""", (f"{PREPROCESS}::test_an_output_that_failed_to_write_is_not_recorded_as_done",)),
    Mutant("is_current_without_output", "`current_entry` does not check that the output exists", "features/manifest.py",
           "entry is not None and output.exists() and", "entry is not None and",
           (f"{PREPROCESS}::test_an_output_missing_from_the_cache_is_made_again",)),
    Mutant("stale_temporaries_kept", "stale temporaries from a killed run are never removed",
           "pipeline/preprocess.py", "atomic.remove_stale(config.cache)", "None",
           (f"{PREPROCESS}::test_temporaries_of_dead_processes_on_this_host_are_removed",
            f"{PREPROCESS}::test_killed_run_resumes_to_the_same_result")),
    # --- scoring and the submission ----------------------------------------------------------------
    Mutant("blank_evaluation_sees_images", "`score`'s same-checkpoint blank-image evaluation uses the real images",
           "model/score.py", "predictor.predict(data, blank_images=True, mode_scores=True)",
           "predictor.predict(data, blank_images=False, mode_scores=True)",
           (f"{SCORE}::test_blank_images_are_the_same_checkpoint_fed_each_encoders_blank_embedding",)),
    Mutant("learned_is_argmax", "--select learned submits the most probable mode, not the highest scored",
           "model/evaluation/select.py",
           "return _highest(np.asarray(mode_scores, dtype=np.float64), probabilities)",
           "return most_probable_modes(trajectories, probabilities, initial_speed)",
           ("tests/model/evaluation/test_select.py::"
            "test_learned_submits_the_mode_the_scorer_scores_highest_whatever_the_probabilities",
            f"{MODE_SCORER}::test_score_and_submit_select_the_mode_the_scorer_scores_highest")),
    Mutant("parameters_without_encoders", "the submission's parameter count leaves out the frozen encoders",
           "model/submission.py", "format_parameter_count(predictor.num_parameters + encoder_parameters)",
           "format_parameter_count(predictor.num_parameters)", (f"{SCORE}::{SUBMISSION_TEST}",)),
    Mutant("pretraining_always_false", "`uses_public_model_pretraining` always False", "model/submission.py",
           "uses_public_model_pretraining=predictor.uses_public_model_pretraining,",
           "uses_public_model_pretraining=False,",
           (f"{SCORE}::{SUBMISSION_TEST}",)),
    Mutant("ensemble_members_weigh_one_each", "an ensemble's probabilities are not shared among its members",
           "model/ensemble.py", "probabilities = probabilities / len(self.members)",
           "probabilities = probabilities", (f"{ENSEMBLE}::{ENSEMBLE_MODES_TEST}",)),
    Mutant("consensus_counts_the_outside", "consensus sums the probability outside each mode's trust regions",
           "model/evaluation/select.py", "(probabilities * feedback.is_fully_within_trust_region)",
           "(probabilities * ~feedback.is_fully_within_trust_region)", ("tests/model/evaluation/test_select.py",)),
    Mutant("temperature_not_applied", "an ensemble member's fitted temperature is not applied to its logits",
           "model/predict.py", "probabilities = (torch.from_numpy(logits) / temperature).softmax(dim=-1)",
           "probabilities = torch.from_numpy(logits).softmax(dim=-1)", (f"{ENSEMBLE}::{CALIBRATION_TEST}",)),
    # --- tuning on val's raters ------------------------------------------------------------------
    Mutant("tuning_on_unrated_sequences", "`tune` may tune on a val sequence without a rated frame", "model/tune.py",
           "eligible = sorted(set(sequence_id[rated]))", "eligible = sorted(set(sequence_id))",
           (f"{TUNE}::test_the_split_is_by_sequence_deterministic_and_stratified_by_cluster",)),
    Mutant("tuning_weighs_padded_raters", "the tuning objective weighs a rater repeated by the padding twice",
           "model/tune.py", "weights = torch.where(real, scores, 0.0)", "weights = scores.clone()",
           (f"{TUNE}::test_the_objective_weighs_raters_by_score_and_ignores_padding",)),
    Mutant("tuned_run_scored_on_all_of_val", "`score` of a tuned run also scores the sequences it was tuned on",
           "model/score.py", "sequences, data = len(data.sequence_ids), held_out(data, tuning[\"tuned_sequences\"])",
           "sequences = len(data.sequence_ids)",
           (f"{TUNE}::test_score_of_a_tuned_run_leaves_out_every_frame_of_every_tuned_sequence_and_says_so",)),
    Mutant("tuned_run_compared_on_all_frames", "`compare` of a tuned run keeps the tuned sequences' frames",
           "model/compare.py", "kept = held_out_frames(names, tuned) if tuned is not None else slice(None)",
           "kept = slice(None)",
           (f"{TUNE}::test_compare_of_a_tuned_run_and_its_source_uses_the_held_out_frames_on_both_sides",)),
    # --- the WOD-E2E format ----------------------------------------------------------------------
    Mutant("inspect_drops_corrupt_records", "`inspect` silently drops corrupt records from its problem list",
           "pipeline/inspect.py", """            self.problems.append(str(error))
            index += 1""", """            index += 1""",
           ("tests/pipeline/test_inspect.py",)),
    Mutant("crc_mask", "the TFRecord CRC mask constant off by one", "wod_e2e/tfrecord.py",
           "_MASK_DELTA = 0xA282EAD8", "_MASK_DELTA = 0xA282EAD9", ("tests/wod_e2e/test_tfrecord.py",)),
    Mutant("panorama_left_right_swapped", "the panorama's left and right cameras swapped",
           "wod_e2e/schema.py",
           "PANORAMA_CAMERAS = (CameraName.FRONT_LEFT, CameraName.FRONT, CameraName.FRONT_RIGHT)",
           "PANORAMA_CAMERAS = (CameraName.FRONT_RIGHT, CameraName.FRONT, CameraName.FRONT_LEFT)",
           ("tests/features/test_panorama.py",)),
    Mutant("side_panorama_left_right_swapped", "the side panorama's left and right cameras swapped",
           "wod_e2e/schema.py", "SIDE_PANORAMA_CAMERAS = (CameraName.SIDE_LEFT, CameraName.SIDE_RIGHT)",
           "SIDE_PANORAMA_CAMERAS = (CameraName.SIDE_RIGHT, CameraName.SIDE_LEFT)",
           ("tests/features/test_panorama.py::"
            "test_side_cameras_fill_their_halves_left_to_right_and_stay_out_of_the_front_panorama",)),
    Mutant("holdout_by_frame", "the holdout split draws frames, not sequences", "features/dataset.py",
           "in_holdout = torch.from_numpy(np.isin(codes.numpy(), held))",
           "in_holdout = torch.from_numpy(np.random.default_rng(seed).random(len(codes)) < fraction)",
           ("tests/features/test_dataset.py",)),
    # --- the report ------------------------------------------------------------------------------
    Mutant("camera_views_at_ground_zero", "the report draws the top-1 at z = 0 instead of the road's height",
           "model/report/html.py",
           "heights = frame.future_states[:, 2] if frame.future_states is not None else np.zeros(len(predicted_xy))",
           "heights = np.zeros(len(predicted_xy))", ("tests/model/report/test_camera_views.py",)),
    Mutant("camera_views_one_calibration", "every camera view projects through the FRONT calibration",
           "model/report/plots.py", "project_to_image(points, calibrations[camera])",
           "project_to_image(points, calibrations[CameraName.FRONT])", ("tests/model/report/test_camera_views.py",)),
]


@dataclasses.dataclass
class Outcome:
    mutant: Mutant
    result: str  # caught, SURVIVED, or why it could not be judged
    seconds: float
    detail: str = ""  # the last lines of pytest's output where that helps


def check_snippets(root: Path = ROOT) -> list[str]:
    """What no longer fits the code: each mutant's snippet must occur exactly once, its tests exist."""
    problems = []
    names = [m.name for m in MUTANTS]
    problems += [f"two mutants are named {n}" for n in sorted({n for n in names if names.count(n) > 1})]
    for mutant in MUTANTS:
        path = root / mutant.path
        count = path.read_text().count(mutant.original) if path.is_file() else 0
        if count != 1:
            problems.append(f"{mutant.name}: {mutant.path} holds its snippet {count} times, not once: "
                            f"update tests/mutants.py to the code ({mutant.original!r})")
        for test in mutant.tests:
            file, _, name = test.partition("::")
            if not (root / file).is_file():
                problems.append(f"{mutant.name}: no test file {file}")
            elif name and f"def {name}(" not in (root / file).read_text():
                problems.append(f"{mutant.name}: {file} has no test {name}")
    return problems


def _copy_tree(target: Path) -> None:
    """The working tree as git sees it (tracked and untracked, not ignored files) under `target`."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            check=True, capture_output=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = ROOT / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)


def _pytest(tree: Path, tests: tuple[str, ...]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                          check=False, cwd=tree, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)


def run_mutant(mutant: Mutant, tree: Path) -> Outcome:
    """Plant `mutant` in `tree` (a copy of the working tree), run its tests, and restore the file."""
    path = tree / mutant.path
    original = path.read_text()
    if original.count(mutant.original) != 1:
        return Outcome(mutant, "snippet not found once", 0.0)
    path.write_text(original.replace(mutant.original, mutant.mutated))
    started = time.perf_counter()
    try:
        result = _pytest(tree, mutant.tests)
    except subprocess.TimeoutExpired:
        return Outcome(mutant, f"timed out after {TIMEOUT_S} s", time.perf_counter() - started)
    finally:
        path.write_text(original)
    seconds = time.perf_counter() - started
    tail = "\n".join(result.stdout.strip().splitlines()[-3:])
    # pytest exits 1 when a test failed; 2-4 (interrupted, internal or usage error) or 5 (nothing
    # collected) mean the tests did not judge the mutant.
    verdict = {0: "SURVIVED", 1: "caught"}.get(result.returncode, f"pytest exit {result.returncode}")
    return Outcome(mutant, verdict, seconds, tail)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.mutants", description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="mutants to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--jobs", type=int, default=1, help="mutants tested at once, each in its own copy")
    parser.add_argument("--skip-baseline", action="store_true",
                        help="do not first check that the chosen tests pass without a mutant (they just did)")
    args = parser.parse_args(argv)
    if args.list:
        for mutant in MUTANTS:
            print(f"{mutant.name:<28} {mutant.path:<36} {mutant.bug}")
        return 0
    unknown = sorted(set(args.names) - {m.name for m in MUTANTS})
    if unknown:
        parser.error(f"unknown mutants: {', '.join(unknown)} (see --list)")
    problems = check_snippets()
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2
    chosen = [m for m in MUTANTS if not args.names or m.name in args.names]
    with tempfile.TemporaryDirectory(prefix="mutants-") as scratch:
        trees = []
        for job in range(max(1, args.jobs)):
            trees.append(Path(scratch) / f"tree{job}")
            _copy_tree(trees[-1])
        baseline = None if args.skip_baseline else _pytest(trees[0], tuple(dict.fromkeys(t for m in chosen
                                                                                    for t in m.tests)))
        if baseline is not None and baseline.returncode != 0:
            print("the tests fail without any mutant; fix them first:\n" + baseline.stdout[-3000:], file=sys.stderr)
            return 2
        free = list(trees)
        outcomes = []
        with concurrent.futures.ThreadPoolExecutor(len(trees)) as pool:
            def planted(mutant: Mutant) -> Outcome:
                tree = free.pop()
                try:
                    return run_mutant(mutant, tree)
                finally:
                    free.append(tree)

            for outcome in pool.map(planted, chosen):
                outcomes.append(outcome)
                print(f"{outcome.mutant.name:<28} {outcome.result:<10} {outcome.seconds:6.0f} s", flush=True)
    print()
    print("| mutant | planted bug | where | result |")
    print("|---|---|---|---|")
    for outcome in outcomes:
        print(f"| {outcome.mutant.name} | {outcome.mutant.bug} | {outcome.mutant.path} | {outcome.result} |")
    caught = sum(o.result == "caught" for o in outcomes)
    print(f"\n{caught} of {len(outcomes)} mutants caught")
    for outcome in outcomes:
        if outcome.result != "caught":
            print(f"\n{outcome.mutant.name}: {outcome.result}\n{outcome.detail}")
    return 0 if caught == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
