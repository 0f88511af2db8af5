"""A checkpoint's image preprocessing, applied in torch, and the panoramas it takes.

Each model sees the panorama through its own checkpoint's preprocessing (resize, center crop,
rescale, normalise), read from the checkpoint's image processor and applied here in torch, batched
on the device: on a GPU the model takes a few milliseconds a frame, less than the processors' PIL
path on a CPU core. The resize runs as PIL does, horizontal pass then vertical, each rounded to
uint8, which reproduces the PIL processor to one grey level: on a CPU by torch's uint8 kernel (a
port of Pillow-SIMD's), elsewhere by two float passes, each rounded.

The encoders take uint8 RGB panoramas [B, S, S, 3] (`check_panoramas`), copied to the device once
per batch for every encoder (`upload`).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
import torch.nn.functional as F
from transformers.image_utils import PILImageResampling

from common.errors import UsageError

_RESAMPLE_MODES = {PILImageResampling.BILINEAR: "bilinear", PILImageResampling.BICUBIC: "bicubic"}


def check_panoramas(panoramas: np.ndarray) -> None:
    """Refuse anything but uint8 RGB panoramas [B, S, S, 3], in one line saying what came instead."""
    if not (isinstance(panoramas, np.ndarray) and panoramas.dtype == np.uint8 and panoramas.ndim == 4
            and panoramas.shape[3] == 3 and panoramas.shape[1] == panoramas.shape[2]):
        shape = getattr(panoramas, "shape", None)
        raise UsageError(f"encoders take uint8 RGB panoramas [B, S, S, 3], got {type(panoramas).__name__} "
                         f"{getattr(panoramas, 'dtype', '')} {shape}")


@dataclasses.dataclass(frozen=True)
class Preprocessing:
    """A checkpoint's image preprocessing, as its image processor defines it, applied in torch.

    resize: {"height": h, "width": w} or {"shortest_edge": s}, or None for no resize.
    crop: (height, width) of the center crop after the resize, or None.
    """

    resize: dict | None
    resample: str | None
    crop: tuple[int, int] | None
    rescale: float | None
    mean: tuple[float, ...] | None
    std: tuple[float, ...] | None

    @classmethod
    def from_processor(cls, processor, source: str) -> "Preprocessing":
        resize = None
        if processor.do_resize:
            size = processor.size
            if size.height and size.width:
                resize = {"height": size.height, "width": size.width}
            elif size.shortest_edge and not size.longest_edge:
                resize = {"shortest_edge": size.shortest_edge}
            else:
                raise UsageError(f"{source}: image processor size {size} is not supported")
        resample = _RESAMPLE_MODES.get(processor.resample)
        if resize is not None and resample is None:
            raise UsageError(f"{source}: image processor resample {processor.resample} is not supported "
                             f"(only bilinear and bicubic)")
        crop = (processor.crop_size.height, processor.crop_size.width) if processor.do_center_crop else None
        return cls(resize=resize, resample=resample if resize is not None else None, crop=crop,
                   rescale=processor.rescale_factor if processor.do_rescale else None,
                   mean=tuple(processor.image_mean) if processor.do_normalize else None,
                   std=tuple(processor.image_std) if processor.do_normalize else None)

    def describe(self) -> dict:
        """The JSON-able form that goes into an encoder's metadata."""
        return {"size": self.resize, "crop": list(self.crop) if self.crop else None,
                "rescale": self.rescale, "mean": list(self.mean) if self.mean else None,
                "std": list(self.std) if self.std else None, "resample": self.resample}

    def resized_shape(self, height: int, width: int) -> tuple[int, int]:
        """(height, width) after the resize, by the Hugging Face processors' rule."""
        if self.resize is None:
            return height, width
        if "shortest_edge" in self.resize:
            short, long = sorted((height, width))
            edge = self.resize["shortest_edge"]
            scaled = int(edge * long / short)  # truncated, as the processors do
            return (edge, scaled) if height <= width else (scaled, edge)
        return self.resize["height"], self.resize["width"]

    def uint8_resize(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """uint8 [B, 3, S, S] on the CPU -> float32 [B, 3, height, width]: torch's uint8 kernel (a
        port of Pillow-SIMD's, CPU only) does PIL's two rounded passes, many times faster than
        `float_resize` (`python -m bench.encoders` measures both)."""
        return F.interpolate(x, size=(height, width), mode=self.resample, antialias=True).float()

    def float_resize(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """float32 [B, 3, S, S] 0..255 -> [B, 3, height, width]: PIL's resize in float, a horizontal
        pass, then a vertical one, each rounded to uint8 as PIL rounds them."""
        if width != x.shape[3]:
            x = F.interpolate(x, size=(x.shape[2], width), mode=self.resample, antialias=True)
            x = x.clamp_(0, 255).round_()
        if height != x.shape[2]:
            x = F.interpolate(x, size=(height, width), mode=self.resample, antialias=True)
            x = x.clamp_(0, 255).round_()
        return x

    def __call__(self, panoramas: torch.Tensor) -> torch.Tensor:
        """uint8 [B, S, S, 3] on the device -> float32 pixel values [B, 3, H, W]."""
        x = panoramas.permute(0, 3, 1, 2)  # [B, 3, S, S] uint8, channels last in memory
        height, width = self.resized_shape(x.shape[2], x.shape[3])
        if (height, width) == (x.shape[2], x.shape[3]):
            x = x.float()
        elif x.device.type == "cpu":
            x = self.uint8_resize(x, height, width)
        else:
            x = self.float_resize(x.float(), height, width)
        if self.crop is not None:
            crop_height, crop_width = self.crop
            if crop_height > height or crop_width > width:
                raise UsageError(f"center crop {self.crop} is larger than the resized panorama {(height, width)}")
            top, left = (height - crop_height) // 2, (width - crop_width) // 2
            x = x[:, :, top:top + crop_height, left:left + crop_width]  # [B, 3, crop_h, crop_w]
        if self.rescale is not None:
            x = x * self.rescale
        if self.mean is not None:
            x = (x - _per_channel(self.mean, x.device)) / _per_channel(self.std, x.device)
        return x.contiguous()


@functools.cache
def _per_channel(values: tuple[float, ...], device: torch.device) -> torch.Tensor:
    """[1, C, 1, 1] on the device, made once: a fresh host-to-device copy on every batch would
    wait for the GPU to finish all the work queued before it."""
    return torch.tensor(values).view(1, -1, 1, 1).to(device)


def upload(panoramas: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 RGB panoramas [B, S, S, 3] -> the same on `device`.

    On CUDA in one copy from pinned memory that the host does not wait for (the kernels that read
    the batch queue behind it), so that every encoder of a batch shares one transfer.
    """
    if device.type != "cuda":
        return torch.from_numpy(panoramas)
    pinned = torch.empty(panoramas.shape, dtype=torch.uint8, pin_memory=True)
    pinned.numpy()[...] = panoramas
    return pinned.to(device, non_blocking=True)
