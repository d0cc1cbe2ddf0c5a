"""The texture size settled before any work: automatic size, and refusals the photos decide."""
import numpy as np
import pytest

from hifi3d.core.errors import InputError
from hifi3d.core.texture.scale import AUTO_SCALE, MAX_SIZE, MIN_SCALE, auto_size, check_scale, texture_size
from hifi3d.core.types import Camera, TriMesh, look_at


def _quad(uv=True) -> TriMesh:
    v = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return TriMesh(v, f, (v[:, :2] + 0.5)[f] if uv else None)


def _camera(pixels_across_quad: float) -> Camera:
    """Looks at the unit quad from z = 2; the quad spans ``pixels_across_quad`` pixels."""
    w = int(pixels_across_quad) + 8
    f = 2.0 * pixels_across_quad
    return Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (w - 1) / 2], [0, 0, 1]]),
                  look_at(np.array([0, 0, 2.0]), np.zeros(3), up=(0, 1, 0)), w, w)


def test_auto_is_the_largest_size_at_or_below_x4():
    # One photo pixel per texel of a 40² texture: N0 = 40, so automatic is 160 = x4.
    assert texture_size(_quad(), [_camera(40)], "auto") == int(AUTO_SCALE * 40)
    assert auto_size(40.0) == 160 and auto_size(1.0) == 16 and auto_size(1e6) == MAX_SIZE


def test_sizes_the_photos_cannot_serve_are_refused_with_a_size_that_works():
    cams = [_camera(40)]
    assert texture_size(_quad(), cams, 128) == 128
    with pytest.raises(InputError, match=r"already resolve a 32x32.*up to 160, or automatic"):
        texture_size(_quad(), cams, 32)
    with pytest.raises(InputError, match=r"see too little.*about 160 \(or automatic\)"):
        texture_size(_quad(), cams, 4096)
    check_scale(MIN_SCALE, 100)                     # the limit itself is allowed


def test_a_mesh_without_uvs_is_measured_on_a_probe_unwrap():
    # xatlas packs the two triangles with padding, so N0 differs from the UV'd quad's but stays close.
    size = texture_size(_quad(uv=False), [_camera(40)], "auto")
    assert 0.5 * 160 <= size <= 2.0 * 160


def test_cli_size_auto_bakes_at_x4_and_records_the_size(tmp_path, capfd):
    import json

    from hifi3d.core import ViewSet, cli, io
    from hifi3d.core.synth.textures import procedural_texture
    from hifi3d.core.texture.formation import render_view
    from hifi3d.core.types import View

    mesh, cam = _quad(), _camera(40)
    photo = render_view(mesh, cam, procedural_texture(160, 2), 4)
    io.write_obj(tmp_path / "quad.obj", mesh)
    io.write_views_folder(tmp_path / "views", ViewSet([View("v", cam, depth=np.zeros((cam.height, cam.width),
                                                                                      np.float32), image=photo)]))
    out = tmp_path / "t.png"
    assert cli.main(["texture", str(tmp_path / "quad.obj"), str(tmp_path / "views"), "--size", "auto",
                     "--method", "blend", "--output", str(out)]) == 0
    assert "size: 160x160 (automatic" in capfd.readouterr().err
    stats = json.loads(out.with_suffix(".json").read_text())
    assert stats["size"] == 160 and stats["view_shifts_px"] == {}     # one view: nothing to align to
    assert stats["view_focal_scales"] == {}
    from hifi3d.core.io.images import read_image
    assert read_image(out).shape[:2] == (160, 160)


def test_cli_size_junk_is_one_line_naming_the_value(tmp_path, capfd):
    from hifi3d.core import cli

    with pytest.raises(SystemExit) as exit_:
        cli.main(["texture", "m.obj", "views", "--size", "big", "--output", str(tmp_path / "t.png")])
    assert exit_.value.code == 2
    lines = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert lines[-1].endswith("argument --size: 'big' is not a size; give a number of texels or auto")
    assert not list(tmp_path.iterdir())
