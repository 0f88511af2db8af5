from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from transformers import AutoImageProcessor, ViTConfig, ViTForImageClassification

from common.errors import UsageError
from features.encoder_names import DEFAULT_CHECKPOINTS, ENCODERS, THUMBNAIL_GRID, TINY
from features.encoders import ThumbnailEncoder, load_encoder
from features.panorama import PANORAMA_SIZE, reference_panorama
from features.weights import RANDOM_INIT_FILE, save_random_checkpoint
from tests.support.images import scene_jpeg
from wod_e2e.schema import PANORAMA_CAMERAS

HF_ENCODERS = [name for name in ENCODERS if name != "thumbnail"]


@pytest.fixture(autouse=True)
def offline(monkeypatch):
    # No hub here: a name that is not cached must fail at once instead of retrying the network.
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict:
    """encoder -> a tiny checkpoint directory, saved once for the module."""
    root = tmp_path_factory.mktemp("checkpoints")
    return {name: save_random_checkpoint(name, root / name) for name in HF_ENCODERS}


@pytest.fixture(scope="module")
def panoramas() -> np.ndarray:
    """[3, 384, 384, 3] uint8: panoramas of camera-like scenes (by the definition), the encoders' input."""
    frames = []
    for frame in range(3):
        images = {camera: scene_jpeg(10 * frame + k, 243, 270) for k, camera in enumerate(PANORAMA_CAMERAS)}
        frames.append(reference_panorama(images))
    return np.stack(frames)


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_tiny_checkpoint_loads_by_directory(name, checkpoints, panoramas):
    encoder = load_encoder(name, str(checkpoints[name]))
    embeddings = encoder.encode(panoramas)
    assert embeddings.shape == (len(panoramas), encoder.dim) and embeddings.dtype == np.float32
    assert np.isfinite(embeddings).all()
    assert not np.allclose(embeddings[0], embeddings[1])  # the input reaches the output
    metadata = json.loads(json.dumps(encoder.metadata))  # JSON-able
    assert metadata["encoder"] == name and metadata["dimension"] == encoder.dim
    assert metadata["pretrained"] is False and metadata["dtype"] == "float32"
    assert metadata["revision"] is None


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_embeddings_are_reproducible(name, checkpoints, panoramas, tmp_path):
    first = load_encoder(name, str(checkpoints[name]))
    again = load_encoder(name, str(checkpoints[name]))
    rebuilt = load_encoder(name, str(save_random_checkpoint(name, tmp_path / name)))  # same seed, new build
    expected = first.encode(panoramas)
    np.testing.assert_array_equal(again.encode(panoramas), expected)
    np.testing.assert_array_equal(rebuilt.encode(panoramas), expected)
    assert first.identity == again.identity == rebuilt.identity
    other_seed = load_encoder(name, str(save_random_checkpoint(name, tmp_path / "other", seed=1)))
    assert other_seed.identity != first.identity


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_models_are_frozen(name, checkpoints):
    encoder = load_encoder(name, str(checkpoints[name]))
    assert not encoder.model.training
    assert not any(parameter.requires_grad for parameter in encoder.model.parameters())


@pytest.mark.parametrize("name", HF_ENCODERS)
@pytest.mark.parametrize("size", [PANORAMA_SIZE, 200])  # 200: every model upsamples
def test_preprocessing_matches_the_hugging_face_processor(name, size, checkpoints, panoramas):
    images = np.stack([cv2.resize(p, (size, size), interpolation=cv2.INTER_AREA) for p in panoramas])
    encoder = load_encoder(name, str(checkpoints[name]))
    processor = AutoImageProcessor.from_pretrained(checkpoints[name], backend="pil")
    expected = processor(images=list(images), return_tensors="pt")["pixel_values"]  # [B, 3, H, W]
    ours = encoder.preprocessing(torch.from_numpy(images))
    assert ours.shape == expected.shape and ours.dtype == torch.float32
    # In grey levels: PIL resamples in fixed point, so a value can land one level off after rounding.
    std = torch.tensor(processor.image_std).view(1, 3, 1, 1)
    levels = (ours - expected).abs() * std / processor.rescale_factor
    assert levels.max() <= 1 + 1e-3
    assert (levels > 0.5).float().mean() < 0.01


@pytest.mark.parametrize("name", ["clip", "dino"])  # the two that resize the panorama
def test_the_float_resize_a_gpu_runs_is_the_cpus_uint8_resize_to_one_grey_level(name, checkpoints, panoramas):
    preprocessing = load_encoder(name, str(checkpoints[name])).preprocessing
    x = torch.from_numpy(panoramas).permute(0, 3, 1, 2)
    height, width = preprocessing.resized_shape(x.shape[2], x.shape[3])
    uint8 = preprocessing.uint8_resize(x, height, width)
    floats = preprocessing.float_resize(x.float(), height, width)
    assert floats.shape == uint8.shape == (len(panoramas), 3, height, width) and (height, width) != x.shape[2:]
    assert (floats - uint8).abs().max() <= 1 and (floats != uint8).float().mean() < 0.01


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_tiny_through_backbones_dir_is_the_directory_loaded_explicitly(name, panoramas, tmp_path):
    through_spec = load_encoder(name, TINY, backbones_dir=tmp_path)
    directory = tmp_path / f"{name}-{TINY}"
    assert {"config.json", "model.safetensors", "preprocessor_config.json", RANDOM_INIT_FILE} <= {
        path.name for path in directory.iterdir()}
    explicit = load_encoder(name, str(directory))
    np.testing.assert_array_equal(through_spec.encode(panoramas), explicit.encode(panoramas))
    assert through_spec.identity == explicit.identity
    assert through_spec.metadata["checkpoint"] == TINY and through_spec.metadata["pretrained"] is False
    assert load_encoder(name, TINY, backbones_dir=tmp_path).identity == explicit.identity  # reused


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_missing_weights_say_how_to_get_them(name, tmp_path):
    with pytest.raises(UsageError) as caught:
        load_encoder(name, "mtrvp-tests/not-a-cached-model")
    message = str(caught.value)
    assert "\n" not in message
    assert "hf download mtrvp-tests/not-a-cached-model" in message and f"'{TINY}'" in message
    with pytest.raises(UsageError, match="does not load"):
        load_encoder(name, str(tmp_path))  # a directory without a checkpoint


def test_default_checkpoints_are_the_papers():
    assert DEFAULT_CHECKPOINTS == {"vit": "google/vit-base-patch16-384", "clip": "openai/clip-vit-base-patch32",
                                   "dino": "facebook/dinov2-base"}
    with pytest.raises(UsageError, match="vit-base-patch16-384"):
        load_encoder("vit")  # not cached here


def test_vit_classification_checkpoint_gets_a_seeded_pooler(tmp_path, panoramas):
    # Like google/vit-base-patch16-384: a ViTForImageClassification, whose ViT has no pooler.
    config = ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                       image_size=384, patch_size=16)
    ViTForImageClassification(config).save_pretrained(tmp_path)
    (tmp_path / "preprocessor_config.json").write_text(json.dumps(
        {"do_resize": True, "size": 384, "resample": 2, "do_normalize": True, "image_mean": [0.5] * 3,
         "image_std": [0.5] * 3}))
    with pytest.warns(UserWarning, match="no ViT pooler weights"):
        first = load_encoder("vit", str(tmp_path))
    with pytest.warns(UserWarning):
        again = load_encoder("vit", str(tmp_path))
    np.testing.assert_array_equal(first.encode(panoramas), again.encode(panoramas))
    assert first.metadata["pretrained"] is True and first.metadata["pooler_pretrained"] is False


def test_a_checkpoint_of_another_architecture_is_refused(checkpoints):
    with pytest.raises(UsageError, match="is not a vit checkpoint"):
        load_encoder("vit", str(checkpoints["clip"]))


def test_thumbnail_by_hand():
    # A 4x4 panorama, grid 2: red block means 10, 20 / 30, 40 (from varied pixels), green 0, blue 50.
    red = np.array([[8, 12, 20, 20], [9, 11, 18, 22], [30, 30, 40, 40], [30, 30, 40, 40]])
    panorama = np.stack([red, np.zeros_like(red), np.full_like(red, 50)], axis=-1).astype(np.uint8)
    means = np.array([10, 0, 50, 20, 0, 50, 30, 0, 50, 40, 0, 50], dtype=np.float64)  # row-major, RGB last
    expected = (means - 25.0) / np.sqrt(np.mean((means - 25.0) ** 2))
    encoder = load_encoder("thumbnail", "2")
    np.testing.assert_allclose(encoder.encode(panorama[None])[0], expected, rtol=1e-6)
    assert encoder.dim == 12


def test_thumbnail_uniform_and_blank_give_zeros():
    encoder = load_encoder("thumbnail")
    assert encoder.dim == THUMBNAIL_GRID ** 2 * 3 == 768
    grey = np.full((1, 64, 64, 3), 128, dtype=np.uint8)
    np.testing.assert_array_equal(encoder.encode(grey), np.zeros((1, 768), dtype=np.float32))
    blank = encoder.blank_embedding()
    assert blank.shape == (768,) and blank.dtype == np.float32 and not blank.any()
    assert ThumbnailEncoder(8).identity != encoder.identity == ThumbnailEncoder().identity


@pytest.mark.parametrize("name", HF_ENCODERS)
def test_blank_embedding_is_the_black_panoramas(name, checkpoints, panoramas):
    encoder = load_encoder(name, str(checkpoints[name]))
    blank = encoder.blank_embedding()
    assert blank.shape == (encoder.dim,) and blank.dtype == np.float32
    black = np.zeros((1, PANORAMA_SIZE, PANORAMA_SIZE, 3), dtype=np.uint8)
    np.testing.assert_allclose(encoder.encode(np.concatenate([black, panoramas[:1]]))[0], blank, atol=1e-5)
    assert not np.allclose(blank, encoder.encode(panoramas[:1])[0])


def test_usage_errors():
    with pytest.raises(UsageError, match="unknown encoder"):
        load_encoder("resnet")
    with pytest.raises(UsageError, match="backbones_dir"):
        load_encoder("dino", TINY)
    with pytest.raises(UsageError, match="grid"):
        load_encoder("thumbnail", "big")
    with pytest.raises(UsageError, match="uint8 RGB panoramas"):
        load_encoder("thumbnail").encode(np.zeros((2, 8, 8, 3), dtype=np.float32))
