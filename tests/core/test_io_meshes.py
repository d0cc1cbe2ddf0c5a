"""PLY (plyfile) point clouds and meshes with properties, semantic meshes, and OBJ with per-corner UVs."""
import re

import numpy as np
import pytest
from plyfile import PlyData

from hifi3d.core import InputError, SemanticMesh, TriMesh
from hifi3d.core.classes import class_colors
from hifi3d.core.io import (read_mesh, read_obj, read_point_cloud, read_semantic_mesh,
                            write_obj, write_point_cloud, write_semantic_mesh)

URBAN = ["free", "ground", "building", "roof", "vegetation"]


def test_point_cloud_round_trip_keeps_property_dtypes(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    is_new = rng.random(50) < 0.3
    props = {"is_new": is_new, "weight": rng.random(50), "label": rng.integers(-5, 5, 50).astype(np.int16),
             "count": np.arange(50, dtype=np.int64)}
    write_point_cloud(tmp_path / "c.ply", pts, props)
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert "property uchar is_new" in header and "property double weight" in header
    assert "property short label" in header and "property int count" in header
    cloud = read_point_cloud(tmp_path / "c.ply")
    np.testing.assert_array_equal(cloud.points, pts)
    assert cloud.attributes["is_new"].dtype == np.uint8
    np.testing.assert_array_equal(cloud.attributes["is_new"], is_new)
    np.testing.assert_array_equal(cloud.attributes["weight"], props["weight"])
    assert cloud.attributes["label"].dtype == np.int16
    np.testing.assert_array_equal(cloud.attributes["count"], np.arange(50))


ASCII_MESH = """ply
format ascii 1.0
comment a quad and a pentagon
element vertex 7
property float x
property float y
property float z
property uchar red
element face 2
property list uchar int vertex_indices
property int part
end_header
0 0 0 10
1 0 0 20
1 1 0 30
0 1 0 40
2 0 0 50
3 1 0 60
2 2 0 70
4 0 1 2 3 7
5 1 4 5 6 2 9
"""


def test_ascii_ply_polygons_are_fan_triangulated(tmp_path):
    (tmp_path / "m.ply").write_text(ASCII_MESH)
    mesh = read_mesh(tmp_path / "m.ply")
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 6], [1, 6, 2]])
    np.testing.assert_array_equal(mesh.face_attributes["part"], [7, 7, 9, 9, 9])
    np.testing.assert_array_equal(mesh.vertex_attributes["red"], [10, 20, 30, 40, 50, 60, 70])
    assert mesh.uv is None
    cloud = read_point_cloud(tmp_path / "m.ply")  # the faces are ignored
    assert len(cloud) == 7 and cloud.points[5].tolist() == [3, 1, 0]


def test_semantic_mesh_round_trip_with_palette_colours(tmp_path):
    rng = np.random.default_rng(1)
    mesh = SemanticMesh(rng.normal(size=(30, 3)), rng.integers(0, 30, (40, 3)),
                        face_labels=rng.integers(1, 5, 40), class_names=URBAN)
    write_semantic_mesh(tmp_path / "s.ply", mesh)
    back = read_semantic_mesh(tmp_path / "s.ply")
    assert back.class_names == URBAN
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.face_labels, mesh.face_labels)
    ply = PlyData.read(str(tmp_path / "s.ply"))  # plyfile itself reads what we pack by hand
    face = ply["face"].data
    assert face.dtype["label"] == np.dtype("<i4") and face.dtype["red"] == np.dtype("u1")
    rgb = np.stack([face["red"], face["green"], face["blue"]], 1)
    np.testing.assert_array_equal(rgb, class_colors(5)[mesh.face_labels])
    np.testing.assert_array_equal(np.stack(face["vertex_indices"]), mesh.faces)


def test_palette_is_fixed_and_distinct():
    colors = class_colors(40)
    assert colors[:5].tolist() == [[0, 0, 0], [150, 120, 90], [190, 190, 190], [200, 70, 60], [60, 160, 60]]
    assert len(np.unique(colors, axis=0)) == 40


OBJ = """# a quad with UVs and normals, then a triangle using negative indices
mtllib x.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0 0.5 0.5 0.5
vt 0 0
vt 1 0
vt 1 1
vt 0 1 0
vn 0 0 1
o quad
usemtl m
f 1/1/1 2/2/1 3/3/1 4/4/1
s off
f -4/-4/1 -2/-2/1 -1/-1/1
"""


def test_obj_corners_negative_indices_and_fans(tmp_path):
    (tmp_path / "m.obj").write_text(OBJ)
    mesh = read_obj(tmp_path / "m.obj")
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(mesh.uv[1], [[0, 0], [1, 1], [0, 1]])
    np.testing.assert_array_equal(mesh.uv[2], [[0, 0], [1, 1], [0, 1]])
    assert mesh.vertices.shape == (4, 3) and mesh.vertices.dtype == np.float32


def test_obj_without_texture_coordinates(tmp_path):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\nf 3 2 1\n")
    mesh = read_mesh(tmp_path / "m.obj")
    assert mesh.uv is None
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [2, 1, 0]])


def test_obj_round_trip_shares_uvs(tmp_path):
    rng = np.random.default_rng(2)
    uv = rng.integers(0, 4, (20, 3, 2)) / 4.0
    mesh = TriMesh(rng.normal(size=(12, 3)), rng.integers(0, 12, (20, 3)), uv)
    write_obj(tmp_path / "m.obj", mesh)
    text = (tmp_path / "m.obj").read_text()
    assert text.count("\nvt ") == len(np.unique(uv.reshape(-1, 2), axis=0)) <= 16
    back = read_obj(tmp_path / "m.obj")
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(back.uv, mesh.uv)
    write_obj(tmp_path / "n.obj", TriMesh(mesh.vertices, mesh.faces))
    assert read_obj(tmp_path / "n.obj").uv is None


def test_ply_vertex_texture_coordinates_become_corner_uvs(tmp_path):
    (tmp_path / "t.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nproperty float s\nproperty float t\nelement face 1\n"
                                    "property list uchar int vertex_indices\nend_header\n"
                                    "0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n")
    np.testing.assert_array_equal(read_mesh(tmp_path / "t.ply").uv, [[[0, 0], [1, 0], [0, 1]]])


def _ply(body, header_extra="", fmt="ascii"):
    return (f"ply\nformat {fmt} 1.0\n{header_extra}element vertex 3\nproperty float x\nproperty float y\n"
            f"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n{body}").encode()


GOOD_BODY = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
BAD_PLY = [
    ("not-ply", b"hello", "not a PLY file"),
    ("no-end-header", b"ply\nformat ascii 1.0\nelement vertex 3\n", "PLY header has no end_header line"),
    ("count-too-large", _ply(GOOD_BODY).replace(b"vertex 3", b"vertex 99999999999"),
     "PLY header declares 100000000000 elements but the file has only"),
    ("bad-format", _ply(GOOD_BODY, fmt="weird"), "cannot read the PLY file"),
    ("bad-number", _ply("0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n"), "cannot read the PLY file"),
    ("early-end", _ply("0 0 0\n1 0 0\n"), "cannot read the PLY file"),
    ("binary-truncated", _ply("", fmt="binary_little_endian") + bytes(20), "cannot read the PLY file"),
    ("nan-vertex", _ply("0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n"), "vertex x/y/z contain NaN or infinite values"),
    ("index-out-of-range", _ply("0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n"), "face vertex indices must lie in 0..2"),
    ("two-corner-face", _ply("0 0 0\n1 0 0\n0 1 0\n2 0 1\n"), "face 0 has 2 vertices; faces need at least 3"),
    ("no-x", _ply(GOOD_BODY).replace(b"property float x\n", b"property float w\n"), "vertex element lacks the x properties"),
    ("no-faces-element", _ply("0 0 0\n1 0 0\n0 1 0\n").replace(b"element face 1\nproperty list uchar int vertex_indices\n", b""),
     "PLY file has no 'face' element"),
]


@pytest.mark.parametrize("data, message", [b[1:] for b in BAD_PLY], ids=[b[0] for b in BAD_PLY])
def test_malformed_ply(tmp_path, data, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(InputError, match=re.escape(message)) as info:
        read_mesh(path)
    assert str(path) in str(info.value)


def test_point_cloud_errors(tmp_path):
    with pytest.raises(InputError, match="PLY file does not exist"):
        read_point_cloud(tmp_path / "none.ply")
    with pytest.raises(InputError, match=re.escape("points must be an (N, 3) array, got shape (4, 2)")):
        write_point_cloud(tmp_path / "p.ply", np.zeros((4, 2)))
    with pytest.raises(InputError, match=re.escape("vertex property 'flag' must have one value per point (4)")):
        write_point_cloud(tmp_path / "p.ply", np.zeros((4, 3)), {"flag": np.zeros(3)})
    with pytest.raises(InputError, match="vertex property name 'x' must be an identifier other than x, y, z"):
        write_point_cloud(tmp_path / "p.ply", np.zeros((4, 3)), {"x": np.zeros(4)})
    with pytest.raises(InputError, match="has dtype complex128, which PLY cannot store"):
        write_point_cloud(tmp_path / "p.ply", np.zeros((4, 3)), {"c": np.zeros(4, complex)})
    assert not list(tmp_path.iterdir())


def test_semantic_mesh_errors(tmp_path):
    (tmp_path / "m.ply").write_text(ASCII_MESH)
    with pytest.raises(InputError, match="faces have no 'label' property"):
        read_semantic_mesh(tmp_path / "m.ply")
    (tmp_path / "l.ply").write_text(ASCII_MESH.replace("property int part", "property int label"))
    with pytest.raises(InputError, match="face label 9 does not index the 2 class names"):
        read_semantic_mesh(tmp_path / "l.ply")


BAD_OBJ = [
    ("bad-number", "v 0 0 zero\n", "line 1: 'v' values must be numbers"),
    ("short-vertex", "v 0 0\n", "line 1: 'v' needs 3 to 7 numbers, got 2"),
    ("nan-vertex", "v 0 nan 0\n", "line 1: 'v' contains NaN or infinite values"),
    ("index-zero", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4: face vertex index 0 is out of range (3 defined so far)"),
    ("index-ahead", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: face vertex index 4 is out of range"),
    ("negative-too-far", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n", "line 4: face vertex index -4 is out of range"),
    ("index-not-int", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.5\n", "line 4: face vertex index '3.5' is not an integer"),
    ("two-corners", "v 0 0 0\nv 1 0 0\nf 1 2\n", "line 3: a face needs at least 3 corners, got 2"),
    ("mixed-corners", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\n", "line 5: some corners of this face have texture"),
    ("mixed-faces", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 2 3\n", "line 6: faces mix corners with and without"),
    ("uv-out-of-range", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n", "line 5: face texture index 2 is out of range (1 defined"),
    ("no-faces", "v 0 0 0\n", "OBJ file has no faces"),
]


@pytest.mark.parametrize("text, message", [b[1:] for b in BAD_OBJ], ids=[b[0] for b in BAD_OBJ])
def test_malformed_obj(tmp_path, text, message):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(f"{path}: {message}")):
        read_obj(path)


def test_read_mesh_needs_a_known_suffix(tmp_path):
    with pytest.raises(InputError, match=re.escape("unsupported mesh format '.stl'; use .ply or .obj")):
        read_mesh(tmp_path / "m.stl")
    with pytest.raises(InputError, match="OBJ file does not exist"):
        read_mesh(tmp_path / "m.obj")
