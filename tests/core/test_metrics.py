import numpy as np
import pytest

from hifi3d.core import TriMesh
from hifi3d.core.metrics import fscore, psnr, sample_mesh, semantic_accuracy, ssim


def _square():
    return TriMesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])


def test_fscore_of_shifted_copy(rng):
    truth = rng.random((2000, 3))
    near = fscore(truth + [0.001, 0, 0], truth, 0.01)
    assert near["fscore"] == pytest.approx(1.0)
    assert near["chamfer_l1"] == pytest.approx(0.001, rel=1e-6)
    far = fscore(truth + [0.5, 0, 0], truth, 0.01)
    assert far["precision"] < 0.05 and far["fscore"] < 0.05


def test_sample_mesh_is_on_the_surface(rng):
    pts, faces = sample_mesh(_square(), 5000, rng)
    assert np.all(np.abs(pts[:, 2]) < 1e-12) and pts.min() >= 0 and pts.max() <= 1
    assert abs(np.mean(faces == 0) - 0.5) < 0.03  # equal areas, equal shares


def test_semantic_accuracy_counts_labels_and_distance(rng):
    mesh = _square()
    truth, faces = sample_mesh(mesh, 3000, rng)
    labels = np.where(faces == 0, 1, 2)
    assert semantic_accuracy(truth, labels, mesh, np.array([1, 2]), 0.01) == pytest.approx(1.0, abs=0.01)
    assert semantic_accuracy(truth, labels, mesh, np.array([2, 1]), 0.01) < 0.05
    assert semantic_accuracy(truth + [0, 0, 0.5], labels, mesh, np.array([1, 2]), 0.01) == 0.0


def test_psnr_and_ssim(rng):
    img = (rng.random((32, 32, 3)) * 255).astype(np.uint8)
    mask = np.ones((32, 32), bool)
    noisy = np.clip(img.astype(int) + rng.integers(-5, 6, img.shape), 0, 255).astype(np.uint8)
    assert psnr(img, img, mask) == float("inf")
    assert 33 < psnr(noisy, img, mask) < 40
    assert ssim(img, img, mask) == pytest.approx(1.0)
    assert ssim(noisy, img, mask) < ssim(img, img, mask)
