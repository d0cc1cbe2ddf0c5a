"""Camera geometry and the plain data types."""
import subprocess
import sys

import numpy as np
import pytest

from hifi3d.core import Camera, InputError, SemanticMesh, TriMesh, View
from hifi3d.core.progress import Progress
from hifi3d.core.errors import Cancelled
from hifi3d.core.types import look_at


def make_camera():
    K = [[300.0, 0, 159.5], [0, 310.0, 119.5], [0, 0, 1]]
    return Camera(K, look_at([3, -2, 2], [0, 0, 0]), 320, 240)


def test_project_unproject_round_trip(rng):
    cam = make_camera()
    pts = rng.uniform(-1, 1, (200, 3))
    uv, z = cam.project(pts)
    assert np.all(z > 0)
    back = cam.unproject(uv, z)
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_rays_hit_projected_pixels():
    cam = make_camera()
    origin, d = cam.rays(normalize=False)
    p = origin + 2.5 * d[17, 33]
    uv, z = cam.project(p[None])
    np.testing.assert_allclose(uv[0], [33, 17], atol=1e-9)
    assert z[0] == pytest.approx(2.5)


def test_scaled_camera_keeps_pixel_centres_aligned():
    cam = make_camera()
    big = cam.scaled(4)
    pts = np.array([[0.1, 0.2, 0.3]])
    uv, _ = cam.project(pts)
    uv4, _ = big.project(pts)
    # LR pixel centre u maps to the middle of its 4x4 HR block: 4u + 1.5
    np.testing.assert_allclose(uv4, 4 * uv + 1.5, atol=1e-9)
    assert (big.width, big.height) == (1280, 960)


@pytest.mark.parametrize("kwargs, match", [
    (dict(K=np.eye(3) * [[1], [1], [0]]), "K"),
    (dict(K=[[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), "NaN"),
    (dict(world_from_camera=np.diag([1, 1, -1, 1])), "rotation"),
    (dict(width=0), "size"),
])
def test_camera_rejects_bad_values(kwargs, match):
    args = dict(K=np.diag([100.0, 100.0, 1.0]), world_from_camera=np.eye(4), width=10, height=10)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        Camera(**args)


def test_watertight_and_labels():
    # a tetrahedron, consistently oriented
    v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    f = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    assert TriMesh(v, f).is_watertight()
    assert not TriMesh(v, f[:3]).is_watertight()
    flipped = [[0, 1, 2]] + f[1:]
    assert not TriMesh(v, flipped).is_watertight()
    m = SemanticMesh(v, f, face_labels=[1, 2, 2, 1], class_names=["free", "a", "b"])
    assert m.face_labels.dtype == np.int32
    with pytest.raises(InputError):
        TriMesh(v, [[0, 1, 7]])


def test_edge_counts_are_the_sorted_rows_and_their_multiplicity():
    rng = np.random.default_rng(3)
    faces = rng.integers(0, 40, (300, 3))
    edges, counts = TriMesh(rng.random((40, 3)), faces).edge_counts()
    rows = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    want, want_counts = np.unique(rows, axis=0, return_counts=True)
    np.testing.assert_array_equal(edges, want)
    np.testing.assert_array_equal(counts, want_counts)


def test_label_map_probabilities():
    cam = Camera(np.diag([10.0, 10.0, 1.0]), np.eye(4), 3, 1)
    view = View("v", cam, classes=np.array([[0, 2, 255]], np.uint8))
    p = view.class_probabilities(3)
    np.testing.assert_array_equal(p[0], [[0, 0, 0], [0, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(view.sky_mask()[0], [True, False, False])


def test_progress_sub_ranges_and_cancel():
    seen = []
    p = Progress(lambda f, m: seen.append(round(f, 3)))
    p.sub(0.5, 1.0).sub(0.0, 0.5)(1.0, "x")
    assert seen == [0.75]
    flag = {"stop": False}
    q = Progress(None, lambda: flag["stop"])
    q(0.1, "ok")
    flag["stop"] = True
    with pytest.raises(Cancelled):
        q(0.2, "stop")


def test_core_imports_without_blender():
    code = ("import sys, hifi3d.core, hifi3d.core.io, hifi3d.core.cli;"
            "assert 'bpy' not in sys.modules, 'core imported bpy'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_look_at_frames_the_target_with_image_up_along_up():
    K = [[300.0, 0, 159.5], [0, 310.0, 119.5], [0, 0, 1]]
    eye = np.array([3.0, -2.0, 2.0])
    cam = Camera(K, look_at(eye, [0, 0, 0]), 320, 240)
    (uv, above), z = cam.project(np.array([[0.0, 0, 0], [0, 0, 1]]))
    np.testing.assert_allclose(uv, [159.5, 119.5], atol=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm(eye))
    assert above[0] == pytest.approx(159.5) and above[1] < 119.5  # world up is image up
    turned = look_at(eye, [0, 0, 0], roll=np.pi / 2)[:3, :3]
    np.testing.assert_allclose(turned[:, :2], cam.world_from_camera[:3, [1, 0]] * [1, -1], atol=1e-12)


def test_look_at_takes_the_fallback_up_along_up():
    with np.errstate(invalid="ignore"):
        assert np.isnan(look_at([0, 0, 5], [0, 0, 0])).any()  # looking straight down: +z gives no roll
    pose = look_at([0, 0, 5], [0, 0, 0], fallback=((0, 1, 0), 0.95))
    np.testing.assert_allclose(pose[:3, :3], [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-12)
