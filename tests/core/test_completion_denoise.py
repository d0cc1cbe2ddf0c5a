"""Noisy scans: the noise level, the denoised working copy and a noisy scan's completion."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hifi3d.core.completion import CompletionSettings, complete, denoise, pipeline
from hifi3d.core.synth import shapes
from hifi3d.core.training import completion_eval


@pytest.fixture(scope="module")
def cad_scan():
    """20k samples of a generated union of primitives (creases, concave corners), its dense sample, spacing."""
    rng = np.random.default_rng(31)
    mesh = shapes.normalise_mesh(shapes.random_shape(rng, "cad"))
    scan, _ = shapes.sample_surface(mesh, 20_000, rng)
    dense, _ = shapes.sample_surface(mesh, completion_eval.DENSE_POINTS, rng)
    return scan, dense, pipeline.point_spacing(scan, cKDTree(scan))


def _noisy(scan, sigma, seed=0):
    return (scan + np.random.default_rng(seed).normal(scale=sigma, size=scan.shape)).astype(np.float32)


def _level(cloud):
    tree = cKDTree(cloud)
    return denoise.noise_level(cloud, tree, pipeline.point_spacing(cloud, tree))


def test_the_noise_level_tells_a_noisy_scan_from_a_clean_one(cad_scan):
    # measured 0.016 clean, 0.110 at 0.15 spacings of noise (0.1 % of the diagonal), 0.255 at 0.5
    scan, _, spacing = cad_scan
    threshold = CompletionSettings().max_noise
    assert _level(scan) < threshold / 2
    assert _level(_noisy(scan, 0.15 * spacing)) > threshold
    assert _level(_noisy(scan, 0.5 * spacing)) > 2 * _level(_noisy(scan, 0.15 * spacing))


def test_the_denoised_copy_lies_nearer_the_surface_and_keeps_creases(cad_scan):
    # distances to a dense sample include its own sampling floor (about 0.19 spacings); above it the
    # noise's RMS falls from 0.35 to 0.13 spacings (measured), while a clean scan's points, creases
    # included, move by at most 0.1 spacings
    scan, dense, spacing = cad_scan
    surface = cKDTree(dense)

    def excess(cloud):
        return np.sqrt(max(np.mean(surface.query(cloud)[0] ** 2) - np.mean(surface.query(scan)[0] ** 2), 0)) / spacing

    noisy = _noisy(scan, 0.35 * spacing)
    tree = cKDTree(noisy)
    smoothed = denoise.denoised(noisy, tree, pipeline.point_spacing(noisy, tree))
    assert excess(noisy) > 0.3
    assert excess(smoothed) < 0.5 * excess(noisy)
    kept = denoise.denoised(scan, cKDTree(scan), spacing)
    assert np.quantile(np.linalg.norm(kept - scan, axis=1), 0.99) < 0.2 * spacing


def test_a_noisy_scan_keeps_its_points_and_its_holes_are_filled_on_the_surface():
    # a generated superquadric (never trained on: other seed), 12k points, two holes, noise 0.34
    # spacings: measured recall / precision 0.856 / 0.864 on the noisy copy, 0.992 / 0.989 on the denoised one
    rng = np.random.default_rng(42)
    observed, removed, gt, dense = completion_eval.holed_sample(shapes.random_shape(rng, "superquadric"), rng,
                                                                points=12_000, hole_count=2, radius_range=(0.06, 0.08))
    noisy = (observed + rng.normal(scale=0.003, size=observed.shape)).astype(np.float32)
    metrics = {}
    for max_noise in (0.0, CompletionSettings().max_noise):
        points, is_new = complete(noisy, CompletionSettings(max_noise=max_noise))
        assert np.array_equal(points[:len(noisy)], noisy) and not is_new[:len(noisy)].any()
        metrics[max_noise] = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
    raw, smoothed = metrics[0.0], metrics[CompletionSettings().max_noise]
    assert raw["hole_recall@1%"] < 0.9 and raw["new_precision@1%"] < 0.9
    assert smoothed["hole_recall@1%"] > 0.95
    assert smoothed["new_precision@1%"] > 0.95
    assert smoothed["stray"] <= 0.02
