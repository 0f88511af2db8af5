"""Camera-sized stand-ins for real WOD-E2E frames, made of photographs.

How faithful a panorama is must be judged on photographic content: synthetic renders are smoother
than photographs and flatter every resampling method. The real frames are not here, so each camera
is a mosaic of native-resolution crops of sample photographs, JPEG-encoded at the quality that brings
it to a real camera's ~330 KB: matplotlib's grace_hopper.jpg (matplotlib is a dependency) and, with
the `bench` extra (`pip install -e '.[bench]'`), the colour sample photographs that scikit-image and
scikit-learn ship inside their wheels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import simplejpeg
from matplotlib import cbook

from wod_e2e.schema import CAMERA_SIZES, PANORAMA_CAMERAS

REAL_CAMERA_KB = 330  # a real WOD-E2E front camera JPEG (WOD-E2E.md)
MOSAIC_ROWS = 4  # rows of crops in a camera: 270 pixels each, lower than every sample photograph


def sample_photographs() -> dict[str, np.ndarray]:
    """name -> (h, w, 3) uint8 RGB, every colour sample photograph that is installed."""
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        photographs = {"grace_hopper": simplejpeg.decode_jpeg(f.read(), "RGB")}
    try:
        from skimage import data
    except ImportError:
        pass
    else:
        left, right, _ = data.stereo_motorcycle()
        photographs |= {"astronaut": data.astronaut(), "chelsea": data.chelsea(), "coffee": data.coffee(),
                        "rocket": data.rocket(), "motorcycle_left": left, "motorcycle_right": right}
    try:
        from sklearn.datasets import load_sample_images
    except ImportError:
        pass
    else:
        samples = load_sample_images()
        photographs |= {Path(name).stem: image for name, image in zip(samples.filenames, samples.images, strict=True)}
    return photographs


def mosaic(photographs: list[np.ndarray], width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """(height, width, 3) uint8: rows of crops of randomly chosen photographs at their own
    resolution, each crop as wide as its photograph or the rest of the row allows."""
    image = np.empty((height, width, 3), dtype=np.uint8)
    rows = [round(height * k / MOSAIC_ROWS) for k in range(MOSAIC_ROWS + 1)]
    for top, bottom in zip(rows, rows[1:]):
        left = 0
        while left < width:
            photo = photographs[rng.integers(len(photographs))]
            crop_width = min(photo.shape[1], width - left)
            y = rng.integers(photo.shape[0] - (bottom - top) + 1)
            x = rng.integers(photo.shape[1] - crop_width + 1)
            image[top:bottom, left:left + crop_width] = photo[y:y + bottom - top, x:x + crop_width]
            left += crop_width
    return image


def encode_at_size(rgb: np.ndarray, kilobytes: float = REAL_CAMERA_KB) -> bytes:
    """The JPEG (OpenCV's 4:2:0, like the generator's) of the highest quality within `kilobytes`."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    encode = lambda quality: cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
    low, high = 1, 100  # bisect on the largest quality whose file fits
    while low < high:
        quality = (low + high + 1) // 2
        low, high = (quality, high) if len(encode(quality)) <= kilobytes * 1e3 else (low, quality - 1)
    return encode(low)


def photographic_frames(count: int, seed: int = 0) -> tuple[list[dict[int, bytes]], list[str]]:
    """`count` frames' panorama cameras (camera id -> JPEG at the real camera size), and the names
    of the photographs they are made of."""
    photographs = sample_photographs()
    rng = np.random.default_rng(seed)
    frames = [{camera: encode_at_size(mosaic(list(photographs.values()), *CAMERA_SIZES[camera], rng))
               for camera in PANORAMA_CAMERAS} for _ in range(count)]
    return frames, sorted(photographs)
