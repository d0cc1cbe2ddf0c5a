"""The sRGB transfer curves (IEC 61966-2-1): colour is linear inside ``core``; files and Blender's
byte images are sRGB-encoded. Pure numpy, so the Blender layer can use it without heavy imports.

The curves are written once on any array type with arithmetic operators and a ``where``: numpy
arrays here, torch tensors (``torch.where``, differentiable) in the texture network.
"""
import numpy as np

_ENCODE_KNEE, _DECODE_KNEE = 0.0031308, 0.04045


def encode_curve(c, where=np.where):
    """Linear light to sRGB-encoded values, in ``c``'s own type and precision. The power's base is
    held at the knee on the linear side, so its gradient stays finite there."""
    return where(c <= _ENCODE_KNEE, c * 12.92, 1.055 * where(c <= _ENCODE_KNEE, _ENCODE_KNEE, c) ** (1 / 2.4) - 0.055)


def decode_curve(c, where=np.where):
    """sRGB-encoded values to linear light, in ``c``'s own type and precision."""
    return where(c <= _DECODE_KNEE, c / 12.92, ((where(c <= _DECODE_KNEE, _DECODE_KNEE, c) + 0.055) / 1.055) ** 2.4)


def srgb_to_linear(srgb, clip: bool = False) -> np.ndarray:
    """IEC 61966-2-1 decode: sRGB-encoded values in [0, 1] to linear light (float32); ``clip`` first
    clamps the input to [0, 1] (display values, e.g. after adding noise)."""
    c = np.asarray(srgb, np.float64)
    if clip:
        c = np.clip(c, 0.0, 1.0)
    return decode_curve(c).astype(np.float32)


def linear_to_srgb(linear, clip: bool = False) -> np.ndarray:
    """IEC 61966-2-1 encode: linear light to sRGB-encoded values (float32); ``clip`` clamps the input
    to [0, 1] first (what an 8-bit display value can hold)."""
    c = np.asarray(linear, np.float64)
    if clip:
        c = np.clip(c, 0.0, 1.0)
    return encode_curve(c).astype(np.float32)
