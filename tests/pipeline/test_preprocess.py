import gc
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import weakref
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest
import torch

from common.errors import BadInput, UsageError
from features import manifest, outputs, statistics
from features.encoder_names import ENCODERS, TINY_CHECKPOINTS
from features.encoders import EncoderBatches, load_encoder
from features.kinematics import KINEMATICS_DIR, KINEMATICS_SCHEMA, read_kinematics, table_path
from features.panorama import front_panorama, side_panorama
from features.store import (
    SIDE_TOKENS_GROUP,
    TOKENS_GROUP,
    group_path,
    read_blank_embedding,
    read_embeddings,
    shard_groups,
)
from features.token_grid import DEFAULT_TOKEN_GRID, SIDE_CAMERAS, TokenGrid
from pipeline import decode
from pipeline import preprocess as preprocess_module
from pipeline.decode import RECORDS_PER_CHUNK, Chunk, WorkerPool
from pipeline.lock import cache_lock
from pipeline.preprocess import PreprocessConfig, preprocess
from wod_e2e import schema
from wod_e2e.frames import encode_frame, parse_frame
from wod_e2e.shards import find_shards, load_clusters, partition
from wod_e2e.tfrecord import index_records, read_records, write_records

ROOT = Path(__file__).resolve().parents[2]


def _run(data, cache, **overrides):
    config = dict(data=data, cache=cache, encoders=("thumbnail",), workers=0)
    config.update(overrides)
    return preprocess(PreprocessConfig(**config), progress=False)


def _copy(data, tmp_path):
    target = tmp_path / "data"
    shutil.copytree(data, target)
    return target


def _outputs(cache):
    """Every output file of a cache with its mtime, to see what a rerun touched."""
    roots = [Path(cache) / KINEMATICS_DIR, Path(cache) / "features"]
    return {str(p.relative_to(cache)): p.stat().st_mtime_ns for root in roots for p in root.rglob("*") if p.is_file()}


def test_kinematics_match_parse_frame_for_every_record(synthetic_data, synthetic_cache):
    table = ds.dataset(Path(synthetic_cache) / KINEMATICS_DIR).to_table()
    assert table.schema.equals(KINEMATICS_SCHEMA)
    rows = {name: i for i, name in enumerate(table.column("frame_name").to_pylist())}
    clusters = load_clusters(synthetic_data)
    count = 0
    for shard in find_shards(synthetic_data):
        for offset, payload in read_records(shard.path):
            frame = parse_frame(payload)
            row = table.slice(rows[frame.name], 1).to_pylist()[0]
            assert (row["sequence_id"], row["frame_index"], row["intent"]) == (frame.sequence_id, frame.frame_index,
                                                                              frame.intent)
            assert (row["split"], row["source_file"], row["record_offset"]) == (shard.split, shard.name, offset)
            np.testing.assert_array_equal(np.float32(row["past_states"]), frame.past_states.ravel())
            if frame.future_states is None:
                assert row["future_xy"] is None and row["future_z"] is None
            else:
                np.testing.assert_array_equal(np.float32(row["future_xy"]), frame.future_states[:, :2].ravel())
                np.testing.assert_array_equal(np.float32(row["future_z"]), frame.future_states[:, 2])
            assert row["initial_speed"] == pytest.approx(frame.initial_speed, rel=1e-6)
            assert len(row["rater_trajectories"]) == len(frame.rater_trajectories)
            for stored, trajectory in zip(row["rater_trajectories"], frame.rater_trajectories):
                np.testing.assert_array_equal(np.float32(stored), trajectory.ravel())
            np.testing.assert_array_equal(np.float32(row["rater_scores"]), frame.rater_scores)
            assert row["scenario_cluster"] == (clusters.get(frame.sequence_id) if shard.split == "val" else None)
            count += 1
    assert count == table.num_rows


def test_embeddings_are_the_encoders_outputs_and_blank_is_stored(synthetic_data, synthetic_cache):
    thumbnail = load_encoder("thumbnail")
    shard = find_shards(synthetic_data, ("val",))[0]
    offset, payload = next(read_records(shard.path))
    frame = parse_frame(payload)
    names, embeddings = read_embeddings(synthetic_cache, "thumbnail", "val")
    row = list(names).index(frame.name)
    expected = thumbnail.encode(front_panorama(frame.images)[None])[0]
    np.testing.assert_allclose(embeddings[row].astype(np.float32), expected, atol=2e-3)
    np.testing.assert_array_equal(read_blank_embedding(synthetic_cache, "thumbnail", "val"),
                                  thumbnail.blank_embedding().astype(np.float16))
    kinematics_names = set(read_kinematics(synthetic_cache, "val").column("frame_name").to_pylist())
    for encoder in ("vit", "clip", "dino", "thumbnail"):
        names, embeddings = read_embeddings(synthetic_cache, encoder, "val")
        assert set(names) == kinematics_names and embeddings.dtype == np.float16
        group = shard_groups(synthetic_cache, encoder, "val")[0]
        assert group.attrs["encoder"] == encoder and group.attrs["pretrained"] is False


def test_tokens_are_the_pooled_patch_tokens_with_their_cameras(synthetic_data, synthetic_cache, tmp_path):
    shard = find_shards(synthetic_data, ("val",))[0]
    frames = [parse_frame(payload) for _, payload in read_records(shard.path)][:3]
    panoramas = np.stack([front_panorama(frame.images) for frame in frames])
    grid = TokenGrid.parse(DEFAULT_TOKEN_GRID)
    for name in ("vit", "thumbnail"):
        encoder = load_encoder(name, TINY_CHECKPOINTS.get(name), backbones_dir=Path(synthetic_cache) / "backbones")
        group = shard_groups(synthetic_cache, name, "val")[0]
        tokens = group[TOKENS_GROUP]
        rows = [list(group["frame_names"][:]).index(frame.name) for frame in frames]
        np.testing.assert_allclose(tokens["tokens"][rows].astype(np.float32), encoder.encode_tokens(panoramas, grid),
                                   rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(tokens["blank"][:].astype(np.float32), encoder.blank_tokens(grid), rtol=2e-3, atol=2e-3)
    vit = shard_groups(synthetic_cache, "vit", "val")[0][TOKENS_GROUP]
    assert vit["tokens"].shape[1:] == (12, 32) and vit.attrs["grid"] == "6x2"
    # row-major over 6 columns x 2 rows: each camera owns two adjacent columns
    assert vit.attrs["camera"] == [0, 0, 1, 1, 2, 2] * 2 and vit.attrs["row"] == [0] * 6 + [1] * 6
    assert vit.attrs["column"] == list(range(6)) * 2
    # A token is the mean of the patches in its cell: the top-left one of a 24 x 24 patch grid's 4 x 12.
    vit_encoder = load_encoder("vit", "tiny", backbones_dir=Path(synthetic_cache) / "backbones")
    with torch.no_grad():
        hidden = vit_encoder.model(pixel_values=vit_encoder.preprocessing(torch.from_numpy(panoramas[:1])))
    patches = hidden.last_hidden_state[0, 1:].reshape(24, 24, -1).numpy()
    np.testing.assert_allclose(vit_encoder.encode_tokens(panoramas[:1], grid)[0, 0],
                               patches[:12, :4].mean(axis=(0, 1)), rtol=1e-4, atol=1e-5)


def test_the_sums_preprocess_records_are_those_of_the_outputs_it_wrote(synthetic_cache):
    stages = ["kinematics", *(f"{kind}/{encoder}" for kind in ("images", "tokens") for encoder in ENCODERS)]
    for stage in stages:
        for name in outputs.split_inputs(synthetic_cache, "val", stage):
            recorded = statistics._recorded(synthetic_cache, stage, name)
            assert recorded is not None, (stage, name)  # recorded at commit, not left for the first training
            for field, sums in statistics._computed(synthetic_cache, stage, name).items():
                assert recorded[field].count == sums.count
                np.testing.assert_allclose(recorded[field].total, sums.total, rtol=1e-9, err_msg=f"{stage} {field}")
                np.testing.assert_allclose(recorded[field].squares, sums.squares, rtol=1e-9)


def test_a_cache_has_one_precision_whatever_devices_its_shards_are_made_on(synthetic_data, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",))
    assert json.loads((cache / "manifest" / manifest.PRECISION_FILE).read_text()) == {"precision": "float32"}
    assert {g.attrs["dtype"] for g in shard_groups(cache, "vit")} == {"float32"}
    # Another task on a GPU whose own would be bf16: it computes in the cache's, so nothing is stale.
    monkeypatch.setattr(preprocess_module, "native_precision", lambda device: "bfloat16")
    again = _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",))
    assert again["outputs_written"] == 0
    # Asking for another is refused before any work, naming the one to give.
    before = _outputs(cache)
    with pytest.raises(UsageError, match=r"made in float32 .*--precision bfloat16 would make embeddings that do "
                                         r"not mix .*give --precision float32"):
        _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("training",), precision="bfloat16")
    assert _outputs(cache) == before


def test_a_cache_made_before_precisions_were_recorded_keeps_its_own(synthetic_data, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",))
    (cache / "manifest" / manifest.PRECISION_FILE).unlink()
    monkeypatch.setattr(preprocess_module, "native_precision", lambda device: "bfloat16")
    assert _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",))["outputs_written"] == 0
    assert json.loads((cache / "manifest" / manifest.PRECISION_FILE).read_text()) == {"precision": "float32"}


def test_a_cache_without_tokens_gains_them_alone(synthetic_data, tmp_path):
    cache = tmp_path / "cache"
    _run(synthetic_data, cache, encoders=("thumbnail", "vit"), vit="tiny", token_grid="none", splits=("val",))
    before = _outputs(cache)
    assert not any(TOKENS_GROUP in path for path in before)
    added = _run(synthetic_data, cache, encoders=("thumbnail", "vit"), vit="tiny", splits=("val",))
    assert set(added["stages"]) == {"tokens/thumbnail", "tokens/vit"}
    assert added["outputs_written"] == 2 * len(find_shards(synthetic_data, ("val",)))
    after = _outputs(cache)
    assert all(after[path] == mtime for path, mtime in before.items())  # embeddings and kinematics untouched
    assert _run(synthetic_data, cache, encoders=("thumbnail", "vit"), vit="tiny", splits=("val",))["outputs_written"] == 0
    # another grid is another output: the tokens only are rewritten
    regrid = _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",), token_grid="3x1")
    assert set(regrid["stages"]) == {"tokens/vit"}
    assert shard_groups(cache, "vit", "val")[0][TOKENS_GROUP]["tokens"].shape[1] == 3
    with pytest.raises(UsageError, match="multiple of the 3 cameras"):
        _run(synthetic_data, cache, encoders=("vit",), vit="tiny", splits=("val",), token_grid="4x2")


def test_a_cache_without_side_tokens_gains_them_alone_the_side_panoramas_pooled_tokens(synthetic_data, tmp_path):
    cache, options = tmp_path / "cache", dict(encoders=("thumbnail", "vit"), vit="tiny", splits=("val",))
    _run(synthetic_data, cache, **options)
    before = _outputs(cache)
    # the thumbnail's alone (the workers make its side cells: no encoder runs here), then the ViT's
    added = [_run(synthetic_data, cache, **options | {"encoders": (name,)}, side_cameras=True)
             for name in ("thumbnail", "vit")]
    assert [set(summary["stages"]) for summary in added] == [{"side_tokens/thumbnail"}, {"side_tokens/vit"}]
    assert [summary["outputs_written"] for summary in added] == [len(find_shards(synthetic_data, ("val",)))] * 2
    after = _outputs(cache)
    assert all(after[path] == mtime for path, mtime in before.items())  # the rest untouched
    assert _run(synthetic_data, cache, **options, side_cameras=True)["outputs_written"] == 0
    # The side panorama's tokens, pooled to the front grid's cells per camera: 4x2, two columns a side camera.
    shard = find_shards(synthetic_data, ("val",))[0]
    frames = [parse_frame(payload) for _, payload in read_records(shard.path)][:3]
    sides = np.stack([side_panorama(frame.images) for frame in frames])
    grid = TokenGrid.parse(DEFAULT_TOKEN_GRID).on_cameras(SIDE_CAMERAS)
    for name in ("vit", "thumbnail"):
        encoder = load_encoder(name, TINY_CHECKPOINTS.get(name), backbones_dir=cache / "backbones")
        group = shard_groups(cache, name, "val")[0]
        stored = group[SIDE_TOKENS_GROUP]
        rows = [list(group["frame_names"][:]).index(frame.name) for frame in frames]
        np.testing.assert_allclose(stored["tokens"][rows].astype(np.float32), encoder.encode_tokens(sides, grid),
                                   rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(stored["blank"][:].astype(np.float32), encoder.blank_tokens(grid), rtol=2e-3,
                                   atol=2e-3)
        assert stored["present"][:].all() and stored["present"].shape == group["frame_names"].shape
    vit = shard_groups(cache, "vit", "val")[0][SIDE_TOKENS_GROUP]
    assert vit["tokens"].shape[1:] == (8, 32) and vit.attrs["grid"] == "4x2"
    assert vit.attrs["camera"] == [0, 0, 1, 1] * 2 and vit.attrs["column"] == list(range(4)) * 2
    for name in outputs.split_inputs(cache, "val", "side_tokens/vit"):  # their sums recorded as they were written
        recorded, computed = (statistics._recorded(cache, "side_tokens/vit", name),
                              statistics._computed(cache, "side_tokens/vit", name))
        assert recorded["tokens"].count == computed["tokens"].count
        np.testing.assert_allclose(recorded["tokens"].total, computed["tokens"].total, rtol=1e-9)
    # Made in one run, the side panoramas in the front ones' forward batches: the same arrays.
    together = tmp_path / "together"
    _run(synthetic_data, together, **options, side_cameras=True, batch_size=5)
    for one, other in zip(shard_groups(cache, "vit", "val"), shard_groups(together, "vit", "val"), strict=True):
        for array in ("embeddings", f"{TOKENS_GROUP}/tokens", f"{SIDE_TOKENS_GROUP}/tokens"):
            np.testing.assert_allclose(one[array][:].astype(np.float32), other[array][:].astype(np.float32),
                                       rtol=1e-2, atol=1e-3, err_msg=array)
    with pytest.raises(UsageError, match="--side-cameras stores tokens on the --token-grid's cells per camera"):
        _run(synthetic_data, together, **options, side_cameras=True, token_grid="none")


def test_rerun_does_nothing_and_new_inputs_only_add_work(synthetic_data, tmp_path):
    data = _copy(synthetic_data, tmp_path)
    cache = tmp_path / "cache"
    first = _run(data, cache)
    assert first["outputs_written"] == 3 * len(find_shards(data))  # kinematics, thumbnail embeddings and tokens
    before = _outputs(cache)
    again = _run(data, cache)
    assert again["outputs_written"] == 0 and _outputs(cache) == before

    # A new input shard: only its three outputs are made.
    val = find_shards(data, ("val",))[0].path
    extra = val.with_name(val.name.replace("-00000-of-", "-00099-of-"))
    shutil.copy(val, extra)
    added = _run(data, cache, splits=("val",))
    assert added["outputs_written"] == 3
    after = _outputs(cache)
    assert all(after[k] == v for k, v in before.items())

    # A changed input shard (new mtime): recomputed, nothing else.
    os.utime(extra, ns=(time.time_ns(), time.time_ns()))
    assert _run(data, cache, splits=("val",))["outputs_written"] == 3

    # A new encoder adds its arrays only; a changed encoder config recomputes only that encoder.
    with_vit = _run(data, cache, encoders=("thumbnail", "vit"), vit="tiny")
    assert with_vit["outputs_written"] == 2 * len(find_shards(data))
    assert set(with_vit["stages"]) == {"images/vit", "tokens/vit"}
    regrid = _run(data, cache, encoders=("thumbnail", "vit"), vit="tiny", thumbnail="8")
    assert set(regrid["stages"]) == {"images/thumbnail", "tokens/thumbnail"}
    assert read_embeddings(cache, "thumbnail", "training")[1].shape[1] == 8 * 8 * 3

    forced = _run(data, cache, stages=("kinematics",), splits=("test",), force=True)
    assert forced["outputs_written"] == len(find_shards(data, ("test",)))


def test_the_worker_stream_gives_the_cache_of_the_inline_path(synthetic_data, synthetic_cache, tmp_path):
    # The session cache is made inline (workers=0), one batch of 64 a shard. Here: two workers fed
    # across shard ends, batches of 5 that cut through chunks, the thumbnail in the workers.
    pooled = tmp_path / "pooled"
    _run(synthetic_data, pooled, encoders=ENCODERS, **TINY_CHECKPOINTS, workers=2, batch_size=5)
    for split in schema.SPLITS:
        assert read_kinematics(pooled, split).equals(read_kinematics(synthetic_cache, split))
        for encoder in ENCODERS:
            a, b = read_embeddings(pooled, encoder, split), read_embeddings(synthetic_cache, encoder, split)
            assert list(a[0]) == list(b[0]), (split, encoder)
            # Equal up to float rounding: a batch of 5 and one of 64 block the encoders' matrix products
            # differently (and MKL takes fewer threads on a busy machine), which moves the last bits of
            # a float32 sum; a frame out of place or a missed batch differs by whole units.
            np.testing.assert_allclose(a[1].astype(np.float32), b[1].astype(np.float32), rtol=1e-2, atol=1e-3,
                                       err_msg=f"{split} {encoder}")


def test_without_room_in_shared_memory_the_panoramas_cross_the_pipe_alike(synthetic_data, tmp_path, monkeypatch,
                                                                        caplog):
    # the side panoramas too, which follow the front ones in the same shared-memory block
    options = dict(encoders=("vit",), vit="tiny", splits=("val",), workers=2, side_cameras=True)
    shared = _run(synthetic_data, tmp_path / "shared", **options)
    monkeypatch.setattr(decode.PanoramaSlots, "fit", staticmethod(lambda count, per_record: False))
    with caplog.at_level(logging.WARNING, logger="pipeline.decode"):
        piped = _run(synthetic_data, tmp_path / "piped", **options)
    assert "cross the pipe instead" in caplog.text and piped["frames_read"] == shared["frames_read"]
    for cache in ("shared", "piped"):
        names, embeddings = read_embeddings(tmp_path / cache, "vit", "val")
        sides = [group[SIDE_TOKENS_GROUP]["tokens"][:] for group in shard_groups(tmp_path / cache, "vit", "val")]
        if cache == "shared":
            expected = (names, embeddings, sides)
        else:
            assert list(names) == list(expected[0])
            np.testing.assert_array_equal(embeddings, expected[1])
            for side, expected_side in zip(sides, expected[2], strict=True):
                np.testing.assert_array_equal(side, expected_side)
    assert not [name for name in os.listdir("/dev/shm") if name.startswith("psm_")]  # every block removed


def test_the_pool_keeps_its_window_full_across_a_shard_end(synthetic_data):
    shard_a, shard_b = (s.path for s in find_shards(synthetic_data, ("val",)))
    chunks = [Chunk(path=str(path), split="val", start_index=k, offsets=[offset], kinematics=True, panoramas=False,
                    thumbnail_grid=None, clusters={}, skip=False)
              for path in (shard_a, shard_b) for k, offset, _ in list(index_records(path))[:3]]
    pulled = []

    def stream():
        for chunk in chunks:
            pulled.append(chunk)
            yield chunk

    with WorkerPool(1) as pool:
        handed_out = [(chunk, len(pulled)) for chunk, _ in pool.map(stream(), frames_in_flight=3 * RECORDS_PER_CHUNK)]
    assert [chunk for chunk, _ in handed_out] == chunks  # in order
    # A window of 3 chunks (3 * RECORDS_PER_CHUNK frames > 2 per worker), refilled before each is
    # handed out: while the first shard's last chunk is consumed, the second's are already in the pool.
    assert [seen for _, seen in handed_out] == [4, 5, 6, 6, 6, 6]


def test_the_pool_makes_its_shared_memory_once_for_every_stream_and_none_where_no_panorama_travels(synthetic_data):
    # A worker keeps every block it opened: blocks made afresh for each stream would pile up there.
    shard = find_shards(synthetic_data, ("val",))[0].path
    records = list(index_records(shard))[:3]

    def chunks(panoramas):
        return [Chunk(path=str(shard), split="val", start_index=k, offsets=[offset], kinematics=True,
                      panoramas=panoramas, thumbnail_grid=None, clusters={}, skip=False) for k, offset, _ in records]

    expected = np.stack([front_panorama(parse_frame(payload).images) for _, payload in read_records(shard, count=3)])
    with WorkerPool(1) as pool:
        assert all(result.kinematics.num_rows == 1 for _, result in pool.map(chunks(False)))
        assert pool.slots is None  # kinematics alone: no block made
        given = []
        for _ in range(2):
            for k, (chunk, result) in enumerate(pool.map(chunks(True))):
                assert result.in_slot
                np.testing.assert_array_equal(result.panoramas, expected[k:k + 1])
                given.append(chunk.slot)
        blocks = set(pool.slots.blocks)
        assert set(given) <= blocks and len(blocks) == decode.CHUNKS_IN_FLIGHT_PER_WORKER + 1  # one worker
    assert not set(os.listdir("/dev/shm")) & {name.lstrip("/") for name in blocks}  # removed with the pool


def test_no_shared_memory_is_asked_for_where_no_panorama_travels(synthetic_data, tmp_path, monkeypatch, caplog):
    # Kinematics and the thumbnail, side cells included, are made in the workers: no panorama is
    # handed over, so no block is made and no warning about /dev/shm's room is given.
    asked = []
    monkeypatch.setattr(decode.PanoramaSlots, "fit", staticmethod(lambda count, per_record: asked.append(per_record)))
    with caplog.at_level(logging.WARNING, logger="pipeline.decode"):
        summary = _run(synthetic_data, tmp_path / "cache", splits=("val",), workers=1, side_cameras=True)
    assert set(summary["stages"]) == {"kinematics", "images/thumbnail", "tokens/thumbnail", "side_tokens/thumbnail"}
    assert asked == [] and "cross the pipe" not in caplog.text


def _corrupt_record(path: Path, record: int) -> int:
    _, offset, length = list(index_records(path))[record]
    data = bytearray(path.read_bytes())
    data[offset + 12 + length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return offset


@pytest.mark.parametrize("side_cameras", [False, True])
def test_nothing_of_a_committed_shard_is_still_referenced(synthetic_data, tmp_path, monkeypatch, side_cameras):
    # Every shard's results (kinematics tables, thumbnails, panoramas, the encoders' outputs) are
    # watched by weak references; when a shard is committed, those of every shard before it must be gone.
    watched: dict[str, list[weakref.ref]] = {}
    add, results, commit = preprocess_module.ShardRun.add, EncoderBatches.results, preprocess_module._commit
    committed, alive_at_commit = [], []

    def watched_add(run, result):
        objects = [result.kinematics, result.thumbnails, result.panoramas, result.side_panoramas,
                   result.side_thumbnails, result.with_sides]
        watched.setdefault(run.shard.name, []).extend(weakref.ref(o) for o in objects if o is not None)
        add(run, result)

    def watched_results(batches):
        for lists in (batches.embeddings, batches.tokens, batches.side_tokens):  # the device tensors it gathered
            for tensors in lists.values():
                watched.setdefault(current[0], []).extend(weakref.ref(tensor) for tensor in tensors)
        return results(batches)

    current = [None]

    def watched_commit(run, *args, **kwargs):
        gc.collect()
        alive_at_commit.append(sum(ref() is not None for name in committed for ref in watched.get(name, [])))
        current[0] = run.shard.name
        commit(run, *args, **kwargs)
        committed.append(run.shard.name)

    monkeypatch.setattr(preprocess_module.ShardRun, "add", watched_add)
    monkeypatch.setattr(EncoderBatches, "results", watched_results)
    monkeypatch.setattr(preprocess_module, "_commit", watched_commit)
    _run(synthetic_data, tmp_path / "cache", encoders=("thumbnail", "vit"), vit="tiny", side_cameras=side_cameras)
    assert len(committed) == len(find_shards(synthetic_data)) >= 4
    assert all(watched[name] for name in committed)  # there was something to watch in every shard
    assert alive_at_commit == [0] * len(committed)


def test_bad_record_stops_with_one_line_or_is_skipped_and_recorded(synthetic_data, tmp_path):
    data = _copy(synthetic_data, tmp_path)
    cache = tmp_path / "cache"
    shards = find_shards(data)
    bad = shards[-1].path  # processed last: earlier shards are committed when it fails
    offset = _corrupt_record(bad, 2)
    with pytest.raises(BadInput) as caught:
        _run(data, cache)
    assert (caught.value.file, caught.value.record, caught.value.offset) == (str(bad), 2, offset)
    assert "data CRC mismatch" in str(caught.value)
    committed = manifest.entries(cache)
    assert {e["input"]["name"] for e in committed} == {s.name for s in shards[:-1]}
    for entry in committed:
        assert (Path(cache) / entry["output"]).exists()

    summary = _run(data, cache, on_error="skip")
    assert summary["stages"]["kinematics"]["skipped"] == {"corrupt record": 1}
    entry = manifest.read_entry(cache, "kinematics", bad.name)
    assert [(s["record"], s["offset"], s["reason"]) for s in entry["skipped"]] == [(2, offset, "corrupt record")]
    assert entry["rows"] == len(list(index_records(bad))) - 1


def _custom_shard(tmp_path, frames):
    data = tmp_path / "custom"
    data.mkdir()
    write_records(data / "val_202504211843.tfrecord-00000-of-00001", frames)
    return data


def test_undecodable_jpeg_and_bad_states_are_skipped_by_the_right_stages(synthetic_data, tmp_path):
    shard = find_shards(synthetic_data, ("val",))[0].path
    payloads = [p for _, p in read_records(shard)][:3]
    good = parse_frame(payloads[0])
    images = {c: bytes(v) for c, v in good.images.items()}
    images[schema.CameraName.FRONT] = b"\xff\xd8 not a jpeg"
    common = dict(intent=good.intent, future_states=good.future_states, rater_trajectories=[], rater_scores=[],
                  calibrations=good.calibrations)
    broken_jpeg = encode_frame(name="feed-1", past_states=good.past_states, images=images, **common)
    short_past = encode_frame(name="feed-2", past_states=good.past_states[:10],
                              images={c: bytes(v) for c, v in good.images.items()}, **common)
    data = _custom_shard(tmp_path, [payloads[1], broken_jpeg, short_past, payloads[2]])
    with pytest.raises(BadInput, match="record 1, byte .*, frame feed-1, field images\\[FRONT\\]"):
        _run(data, tmp_path / "fail")
    summary = _run(data, tmp_path / "cache", on_error="skip")
    assert summary["stages"]["kinematics"]["skipped"] == {"bad frame": 1}
    assert summary["stages"]["images/thumbnail"]["skipped"] == {"bad image": 1, "bad frame": 1}
    kinematics = read_kinematics(tmp_path / "cache", "val").column("frame_name").to_pylist()
    assert "feed-1" in kinematics and "feed-2" not in kinematics and len(kinematics) == 3
    names, _ = read_embeddings(tmp_path / "cache", "thumbnail", "val")
    assert "feed-1" not in names and len(names) == 2


def test_truncated_shard_keeps_the_records_before_the_cut(synthetic_data, tmp_path):
    data = _copy(synthetic_data, tmp_path)
    shard = find_shards(data, ("test",))[0].path
    records = list(index_records(shard))
    shard.write_bytes(shard.read_bytes()[:records[-1][1] + 20])
    with pytest.raises(BadInput, match="truncated"):
        _run(data, tmp_path / "fail", splits=("test",))
    summary = _run(data, tmp_path / "cache", splits=("test",), on_error="skip")
    assert summary["stages"]["kinematics"]["rows"] == len(records) - 1
    assert summary["stages"]["kinematics"]["skipped"] == {"corrupt record": 1}


def test_a_second_run_on_the_same_cache_stops_at_once(synthetic_data, tmp_path):
    cache = tmp_path / "cache"
    with cache_lock(cache):
        with pytest.raises(UsageError, match=f"cache {cache} is in use by another preprocess run \\(pid {os.getpid()}"):
            _run(synthetic_data, cache)
    # Tasks of one array job share the cache; a whole run or the same task twice does not.
    with cache_lock(cache, (0, 2)):
        with cache_lock(cache, (1, 2)):
            with pytest.raises(UsageError, match="in use"):
                with cache_lock(cache, (1, 2)):
                    pass
        with pytest.raises(UsageError, match="in use"):
            _run(synthetic_data, cache)
    assert _run(synthetic_data, cache, splits=("test",))["outputs_written"] > 0


def test_array_job_tasks_split_the_shards_and_torchrun_ranks_split_further(synthetic_data, tmp_path, monkeypatch):
    shards = find_shards(synthetic_data)
    parts = [partition(shards, i, 3) for i in range(3)]
    assert sorted(s.name for part in parts for s in part) == sorted(s.name for s in shards)
    assert not set(parts[0]) & set(parts[1])
    summary = _run(synthetic_data, tmp_path / "cache", shard_index=1, num_shards=3, stages=("kinematics",))
    assert summary["outputs_written"] == len(parts[1])
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    summary = _run(synthetic_data, tmp_path / "ranked", shard_index=0, num_shards=2, stages=("kinematics",))
    assert summary["part"] == (1, 4) and summary["outputs_written"] == len(partition(shards, 1, 4))
    with pytest.raises(UsageError, match="--shard-index"):
        _run(synthetic_data, tmp_path / "bad", shard_index=3, num_shards=3)


# Dies by SIGKILL when the third output is complete under its temporary name, before the rename.
KILL_AT_THE_THIRD_OUTPUT = """
import os, signal, sys
from pathlib import Path
import cli

replace, outputs = os.replace, []
def replace_or_die(source, target):
    if ".tmp-" in Path(source).name and "manifest" not in Path(target).parts:  # an output, not an entry
        outputs.append(target)
        if len(outputs) == 3:
            os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no flush: as an OOM kill or preemption
    replace(source, target)
os.replace = replace_or_die
sys.exit(cli.main(sys.argv[1:]))
"""


def test_killed_run_resumes_to_the_same_result(synthetic_data, synthetic_cache, tmp_path):
    cache = tmp_path / "killed"
    killed = subprocess.run(
        [sys.executable, "-c", KILL_AT_THE_THIRD_OUTPUT, "preprocess", "--data", str(synthetic_data), "--cache",
         str(cache), "--encoders", "thumbnail", "--token-grid", "none", "--workers", "0", "--quiet"],
        check=False, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    # The first shard's two outputs are done; the second's table is complete but not renamed.
    assert len(manifest.entries(cache)) == 2
    temporaries = list(cache.rglob("*.tmp-*"))
    assert len(temporaries) == 1 and temporaries[0].parent == cache / KINEMATICS_DIR

    resumed = _run(synthetic_data, cache, token_grid="none")
    total = 2 * len(find_shards(synthetic_data))  # kinematics and thumbnail per shard
    assert resumed["outputs_written"] == total - 2
    assert not list(cache.rglob("*.tmp-*")), "the killed run's temporary was not cleaned up"
    for split in schema.SPLITS:  # the session cache is an uninterrupted run over the same data
        assert read_kinematics(cache, split).equals(read_kinematics(synthetic_cache, split))
        a, b = read_embeddings(cache, "thumbnail", split), read_embeddings(synthetic_cache, "thumbnail", split)
        assert list(a[0]) == list(b[0]) and np.array_equal(a[1], b[1])


def test_an_output_missing_from_the_cache_is_made_again(synthetic_data, tmp_path):
    cache = tmp_path / "cache"
    _run(synthetic_data, cache, splits=("val",))
    shard = find_shards(synthetic_data, ("val",))[0]
    table = read_kinematics(cache, "val")
    table_path(cache, shard.name).unlink()
    shutil.rmtree(group_path(cache, "thumbnail", shard.name))
    again = _run(synthetic_data, cache, splits=("val",))
    # the tokens went with their embeddings' group
    assert again["outputs_written"] == 3 and set(again["stages"]) == {"kinematics", "images/thumbnail",
                                                                      "tokens/thumbnail"}
    assert read_kinematics(cache, "val").equals(table)


def test_an_output_that_failed_to_write_is_not_recorded_as_done(synthetic_data, tmp_path, monkeypatch):
    data = _copy(synthetic_data, tmp_path)
    cache = tmp_path / "cache"
    first, second = find_shards(data, ("val",))
    write_kinematics = preprocess_module.write_kinematics

    def disk_full_on_the_second_shard(cache_, source_file, table):
        if source_file == second.name:
            raise OSError(28, "No space left on device")
        write_kinematics(cache_, source_file, table)

    monkeypatch.setattr(preprocess_module, "write_kinematics", disk_full_on_the_second_shard)
    with pytest.raises(OSError, match="No space"):
        _run(data, cache, splits=("val",), stages=("kinematics",))
    assert [e["input"]["name"] for e in manifest.entries(cache)] == [first.name]

    # The same failure while recomputing a changed input: the old output stays, but is not current.
    monkeypatch.undo()
    _run(data, cache, splits=("val",), stages=("kinematics",))
    os.utime(second.path, ns=(time.time_ns(), time.time_ns()))
    monkeypatch.setattr(preprocess_module, "write_kinematics", disk_full_on_the_second_shard)
    with pytest.raises(OSError, match="No space"):
        _run(data, cache, splits=("val",), stages=("kinematics",))
    monkeypatch.undo()
    assert _run(data, cache, splits=("val",), stages=("kinematics",))["outputs_written"] == 1


def test_an_output_whose_manifest_entry_failed_is_made_again(synthetic_data, synthetic_cache, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    write_entry = manifest.write_entry
    second = find_shards(synthetic_data, ("val",))[1]

    def fail_on_the_second_shard(cache_, stage, input_path, *args, **kwargs):
        if Path(input_path).name == second.name:
            raise OSError(28, "No space left on device")
        return write_entry(cache_, stage, input_path, *args, **kwargs)

    monkeypatch.setattr(manifest, "write_entry", fail_on_the_second_shard)
    with pytest.raises(OSError, match="No space"):
        _run(synthetic_data, cache, splits=("val",), stages=("kinematics",))
    assert table_path(cache, second.name).is_file()  # written, but not recorded
    monkeypatch.undo()
    assert _run(synthetic_data, cache, splits=("val",), stages=("kinematics",))["outputs_written"] == 1
    assert read_kinematics(cache, "val").equals(read_kinematics(synthetic_cache, "val"))


def test_temporaries_of_dead_processes_on_this_host_are_removed(synthetic_data, tmp_path):
    cache = tmp_path / "cache"
    _run(synthetic_data, cache, splits=("test",), stages=("kinematics",))
    finished = subprocess.Popen(["true"])
    finished.wait()  # its pid now names no process
    host, tables = socket.gethostname(), cache / KINEMATICS_DIR
    dead_file = tables / f".a.parquet.tmp-{host}-{finished.pid}"
    dead_directory = cache / "tmp" / f"thumbnail-a.tmp-{host}-{finished.pid}"  # an unfinished Zarr group
    alive = tables / f".b.parquet.tmp-{host}-{os.getpid()}"  # a run still writing
    elsewhere = tables / f".c.parquet.tmp-other-host-{finished.pid}"  # its owner cannot be checked from here
    dead_directory.mkdir(parents=True)
    for path in (dead_file, dead_directory / "zarr.json", alive, elsewhere):
        path.write_text("partial")
    assert _run(synthetic_data, cache, splits=("test",), stages=("kinematics",))["outputs_written"] == 0
    assert not dead_file.exists() and not dead_directory.exists()
    assert alive.exists() and elsewhere.exists()
