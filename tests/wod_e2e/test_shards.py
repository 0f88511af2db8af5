import json

import pytest

from common.errors import UsageError
from wod_e2e import schema
from wod_e2e.frames import frame_key, frame_name
from wod_e2e.shards import load_submission_frames

# The same three frames in each of the side file's forms, with both spellings of the index.
KEYS = [("a1b2", 148), ("c3d4", 150), ("e5f6", 8)]
FORMS = {
    "release object": (schema.SUBMISSION_FRAMES_FILE, json.dumps({"a1b2": 148, "c3d4": 150, "e5f6": 8})),
    "release list text": (schema.SUBMISSION_FRAMES_LIST_FILE, "a1b2-148\nc3d4-150\ne5f6-008\n"),
    "JSON list": (schema.SUBMISSION_FRAMES_FILE, json.dumps(["a1b2-148", "c3d4-150", "e5f6-8"])),
}


@pytest.mark.parametrize("form", FORMS)
def test_every_form_of_the_submission_side_file_gives_the_same_frames(tmp_path, form):
    name, text = FORMS[form]
    (tmp_path / name).write_text(text)
    assert load_submission_frames(tmp_path) == KEYS


def test_the_json_file_is_read_when_both_exist(tmp_path):
    (tmp_path / schema.SUBMISSION_FRAMES_FILE).write_text(json.dumps({"a1b2": 148}))
    (tmp_path / schema.SUBMISSION_FRAMES_LIST_FILE).write_text("zzzz-001\n")
    assert load_submission_frames(tmp_path) == [("a1b2", 148)]


@pytest.mark.parametrize("name, text, message", [
    (schema.SUBMISSION_FRAMES_FILE, '{"a1b2": "x"}', "expected sequence id -> frame index"),
    (schema.SUBMISSION_FRAMES_FILE, '{"a1b2": -1}', "expected sequence id -> frame index"),
    (schema.SUBMISSION_FRAMES_FILE, '{"a1b2": true}', "expected sequence id -> frame index"),
    (schema.SUBMISSION_FRAMES_FILE, '"a1b2-1"', "got a str"),
    (schema.SUBMISSION_FRAMES_FILE, '{"a1b2": 1', "not valid JSON"),
    (schema.SUBMISSION_FRAMES_FILE, '["a1b2-1", 7]', "entry 1: 7 is not a frame name"),
    (schema.SUBMISSION_FRAMES_LIST_FILE, "a1b2-1\nnoindex\n", "line 2: 'noindex' is not a frame name"),
    (schema.SUBMISSION_FRAMES_LIST_FILE, "a1b2-1\na1b2-001\n", "frame a1b2-001 is listed more than once"),
])
def test_a_malformed_side_file_is_one_line_naming_it_and_the_entry(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(UsageError, match=message) as caught:
        load_submission_frames(tmp_path)
    assert name in str(caught.value) and "\n" not in str(caught.value)


def test_no_side_file_names_both_forms(tmp_path):
    with pytest.raises(UsageError, match=f"neither {schema.SUBMISSION_FRAMES_FILE} nor "
                                         f"{schema.SUBMISSION_FRAMES_LIST_FILE}"):
        load_submission_frames(tmp_path)


@pytest.mark.parametrize("name, key", [
    ("a1b2-8", ("a1b2", 8)), ("a1b2-008", ("a1b2", 8)), ("0a-1b-2c-150", ("0a-1b-2c", 150)),
    ("a1b2", None), ("-8", None), ("a1b2-", None), ("a1b2-8x", None), ("a1b2-\u00b2", None)])
def test_frame_key_splits_at_the_last_dash_and_reads_the_index_as_an_integer(name, key):
    assert frame_key(name) == key


def test_frame_name_is_the_releases_spelling():
    assert [frame_name("a1b2", i) for i in (8, 148, 1234)] == ["a1b2-008", "a1b2-148", "a1b2-1234"]
