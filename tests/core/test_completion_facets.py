"""The facets' extensions close a hole over a box's corner sharp and on the faces, never past an edge,
and leave a tube, which curves too tightly for a facet, to the membrane."""
import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.completion import facets
from hifi3d.core.completion.pipeline import point_spacing

HALF = 0.5 / np.sqrt(3)       # a cube whose diagonal is 1
CORNER = np.full(3, HALF)


def _cube(rng, count=40_000):
    p = rng.uniform(-HALF, HALF, size=(count, 3))
    axis = rng.integers(0, 3, count)
    p[np.arange(count), axis] = np.where(rng.random(count) < 0.5, -HALF, HALF)
    return p.astype(np.float32)


def _box_distance(x):
    """Unsigned distance to the cube's surface."""
    q = np.abs(x) - HALF
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))


def _corner_hole(rng):
    """The cube with a ball hole over a corner: the input, a ring of fill inside the rim, the open middle
    (the true middle pulled inward as a membrane rounds it, most at the corner) and the true middle."""
    points = _cube(rng)
    to_corner = np.linalg.norm(points - CORNER, axis=1)
    cloud, ring, truth = points[to_corner > 0.12], points[(to_corner > 0.06) & (to_corner <= 0.12)], points[to_corner <= 0.06]
    rounded = truth - (0.012 * (1 - np.linalg.norm(truth - CORNER, axis=1) / 0.06))[:, None] * CORNER / HALF / np.sqrt(3)
    return cloud, ring, rounded.astype(np.float32), truth


def test_a_corner_hole_is_closed_sharp_on_the_faces():
    cloud, ring, rounded, truth = _corner_hole(np.random.default_rng(3))
    support = np.concatenate([cloud, ring])
    spacing = point_spacing(cloud, cKDTree(cloud))
    added = facets.facet_points(rounded, support, cKDTree(support), spacing)
    assert len(added) > 200
    assert np.mean(_box_distance(added) < 0.05 * spacing) > 0.85          # on the faces, not on the rounding
    assert _box_distance(added).max() < facets.SIDE_SLACK * spacing + 1e-6  # never farther past an edge
    assert np.linalg.norm(added - CORNER, axis=1).min() < 2 * spacing     # out to the corner itself
    assert np.mean(cKDTree(added).query(truth)[0] < spacing) > 0.95


def test_a_tube_is_left_to_the_membrane():
    """A cylinder of radius 0.06 (curving 17 times per diagonal, past ``MAX_BEND``) with a hole in its side."""
    rng = np.random.default_rng(4)
    angle, z = rng.uniform(0, 2 * np.pi, 20_000), rng.uniform(-0.45, 0.45, 20_000)
    points = np.stack([0.06 * np.cos(angle), 0.06 * np.sin(angle), z], 1).astype(np.float32)
    to_centre = np.linalg.norm(points - [0.06, 0, 0], axis=1)
    hole, ring = to_centre < 0.03, (to_centre < 0.03) & (to_centre > 0.015)
    support = np.concatenate([points[~hole], points[ring]])
    spacing = point_spacing(points[~hole], cKDTree(points[~hole]))
    middle = points[hole & ~ring] * 1.03
    assert facets.MAX_BEND < 1 / 0.06
    assert len(facets.facet_points(middle, support, cKDTree(support), spacing)) == 0
