from __future__ import annotations

import cv2
import numpy as np
import pytest
from matplotlib import cbook

from bench.photographs import encode_at_size, mosaic
from common.errors import BadInput, UsageError
from features.panorama import (
    BAD_IMAGE,
    MISSING_CAMERA,
    PANORAMA_SIZE,
    decode_camera,
    front_panorama,
    reference_panorama,
    side_panorama,
)
from tests.support.images import scene_jpeg, solid_jpeg
from wod_e2e.schema import CAMERA_SIZES, PANORAMA_CAMERAS, SIDE_PANORAMA_CAMERAS, CameraName

# FRONT_LEFT red, FRONT green, FRONT_RIGHT blue (RGB): a swapped camera or channel order shows.
SOLID_COLOURS = {CameraName.FRONT_LEFT: (200, 30, 30), CameraName.FRONT: (30, 200, 30),
                 CameraName.FRONT_RIGHT: (30, 30, 200)}
JPEG_TOLERANCE = 4  # a solid colour survives JPEG within a few levels


def solid_cameras(width: int = 60, height: int = 90) -> dict[int, bytes]:
    return {camera: solid_jpeg(colour, width, height) for camera, colour in SOLID_COLOURS.items()}


def test_cameras_fill_their_thirds_left_to_right():
    panorama = front_panorama(solid_cameras(), size=48)
    assert panorama.shape == (48, 48, 3) and panorama.dtype == np.uint8
    # As the car sees the road: FRONT_LEFT on the left, FRONT in the middle, FRONT_RIGHT on the right.
    for third, (camera, colour) in zip(np.split(panorama.astype(int), 3, axis=1),
                                       [("FRONT_LEFT", (200, 30, 30)), ("FRONT", (30, 200, 30)),
                                        ("FRONT_RIGHT", (30, 30, 200))], strict=True):
        assert np.abs(third - colour).max() <= JPEG_TOLERANCE, camera


def test_default_size_and_extra_cameras_ignored():
    images = solid_cameras()
    images[CameraName.REAR] = b"not even a JPEG: never decoded"
    assert front_panorama(images).shape == (PANORAMA_SIZE, PANORAMA_SIZE, 3)


def test_cameras_of_unequal_width_keep_the_strips_proportions():
    images = solid_cameras()
    images[CameraName.FRONT_LEFT] = solid_jpeg(SOLID_COLOURS[CameraName.FRONT_LEFT], 120, 90)
    panorama = front_panorama(images, size=40).astype(int)  # widths 120 | 60 | 60 -> 20 | 10 | 10 columns
    assert np.abs(panorama[:, :20] - SOLID_COLOURS[CameraName.FRONT_LEFT]).max() <= JPEG_TOLERANCE
    assert np.abs(panorama[:, 20:30] - SOLID_COLOURS[CameraName.FRONT]).max() <= JPEG_TOLERANCE
    assert np.abs(panorama[:, 30:] - SOLID_COLOURS[CameraName.FRONT_RIGHT]).max() <= JPEG_TOLERANCE


def test_memoryviews_decode_like_bytes():
    images = solid_cameras()
    views = {camera: memoryview(jpeg) for camera, jpeg in images.items()}
    np.testing.assert_array_equal(front_panorama(views, size=24), front_panorama(images, size=24))


@pytest.mark.parametrize("camera_size, panorama_size, min_db", [
    ((243, 270), 96, 30.0), ((486, 540), 192, 30.0),
    # Cameras smaller than the panorama: the definition's area filter upsamples near-nearest,
    # front_panorama cubic, so the two pictures differ more where there is no detail to lose.
    ((100, 70), 96, 25.0)])
def test_matches_the_full_resolution_definition(camera_size, panorama_size, min_db):
    images = {camera: scene_jpeg(seed, *camera_size) for seed, camera in enumerate(PANORAMA_CAMERAS)}
    fast, reference = front_panorama(images, panorama_size), reference_panorama(images, panorama_size)
    assert fast.shape == reference.shape == (panorama_size, panorama_size, 3)
    assert cv2.PSNR(fast, reference) >= min_db


def test_matches_the_definition_on_camera_sized_photographs():
    # The project's quality target (30 dB) on the content it is judged on: real-sized cameras of
    # about 330 KB made of crops of a photograph (synthetic scenes are smoother and flatter it).
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        photograph = cv2.cvtColor(cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR),
                                  cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    images = {camera: encode_at_size(mosaic([photograph], *CAMERA_SIZES[camera], rng))
              for camera in PANORAMA_CAMERAS}
    assert cv2.PSNR(front_panorama(images), reference_panorama(images)) >= 30.0


def test_decode_uses_the_smallest_dct_scale_that_is_large_enough():
    jpeg = solid_jpeg((90, 90, 90), 400, 480)
    assert decode_camera(jpeg, CameraName.FRONT).shape == (60, 50, 3)  # no minimum: 1/8
    assert decode_camera(jpeg, CameraName.FRONT, min_width=100, min_height=100).shape == (120, 100, 3)  # 1/4
    assert decode_camera(jpeg, CameraName.FRONT, min_width=10, min_height=200).shape == (240, 200, 3)  # 1/2
    assert decode_camera(jpeg, CameraName.FRONT, min_height=130).shape == (240, 200, 3)  # 1/2, not 3/8
    assert decode_camera(jpeg, CameraName.FRONT, min_height=1000).shape == (480, 400, 3)  # never upsampled


def test_missing_camera_names_it():
    images = solid_cameras()
    del images[CameraName.FRONT_RIGHT]
    with pytest.raises(BadInput) as caught:
        front_panorama(images)
    assert caught.value.reason == MISSING_CAMERA
    assert caught.value.field == "images[FRONT_RIGHT]"
    assert "FRONT_RIGHT" in str(caught.value)


@pytest.mark.parametrize("broken", [b"", b"\xff\xd8\xff\xe0 garbage", "truncated"])
def test_broken_jpeg_names_the_camera(broken):
    images = solid_cameras()
    if broken == "truncated":
        # The header survives, the entropy-coded data ends early.
        broken = scene_jpeg(0, 64, 64)[:-400]
    images[CameraName.FRONT] = broken
    for panorama in (front_panorama, reference_panorama):
        with pytest.raises(BadInput) as caught:
            panorama(images, 48)
        assert caught.value.reason == BAD_IMAGE
        assert caught.value.field == "images[FRONT]"
        assert str(caught.value).startswith("field images[FRONT]: bad image")


def test_panorama_smaller_than_its_cameras_is_a_usage_error():
    with pytest.raises(UsageError):
        front_panorama(solid_cameras(), size=2)


# SIDE_LEFT yellow, SIDE_RIGHT cyan: a swapped camera shows.
SIDE_COLOURS = {CameraName.SIDE_LEFT: (200, 200, 30), CameraName.SIDE_RIGHT: (30, 200, 200)}


def test_side_cameras_fill_their_halves_left_to_right_and_stay_out_of_the_front_panorama():
    images = solid_cameras() | {camera: solid_jpeg(colour, 60, 90) for camera, colour in SIDE_COLOURS.items()}
    panorama = side_panorama(images, size=48)
    assert panorama.shape == (48, 48, 3) and panorama.dtype == np.uint8
    # As the car sees its sides from above, front up: SIDE_LEFT on the left, SIDE_RIGHT on the right.
    for half, (camera, colour) in zip(np.split(panorama.astype(int), 2, axis=1), SIDE_COLOURS.items(), strict=True):
        assert np.abs(half - colour).max() <= JPEG_TOLERANCE, camera.name
    np.testing.assert_array_equal(front_panorama(images, 48), front_panorama(solid_cameras(), 48))


def test_the_side_panorama_matches_its_full_resolution_definition():
    images = {camera: scene_jpeg(seed, 243, 270) for seed, camera in enumerate(SIDE_PANORAMA_CAMERAS)}
    fast, reference = side_panorama(images, 96), reference_panorama(images, 96, SIDE_PANORAMA_CAMERAS)
    assert fast.shape == reference.shape == (96, 96, 3)
    assert cv2.PSNR(fast, reference) >= 30.0


def test_a_frame_without_its_side_cameras_names_them():
    with pytest.raises(BadInput) as caught:
        side_panorama(solid_cameras())  # a front-only frame
    assert caught.value.reason == MISSING_CAMERA and caught.value.field == "images[SIDE_LEFT]"
    assert "no image for SIDE_LEFT, SIDE_RIGHT" in str(caught.value)
