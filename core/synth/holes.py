"""Realistic holes cut into a point cloud: spherical cut-outs, scan-like occlusion shadows, strips.

Each function returns a boolean *removed* mask over the points, so the ground truth of what is
missing is always known. Occlusion uses hidden-point removal (Katz et al. 2007: spherical flipping
then ``scipy.spatial.ConvexHull``), restricted to a ball so that one view removes a local shadow
(a crevice, an underside) rather than the whole back of the object.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, cKDTree


def ball_holes(points: np.ndarray, rng: np.random.Generator, count: int, radius_range=(0.02, 0.15),
               centres: np.ndarray | None = None) -> np.ndarray:
    """Remove the points within a random radius of ``count`` random surface points."""
    if centres is None:
        centres = points[rng.choice(len(points), size=count, replace=False)]
    radii = rng.uniform(*radius_range, size=len(centres))
    tree = cKDTree(points)
    removed = np.zeros(len(points), bool)
    for centre, radius in zip(centres, radii):
        removed[tree.query_ball_point(centre, radius)] = True
    return removed


def visible_from(points: np.ndarray, viewpoint: np.ndarray, gamma: float = 2.5) -> np.ndarray:
    """Hidden-point removal: which points a camera at ``viewpoint`` sees."""
    rel = points.astype(np.float64) - viewpoint
    norm = np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-12)
    big_radius = norm.max() * 10 ** gamma
    flipped = rel + 2 * (big_radius - norm) * rel / norm
    hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    visible = np.zeros(len(points), bool)
    visible[hull.vertices[hull.vertices < len(points)]] = True
    return visible


def occlusion_hole(points: np.ndarray, rng: np.random.Generator, radius_range=(0.1, 0.3)) -> np.ndarray:
    """Remove the points that one random viewpoint cannot see, inside a ball around a surface point."""
    centre = points[rng.integers(len(points))]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    viewpoint = centre + direction * rng.uniform(1.0, 2.0)
    region = np.linalg.norm(points - centre, axis=1) < rng.uniform(*radius_range)
    return region & ~visible_from(points, viewpoint)


def strip_hole(points: np.ndarray, rng: np.random.Generator, width_range=(0.01, 0.04),
               length_range=(0.1, 0.3)) -> np.ndarray:
    """Remove a slab |e.x - c| < w near a random surface point (a scan-line gap)."""
    centre = points[rng.integers(len(points))]
    e = rng.normal(size=3)
    e /= np.linalg.norm(e)
    rel = points - centre
    return (np.abs(rel @ e) < rng.uniform(*width_range) / 2) & \
        (np.linalg.norm(rel, axis=1) < rng.uniform(*length_range) / 2)


def random_holes(points: np.ndarray, rng: np.random.Generator, max_fraction: float = 0.3) -> np.ndarray:
    """1-5 holes of mixed kinds; retries smaller cuts if they would remove over ``max_fraction``."""
    for _ in range(10):
        removed = np.zeros(len(points), bool)
        for _ in range(rng.integers(1, 6)):
            kind = rng.choice(["ball", "ball", "occlusion", "strip"])
            if kind == "ball":
                removed |= ball_holes(points, rng, 1)
            elif kind == "occlusion":
                removed |= occlusion_hole(points, rng)
            else:
                removed |= strip_hole(points, rng)
        if 0.01 * len(points) < removed.sum() <= max_fraction * len(points):
            return removed
    return ball_holes(points, rng, 1, (0.03, 0.06))


def degrade(points: np.ndarray, rng: np.random.Generator, noise_max: float = 0.003,
            keep_range=(0.5, 1.0)) -> np.ndarray:
    """Scanner-like input: Gaussian noise and a random thinning (returns the degraded points)."""
    keep = rng.random(len(points)) < rng.uniform(*keep_range)
    sigma = rng.uniform(0, noise_max)
    return (points[keep] + rng.normal(scale=sigma, size=(int(keep.sum()), 3))).astype(np.float32)
