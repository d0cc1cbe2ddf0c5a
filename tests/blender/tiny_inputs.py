"""Tiny inputs for one run of each pipeline (shared by the cancellation and packaging tests)."""
import numpy as np

from hifi3d.core.io import write_views_folder
from hifi3d.core.synth import shapes
from hifi3d.core.synth.primitive_views import box_on_ground
from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.formation import render_view
from hifi3d.core.training import completion_eval
from hifi3d.core.types import Camera, TriMesh, View, ViewSet, look_at

QUAD = np.array([(-.5, -.5, 0), (.5, -.5, 0), (.5, .5, 0), (-.5, .5, 0)], np.float32)
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]])
QUAD_UV = np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32)  # per loop of the quad polygon


def write_views(root) -> None:
    """``root/box``: 4 depth views of a box on the ground; ``root/quad``: 2 photos of a textured quad."""
    write_views_folder(root / "box", box_on_ground(4, 24, 18, seed=2))
    gt = procedural_texture(128, 5)
    mesh = TriMesh(QUAD, QUAD_F, (QUAD[:, :2] + 0.5)[QUAD_F])
    views = []
    for i in range(2):
        cam = Camera(np.array([[128.0, 0, 35.5 + 0.4 * i], [0, 128.0, 35.5], [0, 0, 1]]),
                     look_at(np.array([0.04 * i, 0.0, 2.0]), np.zeros(3), up=(0, 1, 0)), 72, 72)
        views.append(View(f"q{i}", cam, depth=np.zeros((72, 72), np.float32), image=render_view(mesh, cam, gt, 2)))
    write_views_folder(root / "quad", ViewSet(views))


def scan_points() -> np.ndarray:
    """1,500 points of a superquadric with one hole."""
    rng = np.random.default_rng(8)
    return completion_eval.holed_sample(shapes.random_shape(rng, "superquadric"), rng, points=1500, hole_count=1,
                                        radius_range=(0.12, 0.12))[0]
