"""The closure's membrane fills the middle of a wide hole next to the fill, on the surface, and never
past an open border; on a noisy scan it closes the denoised copy."""
import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.completion import CompletionSettings, borders
from hifi3d.core.completion.closure import closing_points
from hifi3d.core.completion.pipeline import point_spacing

RADIUS = 0.35          # a sphere whose bounding box has a diagonal of about 1.2


def _sphere(rng, count=20_000):
    p = rng.normal(size=(count, 3))
    return (RADIUS * p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)


def _run(cloud, new):
    tree = cKDTree(cloud)
    spacing = point_spacing(cloud, tree)
    border = borders.open_border_points(cloud, spacing, CompletionSettings().hole_reach)
    return closing_points(cloud, new, tree, spacing, cKDTree(border) if len(border) else None,
                          CompletionSettings().border_gap, rounds=2)


def test_a_wide_holes_middle_is_closed_on_the_surface():
    """A cap 0.17 wide is missing; the fill has reached only a ring inside its rim."""
    points = _sphere(np.random.default_rng(7))
    polar = np.degrees(np.arccos(points[:, 2] / RADIUS))
    cloud, ring = points[polar > 14], points[(polar > 10) & (polar <= 14)]
    added = _run(cloud, ring)
    middle = np.degrees(np.arccos(np.clip(added[:, 2] / np.linalg.norm(added, axis=1), -1, 1)))
    assert len(added) > 50
    assert np.all(middle < 10)                                          # only where nothing was
    assert np.abs(np.linalg.norm(added, axis=1) - RADIUS).max() < 0.015  # on the sphere (1.5 % of the diagonal)
    truth = points[polar <= 10]
    assert np.mean(cKDTree(np.concatenate([ring, added])).query(truth)[0] < 0.01) > 0.75


def test_a_hole_over_a_box_edge_is_closed_sharp():
    """A ball hole over the middle of a cube's edge: the membrane rounds the edge, the faces' own
    extensions rebuild it (without them a third of the hole stays open and samples sit up to 0.7
    spacings inside the edge)."""
    half = 0.5 / np.sqrt(3)
    rng = np.random.default_rng(5)
    points = rng.uniform(-half, half, size=(20_000, 3))
    points[np.arange(20_000), rng.integers(0, 3, 20_000)] = np.where(rng.random(20_000) < 0.5, -half, half)
    to_edge = np.linalg.norm(points - [half, half, 0], axis=1)
    cloud, ring = points[to_edge > 0.12].astype(np.float32), points[(to_edge > 0.08) & (to_edge <= 0.12)].astype(np.float32)
    tree = cKDTree(cloud)
    spacing = point_spacing(cloud, tree)
    added = closing_points(cloud, ring, tree, spacing, None, CompletionSettings().border_gap, rounds=1)
    q = np.abs(added) - half
    off_box = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    assert np.quantile(off_box, 0.9) < 0.1 * spacing
    truth = points[to_edge <= 0.08]
    assert np.mean(cKDTree(np.concatenate([ring, added])).query(truth)[0] < 0.01) > 0.8


def test_nothing_is_added_past_an_open_border():
    """A hemisphere (a range scan's one side): the fill along its open rim must not be continued."""
    points = _sphere(np.random.default_rng(8))
    cloud = points[points[:, 2] > 0.02]
    rim = points[(points[:, 2] > 0) & (points[:, 2] <= 0.02)]
    assert len(_run(cloud, rim)) == 0


def test_no_fill_adds_nothing():
    points = _sphere(np.random.default_rng(9))
    assert len(_run(points, np.zeros((0, 3), np.float32))) == 0


def _noisy_superquadric(points, hole_radius):
    """A generated superquadric (a seed no validation uses) with one ball hole, and 0.25 % of its
    diagonal of Gaussian noise: (noisy observed, removed, gt, dense)."""
    from hifi3d.core.synth import shapes
    from hifi3d.core.training import completion_eval

    rng = np.random.default_rng(42)
    observed, removed, gt, dense = completion_eval.holed_sample(shapes.random_shape(rng, "superquadric"), rng,
                                                                points=points, hole_count=1, radius_range=hole_radius)
    return (observed + rng.normal(scale=0.0025, size=observed.shape)).astype(np.float32), removed, gt, dense


def test_a_raw_noisy_scan_is_not_closed(monkeypatch):
    """The membrane's gate sits between a clean scan's noise level and that of 0.25 % of the diagonal
    (0.3 spacings at 12k points here): a noisy scan reaches the closure only through its denoised copy."""
    from hifi3d.core.completion import closure, complete, denoise
    from hifi3d.core.completion import pipeline as completion_pipeline

    noisy, *_ = _noisy_superquadric(12_000, (0.12, 0.14))

    def level(cloud):
        tree = cKDTree(cloud)
        return denoise.noise_level(cloud, tree, point_spacing(cloud, tree))

    assert closure.MAX_NOISE < level(noisy)
    calls = []
    monkeypatch.setattr(completion_pipeline.closure, "closing_points", lambda *a, **k: calls.append(k) or a[1][:0])
    assert complete(noisy, CompletionSettings(max_noise=0))[1].any() and not calls
    assert complete(noisy)[1].any() and calls == [dict(denoised=True)]


def test_a_noisy_scans_wide_hole_is_closed_without_strays():
    """On the denoised copy the membrane closes what the rings left open (measured at 12k points:
    recall 0.711 without the closure, 0.799 with it; stray 0 either way)."""
    from hifi3d.core.completion import complete
    from hifi3d.core.training import completion_eval

    noisy, removed, gt, dense = _noisy_superquadric(12_000, (0.12, 0.14))
    points, is_new = complete(noisy)
    metrics = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
    assert metrics["hole_recall@1%"] > 0.77
    assert metrics["stray"] <= 0.01
    assert metrics["new_precision@1%"] > 0.9
