"""Mesh files by suffix: PLY (plyfile) or OBJ."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..types import TriMesh
from .obj import read_obj
from .ply import read_ply_mesh


def read_mesh(path) -> TriMesh:
    """Read a ``.ply`` or ``.obj`` triangle mesh (polygons are fan-triangulated)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return read_ply_mesh(path)
    if suffix == ".obj":
        return read_obj(path)
    raise InputError(f"{path}: unsupported mesh format {suffix or '(no suffix)'!r}; use .ply or .obj")
