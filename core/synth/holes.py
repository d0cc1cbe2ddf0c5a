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


def _view_angles(points: np.ndarray, viewpoint: np.ndarray, target: np.ndarray):
    """(angular coordinates (N, 2) about the axis viewpoint -> target, distance (N,)) of each point."""
    axis = (target - viewpoint) / np.linalg.norm(target - viewpoint)
    e = np.array([0.0, 1.0, 0.0]) if abs(axis[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    a = np.cross(axis, e)
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    rel = points.astype(np.float64) - viewpoint
    depth = rel @ axis
    return np.stack([rel @ a, rel @ b], 1) / np.maximum(depth, 1e-9)[:, None], np.linalg.norm(rel, axis=1)


def occluded_from(points: np.ndarray, normals: np.ndarray, occluders: np.ndarray, viewpoint: np.ndarray,
                  target: np.ndarray, pixel: float, tolerance: float) -> np.ndarray:
    """Points behind a nearer surface as a camera at ``viewpoint`` looking at ``target`` sees them.

    A z-buffer of the dense surface sample ``occluders`` with square pixels of ``pixel`` (angular
    units, tan of the view angle): a point is hidden where some occluder in its pixel is more than
    ``tolerance`` nearer, plus the depth its own sloped surface spans across a pixel (from its unit
    ``normals``), so a surface seen at a slant does not hide itself. Occluders must be dense enough
    to cover every pixel they cross.
    """
    occ_uv, occ_dist = _view_angles(occluders, viewpoint, target)
    uv, dist = _view_angles(points, viewpoint, target)
    lo = np.minimum(occ_uv.min(0), uv.min(0))
    occ_ij = np.floor((occ_uv - lo) / pixel).astype(np.int64)
    ij = np.floor((uv - lo) / pixel).astype(np.int64)
    width = int(max(occ_ij[:, 1].max(), ij[:, 1].max())) + 1
    occ_key, key = occ_ij[:, 0] * width + occ_ij[:, 1], ij[:, 0] * width + ij[:, 1]
    keys, inverse = np.unique(np.concatenate([occ_key, key]), return_inverse=True)
    nearest = np.full(len(keys), np.inf)
    np.minimum.at(nearest, inverse[:len(occ_key)], occ_dist)
    view = (viewpoint - points) / dist[:, None]
    cos = np.clip(np.abs(np.einsum("nc,nc->n", normals, view)), 0.05, 1.0)
    slope = 2 * pixel * dist * np.sqrt(1 - cos ** 2) / cos
    return dist > nearest[inverse[len(occ_key):]] + tolerance + slope


def camera(rng: np.random.Generator, points: np.ndarray, distance_range=(1.5, 3.0)):
    """A random viewpoint round the cloud's centre, and that centre."""
    target = (points.min(0) + points.max(0)) / 2
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return target + direction * rng.uniform(*distance_range), target


def front_facing(normals: np.ndarray, points: np.ndarray, viewpoint: np.ndarray, cos_min: float = 0.1):
    """Points whose (outward) normal faces the viewpoint by more than a grazing angle."""
    view = viewpoint - points
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return np.einsum("nc,nc->n", normals, view) > cos_min


def occlusion_shadow(points: np.ndarray, normals: np.ndarray, occluders: np.ndarray, rng: np.random.Generator,
                     fraction_range=(0.03, 0.12), pixel: float = 0.004, tolerance: float = 0.01,
                     tries: int = 8) -> np.ndarray:
    """Removed mask of a scanner's shadow covering a random share (``fraction_range``) of the points.

    Preferably the shape's own shadow: surface that faces a random viewpoint but lies behind an
    overhang from it, trimmed to its part nearest a random shadow point. A shape without such an
    overhang (of ``tries`` viewpoints none casts one large enough) gets the shadow of an object
    between scanner and surface: the visible points nearest in angle to a ray from the viewpoint.
    """
    share = rng.uniform(*fraction_range)
    keep = int(share * len(points))
    for _ in range(tries):
        viewpoint, target = camera(rng, points)
        shadow = front_facing(normals, points, viewpoint, 0.2) & \
            occluded_from(points, normals, occluders, viewpoint, target, pixel, tolerance)
        if shadow.sum() >= fraction_range[0] * len(points):
            seed = points[rng.choice(np.flatnonzero(shadow))]
            order = np.flatnonzero(shadow)[np.argsort(np.linalg.norm(points[shadow] - seed, axis=1))]
            break
    else:
        seen = front_facing(normals, points, viewpoint) & \
            ~occluded_from(points, normals, occluders, viewpoint, target, pixel, tolerance)
        ray = points[rng.choice(np.flatnonzero(seen))] - viewpoint
        rel = points[seen] - viewpoint
        cos = rel @ ray / np.linalg.norm(rel, axis=1) / np.linalg.norm(ray)
        order = np.flatnonzero(seen)[np.argsort(-cos)]
    removed = np.zeros(len(points), bool)
    removed[order[:keep]] = True
    return removed
