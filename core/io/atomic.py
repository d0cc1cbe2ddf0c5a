"""Atomic file output: write to a temporary sibling, then rename over the target.

A crash or an error mid-write never leaves a half-written file under the target's name, and a
failed job never replaces a previous good output.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError


@contextlib.contextmanager
def atomic_write(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    The temporary name keeps the target's suffix, because writers such as ``np.save`` and Pillow
    pick the format from it. On any error the temporary file is removed and the target is left
    as it was. Missing parent folders are created.
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{target}: cannot create the folder {target.parent}: {err.strerror or err}") from err
    tmp = target.with_name(f".{target.stem}.{secrets.token_hex(6)}.tmp{target.suffix}")
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as err:
        raise InputError(f"{target}: cannot write the file: {err.strerror or err}") from err
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _plain(obj):
    """JSON-ready copy: numpy scalars/arrays become Python values, NaN/inf become null."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return obj.as_posix()
    return obj


def write_json(path, obj) -> None:
    """Write ``obj`` as strict JSON (indented, UTF-8), atomically."""
    text = json.dumps(_plain(obj), indent=2, allow_nan=False, ensure_ascii=False)
    with atomic_write(path) as tmp:
        Path(tmp).write_text(text + "\n", encoding="utf-8")
