"""Scan noise: its level, and a denoised working copy of the cloud for the completion to work on.

Noise scatters a scan's points off their surface; the descriptors then see depth jitter, the snap
fits noisy sheets and the fill inherits the scatter. The completion works on a copy with each point
moved onto the local quadric of its own sheet (``surface_fit.project``, whose sheet-locking fit
keeps creases and both faces of a thin part apart; a plane through the nearest neighbours rounds
concave corners off, and fill grows off the rounded corner). The output keeps the input's own points.

The noise level is the median RMS distance of a point's ``PROBE`` nearest neighbours to their own
plane, in sampling spacings: few neighbours keep a curved surface's own bend out of it (at most
0.035 on the generated validation shapes without noise, 0.11-0.16 with a noise of 0.1 % of the
diagonal, 0.22-0.27 with 0.25 %).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import surface_fit

PROBE = 8           # neighbours of the noise estimate's plane fits
FIT = 6.0           # spacings: radius of the quadric a point is moved onto (about 110 points in it; at 4
                    # spacings the fill of a noisy scan keeps more of the scatter)
BAND = 1.5          # spacings: height band of the fit's sheet (several noise sigmas, under a thin part's thickness)


def noise_level(cloud: np.ndarray, tree: cKDTree, spacing: float) -> float:
    """Median RMS residual of the points' ``PROBE``-neighbour plane fits, in units of ``spacing``."""
    probe = cloud[:: max(1, len(cloud) // 20000)]
    eigval = surface_fit.nearest_pca(probe, cloud, tree, PROBE)[1]
    return float(np.median(np.sqrt(np.maximum(eigval[:, 0], 0)))) / spacing


def denoised(cloud: np.ndarray, tree: cKDTree, spacing: float) -> np.ndarray:
    """(N, 3) float32: each point of ``cloud`` moved onto the quadric of its sheet within ``FIT``
    spacings (left where too few points of its sheet are near)."""
    normals = surface_fit.pca_normals(cloud, tree, neighbours=16)
    moved, ok, _ = surface_fit.project(cloud, cloud, normals, tree, FIT * spacing, max_shift=np.inf,
                                       band=BAND * spacing, max_residual=np.inf, max_offset=np.inf,
                                       min_neighbours=6)
    return np.where(ok[:, None], moved, cloud).astype(np.float32)
