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
_MIN_OTHERS = 3


@dataclass
class Alignment:
    shift: Tuple[float, float]      # (dx, dy) photo pixels added to the principal point
    gain: float
    pixels: int                     # pixels compared
    why: str = ""                   # why the view was not aligned ("" when it was)

    @property
    def converged(self) -> bool:
        return not self.why

    @property
    def hopeless(self) -> bool:
        """The photo matches the others nowhere near its pose: it would only blur the texture."""
        return self.why.startswith("no match")


def _grey(a: np.ndarray) -> np.ndarray:
    return a[..., :3].mean(-1)


def _leave_one_out(ops: List[ViewOperator]):
    """Per view and summed over all: the blend's numerator, denominator and views seeing each texel."""
    parts = []
    for o in ops:
        cy = o.weight[:, None] * o.y
        den = np.asarray(o.A.T @ o.weight)
        parts.append((np.asarray(o.A.T @ cy), den, (den > 0).astype(np.float32)))
    return parts, *(sum(p[k] for p in parts) for k in range(3))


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
    far = f"no match within {SEARCH_PX} px of its pose"
    if np.abs(d).max() >= SEARCH_PX:
        return d, 1.0, far
    a, b = 1.0, 0.0
    for _ in range(30):
        s, sx, sy = sample(grey, d), sample(gx, d), sample(gy, d)
        r = a * s + b - target
        scale = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
        w = weight * np.minimum(1.0, 1.345 * scale / np.maximum(np.abs(r), 1e-12))     # Huber
        J = np.stack([a * sx, a * sy, s, np.ones_like(s)], axis=1)
        H = (J * w[:, None]).T @ J
        if np.linalg.cond(H) > 1e10:
            return d, a, "too little texture to align on"
        step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
        d += step[:2]
        a, b = a + step[2], b + step[3]
        if np.abs(d).max() > SEARCH_PX:
            return d, a, far
        if np.abs(step[:2]).max() < 1e-3:
            return d, a, ""
    return d, a, "the alignment did not converge"


def _shifted(view: View, d) -> View:
    K = view.camera.K.copy()
    K[0, 2] += d[0]
    K[1, 2] += d[1]
    return replace(view, camera=replace(view.camera, K=K))


def align_views(views: List[View], ops: List[ViewOperator]) -> Dict[str, Alignment]:
    """Each view's shift onto the others' prediction (``ops``: their operators, with photos, for any
    texture size). The shifts' mean is removed: the photos fix the views relative to each other, and
    the cameras as given are the best guess of where they sit together."""
    parts, num, den, seen = _leave_one_out(ops)
    report = {}
    for view, op, (own_num, own_den, own_seen) in zip(views, ops, parts):
        den_other = den - own_den
        # Compared only where several others agree, so that no single misaligned view sets the target.
        known = (den_other > 1e-6 * max(float(den.max()), 1e-30)) & (seen - own_seen >= min(_MIN_OTHERS, len(views) - 1))
        t = np.where(known[:, None], (num - own_num) / np.maximum(den_other, 1e-30)[:, None], 0.0)
        A = op.A
        ones = np.ones(A.shape[1], np.float32)
        use = np.asarray(A @ known.astype(np.float32)) >= _MIN_KNOWN * np.asarray(A @ ones)
        if use.sum() < _MIN_PIXELS:
            report[view.name] = Alignment((0.0, 0.0), 1.0, int(use.sum()), "too little overlap with the other views")
            continue
        target = _grey(np.asarray(A @ t))[use]
        rows, cols = np.divmod(op.pixels[use], op.shape[1])
        d, gain, why = _fit(view.image, rows.astype(np.float64), cols.astype(np.float64), target,
                            op.weight[use].astype(np.float64))
        report[view.name] = Alignment((0.0, 0.0) if why else (float(d[0]), float(d[1])), float(gain),
                                      int(use.sum()), why)
    moved = [a.shift for a in report.values() if a.converged]
    if moved:
        mean = np.mean(moved, axis=0)
        for a in report.values():
            if a.converged:
                a.shift = (a.shift[0] - float(mean[0]), a.shift[1] - float(mean[1]))
    return report


def register_views(views: List[View], build_ops: Callable[[List[View], object], List[ViewOperator]], rounds: int = 1,
                   progress=None) -> Tuple[List[View], Dict[str, Alignment]]:
    """``views`` with aligned cameras after ``rounds`` of :func:`align_views`, each on operators that
    ``build_ops(views, progress)`` makes for the cameras of the round before (the prediction sharpens
    as they align). One round by default: later ones drift by ~0.03 px a round on exact cameras."""
    progress = as_progress(progress)
    total = {v.name: np.zeros(2) for v in views}
    report: Dict[str, Alignment] = {}
    current = list(views)
    for k in range(rounds):
        ops = build_ops(current, progress.sub(k / rounds, (k + 0.8) / rounds))
        progress((k + 0.8) / rounds, f"aligning the views (round {k + 1}/{rounds})")
        report = align_views(current, ops)
        for v in views:
            total[v.name] += report[v.name].shift
        current = [_shifted(v, total[v.name]) for v in views]
    for name, a in report.items():
        a.shift = (float(total[name][0]), float(total[name][1]))
    return current, report
