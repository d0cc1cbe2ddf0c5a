"""sRGB curves, image files, and atomic writes (no partial outputs, targets kept on failure)."""
import json

import numpy as np
import pytest
from PIL import Image

from hifi3d.core import InputError
from hifi3d.core.io import atomic_write, linear_to_srgb, read_image, srgb_to_linear, write_json, write_texture_png


def test_srgb_curves_match_iec_61966_2_1():
    np.testing.assert_allclose(srgb_to_linear([0.0, 0.04045, 0.5, 1.0]),
                               [0.0, 0.04045 / 12.92, 0.21404114, 1.0], rtol=1e-6)
    np.testing.assert_allclose(linear_to_srgb([0.0, 0.0031308, 0.21404114, 1.0]),
                               [0.0, 0.0031308 * 12.92, 0.5, 1.0], rtol=1e-6)
    x = np.linspace(0, 1, 10001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=2e-6)
    # the two pieces meet: no jump at the threshold
    assert abs(float(srgb_to_linear(0.04045 + 1e-7)) - float(srgb_to_linear(0.04045))) < 1e-7


def test_every_8bit_level_survives_write_and_read(tmp_path):
    levels = np.arange(256) / 255.0
    texture = srgb_to_linear(np.stack([levels, levels[::-1], levels], 1)[None].repeat(2, 0))
    write_texture_png(tmp_path / "t.png", texture)
    stored = np.asarray(Image.open(tmp_path / "t.png"))
    assert stored.dtype == np.uint8 and stored.shape == (2, 256, 3)
    np.testing.assert_array_equal(stored[0, :, 0], np.arange(256))
    np.testing.assert_allclose(read_image(tmp_path / "t.png"), texture, atol=1e-6)


def test_texture_values_outside_0_1_and_nan_are_clamped(tmp_path):
    write_texture_png(tmp_path / "t.png", np.array([[[-1.0, 2.0, np.nan]]], np.float32))
    assert np.asarray(Image.open(tmp_path / "t.png")).tolist() == [[[0, 255, 0]]]
    with pytest.raises(InputError, match=r"texture must be a linear float \(H, W, 3\) array, got shape \(4, 4\)"):
        write_texture_png(tmp_path / "u.png", np.zeros((4, 4)))


def test_grey_16bit_and_alpha_images_read_as_rgb(tmp_path):
    Image.fromarray(np.array([[0, 65535]], np.uint16)).save(tmp_path / "g.png")
    np.testing.assert_allclose(read_image(tmp_path / "g.png"), [[[0, 0, 0], [1, 1, 1]]])
    Image.fromarray(np.array([[[255, 0, 0, 7]]], np.uint8)).save(tmp_path / "a.png")
    np.testing.assert_allclose(read_image(tmp_path / "a.png"), [[[1, 0, 0]]])
    (tmp_path / "x.png").write_bytes(b"junk")
    with pytest.raises(InputError, match="x.png: cannot read the image"):
        read_image(tmp_path / "x.png")


def test_atomic_write_replaces_only_on_success(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".txt" and tmp != target
            tmp.write_text("half")
            raise RuntimeError("job failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    with atomic_write(target) as tmp:
        tmp.write_text("new")
        assert target.read_text() == "old"  # not visible until the block ends
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_atomic_write_reports_unwritable_targets(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="cannot create the folder"):
        with atomic_write(tmp_path / "file" / "sub" / "out.txt") as tmp:
            tmp.write_text("never")


def test_write_json_is_strict_and_numpy_aware(tmp_path):
    write_json(tmp_path / "s.json", {"gap": np.float32(0.5), "n": np.int64(3), "bad": float("nan"),
                                     "v": np.arange(3), "ok": np.bool_(True)})
    text = (tmp_path / "s.json").read_text()
    assert json.loads(text) == {"gap": 0.5, "n": 3, "bad": None, "v": [0, 1, 2], "ok": True}
    assert "NaN" not in text
