"""Photos and textures on disk: 8-bit (or 16-bit) sRGB files <-> linear float32 arrays (Pillow).

Colour inside ``core`` is linear; the sRGB transfer curve (IEC 61966-2-1) is applied exactly here,
at the file boundary.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from PIL import Image

from ..colour import linear_to_srgb, srgb_to_linear
from ..errors import InputError
from .atomic import atomic_write
from .paths import is_file

# Refuse images beyond this many pixels before decoding them (Pillow's own bomb guard, made an error).
MAX_IMAGE_PIXELS = 1 << 28


def _open(path, what: str) -> Image.Image:
    """Open and fully decode an image file; any decoder failure becomes an InputError."""
    path = Path(path)
    if not is_file(path):
        raise InputError(f"{path}: {what} file does not exist")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                if img.width * img.height > MAX_IMAGE_PIXELS:
                    raise InputError(f"{path}: {what} is {img.width}x{img.height} pixels, more than "
                                     f"{MAX_IMAGE_PIXELS} allowed")
                img.load()
                return img.copy()
    except InputError:
        raise
    except Exception as err:  # Pillow's decoders raise many types (OSError, SyntaxError, struct.error, ...)
        raise InputError(f"{path}: cannot read the {what} ({type(err).__name__}: {err})") from err


def read_image(path, what: str = "image") -> np.ndarray:
    """Read a photo as linear float32 (H, W, 3); 8- and 16-bit, grey, palette and alpha files accepted."""
    img = _open(path, what)
    try:
        if img.mode.startswith("I"):
            grey = np.asarray(img, np.float64) / 65535.0
            srgb = np.repeat(np.clip(grey, 0.0, 1.0)[..., None], 3, axis=2)
        else:
            srgb = np.asarray(img.convert("RGB"), np.float64) / 255.0
    except Exception as err:  # Pillow raises ValueError/OSError for modes it cannot convert
        raise InputError(f"{path}: cannot convert the {what} (mode {img.mode}) to RGB ({err})") from err
    return srgb_to_linear(srgb)


def read_label_png(path, what: str = "class labels") -> np.ndarray:
    """Read an 8-bit single-channel (grey or palette-index) PNG as uint8 (H, W) labels."""
    img = _open(path, what)
    if img.mode not in ("L", "P"):
        raise InputError(f"{path}: {what} must be an 8-bit single-channel PNG (mode L or P), got mode {img.mode}")
    return np.array(img, np.uint8)


def image_size(path, what: str = "image"):
    """(width, height) of an image file, read from its header only."""
    path = Path(path)
    if not is_file(path):
        raise InputError(f"{path}: {what} file does not exist")
    try:
        with Image.open(path) as img:
            return img.width, img.height
    except Exception as err:  # see _open
        raise InputError(f"{path}: cannot read the {what} ({type(err).__name__}: {err})") from err


def resize_image(linear: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample a linear float32 (H, W, 3) image to (height, width, 3) with a box filter."""
    channels = [Image.fromarray(np.ascontiguousarray(linear[..., c], np.float32))
                .resize((width, height), Image.Resampling.BOX) for c in range(3)]
    return np.stack([np.asarray(c, np.float32) for c in channels], axis=2)


def _to_srgb8(linear: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(linear, np.float32)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"{what} must be a linear float (H, W, 3) array, got shape {a.shape}")
    a = np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(linear_to_srgb(a, clip=True), 0.0, 1.0) * 255.0).astype(np.uint8)


def write_texture_png(path, texture_linear) -> None:
    """Write a linear float (H, W, 3) texture as an 8-bit sRGB PNG, atomically."""
    pixels = _to_srgb8(texture_linear, f"{path}: texture")
    with atomic_write(path) as tmp:
        Image.fromarray(pixels).save(tmp, format="PNG")


def write_label_png(path, labels: np.ndarray) -> None:
    """Write uint8 (H, W) class labels as an 8-bit grey PNG, atomically."""
    with atomic_write(path) as tmp:
        Image.fromarray(np.ascontiguousarray(labels, np.uint8)).save(tmp, format="PNG")
