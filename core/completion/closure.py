"""Closing the middle of a wide hole that the rings of fill have not reached.

The network's fill grows into a hole ring by ring from its rim, and in the middle of a wide
occlusion shadow it stops short: the descriptors there see too little surface to predict it, and
the snap finds no observed sheet to lock on. A screened Poisson surface through the input and the
fill spans that middle as a smooth membrane. Its samples are taken only next to the fill (so
nothing is added where KAPLAN found no hole: open borders, sampling gaps, holeless clouds) and
only where the completion's own tests allow: away from open borders, not floating above the
plane of the nearest input points, and not off the input's own quadric across the hole where the
input is a smooth sheet there. Where the open part lies by creases between flat or gently bent
faces, which the membrane rounds off, the faces' own extensions close it instead, sharp
(``facets``). Each round solves one membrane and takes its samples in steps, each within reach
of the last step's points; a further round solves a new membrane through them.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..types import sample_surface
from . import descriptor, facets, surface_fit
from .meshing import poisson_mesh

DEPTH = 6             # the membrane's octree depth: cells of 1/64 of the diagonal (7: the same recall and stray, 3x the time)
REACH = 0.04          # of the diagonal: how far from the fill (or the last step) a sample may be added
# Steps per round that grow from the last step's samples on the same membrane (its samples lie on
# the membrane a second Poisson solve would give): revolution's recall 0.72 -> 0.85 at 3 steps.
GROWTH = 3
GAP = 2.0             # sampling spacings: samples nearer to a point already there add nothing
MAX_HEIGHT = 2.5      # ``surface_fit.floating``'s bound for the membrane's samples
# Where the input is a smooth sheet across the hole, a sample may lie this many cells (an eighth of
# the fit radius, which spans twice its distance from the input) off that sheet's quadric: the
# membrane bulges out of a wide round hole (0.02 of the diagonal on a sphere's cap 0.24 wide).
MAX_DRIFT = 1.5
# On a denoised copy the membrane deep in a wide hole strays farther (at a noise of 0.25 % of the
# diagonal, 1.5 cells let the generated blob's stray reach 0.029, 1 cell keeps it at 0.008).
DENOISED_DRIFT = 1.0
FIT_RADII = (0.025, 0.3)   # of the diagonal: the narrowest and widest fit, in steps of 1.5x
# The membrane follows the noise of a scan: on the generated validation shapes at a noise of 0.1 %
# of the diagonal (a level of 0.11-0.16 spacings) its samples raised stray from 0.014 to 0.036,
# while noise-free clouds read at most 0.045. Noisier clouds are closed only on their denoised copy.
MAX_NOISE = 0.08
SAMPLES = 4           # surface samples per point of the cloud, before the voxel fusion at one spacing
# The membrane needs no finer support than its cells: a dense cloud is voxel-subsampled to this.
SUPPORT_SPACING = 1.0 / 512


def closing_points(cloud: np.ndarray, new: np.ndarray, input_tree: cKDTree, spacing: float,
                   border_tree, border_gap: float, rounds: int, progress=None, denoised: bool = False) -> np.ndarray:
    """The points that ``rounds`` of the membrane add next to ``new`` (all normalised to the diagonal).

    On a ``denoised`` copy of a noisy scan the facets are left out and the membrane's samples keep
    nearer the input's quadric (``DENOISED_DRIFT``): the fill's remaining scatter splits faces into
    fragments whose extensions no neighbour bounds (at a noise of 0.25 % of the diagonal they raised
    the generated airplane's stray from 0.012 to 0.066)."""
    added = []
    frontier = new
    points = np.concatenate([cloud, new])
    rng = np.random.default_rng(0)
    for r in range(rounds):
        if len(frontier) == 0:
            break
        if progress is not None:
            progress(r / rounds, f"closing the middle of the holes (round {r + 1}/{rounds})")
        support = points[descriptor.voxel_subsample(points, SUPPORT_SPACING)]
        membrane, _ = sample_surface(poisson_mesh(support, depth=DEPTH), SAMPLES * len(support), rng)
        grown = []
        for step in range(GROWTH):
            samples = _grown(membrane, frontier, points, input_tree, spacing, border_tree, border_gap,
                             support if step == 0 and not denoised else None,
                             DENOISED_DRIFT if denoised else MAX_DRIFT)
            if not len(samples):
                break
            grown.append(samples)
            points = np.concatenate([points, samples])
            frontier = samples
        added += grown
        frontier = np.concatenate(grown) if grown else frontier[:0]
    return np.concatenate(added).astype(np.float32) if added else np.zeros((0, 3), np.float32)


def _grown(membrane, frontier, points, input_tree, spacing, border_tree, border_gap, facet_support, max_drift):
    """The membrane's samples that close the open part of a hole within ``REACH`` of ``frontier``,
    and given ``facet_support`` (the round's membrane support) the facets' extensions by its creases
    instead of the membrane's rounding. Only the first step takes the facets: further out from the fill's rim a facet's
    extension past an edge finds no neighbour to stop it (on the generated cube they raised stray
    from 0 to 0.024)."""
    samples = membrane[cKDTree(frontier).query(membrane, distance_upper_bound=REACH)[0] < REACH]
    points_tree = cKDTree(points)
    open_part = _open(samples, points_tree, input_tree, spacing, border_tree, border_gap)
    if not len(open_part):
        return open_part
    sharp = _open(_facet_points(open_part, facet_support, spacing), points_tree, input_tree, spacing, border_tree,
                  border_gap) if facet_support is not None else open_part[:0]
    samples = open_part[cKDTree(sharp).query(open_part)[0] > GAP * spacing] if len(sharp) else open_part
    if len(samples):
        samples = samples[~surface_fit.floating(samples, input_tree.data, input_tree, MAX_HEIGHT)]
    if len(samples):
        samples = samples[_near_input_quadric(samples, input_tree, max_drift)]
    return np.concatenate([sharp, samples])


def _facet_points(open_part, support, spacing):
    """``facets.facet_points`` on the membrane's voxel-subsampled support, at that support's spacing
    where the cloud is denser: the facets need no finer support or samples than the membrane."""
    return facets.facet_points(open_part, support, cKDTree(support), max(spacing, SUPPORT_SPACING))


def _open(samples, points_tree, input_tree, spacing, border_tree, border_gap):
    """The samples, one spacing apart, that lie in what is still open (more than ``GAP`` spacings
    from the points of ``points_tree``) and away from open borders."""
    samples = samples[points_tree.query(samples)[0] > GAP * spacing] if len(samples) else samples
    if len(samples):
        samples = samples[descriptor.voxel_subsample(samples, spacing)]
    if len(samples) and border_tree is not None:
        samples = samples[border_tree.query(samples)[0] > input_tree.query(samples)[0] + border_gap * spacing]
    return samples


def _near_input_quadric(samples: np.ndarray, tree: cKDTree, max_drift: float) -> np.ndarray:
    """(M,) bool: samples within ``max_drift`` cells of the input's quadric fitted across the hole,
    or where the input is no smooth sheet at that scale (an edge, a thin part: nothing to test)."""
    # one sample per cell of the finest fit speaks for all in it: a dense cloud's closure has dozens
    _, first, inverse = np.unique(descriptor.voxel_keys(samples, FIT_RADII[0] / 8), return_index=True,
                                  return_inverse=True)
    return _near_quadric(samples[first], tree, max_drift)[inverse.ravel()]


def _near_quadric(samples: np.ndarray, tree: cKDTree, max_drift: float) -> np.ndarray:
    span = np.clip(2 * tree.query(samples)[0], *FIT_RADII)
    step = np.ceil(np.log(span / FIT_RADII[0]) / np.log(1.5)).astype(np.int64)
    keep = np.ones(len(samples), bool)
    for k in np.unique(step):
        at = np.flatnonzero(step == k)
        radius = FIT_RADII[0] * 1.5 ** k
        cell = radius / 8
        # a fit needs no finer input than a quarter cell: a dense cloud's fits would hold millions
        points = tree.data[descriptor.voxel_subsample(tree.data, max(cell / 4, SUPPORT_SPACING))]
        tree_k = cKDTree(points)
        near = cKDTree(samples[at]).query(points, distance_upper_bound=radius)[0] < radius
        normals = surface_fit.pca_normals(points, tree_k, where=near)
        snapped, smooth, _ = surface_fit.project(samples[at], points, normals, tree_k, radius, max_shift=np.inf,
                                                 band=2 * cell, max_residual=0.5 * cell, max_offset=np.inf)
        keep[at] = ~smooth | (np.linalg.norm(snapped - samples[at], axis=1) <= max_drift * cell)
    return keep
