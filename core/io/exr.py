"""Uncompressed single-part scanline OpenEXR files, as Render Views has Cycles write its passes.

Hand-written because bpy cannot read the passes of a multilayer EXR back (its pixels are empty,
checked in bpy 5.0.1) and Blender's Python ships no EXR library. Such a file is a header, an offset
table and raw scanlines (one per chunk); every field is checked against the file, so a corrupt one
raises InputError.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np

from ..errors import InputError
from .binary import ByteReader

MAGIC = 20000630
# version flags of tiled (0x200), deep (0x800) and multi-part (0x1000) files
_UNSUPPORTED_FLAGS = 0x1A00
PIXEL_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}


def _header(buf: ByteReader) -> Dict[str, bytes]:
    magic, version = buf.unpack("ii", "the magic number and version")
    if magic != MAGIC or version & _UNSUPPORTED_FLAGS:
        raise InputError(f"{buf.path}: not a single-part scanline OpenEXR file")
    header = {}
    while True:
        name = buf.cstring("a header attribute name")
        if not name:
            return header
        buf.cstring(f"the type of header attribute '{name}'")
        (size,) = buf.unpack("i", f"the size of header attribute '{name}'")
        if size < 0:
            raise InputError(f"{buf.path}: header attribute '{name}' has a negative size {size}")
        header[name] = buf.take(size, f"header attribute '{name}'")


def _attribute(path, header, name: str, size: int) -> bytes:
    value = header.get(name)
    if value is None or len(value) < size:
        raise InputError(f"{path}: the header lacks a valid '{name}' attribute")
    return value


def _channels(path, chlist: bytes) -> list:
    """(name, dtype) of every channel, in file order; only full-resolution channels (sampling 1, 1)."""
    buf, layout = ByteReader(path, chlist), []
    while True:
        name = buf.cstring("a channel name")
        if not name:
            return layout
        pixel_type, _, x_sampling, y_sampling = buf.unpack("iB3xii", f"channel '{name}'")
        if pixel_type not in PIXEL_TYPES:
            raise InputError(f"{path}: channel '{name}' has unknown pixel type {pixel_type}")
        if (x_sampling, y_sampling) != (1, 1):
            raise InputError(f"{path}: channel '{name}' is subsampled ({x_sampling}, {y_sampling}); "
                             "only full-resolution channels can be read")
        layout.append((name, PIXEL_TYPES[pixel_type]))


def read_exr_channels(path) -> Dict[str, np.ndarray]:
    """Every channel of an uncompressed single-part scanline EXR as (H, W) arrays, row 0 on top."""
    path = Path(path)
    buf = ByteReader(path)
    header = _header(buf)
    codec = _attribute(path, header, "compression", 1)[0]
    if codec != 0:
        raise InputError(f"{path}: compressed EXR (codec {codec}) cannot be read here")
    x0, y0, x1, y1 = ByteReader(path, _attribute(path, header, "dataWindow", 16)).unpack("iiii", "dataWindow")
    width, height = x1 - x0 + 1, y1 - y0 + 1
    if width < 1 or height < 1:
        raise InputError(f"{path}: empty data window ({x0}, {y0}) - ({x1}, {y1})")
    layout = _channels(path, _attribute(path, header, "channels", 1))
    row_bytes = width * sum(dtype.itemsize for _, dtype in layout)
    offsets = buf.array("<u8", height, "the scanline offset table")
    buf.need(height * (8 + row_bytes), f"{height} scanlines of {row_bytes} bytes")  # before allocating
    channels = {name: np.empty((height, width), dtype) for name, dtype in layout}
    seen = np.zeros(height, bool)
    for offset in offsets:
        buf.pos = int(offset)
        y, size = buf.unpack("ii", "a scanline's row and size")
        if not y0 <= y <= y1 or size != row_bytes:
            raise InputError(f"{path}: scanline at byte {offset} claims row {y} of {size} bytes; the data window "
                             f"holds rows {y0}..{y1} of {row_bytes} bytes")
        for name, dtype in layout:
            channels[name][y - y0] = buf.array(dtype, width, f"row {y} of channel '{name}'")
        seen[y - y0] = True
    if not seen.all():
        raise InputError(f"{path}: {int((~seen).sum())} rows of the data window have no scanline")
    return channels
