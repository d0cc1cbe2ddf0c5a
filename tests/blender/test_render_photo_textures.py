"""tools/render_photo_textures.py: photo-like training textures from Cycles renders of random scenes."""
import pathlib
import subprocess
import sys

import numpy as np

from hifi3d.core.training.texture import photo_textures

TOOL = pathlib.Path(__file__).resolve().parents[2] / "tools" / "render_photo_textures.py"


def test_renders_are_exposed_varied_and_cut_into_textures(tmp_path):
    proc = subprocess.run([sys.executable, str(TOOL), str(tmp_path), "--images", "3", "--size", "64", "--samples",
                           "4"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    photos = [np.load(p)["image"] for p in sorted(tmp_path.glob("photo_*.npz"))]
    assert photos and not list(tmp_path.glob("*.exr"))
    for image in photos:
        assert image.shape == (64, 64, 3) and image.dtype == np.float32
        assert 0.0 <= image.min() and image.max() <= 1.0
        luminance = image @ np.float32([0.2126, 0.7152, 0.0722])
        assert abs(np.percentile(luminance, 90) - 0.55) < 0.1          # auto exposure
        assert np.abs(np.diff(image, axis=1)).mean() > 2e-3             # not one flat colour
    assert not np.allclose(photos[0], photos[-1])                       # different random scenes
    textures = photo_textures(str(tmp_path), 5, 32, seed=1)
    assert len(textures) == 5 and all(t.shape == (32, 32, 3) for t in textures)
    again = photo_textures(str(tmp_path), 5, 32, seed=1)
    assert all(np.array_equal(a, b) for a, b in zip(textures, again))   # seeded crops
