"""PLY point clouds and meshes via plyfile, with per-vertex and per-face properties.

Reading checks the header's element counts against the file size first (a corrupt header must
not make plyfile allocate what it claims), and every plyfile/numpy failure becomes an InputError.
"""
from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from plyfile import PlyData, PlyElement

from ..classes import class_colors
from ..errors import InputError
from ..types import PointCloud, SemanticMesh, TriMesh, coordinate_dtype
from .atomic import atomic_write
from .paths import is_file

_MAX_HEADER = 1 << 20
_FACE_LISTS = ("vertex_indices", "vertex_index")
_CLASS_NAMES_COMMENT = "hifi3d_class_names "
_PLY_DTYPES = {np.dtype(t) for t in ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_header(path: Path) -> None:
    """The file exists, is a PLY with an ``end_header``, and its element counts fit its size."""
    if not is_file(path):
        raise InputError(f"{path}: PLY file does not exist")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(_MAX_HEADER)
    except OSError as err:
        raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from err
    if not head.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY file (it must start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header has no end_header line")
    counts = [int(c) for c in re.findall(rb"^element\s+\S+\s+(\d+)", head[:end], re.MULTILINE)]
    if sum(counts) > size:
        raise InputError(f"{path}: PLY header declares {sum(counts)} elements but the file has only {size} bytes")


def _read_ply(path) -> PlyData:
    path = Path(path)
    _check_header(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy's notes on empty ASCII lists; errors still raise
        try:
            # Fast path: memory-map binary elements, triangles as fixed-length lists.
            return PlyData.read(str(path), mmap="c", known_list_len={"face": {n: 3 for n in _FACE_LISTS}})
        except Exception:  # polygons, ASCII or a corrupt file: the general reader says which
            pass
        try:
            return PlyData.read(str(path), mmap=False)
        except Exception as err:  # plyfile raises PlyParseError, ValueError, TypeError, MemoryError, ...
            raise InputError(f"{path}: cannot read the PLY file ({type(err).__name__}: {err})") from err


def _element(ply: PlyData, name: str) -> Optional[PlyElement]:
    return next((e for e in ply.elements if e.name == name), None)


def _scalar_props(element: PlyElement, skip=()) -> Dict[str, np.ndarray]:
    data = element.data
    return {p.name: np.array(data[p.name], dtype=data.dtype[p.name].newbyteorder("="))
            for p in element.properties if p.name not in skip and data.dtype[p.name].shape == ()
            and data.dtype[p.name].kind != "O"}


def _vertices(ply: PlyData, path) -> tuple:
    vertex = _element(ply, "vertex")
    if vertex is None:
        raise InputError(f"{path}: PLY file has no 'vertex' element")
    names = {p.name for p in vertex.properties}
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(f"{path}: vertex element lacks the {', '.join(missing)} properties")
    try:
        xyz = np.stack([np.asarray(vertex.data[c], np.float64) for c in "xyz"], axis=1)
    except (TypeError, ValueError) as err:
        raise InputError(f"{path}: vertex x, y, z must be numbers") from err
    if not np.isfinite(xyz).all():
        raise InputError(f"{path}: vertex x/y/z contain NaN or infinite values")
    double = any(vertex.data[c].dtype.kind == "f" and vertex.data[c].dtype.itemsize == 8 for c in "xyz")
    return xyz.astype(np.float64 if double else np.float32), _scalar_props(vertex, skip=("x", "y", "z"))


def read_point_cloud(path) -> PointCloud:
    """The vertices of any PLY file (faces ignored); other scalar vertex properties become attributes."""
    ply = _read_ply(path)
    points, attributes = _vertices(ply, path)
    return PointCloud(points, attributes)


def _ply_dtype(name: str, values: np.ndarray, path) -> np.ndarray:
    """``values`` in a dtype PLY can store: bool -> uchar, 64-bit ints -> 32-bit where they fit."""
    if values.dtype == np.bool_:
        return values.astype(np.uint8)
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        target = np.dtype("i4") if values.dtype.kind == "i" else np.dtype("u4")
        info = np.iinfo(target)
        if values.size and (values.min() < info.min or values.max() > info.max):
            raise InputError(f"{path}: vertex property '{name}' does not fit in 32 bits")
        return values.astype(target)
    if values.dtype == np.float16:
        return values.astype(np.float32)
    if values.dtype.newbyteorder("=") not in _PLY_DTYPES:
        raise InputError(f"{path}: vertex property '{name}' has dtype {values.dtype}, which PLY cannot store")
    return values


def _write(path, elements: List[PlyElement], comments=()) -> None:
    with atomic_write(path) as tmp:
        PlyData(elements, text=False, byte_order="<", comments=list(comments)).write(str(tmp))


def write_point_cloud(path, points, vertex_props: Optional[Dict[str, np.ndarray]] = None) -> None:
    """Write a binary little-endian PLY of points (N, 3), as double when given float64 (else float),
    with one scalar property per entry of ``vertex_props``, each keeping its dtype (bool is stored
    as uchar)."""
    pts = np.asarray(points, coordinate_dtype(points))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{path}: points must be an (N, 3) array, got shape {pts.shape}")
    fields = [("x", pts[:, 0]), ("y", pts[:, 1]), ("z", pts[:, 2])]
    for name, values in (vertex_props or {}).items():
        values = np.asarray(values)
        if not _NAME.match(name) or name in "xyz":
            raise InputError(f"{path}: vertex property name {name!r} must be an identifier other than x, y, z")
        if values.shape != (len(pts),):
            raise InputError(f"{path}: vertex property '{name}' must have one value per point "
                             f"({len(pts)}), got shape {values.shape}")
        fields.append((name, _ply_dtype(name, values, path)))
    vertex = np.empty(len(pts), dtype=[(n, v.dtype.newbyteorder("<")) for n, v in fields])
    for name, values in fields:
        vertex[name] = values
    _write(path, [PlyElement.describe(vertex, "vertex")])


# --------------------------------------------------------------------------------------- meshes


def _face_lists(face: PlyElement, path):
    name = next((p.name for p in face.properties if p.name in _FACE_LISTS), None)
    if name is None:
        raise InputError(f"{path}: face element has no vertex_indices list")
    column = face.data[name]
    if column.dtype.kind != "O":  # memory-mapped triangles: already (F, 3)
        return np.asarray(column, np.int64).reshape(-1, 3), np.full(len(column), 3)
    lists = [np.asarray(f) for f in column]
    counts = np.array([len(f) for f in lists], np.int64)
    if len(lists) and counts.min() < 3:
        bad = int(np.argmax(counts < 3))
        raise InputError(f"{path}: face {bad} has {counts[bad]} vertices; faces need at least 3")
    if len(lists) == 0:
        return np.zeros((0, 3), np.int64), counts
    flat = np.concatenate(lists).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # Fan triangulation: polygon (v0, v1, ..., vn-1) -> (v0, vi, vi+1) for i = 1..n-2.
    owner = np.repeat(np.arange(len(counts)), counts - 2)
    offset = np.arange(len(owner)) - np.repeat(np.cumsum(counts - 2) - (counts - 2), counts - 2)
    first = starts[owner]
    tris = np.stack([flat[first], flat[first + offset + 1], flat[first + offset + 2]], axis=1)
    return tris, counts


def _corner_uv(face: PlyElement, vertex_props, faces, counts, path) -> Optional[np.ndarray]:
    """Per-corner UVs from a face ``texcoord`` list (triangles) or vertex s/t, u/v or texture_u/v."""
    if "texcoord" in {p.name for p in face.properties} and np.all(counts == 3):
        try:
            uv = np.stack([np.asarray(t, np.float32).reshape(3, 2) for t in face.data["texcoord"]])
        except ValueError as err:
            raise InputError(f"{path}: face texcoord lists must hold 6 numbers per triangle") from err
        return uv.reshape(-1, 3, 2)
    for u, v in (("s", "t"), ("u", "v"), ("texture_u", "texture_v")):
        if u in vertex_props and v in vertex_props:
            st = np.stack([vertex_props[u], vertex_props[v]], axis=1).astype(np.float32)
            return st[faces]
    return None


def _read_ply_mesh(path):
    """(TriMesh, header comments) of a PLY mesh."""
    ply = _read_ply(path)
    vertices, vertex_props = _vertices(ply, path)
    face = _element(ply, "face")
    if face is None:
        raise InputError(f"{path}: PLY file has no 'face' element (a mesh is needed, not a point cloud)")
    faces, counts = _face_lists(face, path)
    if len(faces) == 0:
        raise InputError(f"{path}: PLY file has no faces")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputError(f"{path}: face vertex indices must lie in 0..{len(vertices) - 1}")
    uv = _corner_uv(face, vertex_props, faces, counts, path)
    face_props = {k: np.repeat(v, counts - 2) for k, v in _scalar_props(face).items()}
    return TriMesh(vertices, faces, uv, vertex_props, face_props), list(ply.comments)


def read_ply_mesh(path) -> TriMesh:
    """A PLY mesh: polygons fan-triangulated, scalar vertex/face properties as attributes, UVs
    from face ``texcoord`` or vertex s/t."""
    return _read_ply_mesh(path)[0]


def write_semantic_mesh(path, mesh: SemanticMesh) -> None:
    """Binary PLY with face properties ``label`` (int32, indexes the class names, stored in a
    ``hifi3d_class_names`` comment) and ``red``/``green``/``blue`` (uchar, the class palette)."""
    names = list(mesh.class_names)
    labels = np.asarray(mesh.face_labels, np.int32)
    if labels.size and (labels.min() < 0 or labels.max() >= len(names)):
        raise InputError(f"{path}: face labels must index the {len(names)} class names")
    # Vertices are float32 around ``mesh.offset``; a geo-referenced mesh (offset set) is written in
    # double so that its world coordinates keep their millimetres.
    world = mesh.vertices + mesh.offset if mesh.offset.any() else mesh.vertices     # float64 / float32
    vertex = np.empty(len(world), dtype=[(c, world.dtype.newbyteorder("<")) for c in "xyz"])
    vertex["x"], vertex["y"], vertex["z"] = world.T
    face = np.empty(len(mesh.faces), dtype=[("vertex_indices", "<i4", (3,)), ("label", "<i4"),
                                            ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    face["vertex_indices"] = mesh.faces
    face["label"] = labels
    face["red"], face["green"], face["blue"] = class_colors(len(names))[labels].T
    comment = _CLASS_NAMES_COMMENT + json.dumps(names, ensure_ascii=True)
    ply = PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")],
                  text=False, byte_order="<", comments=[comment])
    # plyfile writes list properties row by row in Python (~25 s per million faces); the header
    # comes from plyfile and the rows, all triangles, are packed by numpy in the same layout.
    rows = np.empty(len(face), dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,)), ("label", "<i4"),
                                      ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rows["n"] = 3
    for name in face.dtype.names:
        rows[name] = face[name]
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(ply.header.encode("ascii") + b"\n")
            f.write(vertex.tobytes())
            f.write(rows.tobytes())


def read_semantic_mesh(path) -> SemanticMesh:
    """Read what :func:`write_semantic_mesh` writes (class names from the comment, else free/occupied)."""
    mesh, comments = _read_ply_mesh(path)
    if "label" not in mesh.face_attributes:
        raise InputError(f"{path}: faces have no 'label' property (not a semantic mesh)")
    names = ["free", "occupied"]
    for c in comments:
        if c.startswith(_CLASS_NAMES_COMMENT):
            try:
                names = json.loads(c[len(_CLASS_NAMES_COMMENT):])
            except (json.JSONDecodeError, RecursionError) as err:
                raise InputError(f"{path}: the {_CLASS_NAMES_COMMENT.strip()} comment is not valid JSON") from err
            if not isinstance(names, list) or len(names) < 2 or not all(isinstance(n, str) for n in names):
                raise InputError(f"{path}: the {_CLASS_NAMES_COMMENT.strip()} comment must list class names")
    labels = mesh.face_attributes.pop("label")
    if labels.dtype.kind not in "iu":
        raise InputError(f"{path}: face property 'label' must be an integer, got {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() >= len(names)):
        raise InputError(f"{path}: face label {int(labels.max())} does not index the {len(names)} class names")
    for key in ("red", "green", "blue"):
        mesh.face_attributes.pop(key, None)
    return SemanticMesh(mesh.vertices, mesh.faces, mesh.uv, mesh.vertex_attributes, mesh.face_attributes,
                        face_labels=labels.astype(np.int32), class_names=names)
