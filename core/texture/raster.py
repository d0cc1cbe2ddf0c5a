"""Triangle rasteriser: per-pixel triangle id, perspective-correct barycentrics and depth.

Hand-written in vectorised numpy because none of the project's dependencies rasterises offline
(pyrender / nvdiffrast / moderngl need an OpenGL context or CUDA, Blender's EEVEE lives in
``addon`` and cannot be used from ``core``). Pixel centres are at integer coordinates (OpenCV);
a pixel is covered when its centre lies inside the triangle (closed edges; on shared edges the
depth test picks one of the two triangles).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Candidate (pixel, triangle) pairs processed per chunk: bounds the temporary memory (~60 B each).
_CHUNK = 2_000_000


@dataclass
class Raster:
    """Rasterisation of a mesh into an (H, W) grid; ``face`` is -1 where nothing was hit."""

    face: np.ndarray   # (H, W) int64
    bary: np.ndarray   # (H, W, 3) float32, perspective-correct, sums to 1 on hit pixels
    depth: np.ndarray  # (H, W) float32, +inf where nothing was hit

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


def rasterize(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, height: int, width: int,
              progress=None) -> Raster:
    """Rasterise triangles given per-vertex pixel coordinates ``xy`` (V, 2) and depth ``z`` (V,).

    Faces with a vertex at z <= 0 are skipped (the camera is outside the object in our use).
    For a flat 2D rasterisation (UV space) pass ``z = 1``: barycentrics are then affine.
    """
    xy = np.asarray(xy, np.float64)
    z = np.asarray(z, np.float64)
    faces = np.asarray(faces, np.int64)
    n_pix = height * width
    best_depth = np.full(n_pix, np.inf, np.float32)
    best_face = np.full(n_pix, -1, np.int64)
    best_l = np.zeros((n_pix, 3), np.float32)

    tri = xy[faces]                                    # (F, 3, 2)
    tz = z[faces]                                      # (F, 3)
    # Over the 3 corners by columns: numpy's reductions along a length-3 axis run several times slower.
    (ax, bx, cx), (ay, by, cy) = tri[..., 0].T, tri[..., 1].T
    x0 = np.maximum(np.ceil(np.minimum(np.minimum(ax, bx), cx)), 0).astype(np.int64)
    x1 = np.minimum(np.floor(np.maximum(np.maximum(ax, bx), cx)), width - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(np.minimum(np.minimum(ay, by), cy)), 0).astype(np.int64)
    y1 = np.minimum(np.floor(np.maximum(np.maximum(ay, by), cy)), height - 1).astype(np.int64)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    area2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(ax + bx + cx + ay + by + cy)      # a NaN or an infinity anywhere spreads
    keep = (nx > 0) & (ny > 0) & (np.abs(area2) > 1e-12) & (tz[:, 0] > 0) & (tz[:, 1] > 0) & (tz[:, 2] > 0) & finite
    # Per-face constants of the edge functions, in float32 (the heavy per-candidate part).
    with np.errstate(divide="ignore"):
        inv = np.where(keep, 1.0 / np.where(keep, area2, 1.0), 0.0)
    ax, ay = tri[:, 0, 0].astype(np.float32), tri[:, 0, 1].astype(np.float32)
    k1 = np.stack([e2[:, 1] * inv, -e2[:, 0] * inv], 1).astype(np.float32)   # l1 = k1 · (p − a)
    k2 = np.stack([-e1[:, 1] * inv, e1[:, 0] * inv], 1).astype(np.float32)   # l2 = k2 · (p − a)
    iz = (1.0 / np.where(keep[:, None], tz, 1.0)).astype(np.float32)
    ids = np.nonzero(keep)[0]
    counts = ny[ids]
    cum = np.cumsum(counts)
    tol = np.float32(-1e-6)
    start = 0
    while start < len(ids):
        # Chunks of triangle rows; each row's candidates are the pixels of its analytic span.
        stop = max(int(np.searchsorted(cum, cum[start] - counts[start] + _CHUNK // 8, side="right")), start + 1)
        chunk = ids[start:stop]
        start = stop
        f_row = np.repeat(chunk, ny[chunk])
        y_row = y0[f_row] + np.arange(len(f_row)) - np.repeat(np.cumsum(ny[chunk]) - ny[chunk], ny[chunk])
        # On a row the barycentrics are affine in x: l_i = a_i x + b_i (i = 1, 2; l0 = 1 − l1 − l2).
        dy = y_row - tri[f_row, 0, 1]
        a1, a2 = k1[f_row, 0].astype(np.float64), k2[f_row, 0].astype(np.float64)
        b1 = k1[f_row, 1] * dy - a1 * tri[f_row, 0, 0]
        b2 = k2[f_row, 1] * dy - a2 * tri[f_row, 0, 0]
        lo, hi = x0[f_row].astype(np.float64), x1[f_row].astype(np.float64)
        for a, b in ((a1, b1), (a2, b2), (-(a1 + a2), 1.0 - b1 - b2)):
            with np.errstate(divide="ignore", invalid="ignore"):
                bound = (tol - b) / a
            lo = np.where(a > 0, np.maximum(lo, bound), lo)
            hi = np.where(a < 0, np.minimum(hi, bound), hi)
            hi = np.where((a == 0) & (b < tol), -1.0, hi)
        # One pixel of slack each side: the exact float32 test below decides, as for a full scan.
        xl = np.maximum(np.ceil(lo) - 1, x0[f_row]).astype(np.int64)
        n = np.maximum(np.minimum(np.floor(hi) + 1, x1[f_row]).astype(np.int64) - xl + 1, 0)
        # What is constant along a row is computed per row and repeated over its candidates (the
        # same float32 operations as per candidate, so the same bits), and the candidates outside
        # the triangle are masked rather than compressed out of every array.
        def along(per_row):
            return np.repeat(per_row, n)

        px = along(xl - (np.cumsum(n) - n)) + np.arange(int(n.sum()))
        dxf = px.astype(np.float32) - along(ax[f_row])
        dyf = y_row.astype(np.float32) - ay[f_row]
        l1 = along(k1[f_row, 0]) * dxf + along(k1[f_row, 1] * dyf)
        l2 = along(k2[f_row, 0]) * dxf + along(k2[f_row, 1] * dyf)
        l0 = 1.0 - l1 - l2
        inside = (l0 >= tol) & (l1 >= tol) & (l2 >= tol)
        # Perspective correction: screen-space weights divided by depth, renormalised.
        w0, w1, w2 = l0 * along(iz[f_row, 0]), l1 * along(iz[f_row, 1]), l2 * along(iz[f_row, 2])
        wsum = w0 + w1 + w2
        with np.errstate(divide="ignore"):
            depth = 1.0 / wsum
        depth[~inside] = np.inf
        pix = along(y_row * width) + px
        np.minimum.at(best_depth, pix, depth)
        win = np.flatnonzero((depth <= best_depth[pix]) & inside)
        pw = pix[win]
        best_face[pw] = along(f_row)[win]
        for k, w in enumerate((w0, w1, w2)):
            best_l[pw, k] = w[win] / wsum[win]
        if progress is not None:
            progress(start / max(len(ids), 1), "rasterising")
    best_depth[best_face < 0] = np.inf
    return Raster(best_face.reshape(height, width), best_l.reshape(height, width, 3),
                  best_depth.reshape(height, width))
