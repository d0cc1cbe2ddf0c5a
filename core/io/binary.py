"""A bounds-checked cursor over a binary file's bytes, shared by the hand-written readers (COLMAP, EXR):
truncated or corrupt files raise InputError naming the file and the field instead of ``struct.error``."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError


class ByteReader:
    """Reads little-endian values from ``data`` (the file at ``path`` unless given) at ``pos``."""

    def __init__(self, path: Path, data: Optional[bytes] = None):
        self.path = path
        if data is None:
            try:
                data = Path(path).read_bytes()
            except OSError as err:
                raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from err
        self.data = data
        self.pos = 0

    def need(self, n: int, what: str) -> None:
        if self.pos + n > len(self.data):
            raise InputError(f"{self.path}: file is truncated (needs {n} more bytes for {what} at byte "
                             f"{self.pos}, has {len(self.data) - self.pos})")

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        self.need(size, what)
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n

    def take(self, n: int, what: str) -> bytes:
        self.skip(n, what)
        return self.data[self.pos - n:self.pos]

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        self.need(count * dtype.itemsize, what)
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += count * dtype.itemsize
        return out

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise InputError(f"{self.path}: file is truncated (unterminated {what} at byte {self.pos})")
        raw, self.pos = self.data[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as err:
            raise InputError(f"{self.path}: {what} at byte {end - len(raw)} is not UTF-8") from err
