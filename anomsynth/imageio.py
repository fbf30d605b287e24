"""Reading and writing images at the library boundary.

Every image inside the library is a float32 tensor in [0, 1]: ``(3, H, W)`` for one image,
``(B, 3, H, W)`` for a batch. This module is the one place that turns files (any mode PIL
reads: RGB, RGBA, grayscale, palette, 16-bit, CMYK) into that form, and back.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageOps, UnidentifiedImageError

from anomsynth.errors import AnomsynthError

MAX_PIXELS = 60_000_000  # larger images are refused before decoding (decompression bombs)
MIN_SIDE = 8  # smaller images carry no scene to edit


def parse_size(text: str) -> tuple[int, int]:
    """An image size ``'HxW'`` (e.g. ``'152x240'``) -> ``(H, W)``, or a one-line AnomsynthError."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise AnomsynthError(f"size must look like HxW (e.g. 152x240), got {text!r}") from None
    if h < 1 or w < 1:
        raise AnomsynthError(f"size must be positive, got {text!r}")
    return h, w


def pil_to_tensor(image: Image.Image, name: str = "image") -> torch.Tensor:
    """Convert a PIL image of any common mode to ``(3, H, W)`` float32 in [0, 1].

    Alpha is composited onto white; 16-bit and float grayscale are scaled by their range;
    EXIF orientation is applied.
    """
    if image.width * image.height > MAX_PIXELS:
        raise AnomsynthError(
            f"{name} is {image.width}x{image.height}, over the limit of {MAX_PIXELS:,} pixels"
        )
    if min(image.width, image.height) < MIN_SIDE:
        raise AnomsynthError(
            f"{name} is {image.width}x{image.height}; each side must be at least {MIN_SIDE} px"
        )
    image = ImageOps.exif_transpose(image)
    if image.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        array = np.asarray(image, dtype=np.float64)
        top = 65535.0 if image.mode.startswith("I;16") or array.max() > 255 else 255.0
        if image.mode == "F":
            top = max(float(array.max()), 1.0) if array.max() > 1.0 else 1.0
        gray = np.clip(array / top, 0.0, 1.0).astype(np.float32)
        rgb = np.repeat(gray[..., None], 3, axis=2)
    else:
        if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
            rgba = image.convert("RGBA")
            background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
            image = Image.alpha_composite(background, rgba)
        rgb = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).contiguous()


def load_image(source: str | Path | bytes | Image.Image | np.ndarray) -> torch.Tensor:
    """Load an image file (path, bytes, PIL image or HxWx{1,3,4} array) as ``(3, H, W)`` in [0, 1].

    Raises AnomsynthError with one line naming the problem for a missing file, a file that is not
    an image, a truncated image, or an image too small or too large.
    """
    if isinstance(source, Image.Image):
        return pil_to_tensor(source)
    if isinstance(source, np.ndarray):
        return array_to_tensor(source)
    if isinstance(source, bytes):
        name, stream = "image", io.BytesIO(source)
    else:
        path = Path(source)
        name = str(path)
        if not path.is_file():
            raise AnomsynthError(f"no such image file: {path}")
        stream = path
    try:
        with Image.open(stream) as image:
            image.load()
            return pil_to_tensor(image, name)
    except UnidentifiedImageError:
        raise AnomsynthError(f"{name} is not an image file PIL can read") from None
    except Image.DecompressionBombError:
        raise AnomsynthError(f"{name} is too large to decode safely") from None
    except (OSError, SyntaxError, ValueError) as error:
        if isinstance(error, AnomsynthError):
            raise
        raise AnomsynthError(f"{name} is damaged or truncated ({error})") from None


def array_to_tensor(array: np.ndarray) -> torch.Tensor:
    """``(H, W)``, ``(H, W, 1|3|4)`` uint8/uint16/float array -> ``(3, H, W)`` float32 in [0, 1]."""
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise AnomsynthError(f"image array must be HxW or HxWx(1|3|4), got shape {array.shape}")
    if array.dtype == np.uint8:
        values = array.astype(np.float32) / 255.0
    elif array.dtype == np.uint16:
        values = array.astype(np.float32) / 65535.0
    else:
        values = array.astype(np.float32)
        if not np.isfinite(values).all():
            raise AnomsynthError("image array contains NaN or inf")
        if values.max() > 1.0:
            values = values / 255.0
    if values.shape[2] == 4:
        alpha = values[..., 3:4]
        values = values[..., :3] * alpha + (1.0 - alpha)
    if values.shape[2] == 1:
        values = np.repeat(values, 3, axis=2)
    if min(values.shape[:2]) < MIN_SIDE:
        raise AnomsynthError(
            f"image is {values.shape[1]}x{values.shape[0]}; each side must be at least {MIN_SIDE} px"
        )
    tensor = torch.from_numpy(np.ascontiguousarray(np.clip(values, 0.0, 1.0)))
    return tensor.permute(2, 0, 1).contiguous()


def tensor_to_uint8(image: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` in [0, 1] -> ``(H, W, 3)`` uint8 (rounded, clipped)."""
    if image.ndim != 3 or image.shape[0] != 3:
        raise ValueError(f"expected a (3, H, W) image, got {tuple(image.shape)}")
    array = image.detach().float().clamp(0, 1).mul(255).round().to(torch.uint8)
    return array.permute(1, 2, 0).cpu().numpy()


def save_image(image: torch.Tensor, path: str | Path) -> Path:
    """Write a ``(3, H, W)`` image in [0, 1] to ``path`` (format from the suffix); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(tensor_to_uint8(image)).save(path)
    return path


def resize(images: torch.Tensor, size: tuple[int, int], clamp: bool = True) -> torch.Tensor:
    """Resize ``(B, C, H, W)`` or ``(C, H, W)`` to ``size = (h, w)`` (bilinear, antialiased);
    ``clamp``: into [0, 1] (images; off for score maps)."""
    single = images.ndim == 3
    batch = images[None] if single else images
    if tuple(batch.shape[-2:]) != tuple(size):
        batch = F.interpolate(batch, size=tuple(size), mode="bilinear", antialias=True, align_corners=False)
        batch = batch.clamp(0, 1) if clamp else batch
    return batch[0] if single else batch


def limit_side(image: torch.Tensor, max_side: int | None) -> torch.Tensor:
    """``(3, H, W)`` -> the same image downscaled (bilinear, antialiased, aspect kept) so that its
    long side is at most ``max_side`` (the app's uploads, ``detect --max-side``); unchanged when it
    fits or ``max_side`` is None."""
    h, w = image.shape[-2:]
    if max_side is None or max(h, w) <= max_side:
        return image
    if max_side < 1:
        raise AnomsynthError(f"the largest side must be at least 1 pixel, got {max_side}")
    scale = max_side / max(h, w)
    return resize(image, (max(1, round(h * scale)), max(1, round(w * scale))))


def to_model_range(images: torch.Tensor) -> torch.Tensor:
    """[0, 1] -> [-1, 1], the range the diffusion models work in."""
    return images * 2.0 - 1.0


def from_model_range(images: torch.Tensor) -> torch.Tensor:
    """[-1, 1] -> [0, 1], clipped."""
    return ((images + 1.0) / 2.0).clamp(0.0, 1.0)
