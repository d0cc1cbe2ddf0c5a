"""Per-view sub-pixel alignment of the photos against what the other views predict.

Real poses (SfM, a tracked rig) are off by a fraction of a pixel to a few pixels, and a
super-resolution solve that trusts them averages misaligned detail into blur. Each view is
predicted from all the *other* views' blend (leave-one-out, so a view never aligns to itself),
and a 2D shift plus a gain and offset is fitted, robustly, to map its photo onto that prediction.
The shift goes into the camera's principal point, which is exact for a small rotation of a
distant camera and the first-order correction otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Dict, List, Tuple

import numpy as np
from scipy.ndimage import map_coordinates

from ..progress import as_progress
from ..types import View
from .formation import ViewOperator

SEARCH_PX = 4           # integer search radius before the sub-pixel refinement, in photo pixels
_MIN_KNOWN = 0.99       # a pixel is compared only where the other views observe all of its texels
_MIN_PIXELS = 64


@dataclass
class Alignment:
    shift: Tuple[float, float]      # (dx, dy) photo pixels added to the principal point
    gain: float
    pixels: int                     # pixels compared
    converged: bool


def _grey(a: np.ndarray) -> np.ndarray:
    return a[..., :3].mean(-1)


def _leave_one_out(ops: List[ViewOperator]):
    """(numerator, denominator) sums of the blend over all views, per texel, to subtract one view from."""
    parts = []
    for o in ops:
        cy = o.weight[:, None] * o.y
        parts.append((np.asarray(o.A.T @ cy), np.asarray(o.A.T @ o.weight)))
    num = sum(p[0] for p in parts)
    den = sum(p[1] for p in parts)
    return parts, num, den


def _fit(photo: np.ndarray, rows: np.ndarray, cols: np.ndarray, target: np.ndarray, weight: np.ndarray):
    """Robust Gauss-Newton for y(x + d)·a + b ≈ target: integer search, then sub-pixel refinement."""
    grey = _grey(photo)
    gy, gx = np.gradient(grey)

    def sample(img, d):
        return map_coordinates(img, [rows + d[1], cols + d[0]], order=1, mode="nearest")

    def ncc(d):
        s = sample(grey, d)
        s, t = s - np.average(s, weights=weight), target - np.average(target, weights=weight)
        return np.sum(weight * s * t) / np.sqrt(np.sum(weight * s * s) * np.sum(weight * t * t) + 1e-20)

    scores = {(dx, dy): ncc((dx, dy)) for dx in range(-SEARCH_PX, SEARCH_PX + 1)
              for dy in range(-SEARCH_PX, SEARCH_PX + 1)}
    d = np.array(max(scores, key=scores.get), np.float64)
    a, b, converged = 1.0, 0.0, False
    for _ in range(30):
        s, sx, sy = sample(grey, d), sample(gx, d), sample(gy, d)
        r = a * s + b - target
        scale = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
        w = weight * np.minimum(1.0, 1.345 * scale / np.maximum(np.abs(r), 1e-12))     # Huber
        J = np.stack([a * sx, a * sy, s, np.ones_like(s)], axis=1)
        H = (J * w[:, None]).T @ J
        if np.linalg.cond(H) > 1e10:
            break
        step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
        d += step[:2]
        a, b = a + step[2], b + step[3]
        if np.abs(d).max() > SEARCH_PX + 1:
            break
        if np.abs(step[:2]).max() < 1e-3:
            converged = True
            break
    return d, a, converged


def _shifted(view: View, d) -> View:
    K = view.camera.K.copy()
    K[0, 2] += d[0]
    K[1, 2] += d[1]
    return replace(view, camera=replace(view.camera, K=K))


def align_views(views: List[View], ops: List[ViewOperator]) -> Dict[str, Alignment]:
    """Each view's shift onto the others' prediction (``ops``: their operators, with photos, for any
    texture size). The shifts' mean is removed: the photos fix the views relative to each other, and
    the cameras as given are the best guess of where they sit together."""
    parts, num, den = _leave_one_out(ops)
    report = {}
    for view, op, (own_num, own_den) in zip(views, ops, parts):
        den_other = den - own_den
        known = den_other > 1e-6 * max(float(den.max()), 1e-30)
        t = np.where(known[:, None], (num - own_num) / np.maximum(den_other, 1e-30)[:, None], 0.0)
        A = op.A
        ones = np.ones(A.shape[1], np.float32)
        use = np.asarray(A @ known.astype(np.float32)) >= _MIN_KNOWN * np.asarray(A @ ones)
        if use.sum() < _MIN_PIXELS or len(views) < 2:
            report[view.name] = Alignment((0.0, 0.0), 1.0, int(use.sum()), False)
            continue
        target = _grey(np.asarray(A @ t))[use]
        rows, cols = np.divmod(op.pixels[use], op.shape[1])
        d, gain, converged = _fit(view.image, rows.astype(np.float64), cols.astype(np.float64), target,
                                  op.weight[use].astype(np.float64))
        converged = converged and np.abs(d).max() <= SEARCH_PX
        report[view.name] = Alignment((float(d[0]), float(d[1])) if converged else (0.0, 0.0), float(gain),
                                      int(use.sum()), converged)
    moved = [a.shift for a in report.values() if a.converged]
    if moved:
        mean = np.mean(moved, axis=0)
        for a in report.values():
            if a.converged:
                a.shift = (a.shift[0] - float(mean[0]), a.shift[1] - float(mean[1]))
    return report


def register_views(views: List[View], build_ops: Callable[[List[View]], List[ViewOperator]], rounds: int = 2,
                   progress=None) -> Tuple[List[View], Dict[str, Alignment]]:
    """``views`` with aligned cameras after ``rounds`` of :func:`align_views`, each on operators that
    ``build_ops`` makes for the cameras of the round before (the prediction sharpens as they align)."""
    progress = as_progress(progress)
    total = {v.name: np.zeros(2) for v in views}
    report: Dict[str, Alignment] = {}
    current = list(views)
    for k in range(rounds):
        progress(k / rounds, f"aligning the views (round {k + 1}/{rounds})")
        report = align_views(current, build_ops(current))
        for v in views:
            total[v.name] += report[v.name].shift
        current = [_shifted(v, total[v.name]) for v in views]
    for name, a in report.items():
        a.shift = (float(total[name][0]), float(total[name][1]))
    return current, report
