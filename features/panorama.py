"""From camera JPEGs to the planner's view: the front panorama, and the side one.

The panorama is, by definition, FRONT_LEFT | FRONT | FRONT_RIGHT decoded at full resolution, stitched
left to right and area-resized to a square (`reference_panorama`). `front_panorama` computes nearly
the same picture at a fraction of the cost. `side_panorama` is SIDE_LEFT | SIDE_RIGHT made the same
way (`stitched_panorama`, of any cameras), each side camera into its half of the square: what
`preprocess --side-cameras` gives the encoders.

A WOD-E2E camera is 972x1079 and its third of a 384 panorama is 128x384, so libjpeg-turbo (through
simplejpeg) decodes each camera at the smallest power-of-two DCT scale that keeps at least those 128
columns (1/4 there: 243x270, the entropy decoding being most of what is left; the same for a side
camera's 192 columns), and two cheap resizes put it into its columns: a cubic one to twice the
columns and the panorama's rows, then an exact 2:1 linear one, which averages each pair of columns,
the box filter of the definition's area resize. OpenCV's INTER_AREA would cost more here and do
worse: when one axis shrinks and the other grows it degrades to a near-nearest filter. The 270 rows
carry less vertical detail than the 384 of the panorama; against the definition that costs a few dB,
and the benchmark measures it on photographs (bench/panorama.py), on which synthetic renders, being
smoother, would flatter any resampling.

Single-threaded: simplejpeg decodes on the calling thread, but cv2.resize uses OpenCV's thread pool;
a worker process should call `cv2.setNumThreads(1)` so that workers do not oversubscribe the cores.
"""

from __future__ import annotations

import math
from typing import Mapping

import cv2
import numpy as np
import simplejpeg

from common.errors import BadInput, UsageError
from wod_e2e.schema import PANORAMA_CAMERAS, SIDE_PANORAMA_CAMERAS, CameraName

PANORAMA_SIZE = 384  # the paper's ViT input: google/vit-base-patch16-384
MISSING_CAMERA = "missing camera"
BAD_IMAGE = "bad image"
_DCT_REDUCTIONS = (8, 4, 2)  # reduced scales libjpeg-turbo decodes with a SIMD inverse DCT


def _field(camera: int) -> str:
    return f"images[{CameraName(camera).name}]"


def _jpeg_size(jpeg, camera: int) -> tuple[int, int]:
    """(width, height) from the JPEG header, without decoding."""
    try:
        height, width, _, _ = simplejpeg.decode_jpeg_header(jpeg)
    except ValueError as error:
        raise BadInput(BAD_IMAGE, f"JPEG header does not parse ({error})", field=_field(camera)) from None
    return width, height


def _dct_reduction(width: int, height: int, min_width: int, min_height: int) -> int:
    """The largest of 8, 4, 2 that keeps the reduced image at least min_width x min_height, else 1."""
    for reduction in _DCT_REDUCTIONS:
        if math.ceil(width / reduction) >= min_width and math.ceil(height / reduction) >= min_height:
            return reduction
    return 1


def decode_camera(jpeg, camera: int, min_width: int = 0, min_height: int = 0) -> np.ndarray:
    """Decode one camera JPEG (bytes or memoryview) to (height, width, 3) uint8 RGB.

    The JPEG is decoded at the largest power-of-two reduction (1/8, 1/4, 1/2, else full size) that
    keeps the image at least `min_width` x `min_height`: libjpeg-turbo offers every n/8 scale, but
    only those have a SIMD inverse DCT. Raises `BadInput` naming the camera if the JPEG does not
    decode.
    """
    width, height = _jpeg_size(jpeg, camera)
    reduction = _dct_reduction(width, height, min_width, min_height)
    try:
        # simplejpeg picks the smallest n/8 scale at least this large: exactly 1/reduction, because
        # libjpeg-turbo rounds scaled sizes up.
        return simplejpeg.decode_jpeg(jpeg, colorspace="RGB", min_width=math.ceil(width / reduction),
                                      min_height=math.ceil(height / reduction))
    except ValueError as error:
        raise BadInput(BAD_IMAGE, f"JPEG does not decode ({error})", field=_field(camera)) from None


def _panorama_jpegs(images: Mapping[int, bytes], cameras: tuple[int, ...], size: int) -> list:
    """The JPEGs of `cameras`, left to right; raises on a missing camera or a bad size."""
    if size < len(cameras):
        raise UsageError(f"panorama size {size} is smaller than its {len(cameras)} cameras")
    missing = [CameraName(camera).name for camera in cameras if camera not in images]
    if missing:
        raise BadInput(MISSING_CAMERA, f"no image for {', '.join(missing)}", field=f"images[{missing[0]}]")
    return [images[camera] for camera in cameras]


def _column_edges(widths: list[int], size: int) -> list[int]:
    """Where each camera starts and ends in the panorama's columns: the stitched strip's
    proportions (a third each of the front panorama for WOD-E2E's equal cameras, a half each of the
    side one), rounded to whole columns."""
    total = sum(widths)
    return [round(size * sum(widths[:k]) / total) for k in range(len(widths) + 1)]


def front_panorama(images: Mapping[int, bytes], size: int = PANORAMA_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB: FRONT_LEFT | FRONT | FRONT_RIGHT, resized to a square."""
    return stitched_panorama(images, PANORAMA_CAMERAS, size)


def side_panorama(images: Mapping[int, bytes], size: int = PANORAMA_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB: SIDE_LEFT | SIDE_RIGHT, resized to a square as the front one is."""
    return stitched_panorama(images, SIDE_PANORAMA_CAMERAS, size)


def stitched_panorama(images: Mapping[int, bytes], cameras: tuple[int, ...], size: int = PANORAMA_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB: `cameras` left to right, resized to a square.

    `images` maps camera id -> JPEG (bytes or memoryview). Each camera is decoded at a reduced DCT
    scale and resized into its own columns: with cameras of equal height, the picture of the resize
    of the stitched strip (`reference_panorama`) without ever building the full-resolution strip.
    """
    jpegs = _panorama_jpegs(images, cameras, size)
    widths = [_jpeg_size(jpeg, camera)[0] for jpeg, camera in zip(jpegs, cameras)]
    edges = _column_edges(widths, size)
    panorama = np.empty((size, size, 3), dtype=np.uint8)
    for k, (jpeg, camera) in enumerate(zip(jpegs, cameras)):
        left, right = edges[k], edges[k + 1]
        columns = right - left
        image = decode_camera(jpeg, camera, min_width=columns)  # (h, w, 3), w >= columns
        doubled = cv2.resize(image, (2 * columns, size), interpolation=cv2.INTER_CUBIC)  # (size, 2 columns, 3)
        # At exactly 2:1 a linear resize samples between each pair of columns: their mean.
        panorama[:, left:right] = cv2.resize(doubled, (columns, size), interpolation=cv2.INTER_LINEAR)
    return panorama


def reference_panorama(images: Mapping[int, bytes], size: int = PANORAMA_SIZE,
                       cameras: tuple[int, ...] = PANORAMA_CAMERAS) -> np.ndarray:
    """(size, size, 3) uint8 RGB by the definition, the naive way: every camera decoded at full
    resolution with OpenCV, stitched into one strip (cameras of equal height), one area resize.

    `stitched_panorama` is measured against this in the tests and the benchmark; it is too slow for
    stage 1 (OpenCV's full-size decode, and the resize of the 2916x1079 strip).
    """
    jpegs = _panorama_jpegs(images, cameras, size)
    decoded = []
    for jpeg, camera in zip(jpegs, cameras):
        buffer = np.frombuffer(jpeg, dtype=np.uint8)
        image = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None  # (h, w, 3) BGR
        if image is None:
            raise BadInput(BAD_IMAGE, "JPEG does not decode", field=_field(camera))
        decoded.append(image)
    strip = np.concatenate(decoded, axis=1)  # (h, sum of widths, 3)
    return cv2.cvtColor(cv2.resize(strip, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
