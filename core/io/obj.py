"""Wavefront OBJ meshes with per-corner texture coordinates.

Hand-written: no library in the dependency set reads OBJ with per-corner UVs intact (pymeshlab
and trimesh-style loaders merge or split vertices by UV; plyfile is PLY only), and the subset we
need (v, vt, f with v/vt/vn forms, negative indices, polygons) is small.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types import TriMesh
from .atomic import atomic_write
from .paths import is_file


def _numbers(path, no: int, tokens, least: int, most: int, what: str):
    if not least <= len(tokens) <= most:
        raise InputError(f"{path}: line {no}: '{what}' needs {least} to {most} numbers, got {len(tokens)}")
    try:
        values = [float(t) for t in tokens]
    except ValueError as err:
        raise InputError(f"{path}: line {no}: '{what}' values must be numbers, got {' '.join(tokens)!r}") from err
    if not all(abs(v) < float("inf") for v in values):
        raise InputError(f"{path}: line {no}: '{what}' contains NaN or infinite values")
    return values


def _index(path, no: int, token: str, count: int, what: str) -> int:
    """OBJ index (1-based, or negative = relative to the ``count`` defined so far) to 0-based."""
    try:
        i = int(token)
    except ValueError as err:
        raise InputError(f"{path}: line {no}: face {what} index {token!r} is not an integer") from err
    if i == 0 or i > count or -i > count:
        raise InputError(f"{path}: line {no}: face {what} index {i} is out of range ({count} defined so far)")
    return i - 1 if i > 0 else count + i


def read_obj(path) -> TriMesh:
    """Read an OBJ: polygons fan-triangulated; ``uv`` per corner (F, 3, 2) from ``vt``, or None when
    the file has no texture coordinates. Normals, groups and materials are ignored."""
    path = Path(path)
    if not is_file(path):
        raise InputError(f"{path}: OBJ file does not exist")
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from err
    vertices, texcoords, tri_v, tri_t = [], [], [], []
    with_uv = without_uv = 0
    for no, line in enumerate(text.splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        tag = tokens[0]
        if tag == "v":
            vertices.append(_numbers(path, no, tokens[1:], 3, 7, "v")[:3])
        elif tag == "vt":
            uv = _numbers(path, no, tokens[1:], 1, 3, "vt")
            texcoords.append((uv + [0.0])[:2])
        elif tag == "f":
            corners = [c.split("/") for c in tokens[1:]]
            if len(corners) < 3:
                raise InputError(f"{path}: line {no}: a face needs at least 3 corners, got {len(corners)}")
            v = [_index(path, no, c[0], len(vertices), "vertex") for c in corners]
            has_t = [len(c) > 1 and c[1] != "" for c in corners]
            if any(has_t) and not all(has_t):
                raise InputError(f"{path}: line {no}: some corners of this face have texture coordinates, some not")
            t = [_index(path, no, c[1], len(texcoords), "texture") for c in corners] if all(has_t) else None
            with_uv, without_uv = with_uv + (t is not None), without_uv + (t is None)
            if with_uv and without_uv:
                raise InputError(f"{path}: line {no}: faces mix corners with and without texture coordinates "
                                 "(give every face v/vt indices, or none)")
            for k in range(1, len(v) - 1):  # fan triangulation
                tri_v.append((v[0], v[k], v[k + 1]))
                if t is not None:
                    tri_t.append((t[0], t[k], t[k + 1]))
    if not tri_v:
        raise InputError(f"{path}: OBJ file has no faces")
    verts = np.array(vertices, np.float32).reshape(-1, 3)
    uv = np.array(texcoords, np.float32).reshape(-1, 2)[np.array(tri_t, np.int64)] if tri_t else None
    return TriMesh(verts, np.array(tri_v, np.int64), uv)


def write_obj(path, mesh: TriMesh) -> None:
    """Write an OBJ (``v``, deduplicated ``vt`` when the mesh has UVs, ``f`` with 1-based indices), atomically."""
    out = io.StringIO()
    out.write("# written by HiFi 3D\n")
    np.savetxt(out, np.asarray(mesh.vertices, np.float64), fmt="v %.9g %.9g %.9g")
    faces = np.asarray(mesh.faces, np.int64) + 1
    if mesh.uv is not None:
        unique_uv, corner_uv = np.unique(mesh.uv.reshape(-1, 2), axis=0, return_inverse=True)
        np.savetxt(out, unique_uv.astype(np.float64), fmt="vt %.9g %.9g")
        corners = np.stack([faces, corner_uv.reshape(-1, 3) + 1], axis=2).reshape(-1, 6)
        np.savetxt(out, corners, fmt="f %d/%d %d/%d %d/%d")
    else:
        np.savetxt(out, faces, fmt="f %d %d %d")
    with atomic_write(path) as tmp:
        tmp.write_text(out.getvalue(), encoding="utf-8")
