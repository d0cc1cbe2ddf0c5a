"""The KAPLAN descriptor: a point's neighbourhood projected onto k planes, each an n x n grid.

For a query q and radius r, every neighbour p (|p - q| <= r) is expressed in units of r in the
frame (a_j, b_j, n_j) of plane j: (u, v) picks the cell, d = n_j.(p - q) / r is its depth. Per cell
the descriptor keeps a valid flag V and the depth D of the *nearest surface layer* (points within
tau cells of the smallest |d|, so two sheets in one column do not average to a point between
them); a cell is valid only if its layer's points lie on average within alpha cells of the cell
centre (corner-grazed cells would back-project off the surface). See
shared/design/kaplan_completion.md section 2.

Everything is vectorised over all (query, neighbour, plane) triples: one KD-tree ball query, one
lexsort by (cell key, |d|) and ``np.bincount`` reductions, no Python loop per point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..memory import check_memory


@dataclass(frozen=True)
class DescriptorConfig:
    grid: int = 16          # n: cells per side
    planes: int = 3         # k: global frames with normals x, y, z
    tau: float = 1.0        # nearest-layer thickness, in cells
    alpha: float = 0.5      # max mean distance of a valid cell's points to its centre, in cells

    @property
    def channels(self) -> int:
        return 2 * self.planes


def plane_frames(planes: int) -> np.ndarray:
    """(k, 3, 3) rows (a, b, n) of each plane, fixed in the object's normalised frame."""
    if planes == 3:
        normals = np.eye(3)
    else:  # Fibonacci points on the upper hemisphere
        i = np.arange(planes) + 0.5
        z = i / planes
        azimuth = np.pi * (1 + np.sqrt(5)) * i
        rho = np.sqrt(1 - z ** 2)
        normals = np.stack([rho * np.cos(azimuth), rho * np.sin(azimuth), z], 1)
    frames = []
    for n in normals:
        e = np.array([0.0, 1.0, 0.0]) if abs(n[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
        a = np.cross(n, e)
        a /= np.linalg.norm(a)
        frames.append([a, np.cross(n, a), n])
    return np.asarray(frames)


def disk_mask(grid: int) -> np.ndarray:
    """(n, n) cells whose centre lies inside the unit disk; the others can never be valid."""
    c = -1 + (np.arange(grid) + 0.5) * 2 / grid
    return (c[:, None] ** 2 + c[None, :] ** 2) <= 1.0


def cell_centres(grid: int) -> np.ndarray:
    """(n, n, 2) in-plane centre (u, v) of each cell, in units of the radius."""
    c = -1 + (np.arange(grid) + 0.5) * 2 / grid
    return np.stack(np.meshgrid(c, c, indexing="ij"), -1)


def voxel_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first in input order, so it is deterministic)."""
    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    return np.sort(first)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point naming its voxel (1D keys make ``np.unique`` several times faster)."""
    ijk = np.floor(points / voxel).astype(np.int64)
    ijk -= ijk.min(0)
    dims = ijk.max(0) + 1
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def level_spacing(radius: float, cfg: DescriptorConfig) -> float:
    """Cloud spacing a level works at: half a cell, so full cells hold several points."""
    return radius / cfg.grid


def compute(points: np.ndarray, tree: cKDTree, queries: np.ndarray, radius: float,
            cfg: DescriptorConfig, max_pairs: int = 3_000_000):
    """Descriptors of ``queries`` over ``points`` (indexed by ``tree``).

    Returns V (B, k, n, n) bool and D (B, k, n, n) float32 (depth / r, 0 where invalid).
    Queries are processed in chunks of about ``max_pairs`` neighbour pairs to bound memory.
    """
    n, k = cfg.grid, cfg.planes
    B = len(queries)
    V = np.zeros((B, k, n, n), bool)
    D = np.zeros((B, k, n, n), np.float32)
    if B == 0:
        return V, D
    neighbours = tree.query_ball_point(queries, radius)
    lengths = np.fromiter((len(x) for x in neighbours), np.int64, count=B)
    # ~ 60 bytes per (pair, plane) while the chunk is reduced
    check_memory(min(lengths.sum(), max_pairs) * k * 60, "KAPLAN descriptors",
                 "use fewer points or a smaller radius")
    frames = plane_frames(k).astype(np.float32)
    ends = np.cumsum(lengths)
    start = 0
    while start < B:
        done = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, done + max_pairs, side="right")), start + 1)
        _fill(points, queries, neighbours, lengths, start, stop, radius, frames, cfg, V, D)
        start = stop
    return V, D


def _fill(points, queries, neighbours, lengths, start, stop, radius, frames, cfg, V, D):
    n, k = cfg.grid, cfg.planes
    count = stop - start
    chunk_lengths = lengths[start:stop]
    if chunk_lengths.sum() == 0:
        return
    idx = np.concatenate([np.asarray(neighbours[i], np.int64) for i in range(start, stop)])
    qi = np.repeat(np.arange(count), chunk_lengths)
    rel = (points[idx] - queries[start:stop][qi]).astype(np.float32) / np.float32(radius)
    uvd = np.einsum("ec,kjc->ekj", rel, frames)               # (E, k, 3): u, v, d per plane
    cell = 2.0 / n
    ij = np.clip(np.floor((uvd[..., :2] + 1) / cell), 0, n - 1).astype(np.int64)  # (E, k, 2)
    plane = np.arange(k)[None, :]
    key = ((qi[:, None] * k + plane) * n + ij[..., 0]) * n + ij[..., 1]
    key, u, v, d = key.ravel(), uvd[..., 0].ravel(), uvd[..., 1].ravel(), uvd[..., 2].ravel()
    i_cell, l_cell = ij[..., 0].ravel(), ij[..., 1].ravel()

    order = np.lexsort((np.abs(d), key))                      # nearest sheet first within each cell
    key, u, v, d, i_cell, l_cell = key[order], u[order], v[order], d[order], i_cell[order], l_cell[order]
    first = np.ones(len(key), bool)
    first[1:] = key[1:] != key[:-1]
    group = np.cumsum(first) - 1
    in_layer = np.abs(d - d[first][group]) <= cfg.tau * cell
    g = group[in_layer]
    groups = int(first.sum())
    count_layer = np.bincount(g, minlength=groups)
    depth = np.bincount(g, d[in_layer], minlength=groups) / count_layer
    cu = -1 + (i_cell[in_layer] + 0.5) * cell
    cv = -1 + (l_cell[in_layer] + 0.5) * cell
    offset = np.hypot(u[in_layer] - cu, v[in_layer] - cv) / cell
    valid = np.bincount(g, offset, minlength=groups) / count_layer <= cfg.alpha

    flat_key = key[first] + start * k * n * n
    disk = disk_mask(n).ravel()
    valid &= disk[flat_key % (n * n)]
    V.reshape(-1)[flat_key[valid]] = True
    D.reshape(-1)[flat_key[valid]] = depth[valid]


def network_input(V: np.ndarray, D: np.ndarray) -> np.ndarray:
    """(B, 2k, n, n) float32, plane-major channels [V_1, D_1, V_2, D_2, ...]."""
    return np.stack([V.astype(np.float32), D], 2).reshape(V.shape[0], -1, *V.shape[2:])
