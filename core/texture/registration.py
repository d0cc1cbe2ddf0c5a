"""Per-view sub-pixel alignment of the photos against what the other views predict.

Real cameras (SfM, a tracked rig) are off by a fraction of a pixel to a few pixels, and a
super-resolution solve that trusts them averages misaligned detail into blur. Each view is
predicted from all the *other* views' blend (leave-one-out, so a view never aligns to itself),
and a 2D shift plus a gain and offset is fitted, robustly, to map its photo onto that prediction.
SfM also gets the focal length of a camera wrong by ~1 %, a scale about the principal point in
every photo that camera took. One view's own estimate of it is noisy (a small object spans few
pixels), so each view fits an affine warp, the camera's scale is the median of its views' scales,
and each view's shift is fitted again with that scale held. The warp goes into the camera exactly:
a homography of the image is a new K and a rotation (H K = K' Q).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Dict, List, Tuple

import numpy as np
from scipy.linalg import rq
from scipy.ndimage import binary_erosion, map_coordinates

from ..progress import as_progress
from ..types import Camera, View
from .formation import ViewOperator

SEARCH_PX = 4           # integer search radius before the sub-pixel refinement, in photo pixels
MAX_SCALE = 0.05        # largest focal change accepted (SfM's are ~0.01)
# Pixels this close to the view's silhouette are not compared: under a pose error they mix in the
# background, which pulls the scale inwards (-3 % on the SfM bench's sphere with 2 px, ~0 with 4).
EDGE_PX = 4
_MIN_KNOWN = 0.99       # a pixel is compared only where the other views observe all of its texels
_MIN_PIXELS = 64
_MIN_OTHERS = 3
_MIN_VIEWS_FOR_SCALE = 3


@dataclass
class Alignment:
    shift: Tuple[float, float]      # (dx, dy) photo pixels the principal point moves by
    gain: float
    pixels: int                     # pixels compared
    why: str = ""                   # why the view was not aligned ("" when it was)
    scale: float = 0.0              # relative change of the focal length (about the principal point)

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


class _Fit:
    """Robust Gauss-Newton for y(x + d(x))·a + b ≈ target on one view's compared pixels, with
    d(x) = t + M (x - c): t a shift, M a 2x2 map about the principal point c."""

    def __init__(self, photo, rows, cols, target, weight, centre):
        self.grey = _grey(photo)
        self.gy, self.gx = np.gradient(self.grey)
        self.rows, self.cols, self.target, self.weight = rows, cols, target, weight
        self.radius = max(float(np.abs(np.stack([cols - centre[0], rows - centre[1]])).max()), 1.0)
        self.u, self.v = (cols - centre[0]) / self.radius, (rows - centre[1]) / self.radius   # for conditioning

    def sample(self, img, p):
        """``img`` at x + d(x); ``p`` = (tx, ty, M in pixels at the radius, row-major)."""
        dx = p[0] + p[2] * self.u + p[3] * self.v
        dy = p[1] + p[4] * self.u + p[5] * self.v
        return map_coordinates(img, [self.rows + dy, self.cols + dx], order=1, mode="nearest")

    def search(self):
        """The best whole-pixel shift by normalised cross-correlation."""
        w, t = self.weight, self.target - np.average(self.target, weights=self.weight)

        def ncc(d):
            s = self.sample(self.grey, (d[0], d[1], 0, 0, 0, 0))
            s = s - np.average(s, weights=w)
            return np.sum(w * s * t) / np.sqrt(np.sum(w * s * s) * np.sum(w * t * t) + 1e-20)

        scores = {(dx, dy): ncc((dx, dy)) for dx in range(-SEARCH_PX, SEARCH_PX + 1)
                  for dy in range(-SEARCH_PX, SEARCH_PX + 1)}
        return np.array(max(scores, key=scores.get), np.float64)

    def refine(self, p, free):
        """(p, gain, why) after refining the parameters ``free`` of ``p`` (Huber weights)."""
        p, a, b = np.asarray(p, np.float64).copy(), 1.0, 0.0
        far = f"no match within {SEARCH_PX} px of its pose"
        u, v = self.u, self.v
        for _ in range(50):
            s, sx, sy = self.sample(self.grey, p), self.sample(self.gx, p), self.sample(self.gy, p)
            r = a * s + b - self.target
            scale = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
            w = self.weight * np.minimum(1.0, 1.345 * scale / np.maximum(np.abs(r), 1e-12))
            J = np.stack([a * sx, a * sy, a * sx * u, a * sx * v, a * sy * u, a * sy * v, s, np.ones_like(s)],
                         axis=1)[:, list(free) + [6, 7]]
            H = (J * w[:, None]).T @ J
            if np.linalg.cond(H) > 1e10:
                return p, a, "too little texture to align on"
            step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
            p[list(free)] += step[:-2]
            a, b = a + step[-2], b + step[-1]
            if np.abs(p[:2]).max() > SEARCH_PX:
                return p, a, far
            if np.abs(step[:-2]).max() < 1e-3:
                return p, a, ""
        return p, a, "the alignment did not converge"


def _homography(shift, scale: float, centre) -> np.ndarray:
    """The image warp x -> x + shift + scale (x - centre), as a 3x3 matrix."""
    H = np.eye(3)
    H[:2, :2] *= 1 + scale
    H[:2, 2] = np.asarray(shift) - scale * np.asarray(centre)
    return H


def warped_camera(camera: Camera, H: np.ndarray) -> Camera:
    """The pinhole camera whose projection is ``H`` after ``camera``'s: H K = K' Q (RQ), Q turns the camera."""
    K, Q = rq(H @ camera.K)
    D = np.diag(np.sign(np.diag(K)))
    K, Q = K @ D, D @ Q
    K = K / K[2, 2]
    K[1, 0], K[2] = 0.0, (0.0, 0.0, 1.0)
    pose = camera.world_from_camera.copy()
    pose[:3, :3] = pose[:3, :3] @ Q.T
    return replace(camera, K=K, world_from_camera=pose)


def _centre(view: View) -> np.ndarray:
    return view.camera.K[:2, 2].copy()


def camera_groups(views: List[View]) -> List[int]:
    """Per view, its physical camera: views with the same intrinsics share them, and their focal error."""
    keys = [(v.camera.width, v.camera.height, *v.camera.K[:2].ravel().round(6)) for v in views]
    return [sorted(set(keys)).index(k) for k in keys]


def align_views(views: List[View], ops: List[ViewOperator], groups: List[int] = None) -> Dict[str, Alignment]:
    """Each view's shift and its camera's scale onto the others' prediction (``ops``: their
    operators, with photos, for any texture size; ``groups``: each view's camera, by default from
    their intrinsics). The shifts' mean is kept: cameras placed together (SfM aligned to a frame)
    share a shift that the other views' disagreement reveals."""
    groups = camera_groups(views) if groups is None else groups
    parts, num, den, seen = _leave_one_out(ops)
    report, fits = {}, {}
    for view, op, (own_num, own_den, own_seen) in zip(views, ops, parts):
        den_other = den - own_den
        # Compared only where several others agree, so that no single misaligned view sets the target.
        known = (den_other > 1e-6 * max(float(den.max()), 1e-30)) & (seen - own_seen >= min(_MIN_OTHERS, len(views) - 1))
        t = np.where(known[:, None], (num - own_num) / np.maximum(den_other, 1e-30)[:, None], 0.0)
        A = op.A
        ones = np.ones(A.shape[1], np.float32)
        use = np.asarray(A @ known.astype(np.float32)) >= _MIN_KNOWN * np.asarray(A @ ones)
        inner = np.zeros(op.shape, bool)
        inner.flat[op.pixels] = True
        use &= binary_erosion(inner, iterations=EDGE_PX, border_value=0).flat[op.pixels]
        if use.sum() < _MIN_PIXELS:
            report[view.name] = Alignment((0.0, 0.0), 1.0, int(use.sum()), "too little overlap with the other views")
            continue
        rows, cols = np.divmod(op.pixels[use], op.shape[1])
        fit = _Fit(view.image, rows.astype(np.float64), cols.astype(np.float64), _grey(np.asarray(A @ t))[use],
                   op.weight[use].astype(np.float64), _centre(view))
        p = np.zeros(6)
        p[:2] = fit.search()
        if np.abs(p[:2]).max() >= SEARCH_PX:
            report[view.name] = Alignment((0.0, 0.0), 1.0, int(use.sum()), f"no match within {SEARCH_PX} px of its pose")
            continue
        p, gain, why = fit.refine(p, (0, 1))
        report[view.name] = Alignment((float(p[0]), float(p[1])), float(gain), int(use.sum()), why)
        if not why:
            fits[view.name] = (fit, p)
    # The camera's scale: the median of its views' affine scales, then every shift again with it held.
    for camera in set(groups):
        group = [v.name for v, g in zip(views, groups) if g == camera and v.name in fits]
        scales = []
        for name in group:
            fit, p = fits[name]
            q, _, why = fit.refine(p, (0, 1, 2, 3, 4, 5))
            if not why:
                scales.append((q[2] + q[5]) / 2 / fit.radius)
        scale = float(np.median(scales)) if len(scales) >= _MIN_VIEWS_FOR_SCALE else 0.0
        if abs(scale) > MAX_SCALE or not scale:
            continue
        for name in group:
            fit, p = fits[name]
            held = p.copy()
            held[[2, 5]] = scale * fit.radius
            q, gain, why = fit.refine(held, (0, 1))
            if not why:
                report[name] = replace(report[name], shift=(float(q[0]), float(q[1])), gain=float(gain), scale=scale)
    return report


def register_views(views: List[View], build_ops: Callable[[List[View], object], List[ViewOperator]], rounds: int = 1,
                   progress=None) -> Tuple[List[View], Dict[str, Alignment]]:
    """``views`` with aligned cameras after ``rounds`` of :func:`align_views`, each on operators that
    ``build_ops(views, progress)`` makes for the cameras of the round before (the prediction sharpens
    as they align). The report holds each view's shift and scale over all rounds."""
    progress = as_progress(progress)
    total = {v.name: np.eye(3) for v in views}
    report: Dict[str, Alignment] = {}
    current, groups = list(views), camera_groups(views)
    for k in range(rounds):
        ops = build_ops(current, progress.sub(k / rounds, (k + 0.8) / rounds))
        progress((k + 0.8) / rounds, f"aligning the views (round {k + 1}/{rounds})")
        report = align_views(current, ops, groups)
        for v, c in zip(views, current):
            a = report[v.name]
            total[v.name] = _homography(a.shift, a.scale, _centre(c)) @ total[v.name]
        current = [replace(v, camera=warped_camera(v.camera, total[v.name])) for v in views]
    for v in views:
        c, H = _centre(v), total[v.name]
        a = report[v.name]
        a.shift = tuple(float(x) for x in H[:2, :2] @ c + H[:2, 2] - c)
        a.scale = float(H[0, 0] - 1)
    return current, report
