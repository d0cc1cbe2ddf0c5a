"""Per-view sub-pixel alignment of the photos against what the other views predict.

Real cameras (SfM, a tracked rig) are off by a fraction of a pixel to a few pixels, and a
super-resolution solve that trusts them averages misaligned detail into blur. Each view is
predicted from all the *other* views' blend (leave-one-out, so a view never aligns to itself),
and a 2D shift, a scale about the principal point, a gain and an offset are fitted, robustly, to
map its photo onto that prediction. The shift goes into the principal point (exact for a small
rotation of a distant camera, the first-order correction otherwise); the views of one camera
(identical K) share its focal length, which takes the median of their scales.

Inside the object a focal error shared by all views is hardly seen: the other views err the same
way, and the blend's blur pulls the scale (a magnified photo looks blurrier; on a generated cube
with exact cameras, targets blurred by 1 and 2 texels read −0.36 % and −0.60 %). The outline sees
it: the comparison reaches over the mesh's silhouette, where the prediction is the photo's own
background (filled in from the pixels away from the surface) and the photo shows the object
wherever the camera is off. Rounds repeat on the corrected cameras while a focal length moves.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Dict, List, Tuple

import numpy as np
from scipy.ndimage import binary_dilation, map_coordinates

from ..progress import as_progress
from ..types import TriMesh, View
from .formation import BACKGROUND_GAP, ViewOperator, rasterize_view

SEARCH_PX = 4           # integer search radius before the sub-pixel refinement, in photo pixels
ROUNDS = 4              # at most this many alignment rounds
# The rounds stop once no camera's focal length moves by more than this (exact cameras: after two).
FOCAL_TOLERANCE = 1e-3
MAX_FOCAL_ERROR = 0.05  # a camera whose views read a focal error beyond ±5 % keeps its focal length
# Below this the reads are noise: exact cameras of small, nearly flat patches (8 views of ~65 px)
# read -0.25 % and +0.11 %, which cost the variational 0.46 dB; SfM's focal errors are ~1 %.
MIN_FOCAL_CHANGE = 3e-3
# A Gaussian this narrow leaves the pixel's box, but its operator gives the pixels half on the
# surface a row (the photo's background stands in for the rest), so the comparison reaches the outline.
OUTLINE_BLUR = 0.05
OUTLINE_PX = 2          # photo pixels beyond the silhouette compared with the background
# Their weight, relative to a typical row's: a blurred photo spreads the object over them, which the
# sharp outline does not model (with a 1 px lens blur, 0.5 left the SfM bench's sphere cameras 0.09 px
# further from the truth than 0.2, and 0.1 the cone's 0.03 px).
OUTLINE_WEIGHT = 0.2
_ITERATIONS = 60
_MAX_PIXELS = 40_000    # pixels compared per view at most
_MIN_KNOWN = 0.99       # a pixel is compared only where the other views observe all of its texels
_MIN_PIXELS = 64
_MIN_OTHERS = 3


@dataclass
class Alignment:
    shift: Tuple[float, float]      # (dx, dy) photo pixels added to the principal point
    gain: float
    pixels: int                     # pixels compared
    why: str = ""                   # why the view was not aligned ("" when it was)
    scale: float = 0.0              # the view's own read of its image's scale about the principal point, − 1
    focal_scale: float = 1.0        # its camera's focal length was multiplied by this (shared per camera)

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
    """Per view and summed over all: the blend's numerator, denominator and views seeing each texel,
    from the rows wholly on the surface (a row over the outline holds the photo's background too)."""
    parts = []
    for o in ops:
        w = o.weight * (np.asarray(o.A @ np.ones(o.A.shape[1], np.float32)) >= _MIN_KNOWN)
        den = np.asarray(o.A.T @ w)
        parts.append((np.asarray(o.A.T @ (w[:, None] * o.y)), den, (den > 0).astype(np.float32)))
    return parts, *(sum(p[k] for p in parts) for k in range(3))


def _fit(grey: np.ndarray, rows: np.ndarray, cols: np.ndarray, target: np.ndarray, weight: np.ndarray,
         centre: np.ndarray, search: bool):
    """Robust Gauss-Newton for y(x + d + s (x − centre))·a + b ≈ target: with ``search``, an integer
    search for the shift, then the sub-pixel shift alone; else the shift and the scale s from d = 0.
    Returns (d, s, a, why)."""
    with_scale = not search
    gy, gx = np.gradient(grey)
    u, v = cols - centre[0], rows - centre[1]

    def sample(img, d, s=0.0):
        return map_coordinates(img, [rows + d[1] + s * v, cols + d[0] + s * u], order=1, mode="nearest")

    def ncc(d):
        s = sample(grey, d)
        s, t = s - np.average(s, weights=weight), target - np.average(target, weights=weight)
        return np.sum(weight * s * t) / np.sqrt(np.sum(weight * s * s) * np.sum(weight * t * t) + 1e-20)

    far = f"no match within {SEARCH_PX} px of its pose"
    d = np.zeros(2)
    if search:
        scores = {(dx, dy): ncc((dx, dy)) for dx in range(-SEARCH_PX, SEARCH_PX + 1)
                  for dy in range(-SEARCH_PX, SEARCH_PX + 1)}
        d = np.array(max(scores, key=scores.get), np.float64)
        if np.abs(d).max() >= SEARCH_PX:
            return d, 0.0, 1.0, far
    scale, a, b = 0.0, 1.0, 0.0
    for _ in range(_ITERATIONS):
        s, sx, sy = sample(grey, d, scale), sample(gx, d, scale), sample(gy, d, scale)
        r = a * s + b - target
        spread = 1.4826 * np.median(np.abs(r - np.median(r))) + 1e-6
        w = weight * np.minimum(1.0, 1.345 * spread / np.maximum(np.abs(r), 1e-12))     # Huber
        J = np.stack([a * sx, a * sy, a * (sx * u + sy * v) * with_scale, s, np.ones_like(s)], axis=1)
        H = (J * w[:, None]).T @ J + np.diag([0.0, 0.0, 0.0 if with_scale else 1.0, 0.0, 0.0])
        if np.linalg.cond(H) > 1e12:
            return d, 0.0, a, "too little texture to align on"
        step = -np.linalg.solve(H, (J * w[:, None]).T @ r)
        d += step[:2]
        scale += step[2]
        a, b = a + step[3], b + step[4]
        if np.abs(d).max() > SEARCH_PX:
            return d, 0.0, a, far
        if np.abs(step[:2]).max() < 1e-3 and abs(step[2]) < 2e-5:
            return d, scale, a, ""
    return d, 0.0, a, "the alignment did not converge"


def _outline(photo: np.ndarray, hit: np.ndarray):
    """(flat pixels, grey background) of the band OUTLINE_PX wide just beyond the silhouette (``hit``:
    the pixel centres on the surface), where the photo shows the background: filled in from the
    pixels more than BACKGROUND_GAP from the surface."""
    from .layout import push_pull        # layout builds on formation, as this module does

    near = binary_dilation(hit, iterations=1)
    band = binary_dilation(near, iterations=OUTLINE_PX) & ~near
    edge = OUTLINE_PX + 1                # the fit samples the photo up to the search radius away
    band[:edge], band[-edge:], band[:, :edge], band[:, -edge:] = False, False, False, False
    far = ~binary_dilation(hit, iterations=BACKGROUND_GAP + 1)
    behind = push_pull(np.where(far[..., None], photo, 0.0).astype(np.float32), far)
    pixels = np.flatnonzero(band)
    return pixels, _grey(behind.reshape(-1, 3)[pixels])


def align_views(views: List[View], ops: List[ViewOperator], hits: List[np.ndarray], search: bool = True
                ) -> Dict[str, Alignment]:
    """Each view's shift onto the others' prediction (``ops``: their operators, with photos, for any
    texture size; ``hits``: per view, its pixel centres on the surface), over the outline: with
    ``search`` searched for first, else with the scale, from where the cameras are. Where the views
    show too little outline, the shifts' mean is removed."""
    parts, num, den, seen = _leave_one_out(ops)
    report, outline = {}, 0
    for i, (view, op, (own_num, own_den, own_seen)) in enumerate(zip(views, ops, parts)):
        den_other = den - own_den
        # Compared only where several others agree, so that no single misaligned view sets the target.
        known = (den_other > 1e-6 * max(float(den.max()), 1e-30)) & (seen - own_seen >= min(_MIN_OTHERS, len(views) - 1))
        t = np.where(known[:, None], (num - own_num) / np.maximum(den_other, 1e-30)[:, None], 0.0)
        A = op.A
        use = np.asarray(A @ known.astype(np.float32)) >= _MIN_KNOWN * np.asarray(A @ np.ones(A.shape[1], np.float32))
        if use.sum() < _MIN_PIXELS:
            report[view.name] = Alignment((0.0, 0.0), 1.0, int(use.sum()), "too little overlap with the other views")
            continue
        photo = np.asarray(view.image, np.float32)[..., :3]
        # A row over the outline reads the photo's background beside the surface (photo − y there).
        predicted = np.asarray(A @ t) + photo.reshape(-1, 3)[op.pixels] - op.y
        band, behind = _outline(photo, hits[i])
        pixels = np.concatenate([op.pixels[use], band])
        target = np.concatenate([_grey(predicted[use]), behind])
        weight = op.weight[use].astype(np.float64)
        weight = np.concatenate([weight, np.full(len(band), OUTLINE_WEIGHT * float(np.median(weight)))])
        if len(pixels) > _MAX_PIXELS:     # evenly thinned: enough for a few parameters, and bounded in time
            keep = np.linspace(0, len(pixels) - 1, _MAX_PIXELS).astype(np.int64)
            pixels, target, weight = pixels[keep], target[keep], weight[keep]
        rows, cols = np.divmod(pixels, op.shape[1])
        d, scale, gain, why = _fit(_grey(photo), rows.astype(np.float64), cols.astype(np.float64), target, weight,
                                   view.camera.K[:2, 2], search)
        report[view.name] = Alignment((0.0, 0.0) if why else (float(d[0]), float(d[1])), float(gain),
                                      int(len(pixels)), why, float(scale))
        outline += len(band)
    moved = [a.shift for a in report.values() if a.converged]
    if moved and outline < _MIN_PIXELS * len(views):
        # Without an outline a shift common to all views is hardly seen (on a flat target not at all):
        # the cameras as given are the best guess of where the views sit together.
        mean = np.mean(moved, axis=0)
        for a in report.values():
            if a.converged:
                a.shift = (a.shift[0] - float(mean[0]), a.shift[1] - float(mean[1]))
    return report


def camera_groups(views: List[View]) -> List[int]:
    """Per view, the index of its camera: views with the same K and photo size share one (a COLMAP
    camera id becomes one K for all of its images; a views folder's photos from one camera too)."""
    keys: Dict[bytes, int] = {}
    return [keys.setdefault(np.round(v.camera.K, 9).tobytes() + np.array([v.camera.width, v.camera.height]).tobytes(),
                            len(keys)) for v in views]


def _focal_scales(report: Dict[str, Alignment], groups: Dict[str, int]) -> np.ndarray:
    """Per camera: the median of its aligned views' scales (1 + s); 1 where none aligned, or beyond
    MAX_FOCAL_ERROR."""
    out = np.ones(max(groups.values()) + 1)
    for g in set(groups.values()):
        reads = [a.scale for name, a in report.items() if groups[name] == g and a.converged]
        if reads and abs(float(np.median(reads))) <= MAX_FOCAL_ERROR:
            out[g] = 1.0 + float(np.median(reads))
    return out


def _corrected(view: View, d, focal_scale: float) -> View:
    """``view`` with its focal length times ``focal_scale`` and its principal point moved by ``d``."""
    K = view.camera.K.copy()
    K[:2, :2] *= focal_scale
    K[:2, 2] += d
    return replace(view, camera=replace(view.camera, K=K))


def register_views(mesh: TriMesh, views: List[View],
                   build_ops: Callable[[List[View], object, float], List[ViewOperator]],
                   rounds: int = ROUNDS, progress=None) -> Tuple[List[View], Dict[str, Alignment]]:
    """``views`` with aligned cameras: up to ``rounds`` of :func:`align_views`, each on the operators
    that ``build_ops(views, progress, blur)`` makes for the cameras of the round before (the prediction
    sharpens as they align). Each round moves every principal point by its view's shift and scales
    each camera's focal length by its views' median scale (once that is MIN_FOCAL_CHANGE from the
    given one); the rounds end once no focal length moves by FOCAL_TOLERANCE (at least two rounds).
    A view that matches nothing near its pose leaves the later rounds."""
    progress = as_progress(progress)
    groups = dict(zip((v.name for v in views), camera_groups(views)))
    total = {v.name: np.zeros(2) for v in views}
    focal = np.ones(max(groups.values()) + 1)
    report: Dict[str, Alignment] = {}
    current = list(views)
    for k in range(rounds):
        ops = build_ops(current, progress.sub(k / rounds, (k + 0.8) / rounds), OUTLINE_BLUR)
        progress((k + 0.8) / rounds, f"aligning the views (round {k + 1})")
        # The first round searches and only shifts: against views still off by pixels, a scale reads their blur.
        aligned = align_views(current, ops, [rasterize_view(mesh, v.camera)[0].hit for v in current], k == 0)
        report.update(aligned)
        # A camera's focal length moves once its reads add up to MIN_FOCAL_CHANGE from the given one.
        proposed = focal * _focal_scales(aligned, groups)
        moved = np.abs(proposed - 1.0) >= MIN_FOCAL_CHANGE
        step = np.where(moved, proposed / focal, 1.0)
        focal = np.where(moved, proposed, focal)
        for v in current:
            total[v.name] += aligned[v.name].shift
        current = [_corrected(v, total[v.name], focal[groups[v.name]]) for v in views if not report[v.name].hopeless]
        if (k > 0 and np.abs(step - 1.0).max() < FOCAL_TOLERANCE) or len(current) < 2:
            break
    for name, a in report.items():
        a.shift = (float(total[name][0]), float(total[name][1]))
        a.focal_scale = float(focal[groups[name]])
    return [_corrected(v, total[v.name], focal[groups[v.name]]) for v in views], report
