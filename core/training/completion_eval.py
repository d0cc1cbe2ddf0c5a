"""Hole-filling protocol and metrics shared by the benchmark and the tests.

A mesh is normalised (bounding-box diagonal 1), sampled at ``points`` surface points and given
spherical holes; the removed samples are the hole ground truth. Metrics (lengths in units of the
diagonal, as in shared/design/kaplan_completion.md section 6.1):

- hole recall@t: share of removed samples within t of the output (input + new points);
- new-point precision@t: share of new points within t of the true surface (a dense sample);
- stray: share of new points farther than ``stray_distance`` from every removed sample;
- F1@t and Chamfer-L1 (x1000) of the whole output against 16,384 uniform surface samples.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..synth import holes, shapes
from ..types import TriMesh

GT_POINTS = 16_384
DENSE_POINTS = 200_000


def holed_sample(mesh: TriMesh, rng: np.random.Generator, points: int = 20_000, hole_count: int = 3,
                 radius_range=(0.03, 0.07)):
    """(observed (N, 3), removed (M, 3), ground-truth sample, dense sample) of a normalised mesh."""
    mesh = shapes.normalise_mesh(mesh)
    scan, _ = shapes.sample_surface(mesh, points, rng)
    removed = holes.ball_holes(scan, rng, hole_count, radius_range)
    gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
    dense, _ = shapes.sample_surface(mesh, DENSE_POINTS, rng)
    return scan[~removed], scan[removed], gt, dense


def _f1(precision, recall):
    return 2 * precision * recall / max(precision + recall, 1e-12)


def hole_metrics(output: np.ndarray, is_new: np.ndarray, removed: np.ndarray, gt: np.ndarray,
                 dense: np.ndarray, stray_distance: float = 0.02) -> dict:
    """Metrics of a completed cloud (see the module docstring)."""
    new = output[is_new]
    out_tree = cKDTree(output)
    d_removed = out_tree.query(removed)[0] if len(removed) else np.zeros(0)
    d_new_surface = cKDTree(dense).query(new)[0] if len(new) else np.zeros(0)
    d_new_hole = cKDTree(removed).query(new)[0] if len(new) and len(removed) else np.full(len(new), np.inf)
    d_out_gt = cKDTree(gt).query(output)[0]
    d_gt_out = out_tree.query(gt)[0]
    result = {
        "hole_recall@1%": float(np.mean(d_removed < 0.01)) if len(removed) else 1.0,
        "new_precision@1%": float(np.mean(d_new_surface < 0.01)) if len(new) else float("nan"),
        "stray": float(np.mean(d_new_hole > stray_distance)) if len(new) else 0.0,
        "new_points": int(len(new)),
        "chamfer_l1_x1000": float(500 * (d_out_gt.mean() + d_gt_out.mean())),
    }
    for t, name in ((0.005, "f1@0.5%"), (0.01, "f1@1%")):
        result[name] = _f1(float(np.mean(d_out_gt < t)), float(np.mean(d_gt_out < t)))
    return result
