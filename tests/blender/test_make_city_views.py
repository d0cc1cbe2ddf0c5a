"""tools/make_city_views.py end to end: a tiny city rendered, degraded, with its ground truth."""
import json
import pathlib
import subprocess
import sys

import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.io import read_semantic_mesh, read_views_folder
from hifi3d.core.classes import URBAN_CLASS_NAMES

TOOL = pathlib.Path(__file__).resolve().parents[2] / "tools" / "make_city_views.py"


def surface_samples(mesh, n, rng):
    v = mesh.vertices.astype(np.float64)[mesh.faces]
    areas = mesh.face_areas()
    face = rng.choice(len(areas), n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    points = v[face, 0] * (1 - s)[:, None] + v[face, 1] * (s * (1 - r2))[:, None] + v[face, 2] * (s * r2)[:, None]
    return points, mesh.face_labels[face]


def test_renders_degrades_and_writes_ground_truth(tmp_path):
    out = tmp_path / "city"
    proc = subprocess.run([sys.executable, str(TOOL), str(out), "--seed", "3", "--views", "2", "--width", "64",
                           "--height", "48", "--no-photos", "--depth-noise", "0.01", "--wrong-class", "0.2",
                           "--soft-classes"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]

    clean, noisy = read_views_folder(out / "views_clean"), read_views_folder(out / "views")
    gt = read_semantic_mesh(out / "ground_truth.ply")
    info = json.loads((out / "ground_truth.json").read_text())
    assert len(clean) == len(noisy) == 2 and clean.class_names == list(URBAN_CLASS_NAMES)
    assert gt.class_names == list(URBAN_CLASS_NAMES) and info["size"] == "SMALL" and info["seed"] == 3
    assert sum(o["faces"] for o in info["objects"]) == len(gt.faces)

    # The clean render is the ground truth seen through the cameras: depth on the surface, same classes.
    points, labels = surface_samples(gt, 300_000, np.random.default_rng(0))
    tree = cKDTree(points)
    for view, degraded in zip(clean.views, noisy.views):
        valid = view.valid_depth()
        assert valid.mean() > 0.3
        world = view.camera.unproject(view.camera.pixel_grid()[valid], view.depth[valid])
        distance, nearest = tree.query(world)
        assert np.median(distance) < 0.15  # sample spacing of the ground truth, not a render error
        assert (labels[nearest] == view.classes[valid]).mean() > 0.97

        ratio = degraded.depth[valid] / view.depth[valid] - 1
        assert 0.008 < ratio.std() < 0.012
        soft = degraded.classes
        assert soft.shape == (48, 64, 4)
        flipped = (soft[valid].argmax(axis=1) + 1) != view.classes[valid]
        assert 0.14 < flipped.mean() < 0.26
