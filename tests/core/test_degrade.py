"""Degrading rendered views: noise, outliers, wrong classes and soft probabilities at the asked rates."""
import numpy as np
import pytest

from hifi3d.core import Camera, InputError, View, ViewSet
from hifi3d.core.classes import URBAN_CLASS_NAMES
from hifi3d.core.synth.degrade import degrade_views

H, W = 120, 160


def clean_viewset(n_views=2):
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]])
    views = []
    for i in range(n_views):
        depth = rng.uniform(10, 30, (H, W)).astype(np.float32)
        depth[:10] = 0.0  # sky: no measurement
        labels = rng.integers(1, 5, (H, W)).astype(np.uint8)
        labels[:10] = 0
        views.append(View(f"{i:04d}", Camera(K, np.eye(4), W, H), depth=depth, classes=labels))
    return ViewSet(views, list(URBAN_CLASS_NAMES))


def test_no_degradation_is_the_identity():
    clean = clean_viewset()
    same = degrade_views(clean, seed=3)
    for a, b in zip(clean.views, same.views):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.classes, b.classes)


def test_depth_noise_and_outliers_at_the_asked_rates():
    clean = clean_viewset()
    noisy = degrade_views(clean, seed=3, depth_noise=0.01, outliers=0.05)
    a, b = clean.views[0].depth, noisy.views[0].depth
    assert (b[:10] == 0).all()  # pixels without a measurement stay empty
    ratio = b[10:] / a[10:] - 1
    outlier = np.abs(ratio) > 0.06  # 6 sigma of the noise
    assert outlier.mean() == pytest.approx(0.05 * 0.9, abs=0.01)  # 10% of outliers land near the truth
    assert ratio[~outlier].std() == pytest.approx(0.01, rel=0.05)
    assert b[10:][outlier].min() >= 5.0 - 1e-4 and b[10:][outlier].max() <= 45.0 + 1e-4
    again = degrade_views(clean, seed=3, depth_noise=0.01, outliers=0.05)
    np.testing.assert_array_equal(again.views[1].depth, noisy.views[1].depth)
    assert not np.array_equal(degrade_views(clean, seed=4, depth_noise=0.01).views[0].depth, b)


def test_wrong_classes_and_soft_probabilities():
    clean = clean_viewset()
    wrong = degrade_views(clean, seed=5, wrong_class=0.15)
    a, b = clean.views[0].classes, wrong.views[0].classes
    changed = a != b
    assert (b[:10] == 0).all() and changed[10:].mean() == pytest.approx(0.15, abs=0.01)
    assert ((b[changed] >= 1) & (b[changed] <= 4)).all()

    soft = degrade_views(clean, seed=5, wrong_class=0.15, soft_classes=True).views[0].classes
    assert soft.shape == (H, W, 4) and soft.dtype == np.float32
    np.testing.assert_allclose(soft.sum(axis=2), 1.0, atol=1e-5)
    np.testing.assert_array_equal(soft[10:].argmax(axis=2) + 1, b[10:])  # same seed: same wrong labels
    top = soft[10:].max(axis=2)
    assert top.min() >= 0.5 - 1e-6 and top.max() <= 0.9 + 1e-6 and top.std() > 0.05
    np.testing.assert_allclose(soft[:10], 0.25)  # sky: no class evidence


def test_bad_settings_are_input_errors():
    with pytest.raises(InputError, match="outliers"):
        degrade_views(clean_viewset(1), seed=0, outliers=1.5)
    with pytest.raises(InputError, match="depth noise"):
        degrade_views(clean_viewset(1), seed=0, depth_noise=-0.1)
