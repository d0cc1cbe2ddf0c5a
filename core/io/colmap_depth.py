"""COLMAP dense arrays (``stereo/depth_maps/*.bin``): an ASCII header ``width&height&channels&``
followed by little-endian float32 data in column-major (Fortran) order over (width, height, channels),
as COLMAP's ``mvs/mat.h`` and ``scripts/python/read_write_dense.py`` write and read it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write

_MAX_HEADER = 64


def read_colmap_array(path, what: str = "depth map") -> np.ndarray:
    """Read a COLMAP dense array as float32 (H, W) for one channel, (H, W, C) otherwise."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read the {what} ({err.strerror or err})") from err
    head = data[:_MAX_HEADER]
    fields, start = [], 0
    for _ in range(3):
        end = head.find(b"&", start)
        if end < 0:
            raise InputError(f"{path}: {what} has no 'width&height&channels&' header")
        fields.append(head[start:end])
        start = end + 1
    try:
        width, height, channels = (int(f.decode("ascii")) for f in fields)
    except (UnicodeDecodeError, ValueError) as err:
        raise InputError(f"{path}: {what} header {head[:start]!r} must be 'width&height&channels&'") from err
    if width <= 0 or height <= 0 or channels <= 0:
        raise InputError(f"{path}: {what} header gives size {width}x{height}x{channels}; all must be positive")
    expected = width * height * channels * 4
    if len(data) - start != expected:
        raise InputError(f"{path}: {what} is truncated or padded: header says {width}x{height}x{channels} "
                         f"float32 ({expected} bytes) but the file has {len(data) - start} data bytes")
    array = np.frombuffer(data, "<f4", offset=start).reshape((width, height, channels), order="F")
    array = np.ascontiguousarray(array.transpose(1, 0, 2), np.float32)
    return array[..., 0] if channels == 1 else array


def write_colmap_array(path, array: np.ndarray) -> None:
    """Write float32 (H, W) or (H, W, C) in COLMAP's dense array format, atomically."""
    a = np.asarray(array, np.float32)
    a = a[..., None] if a.ndim == 2 else a
    height, width, channels = a.shape
    body = a.transpose(1, 0, 2).reshape(-1, order="F").astype("<f4").tobytes()
    with atomic_write(path) as tmp:
        tmp.write_bytes(f"{width}&{height}&{channels}&".encode("ascii") + body)
