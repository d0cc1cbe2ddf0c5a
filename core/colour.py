"""The sRGB transfer curves (IEC 61966-2-1): colour is linear inside ``core``; files and Blender's
byte images are sRGB-encoded. Pure numpy, so the Blender layer can use it without heavy imports."""
import numpy as np


def srgb_to_linear(srgb, clip: bool = False) -> np.ndarray:
    """IEC 61966-2-1 decode: sRGB-encoded values in [0, 1] to linear light (float32); ``clip`` first
    clamps the input to [0, 1] (display values, e.g. after adding noise)."""
    c = np.asarray(srgb, np.float64)
    if clip:
        c = np.clip(c, 0.0, 1.0)
    out = np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)
    return out.astype(np.float32)


def linear_to_srgb(linear, clip: bool = False) -> np.ndarray:
    """IEC 61966-2-1 encode: linear light to sRGB-encoded values (float32); ``clip`` clamps the input
    to [0, 1] first (what an 8-bit display value can hold)."""
    c = np.asarray(linear, np.float64)
    if clip:
        c = np.clip(c, 0.0, 1.0)
    out = np.where(c <= 0.0031308, c * 12.92, 1.055 * np.maximum(c, 0.0031308) ** (1 / 2.4) - 0.055)
    return out.astype(np.float32)
