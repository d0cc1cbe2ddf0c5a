"""COLMAP's radial and radial-tangential lenses, undistorted onto pinhole cameras.

SfM leaves the photos with the lens distortion it estimated (SIMPLE_RADIAL by default), while
fusion and texturing model pinhole cameras: such photos are resampled once, here, onto a pinhole
camera with the same centre and orientation, whose focal length keeps every pixel inside the photo.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Tuple

import numpy as np
from scipy.ndimage import map_coordinates

# COLMAP's parameter order per model -> (fx, fy, cx, cy, k1, k2, p1, p2).
_LAYOUT = {
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], 0, 0, 0, 0),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], 0, 0, 0, 0),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], 0, 0, 0),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], p[4], 0, 0),
    "OPENCV": lambda p: tuple(p[:8]),
}
MODELS = tuple(_LAYOUT)


@dataclass(frozen=True)
class Lens:
    """A COLMAP camera's intrinsics in its own convention (pixel centres at +0.5)."""

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    @classmethod
    def of(cls, model: str, params) -> "Lens":
        return cls(*(float(v) for v in _LAYOUT[model](np.asarray(params, np.float64))))

    @property
    def distorted(self) -> bool:
        return any((self.k1, self.k2, self.p1, self.p2))

    def K(self) -> np.ndarray:
        """Our K (pixel centres at integers) of the pinhole part."""
        return np.array([[self.fx, 0, self.cx - 0.5], [0, self.fy, self.cy - 0.5], [0, 0, 1]], np.float64)

    def distort(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates through the lens (COLMAP's ``Distortion`` of these models)."""
        r2 = x * x + y * y
        radial = 1 + self.k1 * r2 + self.k2 * r2 * r2
        return (x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x),
                y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y)


def _source(lens: Lens, pinhole: Lens, u: np.ndarray, v: np.ndarray):
    """Where pixels (u, v) of the ``pinhole`` image lie in the distorted photo (our pixel convention)."""
    xd, yd = lens.distort((u + 0.5 - pinhole.cx) / pinhole.fx, (v + 0.5 - pinhole.cy) / pinhole.fy)
    return lens.fy * yd + lens.cy - 0.5, lens.fx * xd + lens.cx - 0.5


@lru_cache(maxsize=4)
def _source_pixels(lens: Lens, pinhole: Lens, width: int, height: int):
    """``_source`` of every pixel; cached, since the views of one camera share it."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return _source(lens, pinhole, u, v)


def _inside(lens: Lens, pinhole: Lens, width: int, height: int) -> bool:
    """Every pixel samples the photo; the border decides it, as the radial models grow monotonically outward."""
    u = np.concatenate([np.arange(width), np.arange(width), np.zeros(height), np.full(height, width - 1)])
    v = np.concatenate([np.zeros(width), np.full(width, height - 1), np.arange(height), np.arange(height)])
    rows, cols = _source(lens, pinhole, u.astype(np.float64), v.astype(np.float64))
    return bool((rows.min() >= -0.5) & (rows.max() <= height - 0.5) & (cols.min() >= -0.5) & (cols.max() <= width - 0.5))


def _check_unfolded(lens: Lens, width: int, height: int) -> None:
    """The radial part must grow with the radius over the photo, or two rays would share a pixel."""
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]])
    r_max = np.max(np.hypot((corners[:, 0] + 0.5 - lens.cx) / lens.fx, (corners[:, 1] + 0.5 - lens.cy) / lens.fy))
    r2 = np.linspace(0.0, r_max, 256) ** 2
    if np.any(1 + 3 * lens.k1 * r2 + 5 * lens.k2 * r2 * r2 <= 0):
        raise ValueError("the lens distortion folds over inside the photo (two rays meet in one pixel)")


def pinhole_for(lens: Lens, width: int, height: int) -> Lens:
    """The undistorted camera: the lens' centre, and its focal length scaled up (never down, which
    would lose resolution at the centre) until every pixel samples the photo."""
    def scaled(s):
        return Lens(lens.fx * s, lens.fy * s, lens.cx, lens.cy)

    _check_unfolded(lens, width, height)
    lo, hi = 1.0, 1.0
    while not _inside(lens, scaled(hi), width, height):
        lo, hi = hi, hi * 1.25
        if hi > 8:
            raise ValueError("the lens distortion is too strong to undistort onto a pinhole camera")
    for _ in range(20 if lo < hi else 0):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _inside(lens, scaled(mid), width, height) else (mid, hi)
    return scaled(hi)


def undistort(image: np.ndarray, lens: Lens, pinhole: Lens, nearest: bool = False) -> np.ndarray:
    """``image`` (H, W[, C]) of the distorted ``lens`` resampled onto ``pinhole``: bilinear for photos
    (linear light), nearest for depth maps (a depth is the same along the ray, but never blends)."""
    height, width = image.shape[:2]
    rows, cols = _source_pixels(lens, pinhole, width, height)
    order = 0 if nearest else 1
    channels = image.reshape(height, width, -1)
    out = np.stack([map_coordinates(channels[..., c], [rows, cols], order=order, mode="nearest")
                    for c in range(channels.shape[2])], axis=-1)
    return out.reshape(image.shape).astype(image.dtype)
