"""Safe ``.npy`` reading: the header is checked against the file size before any data is read.

``np.load`` on a corrupt or hostile file can allocate what the header claims, unpickle objects,
or fail with raw ValueErrors; here every problem is an InputError naming the file.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write
from .paths import is_file


def read_npy_header(path, what: str):
    """(shape, dtype) of a ``.npy`` file, checking that the file holds exactly that much data."""
    path = Path(path)
    if not is_file(path):
        raise InputError(f"{path}: {what} file does not exist")
    try:
        with open(path, "rb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # numpy's note on Python 2 headers
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            data_offset = f.tell()
    except OSError as err:
        raise InputError(f"{path}: cannot read the {what} ({err.strerror or err})") from err
    except Exception as err:  # numpy's header parser raises ValueError, SyntaxError, TypeError, ...
        raise InputError(f"{path}: {what} is not a valid .npy file ({err})") from err
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise InputError(f"{path}: {what} must hold plain numbers, got dtype {dtype}")
    expected = math.prod(shape) * dtype.itemsize
    actual = path.stat().st_size - data_offset
    if actual != expected:
        raise InputError(f"{path}: {what} is truncated or padded: header says shape {shape} {dtype} "
                         f"({expected} bytes) but the file has {actual} data bytes")
    return tuple(shape), dtype


def read_npy(path, what: str, shape, kinds: str) -> np.ndarray:
    """Load a ``.npy`` whose shape must equal ``shape`` (``None`` entries match any size) and whose
    dtype kind is one of ``kinds`` (numpy kind codes: ``"f"`` float, ``"u"`` unsigned, ...)."""
    got_shape, dtype = read_npy_header(path, what)
    if len(got_shape) != len(shape) or any(s is not None and g != s for g, s in zip(got_shape, shape)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise InputError(f"{path}: {what} must have shape {want}, got {'x'.join(map(str, got_shape)) or 'scalar'}")
    if dtype.kind not in kinds:
        raise InputError(f"{path}: {what} has dtype {dtype}; expected {_kind_names(kinds)}")
    try:
        return np.load(path, allow_pickle=False)
    except Exception as err:  # header already checked; this only guards I/O races and odd files
        raise InputError(f"{path}: cannot read the {what} ({err})") from err


def _kind_names(kinds: str) -> str:
    names = {"f": "floating point", "u": "unsigned integer", "i": "signed integer", "b": "boolean"}
    return " or ".join(names[k] for k in kinds)


def write_npy(path, array: np.ndarray) -> None:
    """Write an array as ``.npy``, atomically."""
    with atomic_write(path) as tmp:
        np.save(tmp, np.ascontiguousarray(array), allow_pickle=False)
