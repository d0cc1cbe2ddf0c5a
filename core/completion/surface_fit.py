"""Snap predicted points onto a local quadric of the observed surface around them.

The network says *where* surface is missing and roughly where it lies; its depth is the least
accurate part of a prediction. Each new point is moved along the normal of a Gaussian-weighted
least-squares height field h(u, v) = a0 + a1 u + a2 v + a3 u^2 + a4 uv + a5 v^2 fitted to the
observed points within ``radius`` (a batched moving-least-squares step: one weighted PCA and one
6x6 solve per point, all with array operations). The network's in-plane position is kept, and
the Gaussian weights centred on the prediction favour the sheet it chose on thin parts.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def project(candidates: np.ndarray, points: np.ndarray, tree: cKDTree, radius: float, max_shift: float,
            max_offset: float = 0.25, min_neighbours: int = 12, chunk: int = 512):
    """(projected (M, 3) float32, ok (M,) bool).

    ok is False where too few observed points are near, where the neighbourhood is not one sheet
    (weighted RMS residual of the fit above ``max_shift / 2``: thin tubes, both sides of a plate),
    where the snap would move the point more than ``max_shift`` (network and surface disagree), or
    where the observed points lie on one side of it (their weighted centroid more than
    ``max_offset * radius`` away along the surface): a hole is surrounded by its rim, while a point
    past a real boundary (a table's edge) is not.
    """
    out = candidates.astype(np.float32).copy()
    ok = np.zeros(len(candidates), bool)
    sigma = radius / 2
    for s in range(0, len(candidates), chunk):
        x = candidates[s:s + chunk].astype(np.float64)
        lists = tree.query_ball_point(x, radius)
        lengths = np.fromiter((len(v) for v in lists), np.int64, count=len(x))
        if lengths.sum() == 0:
            continue
        idx = np.concatenate([np.asarray(v, np.int64) for v in lists])
        ci = np.repeat(np.arange(len(x)), lengths)
        rel = points[idx].astype(np.float64) - x[ci]
        w = np.exp(-np.sum(rel ** 2, 1) / sigma ** 2)
        wsum = np.bincount(ci, w, minlength=len(x)) + 1e-12
        mean = np.stack([np.bincount(ci, w * rel[:, a], minlength=len(x)) for a in range(3)], 1) / wsum[:, None]
        centred = rel - mean[ci]
        cov = np.zeros((len(x), 3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] = cov[:, b, a] = np.bincount(ci, w * centred[:, a] * centred[:, b], minlength=len(x))
        _, vecs = np.linalg.eigh(cov)                      # ascending: column 0 is the normal
        t1, t2, n = vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]
        u = np.einsum("ec,ec->e", centred, t1[ci]) / radius
        v = np.einsum("ec,ec->e", centred, t2[ci]) / radius
        h = np.einsum("ec,ec->e", centred, n[ci])
        phi = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], 1)
        A = np.zeros((len(x), 6, 6))
        rhs = np.zeros((len(x), 6))
        for a in range(6):
            rhs[:, a] = np.bincount(ci, w * phi[:, a] * h, minlength=len(x))
            for b in range(a, 6):
                A[:, a, b] = A[:, b, a] = np.bincount(ci, w * phi[:, a] * phi[:, b], minlength=len(x))
        A += 1e-9 * np.eye(6) * (A[:, :1, :1] + 1e-12)
        coef = np.linalg.solve(A, rhs[..., None])[..., 0]
        # the candidate sits at -mean in the centred frame
        cu = np.einsum("mc,mc->m", -mean, t1) / radius
        cv = np.einsum("mc,mc->m", -mean, t2) / radius
        ch = np.einsum("mk,mk->m", coef, np.stack([np.ones_like(cu), cu, cv, cu * cu, cu * cv, cv * cv], 1))
        offset = mean + cu[:, None] * radius * t1 + cv[:, None] * radius * t2 + ch[:, None] * n
        residual = h - np.einsum("ek,ek->e", phi, coef[ci])
        rms = np.sqrt(np.bincount(ci, w * residual ** 2, minlength=len(x)) / wsum)
        good = (lengths >= min_neighbours) & (rms <= max_shift / 2) & (np.linalg.norm(offset, axis=1) <= max_shift) \
            & (np.hypot(cu, cv) <= max_offset)
        out[s:s + chunk][good] = (x + offset)[good].astype(np.float32)
        ok[s:s + chunk] = good
    return out, ok
