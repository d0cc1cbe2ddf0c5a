"""COLMAP workspaces: binary/text layouts as COLMAP writes them, the +0.5 pixel shift, pose
inversion, dense depth maps, layouts and errors."""
import re
import shutil
import struct

import numpy as np
import pytest
from PIL import Image

from hifi3d.core import InputError
from hifi3d.core.io import read_colmap, read_scene, srgb_to_linear, write_colmap
from hifi3d.core.io.colmap_depth import read_colmap_array, write_colmap_array
from hifi3d.core.synth.primitive_views import box_on_ground

W, H = 16, 12


def sample_viewset():
    vs = box_on_ground(n_views=3, width=W, height=H, seed=5)
    vs.views[2].image = srgb_to_linear(np.random.default_rng(2).integers(0, 256, (H, W, 3)) / 255.0)
    return vs


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_keeps_intrinsics_poses_and_depth(tmp_path, binary):
    vs = sample_viewset()
    write_colmap(tmp_path / "ws", vs, binary=binary)
    assert (tmp_path / "ws" / "sparse" / ("cameras.bin" if binary else "cameras.txt")).is_file()
    back = read_scene(tmp_path / "ws")
    assert [v.name for v in back] == ["0000", "0001", "0002"]
    for a, b in zip(vs, back):
        np.testing.assert_allclose(b.camera.K, a.camera.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.camera.world_from_camera, a.camera.world_from_camera, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.depth, a.depth)
        assert b.classes is None
    np.testing.assert_allclose(back[2].image, vs[2].image, atol=1e-6)
    assert back[0].image is None


def test_written_cameras_use_colmap_pixel_centres(tmp_path):
    vs = sample_viewset()
    write_colmap(tmp_path / "ws", vs, binary=False)
    line = next(l for l in (tmp_path / "ws/sparse/cameras.txt").read_text().splitlines() if not l.startswith("#"))
    cam_id, model, width, height, fx, fy, cx, cy = line.split()
    K = vs[0].camera.K
    assert (model, int(width), int(height)) == ("PINHOLE", W, H)
    assert (float(fx), float(fy), float(cx), float(cy)) == (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)


def _cameras_bin(*cameras):
    out = struct.pack("<Q", len(cameras))
    for cam_id, model_id, w, h, params in cameras:
        out += struct.pack("<iiQQ", cam_id, model_id, w, h) + struct.pack(f"<{len(params)}d", *params)
    return out


def _images_bin(*images):
    out = struct.pack("<Q", len(images))
    for image_id, q, t, cam_id, name, points in images:
        out += struct.pack("<idddddddi", image_id, *q, *t, cam_id) + name.encode() + b"\0"
        out += struct.pack("<Q", len(points)) + b"".join(struct.pack("<ddq", *p) for p in points)
    return out


def _depth_bin(depth):
    """COLMAP's dense array layout written independently: header, then column-major (W, H, 1)."""
    h, w = depth.shape
    return f"{w}&{h}&1&".encode() + np.asarray(depth, "<f4").T.reshape(-1, order="F").tobytes()


Q90Z = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))  # (w, x, y, z): 90 degrees about z


def _workspace(root, cameras_bin, images_bin, depth=None, depth_kind="geometric", name="a.jpg"):
    (root / "sparse").mkdir(parents=True)
    (root / "sparse/cameras.bin").write_bytes(cameras_bin)
    (root / "sparse/images.bin").write_bytes(images_bin)
    if depth is not None:
        (root / "stereo/depth_maps").mkdir(parents=True)
        (root / f"stereo/depth_maps/{name}.{depth_kind}.bin").write_bytes(_depth_bin(depth))
    return root


def test_binary_model_as_colmap_writes_it(tmp_path):
    depth = np.arange(H * W, dtype=np.float32).reshape(H, W) / 10
    cams = _cameras_bin((7, 2, W, H, (40.0, 8.0, 6.0, 0.0)))  # SIMPLE_RADIAL with k = 0
    imgs = _images_bin((3, Q90Z, (1.0, 2.0, 3.0), 7, "a.jpg", [(1.5, 2.5, -1), (3.0, 4.0, 12)]))
    vs = read_colmap(_workspace(tmp_path / "ws", cams, imgs, depth))
    (view,) = vs.views
    assert view.name == "a"
    np.testing.assert_array_equal(view.camera.K, [[40, 0, 7.5], [0, 40, 5.5], [0, 0, 1]])
    R_cw = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(view.camera.world_from_camera[:3, :3], R_cw.T, atol=1e-15)
    np.testing.assert_allclose(view.camera.world_from_camera[:3, 3], -R_cw.T @ [1, 2, 3], atol=1e-15)
    np.testing.assert_array_equal(view.depth, depth)


def test_text_model_with_comments_and_empty_points_lines(tmp_path):
    (tmp_path / "sparse/0").mkdir(parents=True)
    (tmp_path / "sparse/0/cameras.txt").write_text(
        "# Camera list\n1 OPENCV 16 12 50 60 8 6 0 0 0 0\n2 SIMPLE_PINHOLE 16 12 30 8.5 6.5\n")
    (tmp_path / "sparse/0/images.txt").write_text(
        "# Image list\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "2 1 0 0 0 0 0 5 2 sub dir/b.png\n1 2 3 4\n"
        "1 1 0 0 0 0 0 0 1 a.png\n\n")
    vs = read_scene(tmp_path)
    assert [v.name for v in vs] == ["a", "sub dir/b"]  # sorted by image id; names may hold spaces
    np.testing.assert_array_equal(vs[0].camera.K, [[50, 0, 7.5], [0, 60, 5.5], [0, 0, 1]])
    np.testing.assert_array_equal(vs[1].camera.K, [[30, 0, 8], [0, 30, 6], [0, 0, 1]])
    np.testing.assert_array_equal(vs[1].camera.center, [0, 0, -5])
    assert vs[0].depth is None and vs[0].image is None


def test_dense_array_layout_is_column_major_over_width_height_channels(tmp_path):
    path = tmp_path / "d.bin"
    path.write_bytes(b"3&2&1&" + np.array([1, 2, 3, 4, 5, 6], "<f4").tobytes())
    np.testing.assert_array_equal(read_colmap_array(path), [[1, 2, 3], [4, 5, 6]])
    path.write_bytes(b"2&1&2&" + np.array([1, 2, 3, 4], "<f4").tobytes())  # channel planes
    np.testing.assert_array_equal(read_colmap_array(path), [[[1, 3], [2, 4]]])
    a = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "e.bin", a)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "e.bin"), a)


def test_geometric_preferred_then_photometric(tmp_path):
    cams = _cameras_bin((1, 1, W, H, (40.0, 40.0, 8.0, 6.0)))
    imgs = _images_bin((1, (1, 0, 0, 0), (0, 0, 0), 1, "a.jpg", []))
    ws = _workspace(tmp_path / "ws", cams, imgs, np.full((H, W), 2.0), "photometric")
    assert read_colmap(ws)[0].depth[0, 0] == 2.0
    (ws / "stereo/depth_maps/a.jpg.geometric.bin").write_bytes(_depth_bin(np.full((H, W), 3.0)))
    assert read_colmap(ws)[0].depth[0, 0] == 3.0


@pytest.mark.parametrize("layout", ["dense", "dense/0"])
def test_project_folders_with_dense_workspaces(tmp_path, layout):
    write_colmap(tmp_path / "project" / layout, sample_viewset())
    (tmp_path / "project/sparse/0").mkdir(parents=True)  # the undistorted-less SfM model is ignored
    vs = read_scene(tmp_path / "project")
    assert len(vs) == 3 and vs[0].depth is not None


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_project_layout_reads_the_undistorted_dense_workspace(tmp_path, binary):
    """``images/`` + ``sparse/0`` (distorted SIMPLE_RADIAL, as SfM leaves it) + ``dense/0`` (undistorted)."""
    project = tmp_path / "project"
    vs = sample_viewset()
    write_colmap(project / "dense" / "0", vs, binary=binary)
    (project / "images").mkdir()
    for i in range(3):
        Image.fromarray(np.zeros((H + 2, W + 2, 3), np.uint8)).save(project / "images" / f"{i:04d}.png")
    (project / "sparse/0").mkdir(parents=True)
    (project / "sparse/0/cameras.txt").write_text(f"1 SIMPLE_RADIAL {W + 2} {H + 2} 41 9 7 -0.08\n")
    (project / "sparse/0/images.txt").write_text(
        "".join(f"{i + 1} 1 0 0 0 0 0 {i} 1 {i:04d}.png\n\n" for i in range(3)))
    for scene in (project, project / "dense", project / "dense" / "0"):
        back = read_scene(scene)
        assert [v.name for v in back] == ["0000", "0001", "0002"]
        np.testing.assert_allclose(back[1].camera.K, vs[1].camera.K, atol=1e-12)
        np.testing.assert_array_equal(back[1].depth, vs[1].depth)
        np.testing.assert_allclose(back[2].image, vs[2].image, atol=1e-6)
    # Without the dense workspace the project's distorted model is what there is: its photos are undistorted.
    shutil.rmtree(project / "dense")
    back = read_scene(project)
    assert [v.name for v in back] == ["0000", "0001", "0002"] and back[0].depth is None
    assert back[0].image.shape == (H + 2, W + 2, 3) and back[0].camera.K[0, 0] >= 41


def test_reduced_resolution_depth_rescales_camera_and_photo(tmp_path):
    vs = sample_viewset()
    write_colmap(tmp_path / "ws", vs)
    half = np.full((H // 2, W // 2), 4.0, np.float32)
    write_colmap_array(tmp_path / "ws/stereo/depth_maps/0002.png.geometric.bin", half)
    view = read_colmap(tmp_path / "ws")[2]
    K = vs[2].camera.K
    assert (view.camera.width, view.camera.height) == (W // 2, H // 2)
    np.testing.assert_allclose(view.camera.K[0], [K[0, 0] / 2, 0, (K[0, 2] + 0.5) / 2 - 0.5])
    assert view.image.shape == (H // 2, W // 2, 3)
    np.testing.assert_allclose(view.image[0, 0], vs[2].image[:2, :2].mean((0, 1)), atol=1e-6)


def test_photo_must_match_the_camera(tmp_path):
    write_colmap(tmp_path / "ws", sample_viewset())
    Image.fromarray(np.zeros((5, 5, 3), np.uint8)).save(tmp_path / "ws/images/0002.png")
    with pytest.raises(InputError, match=re.escape("images/0002.png: photo is 5x5 but camera 3 is 16x12")):
        read_colmap(tmp_path / "ws")


def _bad_workspace(tmp_path, cameras=None, images=None, depth_bytes=None):
    cams = cameras if cameras is not None else _cameras_bin((1, 1, W, H, (40.0, 40.0, 8.0, 6.0)))
    imgs = images if images is not None else _images_bin((1, (1, 0, 0, 0), (0, 0, 0), 1, "a.jpg", []))
    ws = _workspace(tmp_path / "ws", cams, imgs, np.ones((H, W)))
    if depth_bytes is not None:
        (ws / "stereo/depth_maps/a.jpg.geometric.bin").write_bytes(depth_bytes)
    return ws


BAD = [
    ("full-opencv-model", dict(cameras=_cameras_bin((1, 6, W, H, (40, 40, 8, 6) + (0.0,) * 8))),
     "cameras.bin: camera 1 (FULL_OPENCV): this camera model is not supported (supported: SIMPLE_PINHOLE, PINHOLE, "
     "SIMPLE_RADIAL, RADIAL, OPENCV); run colmap image_undistorter first"),
    ("fisheye-model", dict(cameras=_cameras_bin((1, 5, W, H, (40, 40, 8, 6, 0, 0, 0, 0)))),
     "camera 1 (OPENCV_FISHEYE): this camera model is not supported"),
    ("distortion-folds", dict(cameras=_cameras_bin((1, 2, W, H, (40.0, 8.0, 6.0, -20.0)))),
     "camera 1 (SIMPLE_RADIAL): the lens distortion folds over inside the photo (two rays meet in one pixel); run "
     "colmap image_undistorter first"),
    ("unknown-model-id", dict(cameras=_cameras_bin((1, 42, W, H, ()))), "cameras.bin: camera 1: unknown camera model id 42"),
    ("cameras-truncated", dict(cameras=_cameras_bin((1, 1, W, H, (40.0, 40.0, 8.0, 6.0)))[:-3]),
     "cameras.bin: file is truncated (needs 32 more bytes for camera 1 parameters at byte 32, has 29)"),
    ("camera-count-huge", dict(cameras=struct.pack("<Q", 2 ** 62)), "cameras.bin: file is truncated"),
    ("camera-nan", dict(cameras=_cameras_bin((1, 1, W, H, (np.nan, 40.0, 8.0, 6.0)))),
     "cameras.bin: camera 1: parameters contain NaN or infinite values"),
    ("camera-size-zero", dict(cameras=_cameras_bin((1, 1, 0, H, (40.0, 40.0, 8.0, 6.0)))),
     "cameras.bin: camera 1: image size 0x12 must be positive"),
    ("image-missing-camera", dict(images=_images_bin((1, (1, 0, 0, 0), (0, 0, 0), 9, "a.jpg", []))),
     "images.bin: image 1 (a.jpg): CAMERA_ID 9 is not in cameras.bin"),
    ("image-zero-quaternion", dict(images=_images_bin((1, (0, 0, 0, 0), (0, 0, 0), 1, "a.jpg", []))),
     "images.bin: image 1: rotation quaternion (QW QX QY QZ) must be non-zero"),
    ("image-name-unterminated", dict(images=struct.pack("<Qidddddddi", 1, 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a.jpg" * 4),
     "images.bin: file is truncated (unterminated image 1 name at byte 72)"),
    ("image-points-truncated", dict(images=_images_bin((1, (1, 0, 0, 0), (0, 0, 0), 1, "a.jpg", [(1, 2, 3)]))[:-1]),
     "images.bin: file is truncated (needs 24 more bytes for image 1 points"),
    ("image-name-escapes", dict(images=_images_bin((1, (1, 0, 0, 0), (0, 0, 0), 1, "../a.jpg", []))),
     "images.bin: image 1: image NAME must be relative to the images folder"),
    ("no-images", dict(images=struct.pack("<Q", 0)), "images.bin: the model has no registered images"),
    ("depth-no-header", dict(depth_bytes=b"\x00" * 64), "a.jpg.geometric.bin: depth map has no 'width&height&channels&' header"),
    ("depth-bad-header", dict(depth_bytes=b"a&b&c&" + b"\x00" * 8), "a.jpg.geometric.bin: depth map header b'a&b&c&' must be"),
    ("depth-truncated", dict(depth_bytes=_depth_bin(np.ones((H, W)))[:-4]),
     "a.jpg.geometric.bin: depth map is truncated or padded: header says 16x12x1 float32 (768 bytes) but the file has 764"),
    ("depth-channels", dict(depth_bytes=b"16&12&3&" + bytes(16 * 12 * 3 * 4)), "a.jpg.geometric.bin: depth map must have one channel"),
    ("depth-negative", dict(depth_bytes=_depth_bin(-np.ones((H, W)))), "a.jpg.geometric.bin: depth map: depth has 192 negative"),
]


@pytest.mark.parametrize("kwargs, message", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_malformed_binary_workspace(tmp_path, kwargs, message):
    ws = _bad_workspace(tmp_path, **kwargs)
    with pytest.raises(InputError, match=re.escape(message)):
        read_scene(ws)


BAD_TEXT = [
    ("camera-short-line", "1 PINHOLE 16\n", None, "cameras.txt: line 1: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"),
    ("camera-bad-number", "1 PINHOLE 16 12 40 x 8 6\n", None, "cameras.txt: line 1: a camera parameter must be a float, got 'x'"),
    ("camera-param-count", "1 PINHOLE 16 12 40 40 8\n", None, "cameras.txt: line 1: camera 1: model PINHOLE has 4 parameters, got 3"),
    ("camera-unknown-model", "1 FANCY 16 12 1\n", None, "cameras.txt: line 1: camera 1: unknown camera model 'FANCY'"),
    ("image-short-line", None, "1 1 0 0 0 0 0 0\n", "images.txt: line 1: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"),
    ("image-inf", None, "1 1 0 0 0 inf 0 0 1 a.jpg\n\n", "images.txt: line 1: image 1: pose contains NaN or infinite values"),
    ("image-bad-id", None, "one 1 0 0 0 0 0 0 1 a.jpg\n\n", "images.txt: line 1: IMAGE_ID must be a int, got 'one'"),
]


@pytest.mark.parametrize("cameras, images, message", [b[1:] for b in BAD_TEXT], ids=[b[0] for b in BAD_TEXT])
def test_malformed_text_model(tmp_path, cameras, images, message):
    (tmp_path / "sparse").mkdir()
    (tmp_path / "sparse/cameras.txt").write_text(cameras or "1 PINHOLE 16 12 40 40 8 6\n")
    (tmp_path / "sparse/images.txt").write_text(images or "1 1 0 0 0 0 0 0 1 a.jpg\n\n")
    with pytest.raises(InputError, match=re.escape(message)):
        read_colmap(tmp_path)


def test_not_a_workspace(tmp_path):
    (tmp_path / "sparse").mkdir()
    (tmp_path / "sparse/cameras.bin").write_bytes(b"")
    with pytest.raises(InputError, match="not a COLMAP workspace"):
        read_colmap(tmp_path)
    shutil.rmtree(tmp_path / "sparse")
    with pytest.raises(InputError, match="neither a views folder"):
        read_scene(tmp_path)


def _through_lens(lens, u, v):
    """Invert ``lens.distort`` by fixed-point iteration (written here apart from the reader)."""
    xd, yd = (u + 0.5 - lens.cx) / lens.fx, (v + 0.5 - lens.cy) / lens.fy
    x, y = xd.copy(), yd.copy()
    for _ in range(50):
        dx, dy = lens.distort(x, y)
        x, y = x - (dx - xd), y - (dy - yd)
    return x, y


@pytest.mark.parametrize("model_id, params", [(2, (60.0, 40.5, 30.5, -0.12)), (3, (60.0, 40.5, 30.5, 0.08, 0.02)),
                                              (4, (62.0, 58.0, 40.5, 30.5, -0.1, 0.01, 0.002, -0.001))])
def test_distorted_sfm_photos_are_undistorted_onto_a_pinhole_camera(tmp_path, model_id, params):
    """A photo of a pattern fixed on the rays reads back, on the pinhole camera, as that pattern."""
    from hifi3d.core.io.colmap_model import CAMERA_MODELS
    from hifi3d.core.io.colmap_undistort import Lens

    w, h = 81, 61
    lens = Lens.of(CAMERA_MODELS[model_id][0], params)

    def pattern(x, y):   # smooth, over normalised ray coordinates
        return 0.5 + 0.4 * np.sin(9 * x) * np.cos(7 * y)

    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = _through_lens(lens, u, v)
    photo = np.repeat(pattern(x, y)[..., None], 3, axis=2)
    ws = tmp_path / "ws"
    _workspace(ws, _cameras_bin((1, model_id, w, h, params)),
               _images_bin((1, (1, 0, 0, 0), (0, 0, 0), 1, "a.png", [])))
    (ws / "images").mkdir()
    Image.fromarray(np.round(255 * photo).astype(np.uint8)).save(ws / "images/a.png")
    view = read_scene(ws).views[0]
    K = view.camera.K
    assert K[0, 0] >= lens.fx - 1e-9 and K[1, 1] >= lens.fy - 1e-9     # never a coarser centre
    expected = pattern((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    err = np.abs(view.image[..., 0] - srgb_to_linear(np.round(255 * expected) / 255.0))   # stored as 8-bit sRGB
    assert np.median(err) < 0.01 and np.percentile(err, 99) < 0.05, (np.median(err), err.max())
