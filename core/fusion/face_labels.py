"""Face labels from the views' class maps at full image resolution, the volumetric label as a prior.

The solver labels cells, so a class border can only sit on the cell lattice; the views resolve it
to a pixel. Each view rasterises the mesh itself (its own z-buffer, so only the faces it actually
sees count) and every pixel adds its class log-probability to the face it hits; a face too small
to hold a pixel centre takes the pixel its centre projects to, if the mesh is no nearer there than
``tolerance``. A pixel counts only where its view measured a depth close to the mesh's: where the
mesh is off the true surface, the pixel shows something else. A face's label then maximises its
pixels' log-score sum plus a bonus for the volumetric label (the prior, all that decides where no
view looks), under a Potts term over the face graph (iterated conditional modes), which settles
faces with few, disagreeing pixels.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..texture.raster import rasterize
from ..types import Camera, SemanticMesh, ViewSet


def in_view(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, camera: Camera) -> np.ndarray:
    """Ids of the faces that may cover a pixel of ``camera`` or have their centre round to one: the
    rest lie wholly behind it or wholly beyond one side of the image (outcodes, the exact trivial
    reject of line clipping), so a view of a district rasterises its own part of the mesh, not all of it."""
    w, h = camera.width - 0.5, camera.height - 0.5
    with np.errstate(invalid="ignore"):
        code = ((xy[:, 0] < -0.5).astype(np.uint8) << 1 | (xy[:, 0] > w) << 2 | (xy[:, 1] < -0.5) << 3
                | (xy[:, 1] > h) << 4).astype(np.uint8)
    code[~(z > 0)] = 1                # behind the camera: only a face wholly behind is rejected
    c = code[faces]
    return np.nonzero((c[:, 0] & c[:, 1] & c[:, 2]) == 0)[0]


def visible_pixels(vertices: np.ndarray, faces: np.ndarray, camera: Camera, tolerance: float, every_pixel: bool,
                   centres: np.ndarray = None, planes: np.ndarray = None):
    """(face ids, rows, cols, the mesh's depth there) of what ``camera`` sees of the mesh: each face's
    centre where it projects into the image no more than ``tolerance`` behind the mesh's own
    rasterised depth; with ``every_pixel`` also each hit pixel with the face it hits (a face's centre
    is then only used where no pixel centre falls on the face). ``centres`` are the faces' centres
    (computed when not given). ``planes`` (F, 4), the faces' planes n . x + d with n pointing out, given
    for a closed mesh oriented outwards: the faces turned away from the camera (n . camera + d <= 0) are
    not rasterised, since a face turned towards it hides each of them (a city's bottom cap and far
    walls, half of the faces a view would scan).

    Only the faces whose bounding box holds a pixel centre reach the rasteriser (the others cover no
    pixel): at the pixel footprint most faces are smaller than a pixel (17 a pixel on the bench city)."""
    xy, z = camera.project(vertices)
    near = in_view(xy, z, faces, camera)
    centres = vertices[faces].mean(1) if centres is None else centres
    drawn = _holds_pixel_centre(xy, faces)
    if planes is not None:
        drawn &= planes @ np.r_[camera.center, 1.0] > 0
    drawn = near[drawn[near]]
    raster = rasterize(xy, z, faces[drawn], camera.height, camera.width)
    hit_face = np.where(raster.face >= 0, drawn[np.maximum(raster.face, 0)], -1)
    # Every face whose centre rounds into the image is one of ``near`` (in_view).
    uv, zc = camera.project(centres)
    c, r = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    idx = np.nonzero((zc > 0) & (c >= 0) & (c < camera.width) & (r >= 0) & (r < camera.height))[0]
    c, r = c[idx].astype(np.int64), r[idx].astype(np.int64)
    seen = zc[idx] <= raster.depth[r, c] + tolerance
    f, rows, cols, depth = idx[seen], r[seen], c[seen], zc[idx][seen]
    if every_pixel:
        pr, pc = np.nonzero(raster.hit)
        pf = hit_face[pr, pc]
        lone = ~np.isin(f, pf)
        f, rows, cols = np.r_[pf, f[lone]], np.r_[pr, rows[lone]], np.r_[pc, cols[lone]]
        depth = np.r_[raster.depth[pr, pc], depth[lone]]
    return f, rows, cols, depth


def _holds_pixel_centre(xy: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which faces' bounding boxes hold a point of integer coordinates (a pixel centre), by columns."""
    out = np.ones(len(faces), bool)
    for axis in range(2):
        a, b, c = (xy[:, axis][faces[:, k]] for k in range(3))
        with np.errstate(invalid="ignore"):
            out &= np.ceil(np.minimum(np.minimum(a, b), c)) <= np.floor(np.maximum(np.maximum(a, b), c))
    return out


def class_evidence(vertices: np.ndarray, faces: np.ndarray, viewset: ViewSet, tolerance: float, floor: float = 0.0,
                   every_pixel: bool = True, depth_agreement: float = np.inf, closed: bool = False):
    """(F, C) per-face sums over the views of the class probabilities at the pixels that see it
    (:func:`visible_pixels`), of their logarithms clipped at ``floor`` when ``floor`` > 0 (a confident
    wrong pixel then costs log(floor), not -inf), and (F,) the number of such pixels. With a finite
    ``depth_agreement`` a pixel only counts where its view measured a depth within that distance of
    the mesh's: where the mesh is off the true surface (a tree grown by a cell), the pixel shows
    something else. ``closed``: the mesh is watertight and oriented outwards (fusion's output), so
    every view rasterises only the faces turned towards it (:func:`visible_pixels`)."""
    n_classes = len(viewset.labels) - 1
    scores = np.zeros((len(faces), n_classes))
    count = np.zeros(len(faces))
    corners = vertices[faces]
    centres = corners.mean(1)
    planes = None
    if closed:
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        planes = np.c_[normals, -np.einsum("ij,ij->i", normals, centres)]
    for v in viewset.views:
        f, rows, cols, depth = visible_pixels(vertices, faces, v.camera, tolerance, every_pixel, centres, planes)
        p = v.class_probabilities(n_classes)[rows, cols].astype(np.float64)
        keep = p.sum(1) > 0                   # free/unknown pixels carry no class evidence
        if np.isfinite(depth_agreement) and v.depth is not None:
            keep &= np.abs(v.depth[rows, cols] - depth) <= depth_agreement
        f, p = f[keep], p[keep]
        np.add.at(scores, f, np.log(np.maximum(p, floor)) if floor > 0 else p)
        np.add.at(count, f, 1.0)
    return scores, count


def nearest_seen(centres: np.ndarray, labels: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Faces no view sees take the label of the nearest seen face."""
    from scipy.spatial import cKDTree

    labels = labels.copy()
    if seen.any() and not seen.all():
        _, nearest = cKDTree(centres[seen]).query(centres[~seen])
        labels[~seen] = labels[seen][nearest]
    return labels


def face_adjacency(faces: np.ndarray) -> sp.csr_matrix:
    """(F, F) 0/1 matrix of faces sharing an edge."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64), axis=1)
    _, edge_id = np.unique(edges[:, 0] * (int(faces.max()) + 1) + edges[:, 1], return_inverse=True)   # 1-D keys sort 10x faster
    face = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(len(face)), (face, edge_id)), shape=(len(faces), edge_id.max() + 1))
    adjacency = (incidence @ incidence.T).tocsr()
    adjacency.setdiag(0)
    adjacency.eliminate_zeros()
    adjacency.data[:] = 1.0
    return adjacency


def potts_labels(unary: np.ndarray, faces: np.ndarray, smoothness: float, sweeps: int = 5) -> np.ndarray:
    """Labels 0..C-1 maximising ``unary`` (F, C) + ``smoothness`` per edge-neighbour with the same label:
    ``sweeps`` sweeps of iterated conditional modes (all faces at once) from the argmax of ``unary``."""
    labels = unary.argmax(1)
    if smoothness <= 0 or sweeps <= 0:
        return labels
    adjacency = face_adjacency(faces)
    one_hot = np.eye(unary.shape[1])
    for _ in range(sweeps):
        new = (unary + smoothness * (adjacency @ one_hot[labels])).argmax(1)
        if np.array_equal(new, labels):
            break
        labels = new
    return labels


def view_labels(mesh: SemanticMesh, viewset: ViewSet, tolerance: float, prior_weight: float = 1.0,
                smoothness: float = 0.5, floor: float = 0.2, agreement: float = 1.0, evidence=None) -> np.ndarray:
    """Labels 1..C of ``mesh``'s faces: the log-score sums of the pixels that see each face and whose
    measured depth lies within ``agreement * tolerance`` of the mesh's (:func:`class_evidence`,
    probabilities clipped at ``floor``) + ``prior_weight`` for the mesh's own (volumetric) label,
    smoothed by :func:`potts_labels`. ``tolerance`` is the cell size. The weights are the best of a
    sweep on a generated city (seed 101; docs/benchmarks.md). ``mesh`` is fusion's, closed and oriented
    outwards (each view rasterises only its faces turned towards it), ``mesh.vertices + mesh.offset``
    in the views' frame. ``evidence(vertices, faces, tolerance, floor, depth_agreement)`` may stand in
    for :func:`class_evidence` over ``viewset`` (a tiled job sums it over groups of views on its workers)."""
    if len(mesh.faces) == 0 or all(v.classes is None for v in viewset.views):
        return mesh.face_labels
    vertices = mesh.vertices.astype(np.float64) + mesh.offset
    if evidence is None:
        scores, _ = class_evidence(vertices, mesh.faces, viewset, tolerance, floor, depth_agreement=agreement * tolerance,
                                   closed=True)
    else:
        scores, _ = evidence(vertices, mesh.faces, tolerance, floor, agreement * tolerance)
    unary = with_prior(scores, mesh.face_labels, prior_weight)
    return (1 + potts_labels(unary, mesh.faces, smoothness)).astype(np.int32)


def with_prior(scores: np.ndarray, labels: np.ndarray, weight: float) -> np.ndarray:
    """``scores`` (F, C) shifted to a zero maximum per face, plus ``weight`` at each face's ``labels`` (1..C)."""
    unary = scores - scores.max(1, keepdims=True)
    unary[np.arange(len(unary)), np.clip(labels - 1, 0, unary.shape[1] - 1)] += weight
    return unary
