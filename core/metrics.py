"""Quality metrics shared by benchmarks, the demo and tests.

Point-set metrics take nearest-neighbour distances with scipy KD-trees; lengths are in the units of
the inputs (callers normalise, e.g. by the scene or bounding-box diagonal). Image metrics are on
8-bit sRGB values over a mask, the convention of the texture super-resolution literature.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .types import TriMesh


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from every point of ``a`` to its nearest point of ``b``."""
    return cKDTree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64), workers=-1)[0]


def fscore(prediction: np.ndarray, truth: np.ndarray, threshold: float) -> dict:
    """Precision, recall and F-score at ``threshold`` (Tatarchenko et al. 2019) plus Chamfer-L1."""
    d_pt = nearest_distances(prediction, truth)
    d_tp = nearest_distances(truth, prediction)
    precision, recall = float(np.mean(d_pt < threshold)), float(np.mean(d_tp < threshold))
    f = 2 * precision * recall / max(precision + recall, 1e-12)
    return {"precision": precision, "recall": recall, "fscore": f,
            "chamfer_l1": float(0.5 * (d_pt.mean() + d_tp.mean()))}


def sample_mesh(mesh: TriMesh, count: int, rng: np.random.Generator):
    """``count`` area-uniform surface samples and the index of the face each lies on."""
    areas = mesh.face_areas()
    faces = rng.choice(len(mesh.faces), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    v = mesh.vertices.astype(np.float64)[mesh.faces[faces]]
    return np.einsum("nk,nkd->nd", w, v), faces


def semantic_accuracy(truth_points: np.ndarray, truth_labels: np.ndarray, prediction: TriMesh,
                      prediction_labels: np.ndarray, threshold: float, samples: int = 200_000,
                      seed: int = 0) -> float:
    """Share of ground-truth surface samples whose nearest predicted surface point lies within
    ``threshold`` and carries their class (the prediction is sampled densely to find it)."""
    rng = np.random.default_rng(seed)
    pts, faces = sample_mesh(prediction, samples, rng)
    d, idx = cKDTree(pts).query(np.asarray(truth_points, np.float64), workers=-1)
    return float(np.mean((d < threshold) & (np.asarray(prediction_labels)[faces[idx]] == truth_labels)))


def psnr(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """PSNR in dB of 8-bit images (H, W, C) over the pixels where ``mask`` is true."""
    diff = estimate.astype(np.float64)[mask] - truth.astype(np.float64)[mask]
    mse = float(np.mean(diff ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def ssim(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM (Gaussian window, sigma 1.5) of 8-bit images over the masked pixels."""
    from skimage.metrics import structural_similarity

    _, full = structural_similarity(estimate, truth, data_range=255, channel_axis=-1, gaussian_weights=True,
                                    sigma=1.5, use_sample_covariance=False, full=True)
    return float(full.mean(axis=-1)[mask].mean())
