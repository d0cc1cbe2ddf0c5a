"""P1 Lagrange elements on an adaptive tetrahedral mesh built from the data (§4b, §4d).

Coordinates are normalised (finest cell = 1). The vertex set is a coarse lattice (spacing
2^levels) over the domain plus finer lattice points near the observed surface points; scipy's
Delaunay triangulates it (a small seeded jitter puts the lattice in general position, so no
zero-volume tets). Refinement adds the midpoints of the edges of every tet that carries an
interface or an undecided solution, re-triangulates, gives each midpoint the mean of its edge's
ends (the P1 solution is linear along the edge) and carries the element duals over from the
nearest old element.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.spatial import Delaunay, cKDTree

from .solver import Elements

_JITTER = 0.02


@dataclass
class TetMesh:
    vertices: np.ndarray     # (V, 3) float64, normalised units
    tets: np.ndarray         # (T, 4) int64
    delaunay: Delaunay
    vol: np.ndarray          # (T,)
    grad: np.ndarray         # (T, 4, 3) barycentric gradients

    @property
    def boundary_vertices(self) -> np.ndarray:
        return np.unique(self.delaunay.convex_hull)

    def elements(self, device) -> Elements:
        return Elements(torch.as_tensor(self.tets, device=device),
                        torch.as_tensor(self.grad, dtype=torch.float32, device=device),
                        torch.as_tensor(self.vol, dtype=torch.float32, device=device), len(self.vertices))


def _lattice(size: np.ndarray, spacing: float) -> np.ndarray:
    axes = [np.arange(0.0, s + 1e-9, spacing) if s > 0 else np.zeros(1) for s in size]
    for k, s in enumerate(size):
        if axes[k][-1] < s - 1e-9:
            axes[k] = np.append(axes[k], s)
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def consistent_points(points: np.ndarray, cell: float, min_count: int) -> np.ndarray:
    """The points whose cell (side ``cell``) holds at least ``min_count`` of them: isolated depth
    outliers must not pull fine elements into free space."""
    if len(points) == 0:
        return points
    keys = np.floor(points / cell).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return points[counts[inverse.reshape(-1)] >= min_count]


def adaptive_vertices(size: np.ndarray, surface: np.ndarray, coarse_level: int, fine_level: int) -> np.ndarray:
    """Lattice points: spacing 2^coarse_level everywhere, 2^k (k down to fine_level) within about one
    cell of an observed surface point (outliers removed first)."""
    pts = [_lattice(size, 2.0 ** coarse_level)]
    surface = consistent_points(surface, 2.0 ** fine_level, 4)
    tree = cKDTree(surface) if len(surface) else None
    for level in range(coarse_level - 1, fine_level - 1, -1):
        s = 2.0 ** level
        cand = _lattice(size, s)
        if tree is None:
            break
        d, _ = tree.query(cand, distance_upper_bound=1.5 * s)
        pts.append(cand[np.isfinite(d)])
    return np.unique(np.round(np.concatenate(pts), 6), axis=0)


def triangulate(points: np.ndarray, rng: np.random.Generator, jitter_scale: np.ndarray) -> TetMesh:
    """Delaunay tets of ``points`` after a small seeded jitter (per-point scale)."""
    pts = points + rng.uniform(-1, 1, points.shape) * (_JITTER * jitter_scale)[:, None]
    tri = Delaunay(pts)
    tets = tri.simplices.astype(np.int64)
    X = pts[tets]
    R = X[:, 1:] - X[:, :1]                     # rows a_k - a_0
    det = np.linalg.det(R)
    ok = np.abs(det) > 1e-12
    Rinv = np.zeros_like(R)
    Rinv[ok] = np.linalg.inv(R[ok])
    g = np.empty((len(tets), 4, 3))
    g[:, 1:] = Rinv.transpose(0, 2, 1)          # grad beta_k = column k of R^-1
    g[:, 0] = -g[:, 1:].sum(1)
    return TetMesh(pts, tets, tri, np.abs(det) / 6.0, g)


def mark(mesh: TetMesh, x: np.ndarray, min_edge: float, undecided: float = 0.2, observed_sdf=None) -> np.ndarray:
    """Tets to split: those carrying the free/occupied interface or an undecided free value, or (with
    ``observed_sdf``, per vertex, NaN = unobserved) those the views see a surface cross although the
    coarse solution has none there (small objects the coarse elements smoothed away), and whose
    longest edge exceeds ``min_edge``. (No one-ring dilation: on the city it tripled the element
    count for no measurable gain; the re-triangulation already grades the neighbours.)"""
    free = x[:, 0]
    is_free = (free > 0.5)[mesh.tets]
    unsure = (np.minimum(free, 1 - free) > undecided)[mesh.tets].any(1)
    marked = (is_free != is_free[:, :1]).any(1) | unsure
    if observed_sdf is not None:
        sd = observed_sdf[mesh.tets]                 # NaN compares false: unobserved vertices do not count
        marked |= (sd > 0).any(1) & (sd < 0).any(1)
    X = mesh.vertices[mesh.tets]
    longest = np.max([np.linalg.norm(X[:, a] - X[:, b], axis=1) for a in range(4) for b in range(a + 1, 4)], 0)
    return marked & (longest > min_edge)


def refine(mesh: TetMesh, marked: np.ndarray, rng: np.random.Generator, min_edge: float):
    """New mesh with the midpoints of the marked tets' edges (longer than ``min_edge / 2``) inserted
    after the old vertices (which keep their ids and positions), and those edges (M, 2): the
    midpoints' parents."""
    e = mesh.tets[marked][:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2)
    e = np.unique(np.sort(e, 1), axis=0)
    length = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    e, length = e[length > min_edge / 2], length[length > min_edge / 2]
    mid = 0.5 * (mesh.vertices[e[:, 0]] + mesh.vertices[e[:, 1]])
    pts = np.concatenate([mesh.vertices, mid])
    scale = np.concatenate([np.zeros(len(mesh.vertices)), 0.5 * length])
    return triangulate(pts, rng, scale), e


def transfer(old: TetMesh, new: TetMesh, parents: np.ndarray, state, device):
    """Warm start on ``new`` (from :func:`refine`) for either solver's state (x per vertex, every other
    field per element along its last axis): old vertices keep x, each midpoint gets the mean of
    its edge's ends (P1 is linear along the edge, so the interpolation is exact up to the jitter);
    the piecewise-constant duals come from the old tet with the nearest centroid (a warm start only
    needs to be close, and a KD-tree query is ~10x cheaper than point location in the old mesh)."""
    x_old = state.x
    pe = torch.as_tensor(parents, device=device)
    x = torch.cat([x_old, 0.5 * (x_old[pe[:, 0]] + x_old[pe[:, 1]])])
    _, parent = cKDTree(old.vertices[old.tets].mean(1)).query(new.vertices[new.tets].mean(1))
    parent = torch.as_tensor(parent, device=device)
    element_fields = {f.name: getattr(state, f.name)[..., parent].clone() for f in fields(state) if f.name != "x"}
    return type(state)(x=x, **element_fields)
