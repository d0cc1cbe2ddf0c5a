"""Per-sample label costs rho (N, L) from depth maps and class maps (label 0 = free space).

Each sample point is projected into every view (nearest pixel) and compared with the observed
z-depth there (§3 of the design): occupied labels get cheaper just behind the surface and dearer
just in front of it, free space gets a weak vote along the visible part of the ray, and the class
maps decide between the occupied labels in the band behind the surface. Sky pixels vote free for
the whole ray. All of it is vectorised over samples; the only loops are over views and chunks.

Deviation from the design: class evidence is centred (-log p_i minus its mean over the occupied
classes) and leaves free space untouched, so class maps never push towards or away from "occupied".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from ..progress import as_progress
from ..types import Camera, ViewSet

_CHUNK = 1 << 18


@dataclass
class DataTermParameters:
    """Weights of §3: occupancy vote ``beta``, free-ray vote ``eta`` (relative to beta), class weight
    ``gamma``, sky weight ``kappa``; band half-width max(``band_cells`` * h, ``band_relative`` * depth);
    class evidence on the samples less than ``class_band_cells`` * h behind the observed surface
    (0.5 was the best of 0.5, 0.75, 1, 1.5, 2 on two generated cities, seeds 0 and 1, for both
    discretisations: a deeper band spreads a roof's class into the top of its walls)."""
    beta: float = 1.0
    eta: float = 0.2
    gamma: float = 0.3
    kappa: float = 1.0
    band_cells: float = 2.0
    band_relative: float = 0.015
    class_band_cells: float = 0.5
    min_probability: float = 1e-3


def _class_costs(view, n_classes: int, min_p: float):
    """Centred -log p over the occupied classes (H, W, C), or None when the view carries no classes."""
    if view.classes is None or n_classes < 2:
        return None
    p = view.class_probabilities(n_classes)
    has = p.sum(2) > 0
    nll = -np.log(np.clip(p, min_p, 1.0))
    nll -= nll.mean(2, keepdims=True)
    nll[~has] = 0.0
    return nll.astype(np.float32)


@dataclass
class ViewEvidence:
    """One view's per-pixel inputs to the data term: its depth (0 where none was measured), centred class
    costs (None without class maps) and sky mask (None where no pixel is sky)."""
    camera: Camera
    depth: np.ndarray
    classes: Optional[np.ndarray]
    sky: Optional[np.ndarray]


def view_evidence(viewset: ViewSet, n_labels: int, params: DataTermParameters) -> List[ViewEvidence]:
    """The views' :class:`ViewEvidence`, prepared once for all the calls of :func:`sample_costs` of a job
    (about 6 ms a view of 320x240, paid again on every level otherwise)."""
    out = []
    for view in viewset.views:
        sky = view.sky_mask()
        out.append(ViewEvidence(view.camera, np.where(view.valid_depth(), view.depth, 0).astype(np.float32),
                                _class_costs(view, n_labels - 1, params.min_probability), sky if sky.any() else None))
    return out


def _ray_weight(offsets: np.ndarray) -> np.ndarray:
    """|o| / max_i |o_i| per row: the ray's length per cell it crosses (by columns: row-wise norms and
    maxima over 3 entries run several times slower in numpy)."""
    x, y, z = np.abs(offsets).T
    return np.sqrt(x * x + y * y + z * z) / np.maximum(np.maximum(x, y), z).clip(1e-12)


def sample_costs(points: np.ndarray, viewset: ViewSet, n_labels: int, cell: float,
                 params: DataTermParameters, progress=None, spacing=None, evidence=None):
    """Costs (N, n_labels) float64 of the samples ``points`` (N, 3), normalised by the median number of
    views that observe a sample; that per-sample view count (N,); and the band's truncated signed
    distance summed over views (N,) with its view count (N,): sum of clip(dist / eps, -1, 1) over the
    views whose band holds the sample. Extraction uses the latter to place the interface inside a
    cell instead of at the middle of an edge.

    ``spacing`` (N,), optional: the distance between neighbouring samples in cells (default 1). Class
    evidence is a surface density (one class vote per pixel); a sample s cells from its neighbours
    takes it from a band s times as deep at 1/s the weight, so the evidence per unit of surface
    stays that of one cell, and no surface slips between two coarse samples' class bands.

    ``evidence``: the views' :func:`view_evidence` for these ``n_labels`` and ``params`` (None = prepared here)."""
    progress = as_progress(progress)
    evidence = view_evidence(viewset, n_labels, params) if evidence is None else evidence
    n = len(points)
    n_classes = n_labels - 1
    rho = np.zeros((n, n_labels), np.float64)
    free = np.zeros(n, np.float64)         # 1-D votes, written into rho once at the end
    occupied = np.zeros(n, np.float64)     # (the vote every occupied label shares)
    count = np.zeros(n, np.int32)
    sdf = np.zeros(n, np.float64)
    sdf_count = np.zeros(n, np.int32)
    spacing = np.ones(n) if spacing is None else np.maximum(np.asarray(spacing, np.float64), 1.0)
    for k, view in enumerate(evidence):
        cam, depth, cls, sky = view.camera, view.depth, view.classes, view.sky
        for s in range(0, n, _CHUNK):
            P = points[s:s + _CHUNK]
            uv, z = cam.project(P)
            col = np.rint(uv[:, 0])
            row = np.rint(uv[:, 1])
            inside = (z > 0) & (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
            sel = np.nonzero(inside)[0]
            if len(sel) == 0:
                continue
            at = s + sel                                    # unique indices: plain += accumulates
            r, c = row[sel].astype(np.int64), col[sel].astype(np.int64)
            d = depth[r, c].astype(np.float64)
            w = _ray_weight(P[sel] - cam.center)
            dist = z[sel] - d
            eps = np.maximum(params.band_cells * cell, params.band_relative * d)
            valid = d > 0
            front = valid & (dist >= -eps) & (dist < 0)
            behind = valid & (dist >= 0) & (dist < eps)
            ray = valid & (dist < -eps)
            occupied[at] += params.beta * w * (front.astype(np.float64) - behind)
            vote = -params.beta * params.eta * w * ray
            if sky is not None:
                vote -= params.gamma * params.kappa * w * sky[r, c]
            free[at] += vote
            if cls is not None:
                s_near = spacing[at]
                near = behind & (dist < params.class_band_cells * cell * s_near)
                rho[at[near], 1:] += (params.gamma / s_near[near])[:, None] * cls[r[near], c[near]]
            count[at] += valid & (dist < eps)
            band = front | behind
            sdf[at[band]] += dist[band] / eps[band]
            sdf_count[at[band]] += 1
        progress((k + 1) / len(evidence), f"data term: view {k + 1}/{len(evidence)}")
    rho[:, 0] += free
    rho[:, 1:] += occupied[:, None]
    seen = count[count > 0]
    scale = float(np.median(seen)) if len(seen) else 1.0
    return rho / scale, count, sdf, sdf_count
