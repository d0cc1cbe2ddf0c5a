"""The free/occupied interface of a P1 solution as a labelled, oriented, watertight triangle mesh.

Marching tetrahedra on the occupancy o = 1 - x^free at level 1/2: one triangle per tet with one or
three occupied vertices, a quad (two triangles) with two. Edge points are welded by their edge's
vertex pair, so a conforming tet mesh whose outer boundary is free yields a closed surface. Each
triangle is turned so that its normal opposes grad o (points into free space). The grid runs the
same code on the Kuhn split of its voxel-centre lattice. Hand-written because no library does
vectorised marching tetrahedra with per-face labels.

Labels: every face gets the occupied-class shares m_c of the solution around it (the class
indicators over the occupied vertices of its tet and of their one-ring), and, once the surface is
final (smoothed), the class c minimising its local energy per unit area, phi^{c,free}(n) + (1 - m_c):
the orientation cost the model's Wulff shape charges for a c|free face with that normal, plus the
disagreement with the solution. A cell is the finest unit the solver can label, so where one cell
holds a roof edge and the top of its wall (or a wall foot and the ground), its one class would go
to both; the face's own normal, under the class priors, splits them at sub-cell precision.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp

from ..types import SemanticMesh
from .wulff import WulffShape

_EDGES = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])


def _case_table():
    """For each of the 16 inside-masks: up to two triangles as triples of tet-edge ids (-1 = none)."""
    edge_id = {tuple(e): k for k, e in enumerate(_EDGES.tolist())}
    eid = lambda a, b: edge_id[(min(a, b), max(a, b))]
    table = -np.ones((16, 2, 3), np.int64)
    for mask in range(1, 15):
        ins = [v for v in range(4) if mask >> v & 1]
        out = [v for v in range(4) if not mask >> v & 1]
        if len(ins) in (1, 3):
            lone, rest = (ins[0], out) if len(ins) == 1 else (out[0], ins)
            table[mask, 0] = [eid(lone, r) for r in rest]
        else:
            (a, b), (c, d) = ins, out
            table[mask, 0] = [eid(a, c), eid(a, d), eid(b, d)]
            table[mask, 1] = [eid(a, c), eid(b, d), eid(b, c)]
    return table


_TABLE = _case_table()


def _one_ring_scores(tets: np.ndarray, inside: np.ndarray, class_scores: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Sum of the occupied class scores over each vertex's one-ring (the vertices it shares a tet with),
    at the vertices ``rows`` (V,) bool, 0 elsewhere (the others' sums are never read)."""
    n = len(class_scores)
    sources = np.repeat(tets, 4, axis=1).reshape(-1)
    targets = np.tile(tets, (1, 4)).reshape(-1)
    wanted = rows[sources]
    sources, targets = sources[wanted], targets[wanted]
    ring = sp.csr_matrix((np.ones(len(sources)), (sources, targets)), shape=(n, n))
    ring.data[:] = 1.0                        # duplicates (shared by several tets) count once
    return ring @ (class_scores * inside[:, None])


def marching_tetrahedra(vertices: np.ndarray, tets: np.ndarray, occupancy: np.ndarray, class_scores: np.ndarray,
                        class_names, scale: float = 1.0, offset=np.zeros(3), sdf=None):
    """Surface of {occupancy > 1/2} and its faces' occupied-class shares (F, C), each row summing to 1
    (``class_scores`` (V, C) over the occupied classes, accumulated over the one-ring of the tet's
    occupied vertices). Face labels are 1 + argmax of the shares (see :func:`label_by_orientation`
    for the final ones). Output vertices are ``vertices * scale + offset``.

    ``sdf`` (V,), optional, NaN where unobserved: a signed distance (negative outside, positive
    inside). Where it changes sign along a crossing edge, the edge point goes to its zero crossing
    (sub-cell accuracy; the relaxed solution itself is nearly binary, so its own 1/2 crossing sits
    mid-edge)."""
    occ = occupancy.astype(np.float64)
    inside = occ > 0.5
    all_tets = tets
    corner_inside = inside[tets]
    # By columns: numpy's reductions along an axis of 3 or 4 entries run several times slower.
    mask = corner_inside[:, 0] | corner_inside[:, 1] << 1 | corner_inside[:, 2] << 2 | corner_inside[:, 3] << 3
    mask = mask.astype(np.int64)
    keep = (mask > 0) & (mask < 15)
    tets, mask, corner_inside = tets[keep], mask[keep], corner_inside[keep]
    if len(tets) == 0:
        return SemanticMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), face_labels=np.zeros(0, np.int32),
                            class_names=class_names), np.zeros((0, class_scores.shape[1]))
    rows = np.zeros(len(vertices), bool)
    rows[tets[corner_inside]] = True
    ring_scores = _one_ring_scores(all_tets, inside, class_scores, rows)
    tri_edges = _TABLE[mask]                                   # (T, 2, 3) local edge ids
    has = tri_edges[:, :, 0] >= 0
    tet_of = np.broadcast_to(np.arange(len(tets))[:, None], has.shape)[has]
    local = tri_edges[has]                                     # (F, 3)
    ends = tets[tet_of[:, None, None], _EDGES[local]]          # (F, 3, 2) global vertex ids
    lo, hi = np.minimum(ends[..., 0], ends[..., 1]), np.maximum(ends[..., 0], ends[..., 1])
    keys, inverse = np.unique(lo * np.int64(len(vertices)) + hi, return_inverse=True)
    ea, eb = keys // len(vertices), keys % len(vertices)
    t = np.clip((0.5 - occ[ea]) / (occ[eb] - occ[ea]), 0.0, 1.0)[:, None]
    points = vertices[ea] * (1 - t) + vertices[eb] * t
    faces = inverse.reshape(-1, 3)
    # Orientation: normal against the occupancy gradient of the tet (towards free space).
    X = vertices[tets].astype(np.float64, copy=False)
    E = (X[:, 1:] - X[:, :1]).transpose(0, 2, 1)              # columns a_k - a_0
    dodx = np.linalg.solve(E.transpose(0, 2, 1), (occ[tets[:, 1:]] - occ[tets[:, :1]]))  # E^T grad = diffs
    tri = points[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    g = dodx[tet_of]
    flip = normal[:, 0] * g[:, 0] + normal[:, 1] * g[:, 1] + normal[:, 2] * g[:, 2] > 0
    faces[flip] = faces[flip][:, ::-1]
    if sdf is not None:   # move the edge points only after orienting, so folds cannot flip a face
        sa, sb = sdf[ea], sdf[eb]
        agree = (np.sign(sb - sa) == np.sign(occ[eb] - occ[ea])) & (sa * sb < 0)
        ts = np.clip(sa / np.where(agree, sa - sb, 1.0), 0.0, 1.0)[:, None]
        points = np.where(agree[:, None], vertices[ea] * (1 - ts) + vertices[eb] * ts, points)
    around = corner_inside[:, 0, None] * ring_scores[tets[:, 0]]
    for k in range(1, 4):
        around += corner_inside[:, k, None] * ring_scores[tets[:, k]]
    shares = around[tet_of]
    total = shares[:, 0].copy()
    for c in range(1, shares.shape[1]):
        total += shares[:, c]
    shares /= total.clip(1e-12)[:, None]
    return SemanticMesh(points * scale + offset, faces, face_labels=1 + shares.argmax(1),
                        class_names=class_names), shares


def label_by_orientation(mesh: SemanticMesh, shares: np.ndarray, free_shapes: Sequence[WulffShape],
                         weight: float = 1.0) -> SemanticMesh:
    """Relabel each face with argmin_c weight * phi^{c,free}(n) + (1 - m_c): ``free_shapes[c - 1]`` is the
    unit-strength Wulff shape of (class c, free), n the face's unit normal (towards free space) and
    m the face's class shares from :func:`marching_tetrahedra`; only classes the solution puts
    around the face (m_c > 0) compete. The weight 1 was the best of 0.25 - 3 on two generated
    cities (seeds 0 and 1)."""
    if len(mesh.faces) == 0:
        return mesh
    n = mesh.face_normals()
    cost = np.where(shares > 0, weight * np.stack([w.support(n) for w in free_shapes], 1) - shares, np.inf)
    return SemanticMesh(mesh.vertices, mesh.faces, face_labels=1 + cost.argmin(1), class_names=mesh.class_names,
                        info=mesh.info)


def smooth(mesh: SemanticMesh, steps: int) -> SemanticMesh:
    """Taubin smoothing (pymeshlab) of the vertex positions only: faces, their order, labels and
    orientation stay, so labels and watertightness are preserved while the marching-tetrahedra
    facets of irregular elements are evened out without shrinking."""
    if steps <= 0 or len(mesh.faces) == 0:
        return mesh
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices.astype(np.float64), mesh.faces.astype(np.int32)))
    ms.apply_coord_taubin_smoothing(stepsmoothnum=int(steps))
    vertices = ms.current_mesh().vertex_matrix()
    if vertices.shape != mesh.vertices.shape:
        raise RuntimeError("pymeshlab changed the vertex count while smoothing")
    return SemanticMesh(vertices, mesh.faces, face_labels=mesh.face_labels, class_names=mesh.class_names,
                        info=mesh.info)


def decimate(mesh: SemanticMesh, keep: float) -> SemanticMesh:
    """Quadric edge-collapse decimation (pymeshlab) to about ``keep`` of the faces, label-preserving:
    only faces away from class borders may collapse (every face touching a vertex shared by two
    classes is locked), and the surviving faces keep their labels (carried as face scalars: the
    sign marks locked faces). Topology is preserved, so a watertight mesh stays watertight."""
    if keep >= 1.0 or len(mesh.faces) == 0:
        return mesh
    import pymeshlab

    faces, labels = mesh.faces, np.asarray(mesh.face_labels, np.int64)
    corner_labels = np.repeat(labels, 3)
    lo = np.full(len(mesh.vertices), labels.max() + 1)
    hi = np.full(len(mesh.vertices), -1)
    np.minimum.at(lo, faces.reshape(-1), corner_labels)
    np.maximum.at(hi, faces.reshape(-1), corner_labels)
    locked = (lo != hi)[faces].any(1)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices.astype(np.float64), faces.astype(np.int32),
                               f_scalar_array=np.where(locked, -labels, labels).astype(np.float64)))
    ms.compute_selection_by_condition_per_face(condselect="(fq > 0)")
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=max(4, int(keep * len(faces))), selected=True,
                                                preservetopology=True, preservenormal=True, planarquadric=True,
                                                autoclean=True)
    out = ms.current_mesh()
    return SemanticMesh(out.vertex_matrix(), out.face_matrix().astype(np.int64),
                        face_labels=np.abs(np.rint(out.face_scalar_array())).astype(np.int32),
                        class_names=mesh.class_names, info=mesh.info)
