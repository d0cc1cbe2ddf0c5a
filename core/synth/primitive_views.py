"""Analytic depth and class maps of boxes, spheres and a ground plane (no Blender needed).

Fusion tests and the fallback benchmark need views whose truth is known exactly: every pixel's
ray is intersected with the primitives in closed form (``Camera.rays`` with unit camera z, so the
ray parameter *is* the z-depth). Box tops are "roof", box sides "building", the plane "ground".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np

from ..classes import URBAN_CLASS_NAMES
from ..types import Camera, View, ViewSet, look_at


@dataclass
class Box:
    """Axis-aligned box; ``side_label``/``top_label`` index the class names."""
    lo: Sequence[float]
    hi: Sequence[float]
    side_label: int = 2
    top_label: int = 3


@dataclass
class Sphere:
    center: Sequence[float]
    radius: float
    label: int = 1


@dataclass
class GroundPlane:
    """The plane z = ``height``, seen from above only."""
    height: float = 0.0
    label: int = 1


def look_at_camera(eye, target, width: int, height: int, fov_deg: float = 60.0) -> Camera:
    """An OpenCV camera at ``eye`` looking at ``target`` with world +z up (image y down)."""
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    K = [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]
    return Camera(K, look_at(eye, target), width, height)


def orbit_cameras(n: int, target, radius: float, elevation: float, width: int, height: int,
                  fov_deg: float = 60.0, phase: float = 0.0) -> List[Camera]:
    """``n`` cameras on a circle of ``radius`` at ``elevation`` above ``target``, all looking at it."""
    target = np.asarray(target, float)
    cams = []
    for k in range(n):
        a = phase + 2 * np.pi * k / n
        eye = target + [radius * np.cos(a), radius * np.sin(a), elevation]
        cams.append(look_at_camera(eye, target, width, height, fov_deg))
    return cams


def _hit_plane(o, d, plane: GroundPlane):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane.height - o[2]) / d[:, 2]
    ok = (d[:, 2] < 0) & (t > 0)
    return np.where(ok, t, np.inf), np.full(len(d), plane.label)


def _hit_box(o, d, box: Box):
    lo, hi = np.asarray(box.lo, float), np.asarray(box.hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0, t1 = (lo - o) * inv, (hi - o) * inv
    tnear = np.minimum(t0, t1)
    tfar = np.maximum(t0, t1)
    tn = np.nan_to_num(tnear, nan=-np.inf).max(1)
    tf = np.nan_to_num(tfar, nan=np.inf).min(1)
    axis = np.nan_to_num(tnear, nan=-np.inf).argmax(1)
    ok = (tn <= tf) & (tn > 0)
    top = (axis == 2) & (d[:, 2] < 0)
    return np.where(ok, tn, np.inf), np.where(top, box.top_label, box.side_label)


def _hit_sphere(o, d, s: Sphere):
    c = np.asarray(s.center, float)
    oc = o - c
    a = (d * d).sum(1)
    b = 2 * (d @ oc)
    disc = b * b - 4 * a * (oc @ oc - s.radius ** 2)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    ok = (disc >= 0) & (t > 0)
    return np.where(ok, t, np.inf), np.full(len(d), s.label)


_HITTERS = {Box: _hit_box, Sphere: _hit_sphere, GroundPlane: _hit_plane}


def render_primitives(camera: Camera, primitives) -> tuple:
    """Exact z-depth (H, W) float32 (0 = sky) and labels (H, W) uint8 (0 = sky) of the nearest hit."""
    o, d = camera.rays(normalize=False)
    d = d.reshape(-1, 3)
    depth = np.full(len(d), np.inf)
    labels = np.zeros(len(d), np.uint8)
    for prim in primitives:
        t, lab = _HITTERS[type(prim)](o, d, prim)
        closer = t < depth
        depth[closer] = t[closer]
        labels[closer] = lab[closer]
    depth[~np.isfinite(depth)] = 0.0
    shape = (camera.height, camera.width)
    return depth.reshape(shape).astype(np.float32), labels.reshape(shape)


def noisy_probabilities(labels: np.ndarray, n_classes: int, wrong_fraction: float, confidence: float,
                        rng: np.random.Generator) -> np.ndarray:
    """Soft class maps (H, W, n_classes) over class_names[1:]: the true class (or, for
    ``wrong_fraction`` of the pixels, a random other class) gets ``confidence`` on average."""
    H, W = labels.shape
    cls = labels.astype(np.int64) - 1
    wrong = rng.random((H, W)) < wrong_fraction
    shift = rng.integers(1, max(n_classes, 2), (H, W))
    cls = np.where(wrong & (n_classes > 1), (cls + shift) % n_classes, cls)
    logits = rng.normal(0.0, 0.5, (H, W, n_classes))
    boost = np.log(confidence * (n_classes - 1) / (1 - confidence)) if n_classes > 1 else 0.0
    np.put_along_axis(logits, np.clip(cls, 0, n_classes - 1)[..., None], boost, axis=2)
    p = np.exp(logits - logits.max(2, keepdims=True))
    p /= p.sum(2, keepdims=True)
    p[labels == 0] = 1.0 / n_classes
    return p.astype(np.float32)


def primitive_viewset(primitives, cameras: Sequence[Camera],
                      class_names: Optional[Sequence[str]] = URBAN_CLASS_NAMES, depth_noise: float = 0.0,
                      outlier_fraction: float = 0.0, wrong_class_fraction: float = 0.0,
                      soft: bool = False, confidence: float = 0.8, seed: int = 0) -> ViewSet:
    """Views of ``primitives`` from ``cameras``.

    ``depth_noise`` is the relative standard deviation of the depth; ``outlier_fraction`` of the
    valid pixels get a uniformly random depth in [0.5, 1.5] x truth. With ``class_names=None`` the
    set is geometry-only; ``soft`` gives probability maps instead of uint8 label maps.
    """
    rng = np.random.default_rng(seed)
    views = []
    for k, cam in enumerate(cameras):
        depth, labels = render_primitives(cam, primitives)
        valid = depth > 0
        if depth_noise:
            depth = depth * (1 + depth_noise * rng.standard_normal(depth.shape))
        if outlier_fraction:
            out = valid & (rng.random(depth.shape) < outlier_fraction)
            depth = np.where(out, depth * rng.uniform(0.5, 1.5, depth.shape), depth)
        depth = np.where(valid, depth, 0).astype(np.float32)
        classes = None
        if class_names is not None:
            n = len(class_names) - 1
            if soft:
                classes = noisy_probabilities(labels, n, wrong_class_fraction, confidence, rng)
            else:
                wrong = valid & (rng.random(labels.shape) < wrong_class_fraction)
                other = (labels.astype(np.int64) - 1 + rng.integers(1, max(n, 2), labels.shape)) % n + 1
                classes = np.where(wrong, other, labels).astype(np.uint8)
        views.append(View(f"{k:04d}", cam, depth=depth, classes=classes))
    return ViewSet(views, list(class_names) if class_names is not None else None)


BOX_ON_GROUND = (GroundPlane(0.0, 1), Box((-1.0, -1.0, 0.0), (1.0, 1.0, 1.5), 2, 3))
SPHERE = (Sphere((0.0, 0.0, 0.0), 1.0, 1),)


def box_on_ground(n_views: int = 8, width: int = 64, height: int = 48, **kwargs) -> ViewSet:
    """A 2 x 2 x 1.5 m building (roof on top) on a ground plane, seen from ``n_views`` orbiting cameras."""
    prims = BOX_ON_GROUND
    cams = orbit_cameras(n_views, (0, 0, 0.5), 5.0, 3.5, width, height, fov_deg=55.0, phase=0.3)
    return primitive_viewset(prims, cams, URBAN_CLASS_NAMES, **kwargs)


def floating_sphere(n_views: int = 8, width: int = 64, height: int = 48, **kwargs) -> ViewSet:
    """A geometry-only unit sphere, seen from cameras above and below it."""
    prims = SPHERE
    half = n_views // 2
    cams = (orbit_cameras(half, (0, 0, 0), 3.5, 1.5, width, height, 50.0)
            + orbit_cameras(n_views - half, (0, 0, 0), 3.5, -1.5, width, height, 50.0, phase=0.5))
    return primitive_viewset(prims, cams, None, **kwargs)


def distance_to_surface(points: np.ndarray, primitives) -> np.ndarray:
    """Unsigned distance (N,) from each point to the nearest primitive surface (box faces, sphere, plane)."""
    p = np.asarray(points, float)
    best = np.full(len(p), np.inf)
    for prim in primitives:
        if isinstance(prim, GroundPlane):
            d = np.abs(p[:, 2] - prim.height)
        elif isinstance(prim, Sphere):
            d = np.abs(np.linalg.norm(p - np.asarray(prim.center), axis=1) - prim.radius)
        else:
            lo, hi = np.asarray(prim.lo, float), np.asarray(prim.hi, float)
            q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
            outside = np.linalg.norm(np.maximum(q, 0), axis=1)
            d = np.where(outside > 0, outside, -q.max(1))
        best = np.minimum(best, d)
    return best
