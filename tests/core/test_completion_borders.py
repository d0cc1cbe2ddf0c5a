"""Scanner-like holes and open borders: the occlusion z-buffer, the hole-rim / open-border test, and
the completion leaving a range scan's border and a hole-free cloud alone."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hifi3d.core.completion import CompletionSettings, borders, complete
from hifi3d.core.synth import holes
from hifi3d.core.training import completion_eval


def _disc(rng, count, radius=0.5, hole=None):
    """A gently curved disc of random samples, optionally with a round hole (centre, radius)."""
    xy = rng.uniform(-radius, radius, (count, 2))
    keep = np.linalg.norm(xy, axis=1) < radius
    if hole is not None:
        keep &= np.linalg.norm(xy - hole[0], axis=1) > hole[1]
    xy = xy[keep]
    return np.c_[xy, 0.3 * (xy ** 2).sum(1)].astype(np.float32)


def test_a_point_under_an_overhang_is_occluded_and_others_are_not():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)]
    roof = np.c_[rng.uniform(-0.2, 0.2, (40000, 2)), np.full(40000, 0.5)]   # a square 0.5 above
    normals = np.tile([0.0, 0.0, 1.0], (len(ground), 1))
    hidden = holes.occluded_from(ground, normals, np.concatenate([ground, roof]), np.array([0.0, 0.0, 5.0]),
                                 np.zeros(3), pixel=0.004, tolerance=0.01)
    under = np.abs(ground[:, :2]).max(1) < 0.15
    clear = np.abs(ground[:, :2]).max(1) > 0.3
    assert hidden[under].all() and not hidden[clear].any()


def test_occlusion_shadows_stay_within_their_share_of_the_surface():
    case = next(completion_eval.validation_cases(1))
    assert 0.03 <= case.hole_fraction <= 0.12 + 0.05      # the shadow plus two small ball holes


def test_an_open_border_is_told_from_a_hole_rim():
    # measured: 99 % of the open-border points lie on the disc's outer edge, none on the hole's rim
    cloud = _disc(np.random.default_rng(1), 20_000, hole=((0.1, 0.0), 0.1))
    spacing = float(np.median(cKDTree(cloud).query(cloud, k=5)[0][:, 4])) / 1.13
    found = borders.open_border_points(cloud, spacing, reach=0.3)
    outer = np.linalg.norm(found[:, :2], axis=1) > 0.5 - 3 * spacing
    rim = np.linalg.norm(found[:, :2] - [0.1, 0.0], axis=1) < 0.1 + 3 * spacing
    assert len(found) > 100 and outer.mean() > 0.95 and not rim.any()


@pytest.fixture(scope="module")
def open_scan():
    """A one-sided range scan of a deformed sphere (generated) with a ball hole inside it."""
    return [c for c in completion_eval.open_scan_cases(4) if "sphere" in c.name][0]


def test_a_range_scan_keeps_its_open_border_open_and_its_hole_is_filled(open_scan):
    c = open_scan
    points, is_new = complete(c.observed)
    m = completion_eval.hole_metrics(points, is_new, c.removed, c.gt, c.dense, border=c.border)
    assert m["fringe"] <= 0.01
    assert m["stray"] <= 0.02
    assert m["hole_recall@1%"] >= 0.9


def test_a_cloud_without_holes_gets_almost_nothing_and_says_so():
    cloud = next(completion_eval.no_hole_cases(1)).observed
    messages = []
    points, is_new = complete(cloud, CompletionSettings(), lambda f, m: messages.append(m))
    assert is_new.sum() <= 0.005 * len(cloud)
    if not is_new.any():
        assert "nothing needed filling" in messages[-1]
