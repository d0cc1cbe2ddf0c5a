"""The per-view image-formation operator ``y_i ≈ A_i t`` as a sparse matrix (spec §2).

``A_i = D_q · W_i``: the view is rasterised on a virtual sensor ``q`` times finer than the camera
(``K^(q)`` keeps the q×q samples symmetric inside each LR pixel), every sample reads the texture
bilinearly at its perspective-correct UV (``W_i``), and each LR pixel averages its q² samples
(``D_q``, pixel-area integration). Only LR pixels whose samples all hit the surface without a
depth jump, away from silhouettes (eroded by one pixel) and not at grazing angles, get a row;
their confidence ``c`` is ``|cos θ|^a``. The adjoint is the CSR transpose.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import binary_erosion

from ..types import Camera, TriMesh
from .raster import rasterize

GRAZING_DEG = 80.0
WEIGHT_EXPONENT = 1.0
DEPTH_JUMP = 0.01


def texel_coords(uv: np.ndarray, size: int):
    """UV (…, 2) in [0, 1]² (v up) -> continuous texel coordinates (x, y); row 0 is v = 1."""
    return uv[..., 0] * size - 0.5, (1.0 - uv[..., 1]) * size - 0.5


def bilinear_taps(x: np.ndarray, y: np.ndarray, size: int):
    """Four (texel index, weight) taps per sample, clamped at the texture border: (N, 4) each."""
    x, y = x.astype(np.float32), y.astype(np.float32)
    xf, yf = np.floor(x), np.floor(y)
    ax, ay = x - xf, y - yf
    xi, yi = xf.astype(np.int32), yf.astype(np.int32)
    xs = (np.clip(xi, 0, size - 1), np.clip(xi + 1, 0, size - 1))
    ys = (np.clip(yi, 0, size - 1) * size, np.clip(yi + 1, 0, size - 1) * size)
    cols = np.empty((len(x), 4), np.int32)
    weights = np.empty((len(x), 4), np.float32)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        cols[:, k] = ys[dy] + xs[dx]
        weights[:, k] = (ay if dy else 1 - ay) * (ax if dx else 1 - ax)
    return cols, weights


def rasterize_view(mesh: TriMesh, camera: Camera):
    """(raster, per-vertex pixel coordinates) of ``mesh`` seen by ``camera`` at its own resolution."""
    xy, z = camera.project(mesh.vertices)
    return rasterize(xy, z, mesh.faces, camera.height, camera.width), xy


def _depth_jumps(depth: np.ndarray, q: int) -> np.ndarray:
    """LR pixels containing an occlusion edge: a second difference of inverse depth of more than
    DEPTH_JUMP / z between neighbouring HR samples.

    Inverse depth is affine in the image on any plane, so its second differences vanish there,
    however slanted the plane and however coarse the sampling, stay small on curved surfaces, and
    are large across a step of over 1 % of the depth. (First differences of depth also flag
    slanted surfaces in small photos: a 47-pixel view of a sphere lost 30 % of its pixels at q = 2.)
    """
    jump = np.zeros(depth.shape, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / depth
        for axis in (0, 1):
            d = np.moveaxis(inv, axis, 0)
            step = np.abs(d[:-2] - 2 * d[1:-1] + d[2:]) > DEPTH_JUMP * np.maximum(np.maximum(d[:-2], d[1:-1]), d[2:])
            j = np.moveaxis(jump, axis, 0)
            j[:-2] |= step
            j[1:-1] |= step
            j[2:] |= step
    H, W = depth.shape[0] // q, depth.shape[1] // q
    return jump.reshape(H, q, W, q).any(axis=(1, 3))


@dataclass
class ViewOperator:
    """Rows of ``A`` are the usable LR pixels of one view (``pixels`` = flat index y·W + x)."""

    A: sp.csr_matrix          # (m, size²) float32
    pixels: np.ndarray        # (m,) int64
    weight: np.ndarray        # (m,) float32 confidence c
    shape: tuple              # (H, W) of the view
    y: Optional[np.ndarray] = None  # (m, 3) observed linear colour

    @property
    def n_texels(self) -> int:
        return self.A.shape[1]


def build_view_operator(mesh: TriMesh, camera: Camera, size: int, q: int,
                        image: Optional[np.ndarray] = None) -> ViewOperator:
    """Sparse operator of one view for a ``size``² texture, sampled q×q per LR pixel."""
    H, W = camera.height, camera.width
    ras, _ = rasterize_view(mesh, camera.scaled(q))     # the virtual sensor q times finer (spec §2.1)

    all_hit = ras.hit.reshape(H, q, W, q).all(axis=(1, 3))
    valid = binary_erosion(all_hit & ~_depth_jumps(ras.depth, q), iterations=1, border_value=0)

    # Viewing angle per face (normal against the ray to its centroid; faces are small next to
    # their distance), averaged over each LR pixel's samples.
    nf = mesh.face_normals()
    rays = mesh.vertices.astype(np.float64)[mesh.faces].mean(1) - camera.center
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-30)
    face_cos = np.append(np.abs(np.einsum("ij,ij->i", nf, rays)), 0.0).astype(np.float32)
    face = ras.face.reshape(-1)
    cos_lr = face_cos[face].reshape(H, q, W, q).mean(axis=(1, 3))   # face −1 reads the appended 0
    weight = np.where(cos_lr >= np.cos(np.radians(GRAZING_DEG)), cos_lr ** WEIGHT_EXPONENT, 0.0)
    valid &= weight > 0

    lr_index = np.full((H, W), -1, np.int64)
    pixels = np.flatnonzero(valid)
    lr_index.reshape(-1)[pixels] = np.arange(len(pixels))
    sample_row = np.broadcast_to(lr_index[:, None, :, None], (H, q, W, q)).reshape(-1)
    use = sample_row >= 0
    f_use = face[use]
    b = ras.bary.reshape(-1, 3)[use]
    uv = np.einsum("ij,ijk->ik", b, mesh.uv[f_use])
    x, yv = texel_coords(uv, size)
    cols, wts = bilinear_taps(x, yv, size)
    rows = np.repeat(sample_row[use], 4)
    A = sp.csr_matrix((wts.reshape(-1) / (q * q), (rows, cols.reshape(-1))), shape=(len(pixels), size * size),
                      dtype=np.float32)
    A.sum_duplicates()
    y = None if image is None else np.asarray(image, np.float32).reshape(-1, image.shape[-1])[pixels, :3]
    return ViewOperator(A, pixels, weight.reshape(-1)[pixels].astype(np.float32), (H, W), y)


def operator_nnz_estimate(cameras: List[Camera], q: int) -> int:
    """Upper bound on the non-zeros of all views' operators (4 taps per sample)."""
    return sum(4 * c.width * c.height * q * q for c in cameras)


@dataclass
class StackedOperator:
    """All views' rows in one matrix (order-invariant sums over views become one product)."""

    A: sp.csr_matrix
    weight: np.ndarray
    y: Optional[np.ndarray]

    @staticmethod
    def of(ops: List[ViewOperator]) -> "StackedOperator":
        A = sp.vstack([o.A for o in ops], format="csr", dtype=np.float32)
        w = np.concatenate([o.weight for o in ops])
        y = None if any(o.y is None for o in ops) else np.concatenate([o.y for o in ops])
        return StackedOperator(A, w, y)

    def coverage(self) -> np.ndarray:
        """ω = Σ_i A_iᵀ c_i per texel."""
        return np.asarray(self.A.T @ self.weight, np.float32)

    def back_project(self, eps_rel: float = 1e-6) -> np.ndarray:
        """Weighted back-projection t⁰ = Σ Aᵀ C y / ω (the blend), zero where unobserved."""
        omega = self.coverage()
        num = self.A.T @ (self.weight[:, None] * self.y)
        eps = eps_rel * max(float(omega.max()), 1e-12)
        return (num / (omega[:, None] + eps)).astype(np.float32)


def observed_texels(omega: np.ndarray) -> np.ndarray:
    """Texels some photo constrains: coverage above 1e-3 of the median covered texel's."""
    return omega > 1e-3 * float(np.median(omega[omega > 0])) if (omega > 0).any() else omega > 0


def best_footprint(ops: List[ViewOperator]) -> np.ndarray:
    """f = max_i A_iᵀ 1: LR-pixel area per texel in the best view (1/s² at native scale s)."""
    out = np.zeros(ops[0].n_texels, np.float32)
    for o in ops:
        np.maximum(out, np.asarray(o.A.T @ np.ones(o.A.shape[0], np.float32)), out=out)
    return out


def render_view(mesh: TriMesh, camera: Camera, texture: np.ndarray, q: int) -> np.ndarray:
    """Our own renderer (Route A): area-sample a textured mesh q×q per pixel, black background."""
    H, W = camera.height, camera.width
    ras, _ = rasterize_view(mesh, camera.scaled(q))
    face = ras.face.reshape(-1)
    hit = face >= 0
    uv = np.einsum("ij,ijk->ik", ras.bary.reshape(-1, 3)[hit], mesh.uv[face[hit]])
    size = texture.shape[0]
    x, y = texel_coords(uv, size)
    cols, wts = bilinear_taps(x, y, size)
    flat = texture.reshape(-1, texture.shape[-1])
    out = np.zeros((face.size, texture.shape[-1]), np.float32)
    out[hit] = np.einsum("ij,ijk->ik", wts, flat[cols])
    return out.reshape(H, q, W, q, -1).mean(axis=(1, 3))


def face_footprints(mesh: TriMesh, camera: Camera, size: int) -> np.ndarray:
    """Per face: photo pixels per texel of a ``size``² texture in this view (0 where not visible).

    Cheap native-scale probe (one rasterisation at the photo's resolution): projected triangle
    area over UV triangle area, for the faces that win the depth test somewhere.
    """
    ras, xy = rasterize_view(mesh, camera)
    visible = np.bincount(ras.face[ras.hit], minlength=len(mesh.faces)) > 0

    def area(p):
        e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])

    pix = area(xy[mesh.faces])
    tex = area(mesh.uv.astype(np.float64) * size)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(visible & (tex > 0) & np.isfinite(pix), pix / tex, 0.0)
    return out
