"""tools/render_texture_scenes.py: Cycles photos of generated patches agree with our forward model."""
import pathlib
import subprocess
import sys

import numpy as np

from hifi3d.core.training.texture import load_blender_scenes

TOOL = pathlib.Path(__file__).resolve().parents[2] / "tools" / "render_texture_scenes.py"


def test_route_b_photos_match_the_image_formation_operator(tmp_path):
    proc = subprocess.run([sys.executable, str(TOOL), str(tmp_path), "--scale", "4", "--texels", "64", "--scenes",
                           "2", "--views", "3", "--samples", "16"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    scenes = load_blender_scenes(str(tmp_path), 64, 4)
    assert len(scenes) == 2 and all(len(s.hr) == len(s.lr) == 3 for s in scenes)
    for s in scenes:
        for op in s.hr:
            assert op.A.shape == (len(op.pixels), 64 * 64) and len(op.pixels) > 50
            # Blender's camera, UVs and pixel-area filter are ours: A t reproduces the photo to ~2 %
            # (Cycles' sampling noise); a half-pixel or flipped-v error would give > 10 %.
            residual = np.sqrt(np.mean((op.A @ s.texture.reshape(-1, 3) - op.y) ** 2)) / op.y.mean()
            assert residual < 0.04
