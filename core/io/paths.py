"""Path checks that answer instead of raising: untrusted names (from views.json or a COLMAP model)
can be too long, hold NUL bytes or be unencodable, which makes ``Path.is_file`` raise."""
from __future__ import annotations

from pathlib import Path


def is_file(path) -> bool:
    """Whether ``path`` names an existing regular file (False for any name the OS rejects)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def is_dir(path) -> bool:
    """Whether ``path`` names an existing folder (False for any name the OS rejects)."""
    try:
        return Path(path).is_dir()
    except (OSError, ValueError):
        return False
