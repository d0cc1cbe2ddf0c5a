"""Texture-space layout: charts, the in-chart mask, same-chart neighbours, padding, xatlas unwrap.

Seams (spec §2.6): texels within ``GUTTER`` texels of a chart count as in-chart, because bilinear
taps of border samples land there; regularisers only couple same-chart neighbours; the result
is dilated outside the charts (push-pull) so bilinear/mip lookups across a seam never read
background. Across a seam, the texel pairs that show the same point of a mesh edge are coupled
instead (``seam_pairs``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..types import TriMesh
from .formation import texel_coords
from .raster import rasterize

GUTTER = 2


@dataclass
class UVLayout:
    """Per-texel chart id (-1 = background) of a ``size``² texture, gutter included."""

    chart: np.ndarray      # (size, size) int64
    inside: np.ndarray     # (size, size) bool: covered by a UV triangle (no gutter)
    seams: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))   # (P, 2): seam_pairs

    @property
    def mask(self) -> np.ndarray:
        return self.chart >= 0

    def same_chart_right(self) -> np.ndarray:
        """(size, size) bool: texel and its right neighbour belong to the same chart."""
        c = self.chart
        out = np.zeros(c.shape, bool)
        out[:, :-1] = (c[:, :-1] == c[:, 1:]) & (c[:, :-1] >= 0)
        return out

    def same_chart_down(self) -> np.ndarray:
        c = self.chart
        out = np.zeros(c.shape, bool)
        out[:-1] = (c[:-1] == c[1:]) & (c[:-1] >= 0)
        return out


def face_charts(mesh: TriMesh) -> np.ndarray:
    """Chart id per face: faces are joined across an edge when both corners' UVs agree there."""
    F = len(mesh.faces)
    key_uv = np.round(mesh.uv.reshape(-1, 2) * 2 ** 20).astype(np.int64)
    corners = np.concatenate([mesh.faces.reshape(-1, 1), key_uv], 1)      # (3F, 3): vertex, u, v
    _, corner_id = np.unique(corners, axis=0, return_inverse=True)
    corner_id = corner_id.reshape(F, 3)
    a = corner_id[:, [0, 1, 2]].reshape(-1)
    b = corner_id[:, [1, 2, 0]].reshape(-1)
    edges = np.sort(np.stack([a, b], 1), axis=1)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    face_of = np.repeat(np.arange(F), 3)
    # Faces sharing a UV edge (same corner ids at both ends) are in the same chart.
    g = coo_matrix((np.ones(3 * F), (face_of, edge_id.reshape(-1))), shape=(F, edge_id.max() + 1)).tocsr()
    _, labels = connected_components(g @ g.T, directed=False)
    return labels


def uv_layout(mesh: TriMesh, size: int) -> UVLayout:
    """Rasterise the UV triangles (flat, affine) and grow every chart by the gutter width."""
    if mesh.uv is None:
        raise InputError("the mesh has no UV coordinates; unwrap it first")
    charts = face_charts(mesh)
    x, y = texel_coords(mesh.uv.reshape(-1, 2), size)
    faces = np.arange(3 * len(mesh.faces)).reshape(-1, 3)
    ras = rasterize(np.stack([x, y], 1), np.ones(len(x)), faces, size, size)
    chart = np.where(ras.hit, charts[np.maximum(ras.face, 0)], -1)
    # Thin triangles may cover no texel centre: mark the texel their centroid falls in.
    cx = np.clip(np.round(x.reshape(-1, 3).mean(1)).astype(np.int64), 0, size - 1)
    cy = np.clip(np.round(y.reshape(-1, 3).mean(1)).astype(np.int64), 0, size - 1)
    empty = chart[cy, cx] < 0
    chart[cy[empty], cx[empty]] = charts[empty]
    inside = chart >= 0
    dist, (iy, ix) = distance_transform_edt(~inside, return_indices=True)
    grown = np.where(dist <= GUTTER + 0.5, chart[iy, ix], -1)
    return UVLayout(grown, inside, seam_pairs(mesh, size))


def push_pull(texture: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown texels from the known ones by pull (averaging down) and push (upsampling).

    Hand-written: a short image pyramid; scipy/skimage have no masked pyramid fill.
    """
    H, W, C = texture.shape
    if known.all() or not known.any():
        return texture.copy()
    w = known.astype(np.float32)
    levels = [(texture * w[..., None], w)]
    while min(levels[-1][1].shape) > 1:
        t, m = levels[-1]
        h2, w2 = (t.shape[0] + 1) // 2, (t.shape[1] + 1) // 2
        tp = np.zeros((2 * h2, 2 * w2, C), np.float32)
        mp = np.zeros((2 * h2, 2 * w2), np.float32)
        tp[:t.shape[0], :t.shape[1]] = t
        mp[:m.shape[0], :m.shape[1]] = m
        levels.append((tp.reshape(h2, 2, w2, 2, C).sum((1, 3)), mp.reshape(h2, 2, w2, 2).sum((1, 3))))
    t, m = levels[-1]
    filled = t / np.maximum(m, 1e-12)[..., None]
    for t, m in reversed(levels[:-1]):
        up = np.repeat(np.repeat(filled, 2, 0), 2, 1)[:t.shape[0], :t.shape[1]]
        avg = t / np.maximum(m, 1e-12)[..., None]
        filled = np.where((m > 0)[..., None], avg, up)
    return np.where(known[..., None], texture, filled).astype(np.float32)


def xatlas_unwrap(mesh: TriMesh, size: int, padding: int, passes: int = 3) -> TriMesh:
    """A copy of ``mesh`` with per-corner UVs from xatlas, in a square ``size``² texture.

    xatlas packs at a given texel density (texels per unit length) into an atlas of whatever size
    that needs and normalises UVs per axis. We start from the density that fills half the texture
    and shrink it (up to ``passes`` packs) until the atlas fits ``size``; the longer side is then
    mapped to [0, 1] (the padding shrinks with it when the last pack was still too large).
    """
    import xatlas

    area = float(mesh.face_areas().sum())
    density = float(np.sqrt(0.5 * size * size / max(area, 1e-30)))
    for _ in range(passes):
        atlas = xatlas.Atlas()
        atlas.add_mesh(mesh.vertices, mesh.faces.astype(np.uint32))
        pack = xatlas.PackOptions()
        pack.padding = int(padding)
        pack.bilinear = True
        pack.texels_per_unit = density
        atlas.generate(pack_options=pack)
        side = max(atlas.width, atlas.height)
        if side <= size:
            break
        density *= size / side
    _vmap, indices, uvs = atlas.get_mesh(0)
    if len(indices) != len(mesh.faces) or atlas.atlas_count != 1:
        raise InputError(f"xatlas returned {len(indices)} faces in {atlas.atlas_count} atlases for "
                         f"{len(mesh.faces)} faces; remove degenerate faces (Mesh > Clean Up) or add a UV map")
    scale = np.array([atlas.width, atlas.height], np.float32) / max(side, size)
    uv = uvs[indices.astype(np.int64)] * scale
    return TriMesh(mesh.vertices, mesh.faces, uv, dict(mesh.vertex_attributes), dict(mesh.face_attributes))


SEAM_QUANTILE = 0.9     # a seam pair is coupled when its jump is within this quantile of in-chart steps


def seam_pairs(mesh: TriMesh, size: int, spacing: float = 0.5) -> np.ndarray:
    """(P, 2) texel index pairs that show the same surface point on the two sides of a UV seam.

    A mesh edge whose two faces give its ends different UVs is sampled every ``spacing`` texels
    (along its longer UV image); each sample's nearest texel in either face's chart forms a pair.
    Regularisers couple these pairs as they couple grid neighbours, so a seam is smoothed across
    as if the charts were joined there (spec §2.6, cross-seam coupling through 3D edges).
    """
    F = len(mesh.faces)
    ends = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)             # (3F, 2) directed edges
    corner = np.array([[0, 1], [1, 2], [2, 0]])
    uv_ends = mesh.uv[:, corner].reshape(-1, 2, 2)                        # (3F, end, uv)
    key = np.sort(ends, axis=1)
    flip = ends[:, 0] > ends[:, 1]
    uv_ends = np.where(flip[:, None, None], uv_ends[:, ::-1], uv_ends)    # UVs at (low, high) vertex
    order = np.lexsort((key[:, 1], key[:, 0]))
    k = key[order]
    same = np.all(k[1:] == k[:-1], axis=1)
    a, b = order[:-1][same], order[1:][same]                              # the two sides of an edge
    texel = float(size)
    differ = np.abs(uv_ends[a] - uv_ends[b]).max(axis=(1, 2)) * texel > 0.25
    a, b = a[differ], b[differ]
    if not len(a):
        return np.zeros((0, 2), np.int64)
    length = np.maximum(np.linalg.norm(np.diff(uv_ends[a], axis=1)[:, 0], axis=1),
                        np.linalg.norm(np.diff(uv_ends[b], axis=1)[:, 0], axis=1)) * texel
    n = np.maximum(np.ceil(length / spacing).astype(np.int64), 1) + 1
    edge = np.repeat(np.arange(len(a)), n)
    s = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n)

    def texel_of(side):
        uv = uv_ends[side][edge, 0] * (1 - s)[:, None] + uv_ends[side][edge, 1] * s[:, None]
        x, y = texel_coords(uv, size)
        ix = np.clip(np.round(x).astype(np.int64), 0, size - 1)
        iy = np.clip(np.round(y).astype(np.int64), 0, size - 1)
        return iy * size + ix

    pairs = np.stack([texel_of(a), texel_of(b)], 1)
    pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    return pairs[pairs[:, 0] != pairs[:, 1]]


def agreeing_seams(pairs: np.ndarray, texture: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The seam ``pairs`` across which ``texture`` (an estimate from the photos) is as continuous as
    within its charts. A real surface is continuous across its seams, but an image wrapped onto a
    UV layout jumps there, and coupling such a seam blurs the jump (2 dB on a generated case)."""
    if not len(pairs):
        return pairs
    grey = texture[..., :3].mean(-1)
    within = np.abs(np.diff(grey, axis=1))[inside[:, 1:] & inside[:, :-1]]
    if not len(within):
        return pairs
    flat = grey.reshape(-1)
    across = np.abs(flat[pairs[:, 0]] - flat[pairs[:, 1]])
    return pairs[across <= np.quantile(within, SEAM_QUANTILE)]
