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
from typing import Iterator, List

import numpy as np

from ..errors import InputError
from .paths import is_dir


def _temporary(target: Path) -> Path:
    """A hidden sibling of ``target`` that keeps its suffix (``np.save`` and Pillow pick the format from it)."""
    return target.with_name(f".{target.stem}.{secrets.token_hex(6)}.tmp{target.suffix}")


def _existing_ancestor(folder: Path) -> Path:
    while not os.path.lexists(folder) and folder != folder.parent:
        folder = folder.parent
    return folder


def check_output(path, suffixes, what: str = "output") -> Path:
    """Refuse an output path before any work: its suffix must be one of ``suffixes``, it must not be
    a folder, and a file must be creatable beside it (a temporary file is made and removed again;
    missing parent folders are left for the writer to create)."""
    target, formats = Path(path), " or ".join(suffixes)
    if is_dir(target):
        raise InputError(f"{target}: is a folder; name a {formats} file for the {what}")
    if target.suffix.lower() not in suffixes:
        got = f"'{target.suffix}'" if target.suffix else "no extension"
        raise InputError(f"{target}: the {what} is written as {formats}, so its name must end in {formats} (got {got})")
    ancestor = _existing_ancestor(target.parent)
    if not is_dir(ancestor):
        raise InputError(f"{target}: cannot create the folder {target.parent}: {ancestor} is a file")
    probe = ancestor / _temporary(target).name
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as err:
        raise InputError(f"{target}: cannot create a file in the folder {ancestor}: {err.strerror or err}") from err
    finally:
        with contextlib.suppress(OSError):
            os.unlink(probe)
    return target


@contextlib.contextmanager
def atomic_writes(*paths) -> Iterator[List[Path]]:
    """Yield temporary paths beside ``paths``; once the block succeeds all are renamed into place.

    The renames run back to back after every file is complete and synced, so the outputs of one
    job appear together. On any error, or an interrupt, the temporary files are removed and the
    targets are left as they were. Missing parent folders are created.
    """
    targets = [Path(p) for p in paths]
    for target in targets:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"{target}: cannot create the folder {target.parent}: {err.strerror or err}") from err
    temps = [_temporary(t) for t in targets]
    failed = targets  # which output an error concerns: all of them while the caller's block runs
    try:
        yield temps
        for target, tmp in zip(targets, temps):
            failed = [target]
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        for target, tmp in zip(targets, temps):
            failed = [target]
            os.replace(tmp, target)
    except OSError as err:
        files = "the file" if len(failed) == 1 else "the files"
        raise InputError(f"{' and '.join(map(str, failed))}: cannot write {files}: {err.strerror or err}") from err
    finally:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


@contextlib.contextmanager
def atomic_write(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path`` (see atomic_writes)."""
    with atomic_writes(path) as (tmp,):
        yield tmp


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
