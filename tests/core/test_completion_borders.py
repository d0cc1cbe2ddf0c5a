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


def test_a_border_with_another_part_across_it_is_still_open():
    # two discs 0.2 apart, as a range scan sees two parts of one shape: from each facing edge the
    # other disc lies in view within reach, yet both edges face away from their loops' centres
    # (measured: all the facing edge points are judged open; seeing across alone judged them rims)
    rng = np.random.default_rng(2)
    first = _disc(rng, 20_000, hole=((-0.1, 0.0), 0.1))
    second = _disc(rng, 20_000) + np.float32([1.2, 0.0, 0.0])
    cloud = np.concatenate([first, second])
    spacing = float(np.median(cKDTree(cloud).query(cloud, k=5)[0][:, 4])) / 1.13
    found = borders.open_border_points(cloud, spacing, reach=0.3)
    facing = (np.abs(found[:, 0] - 0.6) < 0.12) & (np.abs(found[:, 1]) < 0.2)
    rim = np.linalg.norm(found[:, :2] - [-0.1, 0.0], axis=1) < 0.1 + 3 * spacing
    edge = cloud[borders.boundary(cloud, cKDTree(cloud))[0]]
    in_view = (np.abs(edge[:, 0] - 0.6) < 0.12) & (np.abs(edge[:, 1]) < 0.2)
    assert facing.sum() >= 0.9 * in_view.sum() > 20 and not rim.any()


def _cut_sphere(rng, count, height):
    """Random samples of a sphere of radius 0.5 without its cap above ``height``."""
    xyz = rng.normal(size=(count, 3))
    xyz = 0.5 * xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    return xyz[xyz[:, 2] < height].astype(np.float32)


@pytest.mark.parametrize("height, is_open", [(0.2, True), (0.46, False)])
def test_a_shell_cut_wider_than_any_hole_is_open_and_a_small_cut_is_a_hole(height, is_open):
    # both rims face their own centre; only the wide one (0.92 across, nothing in view within
    # reach) is wider than a hole to fill
    cloud = _cut_sphere(np.random.default_rng(3), 30_000, height)
    spacing = float(np.median(cKDTree(cloud).query(cloud, k=5)[0][:, 4])) / 1.13
    found = borders.open_border_points(cloud, spacing, reach=0.3)
    edge = cloud[borders.boundary(cloud, cKDTree(cloud))[0]]
    rim = (edge[:, 2] > height - 3 * spacing).sum()
    assert rim > 20
    assert len(found) >= 0.9 * rim if is_open else len(found) == 0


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


def test_a_range_scan_whose_silhouette_sees_other_parts_gets_no_fill_along_it():
    # a generated union of primitives seen from one side: across its silhouette lie other
    # primitives (measured: fringe 0.078, 1,982 new points, 82 % outside every hole when loops
    # were judged by what they see across; 0, 257 and 0 with loops judged by the way they face)
    c = next(completion_eval.open_scan_cases(1))
    points, is_new = complete(c.observed)
    m = completion_eval.hole_metrics(points, is_new, c.removed, c.gt, c.dense, border=c.border)
    assert m["fringe"] <= 0.01
    assert m["stray"] <= 0.02
    assert m["new_points"] >= 100


def test_a_cloud_without_holes_gets_almost_nothing_and_says_so():
    cloud = next(completion_eval.no_hole_cases(1)).observed
    messages = []
    points, is_new = complete(cloud, CompletionSettings(), lambda f, m: messages.append(m))
    assert is_new.sum() <= 0.005 * len(cloud)
    if not is_new.any():
        assert "nothing needed filling" in messages[-1]
