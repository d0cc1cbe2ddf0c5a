"""Per-view alignment: shifted principal points are found again, to a fraction of a pixel."""
import numpy as np
import pytest

from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.formation import build_view_operator, render_view
from hifi3d.core.texture.registration import register_views
from hifi3d.core.types import Camera, TriMesh, View, look_at


def _quad() -> TriMesh:
    v = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return TriMesh(v, f, (v[:, :2] + 0.5)[f])


def _views(n=6, w=72, seed=0):
    mesh, gt = _quad(), procedural_texture(256, seed)
    views = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([0.35 * np.cos(a), 0.35 * np.sin(a), 2.0])
        K = np.array([[110.0, 0, (w - 1) / 2], [0, 110.0, (w - 1) / 2], [0, 0, 1]])
        cam = Camera(K, look_at(eye, np.zeros(3), up=(0, 1, 0)), w, w)
        views.append(View(f"v{i}", cam, image=render_view(mesh, cam, gt, 8)))
    return mesh, views


def _jittered(views, errors):
    out = []
    for v, e in zip(views, errors):
        K = v.camera.K.copy()
        K[:2, 2] += e
        out.append(View(v.name, Camera(K, v.camera.world_from_camera, v.camera.width, v.camera.height), image=v.image))
    return out


def _build(mesh):
    return lambda views, progress: [build_view_operator(mesh, v.camera, 144, 2, v.image) for v in views]


@pytest.mark.parametrize("amplitude", [0.6, 2.5])
def test_jittered_principal_points_are_recovered_up_to_their_common_mean(amplitude):
    mesh, views = _views()
    errors = np.random.default_rng(1).uniform(-amplitude, amplitude, (len(views), 2))
    aligned, report = register_views(_jittered(views, errors), _build(mesh), rounds=3)
    assert all(a.converged for a in report.values())
    found = np.array([report[v.name].shift for v in views])
    residual = errors + found                      # what is left of each view's error
    residual -= residual.mean(0)                   # a shift common to all views is not observable
    assert np.abs(residual).max() < 0.1, residual
    np.testing.assert_allclose(found.mean(0), 0.0, atol=1e-9)   # the cameras' mean stays where it was


def test_exact_cameras_stay_put_and_an_exposure_difference_is_absorbed():
    mesh, views = _views(seed=2)
    views[1] = View(views[1].name, views[1].camera, image=views[1].image * 0.8)    # one view exposed darker
    aligned, report = register_views(views, _build(mesh), rounds=1)
    shifts = np.array([a.shift for a in report.values()])
    assert np.abs(shifts).max() < 0.05, shifts
    # The gain also takes up the prediction's lost contrast, so the darker view shows against the others.
    others = np.median([a.gain for name, a in report.items() if name != "v1"])
    assert report["v1"].gain / others == pytest.approx(1 / 0.8, rel=0.03)
    assert [v.camera.K[0, 0] for v in aligned] == [v.camera.K[0, 0] for v in views]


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
