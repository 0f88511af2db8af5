from __future__ import annotations

import numpy as np
import pytest

from features import outputs, statistics
from features.kinematics import kinematics_table, write_kinematics
from tests.support.toy_cache import write_toy_cache


@pytest.fixture
def toy(tmp_path):
    return write_toy_cache(tmp_path, sequences=5, frames_per_sequence=6, encoders={"vit": 4}, token_grid="3x2",
                           shards=3)


def _expected(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The moments straight from the values [n, width], in float64 (a constant's deviation is 1)."""
    values = values.astype(np.float64)
    std = values.std(0)
    return values.mean(0), np.where(std < 1e-6, 1.0, std)


def test_a_splits_moments_are_those_of_all_its_values(toy):
    past = np.stack([f.past_states for f in toy.frames])  # [30, 16, 6]
    future = np.stack([f.future_states[:, :2] for f in toy.frames])  # [30, 20, 2]
    embeddings = np.stack([toy.embeddings["vit"][f.name] for f in toy.frames])  # [30, 4]
    tokens = np.stack([toy.tokens["vit"][f.name] for f in toy.frames])  # [30, 6, 4]
    kinematics = statistics.split_statistics(toy.path, "training", "kinematics")
    cases = [(kinematics["past"], past.reshape(-1, 6)), (kinematics["future"], future.reshape(-1, 40)),
             (statistics.split_statistics(toy.path, "training", "images/vit")["embeddings"], embeddings),
             (statistics.split_statistics(toy.path, "training", "tokens/vit")["tokens"], tokens.reshape(30, -1))]
    for sums, values in cases:
        mean, std = sums.moments(min_std=1e-6)
        expected_mean, expected_std = _expected(values)
        assert sums.count == len(values)
        np.testing.assert_allclose(mean, expected_mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(std, expected_std, rtol=1e-4, atol=1e-6)


def test_recorded_once_then_read_without_the_values(toy, monkeypatch):
    first = statistics.split_statistics(toy.path, "training", "tokens/vit")["tokens"]
    assert len(list((toy.path / "manifest" / statistics.STATISTICS_DIR / "tokens-vit").glob("*.npz"))) == 3

    def no_reading(*args):
        raise AssertionError("the values were read again")

    monkeypatch.setattr(statistics, "_computed", no_reading)
    again = statistics.split_statistics(toy.path, "training", "tokens/vit")["tokens"]
    np.testing.assert_array_equal(again.total, first.total)


def test_an_output_made_again_has_its_sums_made_again(toy):
    before = statistics.split_statistics(toy.path, "training", "kinematics")["past"]
    name = outputs.split_inputs(toy.path, "training", "kinematics")[0]
    fingerprint = outputs.fingerprint(toy.path, "training", ["kinematics", "images/vit"])
    frames = [f for f in toy.frames][:4]
    for frame in frames:
        frame.past_states[:] += 100.0  # another version of that shard
    write_kinematics(toy.path, name, kinematics_table(frames, list(range(4)), "training", name, {}))
    after = statistics.split_statistics(toy.path, "training", "kinematics")["past"]
    assert after.count != before.count and after.total[0] != before.total[0]
    assert outputs.fingerprint(toy.path, "training", ["kinematics", "images/vit"]) != fingerprint


def test_a_constant_feature_is_centred_not_scaled():
    sums = statistics.Sums.of(np.full((5, 3), 7.0, np.float16))
    mean, std = sums.moments(min_std=1e-6)
    np.testing.assert_array_equal(mean, [7.0, 7.0, 7.0])
    np.testing.assert_array_equal(std, [1.0, 1.0, 1.0])
