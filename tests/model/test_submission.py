import tarfile

import numpy as np
import pytest

from common.errors import BadInput, UsageError
from model import submission
from wod_e2e import schema

NAMES = [f"seq{i}-{i * 10}" for i in range(7)]
KEYS = [(f"seq{i}", i * 10) for i in range(7)]  # what load_submission_frames returns for NAMES
TRAJECTORIES = np.random.default_rng(0).normal(size=(7, 20, 2)).astype(np.float32)
INFO = submission.SubmissionInfo(
    account_name="me@example.com", unique_method_name="MTR-VP-test", num_model_parameters="200K",
    uses_public_model_pretraining=True, authors=("A", "B"), affiliation="Lab", description="d",
    method_link="https://example.com", public_model_names=("google/vit-base-patch16-384",))


def test_round_trip_over_several_shards(tmp_path, monkeypatch):
    monkeypatch.setattr(submission, "PREDICTIONS_PER_SHARD", 3)
    path = tmp_path / "MySubmission.tar.gz"
    summary = submission.write_submission(path, NAMES, TRAJECTORIES, INFO, expected=KEYS)
    assert summary["shards"] == 3 and summary["missing"] == []
    with tarfile.open(path) as tar:
        assert sorted(tar.getnames()) == ["MySubmission/part0", "MySubmission/part1", "MySubmission/part2"]
    names, trajectories, messages = submission.read_submission(path)
    assert names == NAMES
    np.testing.assert_array_equal(trajectories, TRAJECTORIES)
    for message in messages:
        assert message.submission_type == schema.SUBMISSION_TYPE_E2ED
        assert message.account_name == "me@example.com" and list(message.authors) == ["A", "B"]
        assert message.uses_public_model_pretraining and message.num_model_parameters == "200K"
        assert list(message.public_model_names) == ["google/vit-base-patch16-384"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["MySubmission.tar.gz"]


@pytest.mark.parametrize("names, trajectories, message", [
    (NAMES[:3] + NAMES[:1], TRAJECTORIES[:4], "appear more than once"),
    (["seq0-0", "seq0-000"], TRAJECTORIES[:2], "appear more than once, e.g. seq0-000"),
    (["seq0-7", "seq0"], TRAJECTORIES[:2], "'seq0' is not a frame name"),
    (NAMES, TRAJECTORIES[:, :19], "expected trajectories of shape"),
    (NAMES, np.where(np.arange(280).reshape(7, 20, 2) == 5, np.nan, TRAJECTORIES), "not finite"),
])
def test_refuses_what_the_server_would_reject(tmp_path, names, trajectories, message):
    with pytest.raises(UsageError, match=message):
        submission.write_submission(tmp_path / "s.tar.gz", names, trajectories, INFO)
    assert not (tmp_path / "s.tar.gz").exists()


def test_missing_frames_are_listed_and_refused_unless_partial(tmp_path):
    with pytest.raises(UsageError, match="1 of 7 test frames have no prediction: seq6-060"):
        submission.write_submission(tmp_path / "s.tar.gz", NAMES[:6], TRAJECTORIES[:6], INFO, expected=KEYS)
    summary = submission.write_submission(tmp_path / "s.tar.gz", NAMES[:6], TRAJECTORIES[:6], INFO,
                                          expected=KEYS, allow_partial=True)
    assert summary["missing"] == ["seq6-060"]


def test_frames_are_matched_by_sequence_and_index_not_spelling(tmp_path):
    padded = [f"seq{i}-{i * 10:03d}" for i in range(7)]  # seq0-000, seq1-010, ..., seq6-060
    summary = submission.write_submission(tmp_path / "s.tar.gz", padded, TRAJECTORIES, INFO, expected=KEYS)
    assert summary["missing"] == []
    names, _, _ = submission.read_submission(tmp_path / "s.tar.gz")
    assert names == padded  # written as the frames are named, whatever the side file's spelling


def test_parameter_count_format():
    assert [submission.format_parameter_count(n) for n in (12, 199_600, 86_389_248, 2_400_000_000)] == \
        ["1K", "200K", "86M", "2B"]


def test_an_unreadable_file_is_bad_input_naming_it(tmp_path):
    path = tmp_path / "junk.tar.gz"
    path.write_bytes(b"not a tar")
    with pytest.raises(BadInput, match=f"{path}: not a readable submission"):
        submission.read_submission(path)
