from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from common.errors import BadInput, UsageError
from features import dataset, store
from features.dataset import BatchStream, holdout_split, load_split
from features.kinematics import kinematics_table, write_kinematics
from features.store import write_embeddings
from tests.support.toy_cache import toy_frame, write_toy_cache


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_cache(tmp_path_factory.mktemp("toy"), sequences=10, frames_per_sequence=8,
                           encoders={"vit": 12, "clip": 6})


def test_load_split_joins_kinematics_and_embeddings_by_frame_name(toy):
    data = load_split(toy.path, "training", ["vit", "clip"])
    frames = {f.name: f for f in toy.frames}
    assert len(data) == len(frames) and set(data.frame_names) == set(frames)
    assert data.past.shape == (80, 16, 6) and data.past.dtype == torch.float32
    assert data.future.shape == (80, 20, 2) and data.intent.dtype == torch.int64
    assert data.embeddings["vit"].shape == (80, 12) and data.embeddings["vit"].dtype == torch.float16
    assert data.has_future.all()
    for i in [0, 17, 79]:  # the two shards were written in different orders: rows must line up
        frame = frames[data.frame_names[i]]
        np.testing.assert_array_equal(data.past[i].numpy(), frame.past_states)
        np.testing.assert_array_equal(data.future[i].numpy(), frame.future_states[:, :2])
        assert data.intent[i] == frame.intent
        assert data.sequence_ids[data.sequence_codes[i]] == frame.sequence_id
        for encoder in ("vit", "clip"):
            np.testing.assert_array_equal(data.embeddings[encoder][i].numpy(),
                                          toy.embeddings[encoder][frame.name])
    np.testing.assert_array_equal(data.blank_embeddings["vit"].numpy(), toy.blank["vit"])
    assert list(data.sequence_ids) == sorted(data.sequence_ids)
    assert data.encoder_metadata["vit"]["identity"] == "toy-vit"


def test_nbytes_is_dominated_by_the_per_frame_arrays(toy):
    data = load_split(toy.path, "training", ["vit", "clip"])
    per_frame_arrays = 16 * 6 * 4 + 20 * 2 * 4 + 8 + 1 + 4 + 8 + (12 + 6) * 2
    assert per_frame_arrays * len(data) < data.nbytes() < (per_frame_arrays + 400) * len(data)


def test_batch_gathers_rows_by_index(toy):
    data = load_split(toy.path, "training", ["vit", "clip"])
    index = torch.tensor([5, 0, 5, 42])
    batch = data.batch(index, ["vit"])
    assert list(batch.embeddings) == ["vit"]
    torch.testing.assert_close(batch.past, data.past[index])
    torch.testing.assert_close(batch.future, data.future[index])
    torch.testing.assert_close(batch.embeddings["vit"], data.embeddings["vit"][index])


def test_tokens_are_read_per_batch_or_held_on_the_device_alike(tmp_path, toy):
    with_tokens = write_toy_cache(tmp_path, sequences=6, frames_per_sequence=5, encoders={"vit": 4}, token_grid="3x2")
    data = load_split(tmp_path, "training", ["vit"], tokens=["vit"])
    streamed = data.tokens["vit"]
    assert not streamed.resident and streamed.shape == (30, 6, 4) and streamed.nbytes == 30 * 6 * 4 * 2
    assert streamed.layout["camera"] == [0, 1, 2] * 2 and streamed.layout["grid"] == "3x2"
    index = torch.tensor([5, 0, 5, 29, 17])
    expected = np.stack([with_tokens.tokens["vit"][data.frame_names[i]] for i in index])  # rows follow frame names
    np.testing.assert_array_equal(data.batch(index, ["vit"], ["vit"]).tokens["vit"].numpy(), expected)
    resident = data.to("cpu", token_placement="device")
    assert resident.tokens["vit"].resident and not data.to("cpu", token_placement="stream").tokens["vit"].resident
    np.testing.assert_array_equal(resident.batch(index, ["vit"], ["vit"]).tokens["vit"].numpy(), expected)
    blank = resident.with_blank_images().batch(index, ["vit"], ["vit"]).tokens["vit"]
    np.testing.assert_array_equal(blank.numpy(), np.broadcast_to(with_tokens.blank_tokens["vit"], (5, 6, 4)))
    with pytest.raises(UsageError, match="no 'vit' image tokens for split 'training'.*preprocess"):
        load_split(toy.path, "training", ["vit"], tokens=["vit"])  # the module's toy cache has none


def test_tokens_are_read_from_the_shard_files_as_zarr_reads_them(tmp_path, monkeypatch):
    # Frames over two of Zarr's shard files (ROWS_PER_CHUNK lowered), the last one partial.
    monkeypatch.setattr(store, "ROWS_PER_CHUNK", 8)
    write_toy_cache(tmp_path, sequences=5, frames_per_sequence=7, encoders={"vit": 4}, token_grid="3x2", shards=2)
    tokens = load_split(tmp_path, "training", ["vit"], tokens=["vit"]).tokens["vit"]
    assert tokens.sources and all(isinstance(source, store.TokenFile) for source in tokens.sources)
    assert sorted(source.rows for source in tokens.sources) == [1, 2, 8, 8, 8, 8]  # 18 and 17 frames a group
    arrays = [group["tokens"] for group in store.token_groups(tmp_path, "vit", "training")]
    by_zarr = np.concatenate([array[:] for array in arrays])  # the groups' rows in load_split's order
    rows = np.array([34, 0, 9, 9, 17, 18, 26])
    np.testing.assert_array_equal(tokens.read(rows), by_zarr[rows])
    # A file whose index no longer says so (here: its crc32c) is read through Zarr instead.
    first = tokens.sources[0].path
    raw = bytearray(first.read_bytes())
    raw[-1] ^= 0xFF
    first.write_bytes(bytes(raw))
    assert store.token_files(arrays[0]) is None


def test_a_batch_stream_gives_the_batches_of_its_steps_with_the_tokens_read_ahead(tmp_path):
    write_toy_cache(tmp_path, sequences=6, frames_per_sequence=5, encoders={"vit": 4}, token_grid="3x2")
    data = load_split(tmp_path, "training", ["vit"], tokens=["vit"]).with_image_history([0.1])
    steps = [np.array([3, 1, 4]), np.array([1, 5, 9]), np.array([2, 6, 5]), np.array([29, 0, 17])] * 2
    with BatchStream(data, steps, "cpu", ["vit"], ["vit"], "vit") as stream:
        streamed = list(stream)
    assert len(streamed) == len(steps)
    for rows, batch in zip(steps, streamed):
        expected = data.batch(torch.from_numpy(rows), ["vit"], ["vit"], "vit")
        for name in ("past", "intent", "future", "history", "history_present"):
            torch.testing.assert_close(getattr(batch, name), getattr(expected, name), rtol=0, atol=0)
        torch.testing.assert_close(batch.tokens["vit"], expected.tokens["vit"], rtol=0, atol=0)


def test_side_tokens_are_read_beside_the_front_ones_and_frames_without_them_are_left_out(tmp_path, caplog):
    toy = write_toy_cache(tmp_path / "sides", sequences=6, frames_per_sequence=5, encoders={"vit": 4},
                          token_grid="3x2", side_tokens=True, frames_without_sides=3)
    assert len(load_split(toy.path, "training", ["vit"], ["vit"])) == 30  # not asked for: every frame
    with caplog.at_level(logging.WARNING):
        data = load_split(toy.path, "training", ["vit"], ["vit"], ["vit"]).with_image_history([0.1])
    assert "3 of 30 'training' frames have no 'vit' side-camera tokens" in caplog.text
    assert sorted(data.frame_names) == sorted(toy.side_tokens["vit"])
    sides = data.side_tokens["vit"]
    assert not sides.resident and sides.shape == (27, 4, 4)  # 2x2: the 3x2 grid's cells per camera, two cameras
    assert sides.layout["grid"] == "2x2" and sides.layout["camera"] == [0, 1] * 2
    index = torch.tensor([5, 0, 5, 26, 17])
    expected = np.stack([toy.side_tokens["vit"][data.frame_names[i]] for i in index])
    fronts = np.stack([toy.tokens["vit"][data.frame_names[i]] for i in index])
    resident = data.to("cpu", token_placement="device")
    assert resident.side_tokens["vit"].resident
    for placed in (data, resident):
        batch = placed.batch(index, ["vit"], ["vit"], "vit", side_tokens=["vit"])
        np.testing.assert_array_equal(batch.side_tokens["vit"].numpy(), expected)
        np.testing.assert_array_equal(batch.tokens["vit"].numpy(), fronts)
    assert data.batch(index, ["vit"], ["vit"]).side_tokens == {}
    steps = [np.array([3, 1, 4]), np.array([26, 0, 17])]
    with BatchStream(data, steps, "cpu", ["vit"], ["vit"], "vit", ["vit"]) as stream:
        for rows, batch in zip(steps, stream, strict=True):
            wanted = data.batch(torch.from_numpy(rows), ["vit"], ["vit"], "vit", side_tokens=["vit"])
            torch.testing.assert_close(batch.side_tokens["vit"], wanted.side_tokens["vit"], rtol=0, atol=0)
    blank = resident.with_blank_images().batch(index, ["vit"], ["vit"], side_tokens=["vit"]).side_tokens["vit"]
    np.testing.assert_array_equal(blank.numpy(), np.broadcast_to(toy.blank_side_tokens["vit"], (5, 4, 4)))
    write_toy_cache(tmp_path / "front", sequences=6, frames_per_sequence=5, encoders={"vit": 4}, token_grid="3x2")
    with pytest.raises(UsageError, match="no 'vit' side-camera image tokens for split 'training'.*preprocess .*"
                                         "--encoders vit --side-cameras"):
        load_split(tmp_path / "front", "training", ["vit"], ["vit"], ["vit"])


def test_selected_frames_keep_their_own_side_tokens(tmp_path):
    toy = write_toy_cache(tmp_path, sequences=6, frames_per_sequence=5, encoders={"vit": 4},
                          token_grid="3x2", side_tokens=True)
    data = load_split(toy.path, "training", ["vit"], ["vit"], ["vit"])
    rows = np.array([17, 3, 29, 0, 11])
    for placed in (data, data.to("cpu", token_placement="device")):
        selected = placed.select(rows)
        assert len(selected.side_tokens["vit"]) == len(rows)
        batch = selected.batch(torch.arange(len(rows)), ["vit"], ["vit"], side_tokens=["vit"])
        expected = np.stack([toy.side_tokens["vit"][name] for name in data.frame_names[rows]])
        np.testing.assert_array_equal(batch.side_tokens["vit"].numpy(), expected)


def test_load_split_lists_each_encoders_shard_groups_once(tmp_path, monkeypatch):
    write_toy_cache(tmp_path, sequences=4, frames_per_sequence=3, encoders={"vit": 4, "clip": 4},
                    token_grid="3x2", side_tokens=True)
    listed, real = [], store.shard_groups
    def counted(cache, encoder, split=None):
        listed.append(encoder)
        return real(cache, encoder, split)
    monkeypatch.setattr(store, "shard_groups", counted)
    monkeypatch.setattr(dataset, "shard_groups", counted)
    load_split(tmp_path, "training", ["vit", "clip"], ["vit", "clip"], ["vit"])
    assert sorted(listed) == ["clip", "vit"]


def test_blank_images_keep_one_row_wherever_the_split_is_moved(tmp_path):
    write_toy_cache(tmp_path, sequences=6, frames_per_sequence=5, encoders={"vit": 4}, token_grid="3x2")
    data = load_split(tmp_path, "training", ["vit"], tokens=["vit"]).with_blank_images()
    moved = data.to("cpu", token_placement="device")  # blank first, then placed: nothing read, nothing copied
    assert moved.embeddings["vit"].stride(0) == 0 and moved.tokens["vit"].values.stride(0) == 0
    assert not moved.streams(["vit"])


def test_blank_images_replace_every_embedding(toy):
    data = load_split(toy.path, "training", ["vit", "clip"]).with_blank_images()
    batch = data.batch(torch.arange(len(data)))
    for encoder in ("vit", "clip"):
        expected = torch.from_numpy(toy.blank[encoder]).expand(len(data), -1)
        torch.testing.assert_close(batch.embeddings[encoder], expected, rtol=0, atol=0)


def test_missing_encoder_names_it_and_the_preprocess_command(toy):
    with pytest.raises(UsageError, match=r"no 'dino' embeddings.*--encoders dino"):
        load_split(toy.path, "training", ["dino"])


def test_frames_without_an_embedding_are_dropped_with_a_count(tmp_path, caplog):
    frames = [toy_frame("seqa", i, 8.0, 0.01, with_future=True) for i in range(4)]
    source = "training_x.tfrecord-00000-of-00001"
    write_kinematics(tmp_path, source, kinematics_table(frames, [0, 1, 2, 3], "training", source, {}))
    kept = [frames[0].name, frames[2].name, frames[3].name]  # frame 1's JPEG was bad
    write_embeddings(tmp_path, "vit", source, "training", kept, np.eye(3, 4), np.zeros(4), {"identity": "x"})
    with caplog.at_level(logging.WARNING):
        data = load_split(tmp_path, "training", ["vit"])
    assert list(data.frame_names) == kept
    np.testing.assert_array_equal(data.embeddings["vit"].numpy(), np.eye(3, 4, dtype=np.float16))
    assert "1 of 4 'training' frames have no 'vit' embedding" in caplog.text


def test_duplicate_frame_names_are_bad_input(tmp_path):
    frame = toy_frame("seqa", 0, 8.0, 0.0, with_future=True)
    for shard in range(2):
        source = f"training_x.tfrecord-0000{shard}-of-00002"
        write_kinematics(tmp_path, source, kinematics_table([frame], [0], "training", source, {}))
    with pytest.raises(BadInput, match=r"field frame_name: duplicate frame: 1 frame names .* 'seqa-000'"):
        load_split(tmp_path, "training")


def test_non_finite_state_names_file_record_frame_and_field(tmp_path):
    frames = [toy_frame("seqa", i, 8.0, 0.0, with_future=True) for i in range(3)]
    frames[1].past_states[4, 2] = np.nan
    source = "training_x.tfrecord-00000-of-00001"
    write_kinematics(tmp_path, source, kinematics_table(frames, [0, 100, 200], "training", source, {}))
    with pytest.raises(BadInput, match=rf"{source}, byte 100, frame seqa-001, field past_states"):
        load_split(tmp_path, "training")


def test_test_split_has_no_future_and_cannot_be_trained_on(tmp_path):
    cache = write_toy_cache(tmp_path, sequences=2, frames_per_sequence=3, split="test")
    data = load_split(cache.path, "test", ["vit"])
    assert not data.has_future.any() and (data.future == 0).all()
    with pytest.raises(UsageError, match="no frame with a logged future"):
        holdout_split(data, 0.2, seed=0)


def test_holdout_groups_by_sequence_and_is_deterministic(toy):
    data = load_split(toy.path, "training")
    train, holdout = holdout_split(data, 0.3, seed=1)
    train_sequences = set(data.sequence_codes[train].tolist())
    holdout_sequences = set(data.sequence_codes[holdout].tolist())
    assert not train_sequences & holdout_sequences
    assert len(holdout_sequences) == 3 and len(train_sequences) == 7  # round(0.3 * 10)
    assert len(train) + len(holdout) == len(data)
    again_train, again_holdout = holdout_split(data, 0.3, seed=1)
    assert torch.equal(train, again_train) and torch.equal(holdout, again_holdout)
    other = {tuple(holdout_split(data, 0.3, seed=s)[1].tolist()) for s in range(2, 8)}
    assert len(other) > 1  # the seed chooses the sequences
    assert len(holdout_split(data, 0.0, seed=1)[1]) == 0
    with pytest.raises(UsageError, match="--holdout"):
        holdout_split(data, 1.0, seed=1)


# Past frames (`SplitData.with_image_history`): joined by sequence id and frame index.

def test_each_frame_gets_its_sequences_frame_that_many_seconds_earlier_or_minus_one(toy):
    # toy frames are 0.1 s apart (indices 0..7): 0.5 s is 5 indices back, 0.2 s two
    data = load_split(toy.path, "training", ["vit"]).with_image_history((0.5, 0.2))
    assert data.history.shape == (80, 2) and data.history.dtype == torch.int64
    assert data.history_offsets == (0.5, 0.2)
    for i, name in enumerate(data.frame_names):
        sequence, index = name.rsplit("-", 1)
        for column, steps in enumerate((5, 2)):
            row = int(data.history[i, column])
            if int(index) < steps:  # the clip's start: -1, not the previous sequence's last frames
                assert row == -1, (name, steps)
            else:
                assert data.frame_names[row] == f"{sequence}-{int(index) - steps:03d}", (name, steps)
    assert (data.history[:, 0] >= 0).sum() == 10 * 3 and (data.history[:, 1] >= 0).sum() == 10 * 6
    assert data.with_image_history((0.5, 0.2)) is data and data.with_image_history(()).history is None


def test_a_past_frame_left_out_or_in_another_sequence_is_minus_one(tmp_path):
    frames = ([toy_frame("seqa", i, 8.0, 0.01, with_future=True) for i in (0, 10, 20)]
              + [toy_frame("seqb", i, 8.0, 0.01, with_future=True) for i in (10, 20)])
    source = "training_x.tfrecord-00000-of-00001"
    write_kinematics(tmp_path, source, kinematics_table(frames, list(range(5)), "training", source, {}))
    kept = [f.name for f in frames if f.name != "seqa-010"]  # seqa-010's JPEG was bad
    write_embeddings(tmp_path, "vit", source, "training", kept, np.eye(4, 4), np.zeros(4), {"identity": "x"})
    data = load_split(tmp_path, "training", ["vit"]).with_image_history((1, 2))
    rows = {name: i for i, name in enumerate(data.frame_names)}
    history = {name: data.history[i].tolist() for name, i in rows.items()}
    assert history == {"seqa-000": [-1, -1], "seqa-020": [-1, rows["seqa-000"]],
                       "seqb-010": [-1, -1], "seqb-020": [rows["seqb-010"], -1]}
    batch = data.batch(torch.tensor([rows["seqb-020"], rows["seqa-020"]]), ["vit"], history_encoder="vit")
    assert batch.history.shape == (2, 2, 4) and batch.history.dtype == torch.float16
    torch.testing.assert_close(batch.history_present, torch.tensor([[True, False], [False, True]]))
    torch.testing.assert_close(batch.history[0, 0], data.embeddings["vit"][rows["seqb-010"]])
    torch.testing.assert_close(batch.history[1, 1], data.embeddings["vit"][rows["seqa-000"]])
    assert data.batch(torch.tensor([0]), ["vit"]).history is None


@pytest.mark.parametrize("offset", [0.05, 0, -1, float("nan")])
def test_an_offset_that_is_no_whole_number_of_frames_is_refused(toy, offset):
    with pytest.raises(UsageError, match="past-frame offset is a positive multiple of 0.1 s"):
        load_split(toy.path, "training", ["vit"]).with_image_history((offset,))
