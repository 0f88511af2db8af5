"""JPEGs for tests: solid colours, and camera-like scenes with every scale of detail."""

from __future__ import annotations

import cv2
import numpy as np


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buffer.tobytes()


def solid_jpeg(colour, width: int, height: int) -> bytes:
    return encode_jpeg(np.full((height, width, 3), colour, dtype=np.uint8))


def scene_jpeg(seed: int, width: int, height: int) -> bytes:
    """A camera-like picture: smooth shading, hard-edged blocks and fine noise, so that every scale
    of detail is present (a flat test image would hide resampling errors)."""
    rng = np.random.default_rng(seed)
    image = cv2.resize(rng.uniform(40, 220, (6, 5, 3)).astype(np.float32), (width, height),
                       interpolation=cv2.INTER_CUBIC)
    for _ in range(12):
        x, y = rng.integers(0, width), rng.integers(0, height)
        image[y:y + rng.integers(4, height // 3), x:x + rng.integers(2, width // 4)] = rng.uniform(0, 255, 3)
    image += rng.normal(0, 8, image.shape)
    return encode_jpeg(np.clip(image, 0, 255).astype(np.uint8))
