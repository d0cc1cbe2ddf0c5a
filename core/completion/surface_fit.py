"""Snap predicted points onto a local quadric of the observed sheet they belong to.

The network says *where* surface is missing and roughly where it lies; its depth is the least
accurate part of a prediction. Each new point is moved along the normal of a Gaussian-weighted
least-squares height field h(u, v) = a0 + a1 u + a2 v + a3 u^2 + a4 uv + a5 v^2 fitted to the
observed points within ``radius`` (a batched moving-least-squares step: one 6x6 solve per point,
all with array operations).

Thin parts (both sides of a plate or a wing) and creases put several sheets into one ball, and one
fit through all of them lies between the sheets. So the frame's normal comes from the neighbours'
own PCA normals, and it is re-fitted a few times with the neighbours re-weighted by how close
they are, along it, first to the candidate's height and then to the fitted plane, and by how
parallel their normal is to it: an iteratively re-weighted fit that locks onto the sheet the
prediction sits on; only that sheet is fitted and checked. The normal term matters: without it a
point floating beside a table's legs "finds" a sheet in the cross-section of the legs at its own
height.
"""
from __future__ import annotations


import numpy as np
from scipy.spatial import cKDTree

SHEET_ITERATIONS = 3
SECTORS = 8
ALIGNED = 0.7          # |cos| between a neighbour's own normal and the sheet's: same sheet


def _neighbour_chunks(candidates, tree, points, radius, chunk):
    """Per chunk of queries with any neighbour: (start, queries, point index, query index, offset).

    Flat (point, query) pairs within ``radius`` keep the per-candidate fits vectorised."""
    for s in range(0, len(candidates), chunk):
        x = candidates[s:s + chunk].astype(np.float64)
        pairs = cKDTree(x).sparse_distance_matrix(tree, radius, output_type="ndarray")
        if len(pairs) == 0:
            continue
        ci, idx = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        yield s, x, idx, ci, points[idx].astype(np.float64) - x[ci]


def nearest_pca(queries: np.ndarray, points: np.ndarray, tree: cKDTree, neighbours: int):
    """Centre (N, 3), ascending eigenvalues (N, 3) and axes (N, 3, 3) of each query's k nearest points' scatter."""
    k = min(neighbours, len(points))
    near = points[tree.query(queries, k=k)[1]].astype(np.float64)
    centre = near.mean(1)
    near -= centre[:, None]
    eigval, eigvec = np.linalg.eigh(np.einsum("nki,nkj->nij", near, near))
    return centre, eigval / k, eigvec


def _tangent_frame(n: np.ndarray):
    """Two unit tangents (M, 3) completing the unit normals ``n`` (M, 3) to a right-handed frame."""
    e = np.where(np.abs(n[:, :1]) > 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(n, e)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def pca_normals(points: np.ndarray, tree: cKDTree, neighbours: int = 12, where: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) unoriented unit normals: smallest principal axis of each point's k nearest neighbours.

    Only at the points ``where`` (a mask; zero elsewhere) when just those are needed: on a dense
    cloud the others would cost most of the time."""
    at = np.ones(len(points), bool) if where is None else where
    normals = np.zeros((len(points), 3), np.float32)
    if at.any():
        normals[at] = nearest_pca(points[at], points, tree, neighbours)[2][:, :, 0]
    return normals


def _moments(ci, w, rel, normals, count):
    """Weighted mean, in-plane axes and normal of each candidate's neighbours (e belongs to ci[e]).

    The normal is the principal axis of the neighbours' own (PCA) normals rather than of their
    positions: an arc of the top sheet and a patch of the bottom sheet of a plate are spread like
    a tilted plane, but every one of their normals says "up".
    """
    wsum = np.bincount(ci, w, minlength=count) + 1e-12
    mean = np.stack([np.bincount(ci, w * rel[:, a], minlength=count) for a in range(3)], 1) / wsum[:, None]
    tensor = np.zeros((count, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            tensor[:, a, b] = tensor[:, b, a] = np.bincount(ci, w * normals[:, a] * normals[:, b], minlength=count)
    n = np.linalg.eigh(tensor)[1][:, :, 2]
    t1, t2 = _tangent_frame(n)
    return wsum, mean, rel - mean[ci], t1, t2, n


def project(candidates: np.ndarray, points: np.ndarray, normals: np.ndarray, tree: cKDTree, radius: float,
            max_shift: float, max_offset: float = 0.25, min_neighbours: int = 12, chunk: int = 512,
            max_residual: float | None = None, max_bend: float = np.inf, band: float | None = None):
    """(projected (M, 3) float32, ok (M,) bool, sheet normal (M, 3) float32).

    ``normals`` are the unoriented normals of ``points`` (``pca_normals``). ok is False where
    fewer than ``min_neighbours`` observed points of the candidate's sheet are near, where that
    sheet is not smooth (weighted RMS residual of the fit above ``max_residual``, default
    ``max_shift / 2``), where it bends round within the fit (a principal curvature above
    ``max_bend / radius``: a tube thinner than the fit cannot be extrapolated across a hole), where
    the snap would move the point more than ``max_shift`` (network and surface disagree), or where
    the sheet's points lie on one side of it (their weighted centroid more than
    ``max_offset * radius`` away along the surface): a hole is surrounded by its rim, while a
    point past a real boundary (a table's edge) is not, at least not until growth reaches it.
    ``band`` (default ``max_shift``) is the height band that separates the candidate's sheet from
    others: the fit's sheet-locking needs it small, while a network depth a few cells off still
    snaps to the right place.
    """
    max_residual = max_shift / 2 if max_residual is None else max_residual
    band = max_shift if band is None else band
    out = candidates.astype(np.float32).copy()
    ok = np.zeros(len(candidates), bool)
    normal_out = np.zeros((len(candidates), 3), np.float32)
    sigma = radius / 2
    for s, x, idx, ci, rel in _neighbour_chunks(candidates, tree, points, radius, chunk):
        m = len(x)
        w0 = np.exp(-np.sum(rel ** 2, 1) / sigma ** 2)
        point_normals = normals[idx].astype(np.float64)
        w = w0
        wsum, mean, centred, t1, t2, n = _moments(ci, w, rel, point_normals, m)
        for it in range(SHEET_ITERATIONS):
            # first the height of each neighbour above the candidate (picks the sheet it is nearest
            # to), then above the fitted plane with a narrower band (drops the other sheet entirely)
            gap = np.einsum("ec,ec->e", rel if it == 0 else centred, n[ci])
            height_band = band if it == 0 else band / 2
            cos = np.einsum("ec,ec->e", point_normals, n[ci])
            w = w0 * np.exp(-(gap / height_band) ** 2) * cos ** 4
            wsum, mean, centred, t1, t2, n = _moments(ci, w, rel, point_normals, m)
        on_sheet = (np.abs(np.einsum("ec,ec->e", rel, n[ci])) <= 2 * band) \
            & (np.abs(np.einsum("ec,ec->e", point_normals, n[ci])) >= ALIGNED)
        sheet_count = np.bincount(ci, on_sheet, minlength=m)
        u = np.einsum("ec,ec->e", centred, t1[ci]) / radius
        v = np.einsum("ec,ec->e", centred, t2[ci]) / radius
        h = np.einsum("ec,ec->e", centred, n[ci])
        phi = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], 1)
        A = np.zeros((m, 6, 6))
        rhs = np.zeros((m, 6))
        for a in range(6):
            rhs[:, a] = np.bincount(ci, w * phi[:, a] * h, minlength=m)
            for b in range(a, 6):
                A[:, a, b] = A[:, b, a] = np.bincount(ci, w * phi[:, a] * phi[:, b], minlength=m)
        A += 1e-9 * np.eye(6) * (A[:, :1, :1] + 1e-12)
        coef = np.linalg.solve(A, rhs[..., None])[..., 0]
        # the candidate sits at -mean in the centred frame
        cu = np.einsum("mc,mc->m", -mean, t1) / radius
        cv = np.einsum("mc,mc->m", -mean, t2) / radius
        ch = np.einsum("mk,mk->m", coef, np.stack([np.ones_like(cu), cu, cv, cu * cu, cu * cv, cv * cv], 1))
        offset = mean + cu[:, None] * radius * t1 + cv[:, None] * radius * t2 + ch[:, None] * n
        residual = h - np.einsum("ek,ek->e", phi, coef[ci])
        rms = np.sqrt(np.bincount(ci, w * residual ** 2, minlength=m) / wsum)
        # principal curvatures x radius (u, v are in units of the radius)
        hessian = np.stack([2 * coef[:, 3], coef[:, 4], coef[:, 4], 2 * coef[:, 5]], 1).reshape(-1, 2, 2)
        bend = np.abs(np.linalg.eigvalsh(hessian)).max(1) / radius
        good = (bend <= max_bend) & (sheet_count >= min_neighbours) & (rms <= max_residual) \
            & (np.linalg.norm(offset, axis=1) <= max_shift) & (np.hypot(cu, cv) <= max_offset)
        out[s:s + chunk][good] = (x + offset)[good].astype(np.float32)
        ok[s:s + chunk] = good
        normal_out[s:s + chunk] = n
    return out, ok, normal_out


def enclosed(candidates: np.ndarray, normals: np.ndarray, points: np.ndarray, tree: cKDTree, radius: float,
             min_sectors: int, belt: float = 0.35, chunk: int = 1024) -> np.ndarray:
    """(M,) bool: observed points surround each candidate within ``radius`` on at least ``min_sectors``
    of 8 angular sectors of its tangent plane.

    Only points near the tangent plane count (|height| <= ``belt`` x distance, a belt that follows
    moderately curved surfaces); their normals are not compared, so a box's edge still encloses.
    Inside a hole the rim surrounds the candidate; past a real boundary (a wing tip, a shell's edge,
    beside a leg) one side is empty.
    """
    result = np.zeros(len(candidates), bool)
    for s, x, idx, ci, rel in _neighbour_chunks(candidates, tree, points, radius, chunk):
        n = normals[s:s + chunk].astype(np.float64)
        m = len(x)
        t1, t2 = _tangent_frame(n)
        height = np.abs(np.einsum("ec,ec->e", rel, n[ci]))
        in_belt = height <= belt * np.linalg.norm(rel, axis=1)
        ci, rel = ci[in_belt], rel[in_belt]
        angle = np.arctan2(np.einsum("ec,ec->e", rel, t2[ci]), np.einsum("ec,ec->e", rel, t1[ci]))
        sector = np.minimum(((angle + np.pi) / (2 * np.pi) * SECTORS).astype(np.int64), SECTORS - 1)
        occupied = np.zeros((m, SECTORS), bool)
        occupied[ci, sector] = True
        result[s:s + chunk] = occupied.sum(1) >= min_sectors
    return result


def floating(candidates: np.ndarray, points: np.ndarray, tree: cKDTree, max_height: float,
             neighbours: int = 8) -> np.ndarray:
    """(M,) bool: candidates that float above the plane of their ``neighbours`` nearest observed points.

    A point in a hole has observed points only round its rim, so it lies in their plane (height
    near 0 in units of their RMS in-plane spread). A point that the snap left off the surface
    (beside a thin plate, in a concave corner) sits above a patch of observed points that are all
    below it. Few neighbours keep the rim of a hole on a thin part's face nearer than the far face.
    """
    centre, eigval, eigvec = nearest_pca(candidates, points, tree, neighbours)
    height = np.abs(np.einsum("nc,nc->n", candidates - centre, eigvec[:, :, 0]))
    return height > max_height * np.sqrt(eigval[:, 2])


def two_sided(candidates: np.ndarray, normals: np.ndarray, points: np.ndarray, point_normals: np.ndarray,
              tree: cKDTree, radius: float, band: float, min_points: int = 3) -> np.ndarray:
    """(M,) bool: a second observed sheet parallel to each candidate's (unit ``normals``) lies within
    ``radius``: the far face of a thin part.

    A point past the rim of an amputated wing tip or leg continues a part whose two faces both end
    at the rim; a point past the edge of an open sheet (a shell cut by a plane, a terrain's border)
    continues a single sheet. Other-sheet points are parallel (|cos| >= ALIGNED), farther than
    ``band`` along the normal and more above the candidate than beside it (a curved single sheet
    rises only slowly with the in-plane distance).
    """
    result = np.zeros(len(candidates), bool)
    for s, x, idx, ci, rel in _neighbour_chunks(candidates, tree, points, radius, 1024):
        n = normals[s:s + len(x)].astype(np.float64)[ci]
        height = np.abs(np.einsum("ec,ec->e", rel, n))
        beside = np.linalg.norm(rel - np.einsum("ec,ec->e", rel, n)[:, None] * n, axis=1)
        parallel = np.abs(np.einsum("ec,ec->e", point_normals[idx].astype(np.float64), n)) >= ALIGNED
        other = parallel & (height > band) & (height > 0.5 * beside)
        result[s:s + len(x)] = np.bincount(ci[other], minlength=len(x)) >= min_points
    return result
