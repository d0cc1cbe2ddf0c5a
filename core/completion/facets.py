"""Rebuilding the sharp edges and corners of a hole that a smooth membrane rounds off.

Where a hole spans a crease between flat or gently bent faces (a box's edge or corner, a table's
top and side), the closure's membrane rounds it, and its samples are then dropped by the closure's
tests. Around the part of a hole left open, the input and the fill split into facets: smooth
patches grown over neighbours of similar normal and stopped by the creases between them. Each
facet that a gentle quadric explains to a fraction of a spacing is extended under the open
samples nearest to it, and kept only on the side of every other facet where the facet's own
points lie, so two extensions stop at their intersection and the edge comes back sharp. Parts
that curve tighter (tubes, rounded ends) grow no facet that passes and are left to the membrane.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import surface_fit

FIT_REACH = 0.05      # of the diagonal: the input and fill this near the open samples are split into facets
CREASE = 0.01         # surface variation (smallest over all PCA eigenvalues, 12 neighbours) of a crease's points
ANGLE = 15.0          # degrees: the most that the normal turns between neighbouring points of one facet
MIN_POINTS = 40       # points of the smallest facet
MAX_RESIDUAL = 0.3    # spacings: RMS of a facet's points off its quadric for it to be extended
MAX_BEND = 8.0        # per diagonal: a facet's quadric curves no tighter (a radius of 1/8 of the diagonal)
MAX_HEIGHT = 0.04     # of the diagonal: an open sample this far off every facet's surface is left to the membrane
EXTENT = 0.02         # of the diagonal: an extension reaches this far from its open samples
SIDE = 0.97           # share of a facet's points on one side of another facet for that one to bound it
SIDE_BAND = 2.0       # spacings: a facet's points this near another's surface are not counted for the side
SIDE_SLACK = 0.5      # spacings: how far an extension may pass a bounding facet's surface


def facet_points(open_samples: np.ndarray, support: np.ndarray, support_tree: cKDTree, spacing: float) -> np.ndarray:
    """(M, 3) samples, one spacing apart, of the facets' extensions under ``open_samples`` (all
    normalised to the diagonal; ``support`` is the input and the fill)."""
    fits = [f for f in _facets(open_samples, support, support_tree, spacing) if f is not None]
    if not fits:
        return np.zeros((0, 3), np.float32)
    height = np.stack([np.abs(_height(open_samples, f)[2]) for f in fits], 1)
    for k, f in enumerate(fits):    # a facet's surface extrapolated far from its points says nothing
        height[cKDTree(f["points"]).query(open_samples, distance_upper_bound=FIT_REACH)[0] > FIT_REACH, k] = np.inf
    owner = np.argmin(height, 1)
    owned = height[np.arange(len(open_samples)), owner] < MAX_HEIGHT
    open_tree = cKDTree(open_samples)
    grids = []
    for k, f in enumerate(fits):
        mine = open_samples[owned & (owner == k)]
        if len(mine):
            grid = _extension(f, mine, spacing)
            grid = grid[open_tree.query(grid, distance_upper_bound=EXTENT)[0] < EXTENT]
            for other in fits[:k] + fits[k + 1:]:
                grid = _bounded(grid, f, other, spacing)
            grids.append(grid)
    return np.concatenate(grids).astype(np.float32) if grids else np.zeros((0, 3), np.float32)


def _facets(open_samples, support, support_tree, spacing):
    """Per smooth patch of the support near the open samples: its fit (``_fit``)."""
    near = np.flatnonzero(cKDTree(open_samples).query(support, distance_upper_bound=FIT_REACH)[0] < FIT_REACH)
    if len(near) < MIN_POINTS:
        return []
    _, eigval, eigvec = surface_fit.nearest_pca(support[near], support, support_tree, 12)
    smooth = eigval[:, 0] / np.maximum(eigval.sum(1), 1e-30) < CREASE
    flat, normals = near[smooth], eigvec[smooth, :, 0]
    if len(flat) < MIN_POINTS:
        return []
    distance, neighbour = cKDTree(support[flat]).query(support[flat], k=9)
    i, j = np.repeat(np.arange(len(flat)), 8), neighbour[:, 1:].ravel()
    linked = (distance[:, 1:].ravel() < 3 * spacing) \
        & (np.abs(np.einsum("ec,ec->e", normals[i], normals[j])) > np.cos(np.radians(ANGLE)))
    graph = coo_matrix((np.ones(linked.sum()), (i[linked], j[linked])), shape=(len(flat), len(flat)))
    label = connected_components(graph, directed=False)[1]
    return [_fit(support[flat[label == k]].astype(np.float64), spacing)
            for k in np.flatnonzero(np.bincount(label) >= MIN_POINTS)]


def _fit(points, spacing):
    """A quadric height field h(u, v) over the points' PCA plane; None where it leaves them more
    than ``MAX_RESIDUAL`` off or curves tighter than ``MAX_BEND`` (a tube, a rounded part: the
    membrane's)."""
    centre = points.mean(0)
    axes = np.linalg.eigh(np.cov((points - centre).T))[1]
    fit = {"frame": (centre, axes[:, 0], axes[:, 1], axes[:, 2]), "points": points, "coef": np.zeros(6)}
    u, v, h = _height(points, fit)
    basis = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], 1)
    coef = np.linalg.lstsq(basis, h, rcond=None)[0]
    bend = np.abs(np.linalg.eigvalsh(np.array([[2 * coef[3], coef[4]], [coef[4], 2 * coef[5]]]))).max()
    if np.sqrt(np.mean((h - basis @ coef) ** 2)) >= MAX_RESIDUAL * spacing or bend > MAX_BEND:
        return None
    fit["coef"] = coef
    return fit


def _height(x, fit):
    """(u, v, signed height of ``x`` above the fit's surface) in the fit's frame."""
    centre, normal, t1, t2 = fit["frame"]
    rel = np.asarray(x, np.float64) - centre
    u, v = rel @ t1, rel @ t2
    return u, v, rel @ normal - _surface(fit, u, v)


def _surface(fit, u, v):
    a = fit["coef"]
    return a[0] + a[1] * u + a[2] * v + a[3] * u * u + a[4] * u * v + a[5] * v * v


def _extension(fit, mine, spacing):
    """Samples of the fit's surface on a grid of one spacing in its plane, within ``EXTENT`` of where
    ``mine`` (the open samples it owns) project."""
    centre, normal, t1, t2 = fit["frame"]
    u, v, _ = _height(mine, fit)
    gu, gv = np.meshgrid(np.arange(u.min() - EXTENT, u.max() + EXTENT, spacing),
                         np.arange(v.min() - EXTENT, v.max() + EXTENT, spacing))
    grid = np.stack([gu.ravel(), gv.ravel()], 1)
    grid = grid[cKDTree(np.stack([u, v], 1)).query(grid, distance_upper_bound=EXTENT)[0] < EXTENT]
    gu, gv = grid.T
    return centre + gu[:, None] * t1 + gv[:, None] * t2 + _surface(fit, gu, gv)[:, None] * normal


def _bounded(grid, fit, other, spacing):
    """The grid's samples on the side of ``other``'s surface where ``fit``'s own points lie, when they
    all lie on one side of it (a neighbouring face across a crease); all of them otherwise."""
    if not len(grid):
        return grid
    side = _height(fit["points"], other)[2]
    side = side[np.abs(side) > SIDE_BAND * spacing]
    if len(side) < 10:
        return grid
    above = np.mean(side > 0)
    if max(above, 1 - above) < SIDE:
        return grid
    sign = 1.0 if above > 0.5 else -1.0
    return grid[sign * _height(grid, other)[2] > -SIDE_SLACK * spacing]
