"""Per-view alignment: shifted principal points and a shared focal error are found again, to a
fraction of a pixel, and exact cameras stay where they are."""
import numpy as np
import pytest

from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.formation import build_view_operator, render_view
from hifi3d.core.texture.registration import camera_groups, register_views
from hifi3d.core.types import Camera, TriMesh, View, look_at


def _quad() -> TriMesh:
    v = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return TriMesh(v, f, (v[:, :2] + 0.5)[f])


def _cube() -> TriMesh:
    """A unit cube, each face its own chart of a 3 x 2 atlas."""
    verts, faces, uvs = [], [], []
    for i, (axis, sign) in enumerate((a, s) for a in range(3) for s in (-1, 1)):
        c = np.zeros(3)
        c[axis] = 0.5 * sign
        u, v = sign * np.eye(3)[(axis + 1) % 3] * 0.5, np.eye(3)[(axis + 2) % 3] * 0.5
        x0, y0, e = (i % 3) / 3, (i // 3) / 2, 0.01
        corners = [(x0 + e, y0 + e), (x0 + 1 / 3 - e, y0 + e), (x0 + 1 / 3 - e, y0 + 0.5 - e), (x0 + e, y0 + 0.5 - e)]
        b = len(verts)
        verts += [c - u - v, c + u - v, c + u + v, c - u + v]
        for t in ((0, 1, 2), (0, 2, 3)):
            faces.append([b + k for k in t])
            uvs.append([corners[k] for k in t])
    return TriMesh(np.array(verts, np.float32), np.array(faces), np.array(uvs, np.float32))


def _render(mesh, gt, eyes, w, f, up):
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (w - 1) / 2], [0, 0, 1]])
    cams = [Camera(K, look_at(eye, np.zeros(3), up=up), w, w) for eye in eyes]
    return [View(f"v{i}", c, image=render_view(mesh, c, gt, 4 if len(gt) < 256 else 8)) for i, c in enumerate(cams)]


def _views(n=6, w=72, seed=0):
    a = 2 * np.pi * np.arange(n) / n
    eyes = np.stack([0.35 * np.cos(a), 0.35 * np.sin(a), np.full(n, 2.0)], 1)
    mesh = _quad()
    return mesh, _render(mesh, procedural_texture(256, seed), eyes, w, 110.0, (0, 1, 0))


def _cube_views(n=8, seed=0):
    """A cube seen from around, at two elevations, filling most of 96² photos."""
    a = 2 * np.pi * (np.arange(n) + 0.3) / n
    el = np.where(np.arange(n) % 2, 0.6, 0.35)
    eyes = 3.2 * np.stack([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)], 1)
    mesh = _cube()
    return mesh, _render(mesh, procedural_texture(192, seed), eyes, 96, 200.0, (0, 0, 1))


def _with_K(views, change):
    return [View(v.name, Camera(change(v.camera.K.copy(), i), v.camera.world_from_camera, v.camera.width,
                                v.camera.height), image=v.image) for i, v in enumerate(views)]


def _jittered(views, errors):
    def shift(K, i):
        K[:2, 2] += errors[i]
        return K
    return _with_K(views, shift)


def _focal_error(views, error):
    def scale(K, i):
        K[:2, :2] *= 1 + error
        return K
    return _with_K(views, scale)


def _build(mesh, size):
    return lambda views, progress, blur: [build_view_operator(mesh, v.camera, size, 2, v.image, blur) for v in views]


def _image_error(mesh, truth, views):
    """Mean over views of the RMS distance (photo pixels) between where the vertices project through
    the views' cameras and through the true ones."""
    errors = [v.camera.project(mesh.vertices)[0] - t.camera.project(mesh.vertices)[0] for v, t in zip(views, truth)]
    return float(np.mean([np.sqrt(np.mean(np.sum(e ** 2, 1))) for e in errors]))


@pytest.mark.parametrize("amplitude", [0.6, 2.5])
def test_jittered_principal_points_are_recovered(amplitude):
    mesh, views = _views()
    errors = np.random.default_rng(1).uniform(-amplitude, amplitude, (len(views), 2))
    aligned, report = register_views(mesh, _jittered(views, errors), _build(mesh, 144), rounds=3)
    assert all(a.converged for a in report.values())
    found = np.array([report[v.name].shift for v in views])
    residual = errors + found                      # what is left of each view's error
    # A shift common to all views of a flat target shows only at its outline, and reads to ±0.2 px.
    assert np.abs(residual - residual.mean(0)).max() < 0.1, residual
    assert all(abs(a.focal_scale - 1) < 5e-3 for a in report.values())     # a flat target: +0.40 % at 2.5 px


def test_exact_cameras_stay_put_and_an_exposure_difference_is_absorbed():
    mesh, views = _views(seed=2)
    views[1] = View(views[1].name, views[1].camera, image=views[1].image * 0.8)    # one view exposed darker
    aligned, report = register_views(mesh, views, _build(mesh, 144), rounds=1)
    shifts = np.array([a.shift for a in report.values()])
    assert np.abs(shifts).max() < 0.05, shifts
    # The gain also takes up the prediction's lost contrast, so the darker view shows against the others.
    others = np.median([a.gain for name, a in report.items() if name != "v1"])
    assert report["v1"].gain / others == pytest.approx(1 / 0.8, rel=0.03)
    assert all(abs(a.focal_scale - 1) < 1e-3 for a in report.values())


def test_a_focal_error_shared_by_all_views_is_recovered_and_exact_cameras_read_none():
    mesh, views = _cube_views()
    assert camera_groups(views) == [0] * len(views)
    exact, report = register_views(mesh, views, _build(mesh, 192))
    reads = np.array([a.scale for a in report.values()])       # each view's own scale, before the median
    assert abs(np.median(reads)) < 5e-4 and np.abs(reads).max() < 2e-3, reads     # the blur's bias stays out
    assert report["v0"].focal_scale == 1.0
    assert _image_error(mesh, views, exact) < 0.05
    for error in (0.01, -0.01):
        bad = _focal_error(views, error)
        aligned, report = register_views(mesh, bad, _build(mesh, 192))
        assert all(a.converged for a in report.values())
        left = (1 + error) * report["v0"].focal_scale - 1
        assert abs(left) < 0.004, left            # 1 % read to within 0.4 %
        assert _image_error(mesh, views, aligned) < 0.45 * _image_error(mesh, views, bad)


def test_the_bake_aligns_jittered_views_and_leaves_out_a_photo_of_something_else():
    from hifi3d.core.texture import super_resolve

    mesh, views = _views(seed=3)
    errors = np.random.default_rng(4).uniform(-1.0, 1.0, (len(views), 2))
    jittered = _jittered(views, errors)
    stranger = procedural_texture(256, 99)
    jittered[4] = View("v4", jittered[4].camera, image=render_view(mesh, views[4].camera, stranger[::-1, ::-1], 8))
    result = super_resolve(mesh, jittered, 160, "blend")
    assert list(result.left_out) == ["v4"] and "does not match the other views" in result.left_out["v4"]
    kept = [i for i in range(len(views)) if i != 4]
    residual = errors[kept] + np.array([result.shifts[f"v{i}"] for i in kept])
    assert np.abs(residual - residual.mean(0)).max() < 0.25, residual


def test_the_bake_reports_the_focal_correction():
    from hifi3d.core.texture import super_resolve

    mesh, views = _cube_views()
    result = super_resolve(mesh, _focal_error(views, 0.01), 256, "blend")
    assert set(result.focal_scales) == {v.name for v in views}
    assert abs((1 + 0.01) * (1 + result.focal_change) - 1) < 0.004, result.focal_change
    assert super_resolve(mesh, views, 256, "blend").focal_scales == {}
