"""Open borders versus hole rims: which boundary of a cloud is a hole to fill.

A boundary point has an empty side: in its tangent plane, its 24 nearest neighbours leave an
angular gap wider than 120 degrees (for random sampling inside a surface the chance is
24 (2/3)^23, 0.2 %). Boundary points linked within a few spacings form loops. A hole's rim
surrounds the missing surface, so its points' empty sides face the loop's own centre; an open
border (a range scan's silhouette, the cut edge of a shell) surrounds the observed surface, so its
points' empty sides face away from it. That holds at every loop's own scale, however near another
part of the shape lies across the border. A loop wider than the largest hole to fill across
which nothing is seen within that reach (a shell cut wide open) is open too. Fill next to an open
border is never a hole's fill. The stump of a thin part that a hole cut off (a wing tip) faces
away from its loop's centre as well, but its two faces both end there: a rim point with an
observed sheet parallel to its own just behind it is a stump, not an open border.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import descriptor, surface_fit

NEIGHBOURS = 24
MIN_GAP = 2 * np.pi / 3   # widest angular gap between tangent-plane neighbours of a boundary point
LINK = 6.0                # boundary points within this many spacings form one loop (a scan's silhouette
                          # is jagged: linked at 3, it falls apart into short, nearly straight pieces
                          # whose centre tells nothing)
MIN_LOOP = 10             # shorter loops are sampling gaps, never open borders
STUMP = 10.0              # spacings within which a thin part's far face ends at the same rim
CONE = 1.0                # tan of the half-angle of the view across the empty side (45 degrees: a
                          # hole's far rim on a curved surface lies below the tangent plane)
WIDE = 1.5                # x reach: a loop this wide that sees nothing across is open (no hole to fill)
ACROSS = 40               # the view across samples the surface at 1/ACROSS of the reach, or at 2
                          # spacings if coarser: enough to see a far rim, and a bounded count per rim point


def boundary(points: np.ndarray, tree: cKDTree):
    """(boundary mask (N,), unit tangent direction of each point's empty side (N, 3))."""
    _, index = tree.query(points, k=NEIGHBOURS + 1)
    rel = points[index[:, 1:]].astype(np.float64) - points[:, None].astype(np.float64)
    centred = rel - rel.mean(1, keepdims=True)
    axes = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))[1]
    t1, t2 = axes[:, :, 2], axes[:, :, 1]
    angle = np.sort(np.arctan2(np.einsum("nkc,nc->nk", rel, t2), np.einsum("nkc,nc->nk", rel, t1)), 1)
    gaps = np.diff(np.concatenate([angle, angle[:, :1] + 2 * np.pi], 1), axis=1)
    rows = np.arange(len(angle))
    widest = np.argmax(gaps, 1)
    middle = angle[rows, widest] + gaps[rows, widest] / 2
    empty = np.cos(middle)[:, None] * t1 + np.sin(middle)[:, None] * t2
    return gaps.max(1) > MIN_GAP, empty


def _sees_across(rim, empty, points, tree, reach, near, chunk=512):
    """(M,) bool: some of ``points`` lie in the cone across each rim point's empty side, between
    ``near`` and ``reach`` away."""
    seen = np.zeros(len(rim), bool)
    for s in range(0, len(rim), chunk):
        lists = tree.query_ball_point(rim[s:s + chunk], reach)
        lengths = np.fromiter((len(v) for v in lists), np.int64, count=len(lists))
        if lengths.sum() == 0:
            continue
        idx = np.concatenate([np.asarray(v, np.int64) for v in lists])
        ri = np.repeat(np.arange(len(lists)), lengths)
        rel = points[idx].astype(np.float64) - rim[s:s + chunk][ri]
        along = np.einsum("ec,ec->e", rel, empty[s:s + chunk][ri])
        side = np.linalg.norm(rel - along[:, None] * empty[s:s + chunk][ri], axis=1)
        hit = (along > near) & (side < CONE * along)
        seen[s:s + chunk] = np.bincount(ri[hit], minlength=len(lists)) > 0
    return seen


def open_border_points(cloud: np.ndarray, spacing: float, reach: float, max_points: int = 100_000) -> np.ndarray:
    """(M, 3) boundary points of ``cloud`` on open borders: loops whose points' empty sides mostly
    face away from the loop's centre, or wider than ``WIDE`` x ``reach`` (``reach``: the largest
    hole to fill) with nothing in view across most of them within ``reach``; stump points count
    for neither. Large clouds are voxel-subsampled to about ``max_points`` first (a border is a
    curve; its shape survives)."""
    points = cloud
    if len(cloud) > max_points:
        spacing *= np.sqrt(len(cloud) / max_points)
        points = cloud[descriptor.voxel_subsample(cloud, spacing)]
    is_boundary, empty = boundary(points, cKDTree(points))
    rim, empty = points[is_boundary], empty[is_boundary]
    if len(rim) < MIN_LOOP:
        return np.zeros((0, 3), np.float32)
    rim_tree = cKDTree(rim)
    loop = connected_components(rim_tree.sparse_distance_matrix(rim_tree, LINK * spacing, output_type="coo_matrix"),
                                directed=False)[1]
    coarse = points[descriptor.voxel_subsample(points, max(2 * spacing, reach / ACROSS))]
    coarse_tree = cKDTree(coarse)
    normals = surface_fit.pca_normals(coarse, coarse_tree)
    stump = surface_fit.two_sided(rim, normals[coarse_tree.query(rim)[1]], coarse, normals, coarse_tree,
                                  STUMP * spacing, 2 * spacing)
    count = np.bincount(loop)
    centre = np.stack([np.bincount(loop, rim[:, axis]) for axis in range(3)], 1) / count[:, None]
    inward = centre[loop] - rim
    outward = np.einsum("nc,nc->n", empty, inward) < 0
    width = 2 * np.sqrt(np.bincount(loop, (inward ** 2).sum(1)) / count)      # a round loop's diameter
    blind = ~_sees_across(rim, empty, coarse, coarse_tree, reach, 3 * spacing)
    faces_out = np.bincount(loop, outward & ~stump) > count / 2
    wide_blind = (np.bincount(loop, blind & ~stump) > count / 2) & (width > WIDE * reach)
    is_open = (faces_out | wide_blind) & (count >= MIN_LOOP)
    return rim[is_open[loop]].astype(np.float32)
