"""From camera JPEGs to the planner's view: the front panorama.

FRONT_LEFT, FRONT and FRONT_RIGHT side by side, left to right, resized to a square with area
interpolation. The three cameras have the same size in WOD-E2E; a smaller panorama than the cameras
lets the JPEG decoder skip most of its work by decoding at a reduced DCT scale (1/2, 1/4, 1/8),
which is chosen only where the reduced image is still at least as large as the target.
"""

from __future__ import annotations

from typing import Mapping

import cv2
import numpy as np

from pipeline.e2ed import PANORAMA_CAMERAS, CameraName
from pipeline.errors import BadInput

PANORAMA_SIZE = 384  # the paper's ViT input: google/vit-base-patch16-384
MISSING_CAMERA = "missing camera"
BAD_IMAGE = "bad image"

_REDUCED_READS = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                  (2, cv2.IMREAD_REDUCED_COLOR_2), (1, cv2.IMREAD_COLOR))


def _jpeg_size(jpeg: np.ndarray) -> tuple[int, int] | None:
    """(width, height) from the JPEG's start-of-frame marker, without decoding."""
    data = jpeg.tobytes() if jpeg.size < 4096 else jpeg[:65536].tobytes()
    pos = 2
    while pos + 9 < len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(data[pos + 5:pos + 7], "big")
            width = int.from_bytes(data[pos + 7:pos + 9], "big")
            return width, height
        pos += 2 + length
    return None


def decode_camera(jpeg, camera: int, min_width: int = 0, min_height: int = 0) -> np.ndarray:
    """Decode one camera JPEG to BGR, at the smallest DCT scale that keeps the image at least
    `min_width` x `min_height`. Raises `BadInput` if it does not decode."""
    buffer = np.frombuffer(jpeg, dtype=np.uint8)
    size = _jpeg_size(buffer)
    flag = cv2.IMREAD_COLOR
    if size is not None:
        for factor, reduced_flag in _REDUCED_READS:
            if size[0] // factor >= min_width and size[1] // factor >= min_height:
                flag = reduced_flag
                break
    image = cv2.imdecode(buffer, flag) if buffer.size else None
    if image is None:
        raise BadInput(BAD_IMAGE, "JPEG does not decode", field=f"images[{CameraName(camera).name}]")
    return image


def front_panorama(images: Mapping[int, bytes], size: int = PANORAMA_SIZE) -> np.ndarray:
    """(size, size, 3) uint8 RGB: FRONT_LEFT | FRONT | FRONT_RIGHT, area-resized.

    Each camera is resized to `size/3` of the width before stitching: with equal camera sizes that is
    the same as resizing the stitched strip, without building the full-resolution strip.
    """
    missing = [CameraName(c).name for c in PANORAMA_CAMERAS if c not in images]
    if missing:
        raise BadInput(MISSING_CAMERA, f"no image for {', '.join(missing)}",
                       field=f"images[{missing[0]}]")
    # Column boundaries of each camera in the output; the remainder goes to the last camera.
    edges = [round(size * k / len(PANORAMA_CAMERAS)) for k in range(len(PANORAMA_CAMERAS) + 1)]
    parts = []
    for k, camera in enumerate(PANORAMA_CAMERAS):
        width = edges[k + 1] - edges[k]
        image = decode_camera(images[camera], camera, width, size)
        parts.append(cv2.resize(image, (width, size), interpolation=cv2.INTER_AREA))
    panorama = np.concatenate(parts, axis=1)
    return cv2.cvtColor(panorama, cv2.COLOR_BGR2RGB)
