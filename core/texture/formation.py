"""The per-view image-formation operator ``y_i ≈ A_i t`` as a sparse matrix (spec §2).

``A_i = D_q · W_i``: the view is rasterised on a virtual sensor ``q`` times finer than the camera
(``K^(q)`` keeps the q×q samples symmetric inside each LR pixel), every sample reads the texture
bilinearly at its perspective-correct UV (``W_i``), and each LR pixel averages its q² samples
(``D_q``, pixel-area integration). Only LR pixels whose samples all hit the surface and not at
grazing angles get a row; their confidence ``c`` is ``|cos θ|^a``, less on and next to a
silhouette or an occlusion edge. The adjoint is the CSR transpose.

Camera blur: the pixel's box convolved with a Gaussian of ``blur`` LR pixels (optics, the
sensor's filter), or the Blackman-Harris window Cycles weighs its samples by (its default pixel
filter), shared by all views. ``A_i = K_y K_x S_i`` then: ``S_i`` averages the samples of cells
1/p of an LR pixel wide, and the separable kernel ``K`` weighs each cell by the integral of the
kernel over it. Cells are as fine as the samples (p = q) while the Gaussian is narrow
and coarser once it is wide. A pixel whose kernel reaches partly off the surface keeps its row over
the cells on it: the photo's background, read where it shows alone, stands in for the rest on the
data side (``y_i − Σ_off k b``), and the row weighs by its share on the surface. The chain is
multiplied out where the product is the smaller, and its product drops the texels too faint to matter.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import binary_erosion
from scipy.special import ndtr

from ..types import Camera, TriMesh
from .raster import rasterize

GRAZING_DEG = 80.0
WEIGHT_EXPONENT = 1.0
DEPTH_JUMP = 0.01
# Confidence of the pixels next to a silhouette or on and next to an occlusion edge (relative).
# They are exact under exact cameras, since each sample reads its own surface (x4, 8 views: dropping
# them lost 1.3 dB at silhouettes, and 1.1-1.6 dB where the depth-jump test fires along the smooth
# silhouettes of bumpy spheres), but the first to mix in another surface when a pose is off.
EDGE_WEIGHT = 0.5
# A blurred pixel whose kernel reaches partly off the surface keeps its row when at least this share
# of the kernel's weight falls on the surface; the photo's background stands in for the rest. On
# 8 Cycles views of bumpy spheres about 49 px across in 50 px photos (x4, lens blur 1 px + JPEG 85,
# told Gaussian 1.04) the variational rose from 18.91 to 20.05 dB, level with a solver that knows
# the black world behind (20.00).
MIN_SHARE = 0.5
# Photo pixels between the surface and the nearest pixel that tells the background: objects that
# nearly fill their photos leave no background 6 px away from them, 3 px is past most of a 1 px blur.
BACKGROUND_GAP = 3
BLUR_SUPPORT = 2.5        # the Gaussian is cut at this many sigmas (1 % of its mass per side)
MAX_BLUR = 2.0            # LR pixels: the widest camera blur modelled
MAX_WINDOW = 3.0          # LR pixels: the widest Blackman-Harris filter width modelled
# A blurred pixel's row keeps the texels that weigh at least this fraction of its largest. The kernel
# is separable, so the corners of its square support weigh the product of two tails: at 3e-3 the
# 2048² timing case's operator (Gaussian 0.56 px) loses 42 % of its non-zeros and 0.16 % of each
# row's weight (at most 0.5 %), and every product with it as much time. On generated spheres at
# about 2 texels per photo pixel (x4 network, 4 seeds) it moved PSNR by -0.015 to +0.019 dB; 1e-2
# by -0.056 to +0.106 dB.
PRUNE = 3e-3
BLACKMAN_HARRIS = (0.35875, 0.48829, 0.14128, 0.01168)


@dataclass(frozen=True)
class BlackmanHarris:
    """Cycles' Blackman-Harris pixel filter of filter width ``width`` LR pixels. Cycles doubles the
    width for this window (scene/film.cpp ``filter_table``), so it weighs radiance over ±``width``
    from the pixel's centre, separably, instead of over the pixel's box."""

    width: float

    def __str__(self):
        return f"blackman-harris:{self.width:g}"

    def integral(self, x: np.ndarray) -> np.ndarray:
        """∫ window from −width to ``x`` (unnormalised; the whole window integrates to a0 · 2 width)."""
        span = 2.0 * self.width
        x = np.clip(x, -self.width, self.width)
        z = 2 * np.pi * (x / span + 0.5)
        a0, a1, a2, a3 = BLACKMAN_HARRIS
        return a0 * (x + self.width) + span / (2 * np.pi) * (-a1 * np.sin(z) + a2 / 2 * np.sin(2 * z)
                                                               - a3 / 3 * np.sin(3 * z))

    @property
    def sigma(self) -> float:
        """The Gaussian sigma whose box ⊛ Gaussian has this window's variance (0.30 px at width 1.5):
        how wide the kernel is, for the cell size."""
        a0, a1, a2, a3 = BLACKMAN_HARRIS
        # Variance of the window over (2 width)²: ∫ x² w / ∫ w, w a cosine sum on [−1/2, 1/2].
        rel = 1 / 12 + sum((-1) ** k * a / (2 * (np.pi * k) ** 2) for k, a in enumerate((a1, a2, a3), 1)) / a0
        return float(np.sqrt(max(rel * (2 * self.width) ** 2 - 1 / 12, 0.0)))


def is_box(blur) -> bool:
    """The pixel's box alone (no kernel wider than the pixel)."""
    return not isinstance(blur, BlackmanHarris) and blur <= 0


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


def cells_per_pixel(blur, q: int) -> int:
    """Cells per LR pixel and axis for a blur of ``blur`` LR pixels on a q×q sensor (a window: its
    equivalent sigma): the coarsest
    divisor p of q with p·blur ≥ 2, else q (the samples themselves). A cell stands for its mean,
    so coarse cells misweigh detail inside them: against views rendered at q = 8, p·blur = 1.5 left
    3x the mean error of p = q (x4; at blur 0.3 the pixel box alone errs 2x more), p·blur ≥ 2 about 1.5x."""
    if is_box(blur):
        return 1
    spread = blur.sigma if isinstance(blur, BlackmanHarris) else blur
    return next((p for p in range(1, q + 1) if q % p == 0 and p * spread >= 2.0), q)


def blur_kernel(blur, p: int):
    """(first cell offset, weights) along one axis: the integral of box ⊛ Gaussian(``blur``), or of
    a :class:`BlackmanHarris` window, over each cell 1/p of an LR pixel wide, from ``first`` cells
    before the pixel's own; they sum to 1. The Gaussian ends at ``BLUR_SUPPORT`` sigmas beyond the box."""
    if is_box(blur):
        return 0, np.full(p, 1.0 / p, np.float32)
    if isinstance(blur, BlackmanHarris):
        reach = int(np.ceil(p * (blur.width - 0.5)))
        edges = (np.arange(-reach, p + reach + 1)) / p - 0.5      # cell edges, LR pixels from the centre
        w = np.diff(blur.integral(edges))
        return -reach, (w / w.sum()).astype(np.float32)
    reach = int(np.ceil(p * BLUR_SUPPORT * blur))
    u = (np.arange(-reach, p + reach) + 0.5) / p - 0.5          # cell centres, LR pixels from the centre

    def box_gauss_integral(x):   # ∫ (box ⊛ Gaussian) from −∞ to x, through ∫Φ(z) dz = zΦ(z) + φ(z)
        def psi(z):
            return z * ndtr(z) + np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        return blur * (psi((x + 0.5) / blur) - psi((x - 0.5) / blur))

    w = box_gauss_integral(u + 0.5 / p) - box_gauss_integral(u - 0.5 / p)
    # Tapered to zero at the cut over half a sigma, so that the kernel changes continuously with
    # ``blur`` as cells enter (a hard cut made the blur estimate's error jump by 1-2 % every 1/(2.5p) px).
    cut = 0.5 + BLUR_SUPPORT * blur
    w = w * np.clip((cut - np.abs(u)) / (0.5 * blur), 0.0, 1.0)
    return -reach, (w / w.sum()).astype(np.float32)


def blur_reach(blur) -> int:
    """LR pixels beyond its own that a pixel's blur kernel reads."""
    if isinstance(blur, BlackmanHarris):
        return int(np.ceil(blur.width - 0.5))
    return int(np.ceil(BLUR_SUPPORT * blur)) if blur > 0 else 0


class SparseChain:
    """A product of sparse matrices applied right to left: the blurred operator ``K_y K_x S``."""

    def __init__(self, factors):
        self.factors = list(factors)

    @property
    def shape(self):
        return self.factors[0].shape[0], self.factors[-1].shape[1]

    @property
    def nnz(self) -> int:
        return sum(f.nnz for f in self.factors)

    @property
    def T(self) -> "SparseChain":
        return SparseChain([f.T.tocsr() for f in reversed(self.factors)])

    def __matmul__(self, x):
        for f in reversed(self.factors):
            x = f @ x
        return x

    def padded(self, n: int) -> "SparseChain":
        """The same operator as ``n`` factors (identities in front), to stack with chains of ``n``."""
        eye = sp.identity(self.shape[0], dtype=np.float32, format="csr")
        return SparseChain([eye] * (n - len(self.factors)) + self.factors)


def multiplied_out(chain: SparseChain, prune: float = 0.0):
    """The chain with its factors multiplied together from the right while each product holds no
    more non-zeros than the two factors it replaces (one CSR matrix when all are). A pixel's kernel
    reads overlapping cells whose samples share texels, so at narrow blurs the products are smaller
    (σ 0.35 at about 2 texels per pixel: 12.6M non-zeros against 44M), and each factor saved is a
    sparse product and an intermediate vector less per application; wide kernels stay factored.
    ``prune``: the whole product is :func:`pruned` to it before it is weighed against its factors."""
    factors = list(chain.factors)
    while len(factors) > 1:
        product = factors[-2] @ factors[-1]
        if prune and len(factors) == 2:
            product = pruned(product.tocsr(), prune)
        if product.nnz > factors[-2].nnz + factors[-1].nnz:
            break
        factors[-2:] = [product.tocsr()]
    return factors[0] if len(factors) == 1 else SparseChain(factors)


def pruned(A: sp.csr_matrix, rel: float = PRUNE) -> sp.csr_matrix:
    """``A`` without the entries below ``rel`` times their row's largest, each row rescaled to its sum."""
    counts = np.diff(A.indptr)
    filled = counts > 0
    starts = A.indptr[:-1][filled]
    keep = np.flatnonzero(A.data >= np.repeat(rel * np.maximum.reduceat(A.data, starts), counts[filled]))
    indptr = np.searchsorted(keep, A.indptr).astype(A.indptr.dtype)     # the kept entries are in row order
    data = A.data[keep]
    # Every filled row keeps its largest entry, so none is left empty.
    data *= np.repeat(np.add.reduceat(A.data, starts) / np.add.reduceat(data, indptr[:-1][filled]),
                      np.diff(indptr)[filled])
    return sp.csr_matrix((data, A.indices[keep], indptr), shape=A.shape)


def adjoint(A, x):
    """``Aᵀ x`` for a CSR matrix or a :class:`SparseChain` without forming ``Aᵀ``: scipy's transpose
    of a CSR factor is a free CSC view, whereas a CSR copy of it costs a sort of all non-zeros."""
    for f in getattr(A, "factors", [A]):
        x = f.T @ x
    return x


def _used_columns(M: sp.csr_matrix):
    """(the columns ``M`` uses, increasing; ``M`` restricted to them)."""
    used = np.zeros(M.shape[1], bool)
    used[M.indices] = True
    renumbered = np.cumsum(used, dtype=np.int32) - 1
    return np.flatnonzero(used).astype(np.int32), sp.csr_matrix(
        (M.data, renumbered[M.indices], M.indptr), shape=(M.shape[0], int(renumbered[-1]) + 1 if len(used) else 0))


def _with_columns(M: sp.csr_matrix, columns: np.ndarray, n: int) -> sp.csr_matrix:
    """``M`` with its column j moved to ``columns[j]`` of ``n`` (undoes :func:`_used_columns`)."""
    return sp.csr_matrix((M.data, columns[M.indices], M.indptr), shape=(M.shape[0], n))


@dataclass
class ViewOperator:
    """Rows of ``A`` are the usable LR pixels of one view (``pixels`` = flat index y·W + x);
    ``A`` is a CSR matrix, or a :class:`SparseChain` for a blurred camera whose product holds more
    non-zeros than its factors."""

    A: object
    pixels: np.ndarray        # (m,) int64
    weight: np.ndarray        # (m,) float32 confidence c
    shape: tuple              # (H, W) of the view
    y: Optional[np.ndarray] = None  # (m, 3) observed linear colour

    @property
    def n_texels(self) -> int:
        return self.A.shape[1]


def cell_matrix(mesh: TriMesh, ras, cells: np.ndarray, grid: tuple, m: int, size: int) -> sp.csr_matrix:
    """Rows = ``cells`` (flat indices into the cell ``grid``), each the mean of its m×m samples' bilinear taps
    (a sample off the surface adds none).

    The samples' taps are gathered cell by cell into CSR directly (no COO sort); the mean over a
    cell's samples is a sparse product, which sums their shared texels faster than sorting the rows."""
    Wc = grid[1]
    i = np.arange(m)
    corner = cells * m if m == 1 else (cells // Wc) * (Wc * m * m) + (cells % Wc) * m   # a cell's first sample
    samples = (corner[:, None] + (i[:, None] * (Wc * m) + i).reshape(-1)).reshape(-1)
    face = ras.face.reshape(-1)[samples]
    b = ras.bary.reshape(-1, 3)[samples]
    missed = face < 0          # off the surface: the sample reads no texel (the background is on the data side)
    uv = np.einsum("ij,ijk->ik", b, mesh.uv[np.maximum(face, 0)])
    x, yv = texel_coords(uv, size)
    cols, wts = bilinear_taps(x, yv, size)
    wts[missed] = 0.0
    taps = sp.csr_matrix((wts.reshape(-1), cols.reshape(-1), np.arange(len(samples) + 1) * 4),
                         shape=(len(samples), size * size), dtype=np.float32)
    if missed.any():
        taps.eliminate_zeros()
    if m == 1:
        taps.sum_duplicates()       # a sample's taps coincide only where they are clamped at the border
        return taps
    mean = sp.csr_matrix((np.full(len(samples), 1.0 / (m * m), np.float32), np.arange(len(samples), dtype=np.int32),
                          np.arange(len(cells) + 1) * (m * m)), shape=(len(cells), len(samples)))
    S = mean @ taps
    S.sort_indices()
    return S


def _unique_inverse(values: np.ndarray):
    """``np.unique(values, return_inverse=True)`` (inverse flat) by a lookup table over the values'
    span instead of a sort, when that span is no wider than the values are many (each kernel tap
    names a strip or cell, so the taps outnumber the grid they fall in)."""
    values = values.reshape(-1)
    if values.size == 0 or int(values.max()) - int(values.min()) >= values.size:
        return np.unique(values, return_inverse=True)
    lo = int(values.min())
    seen = np.zeros(int(values.max()) - lo + 1, bool)
    seen[values - lo] = True
    lookup = np.cumsum(seen, dtype=np.int64) - 1
    return np.flatnonzero(seen) + lo, lookup[values - lo]


def _rows_of_taps(w: np.ndarray, columns: np.ndarray, n_columns: int) -> sp.csr_matrix:
    """CSR whose every row holds the kernel ``w`` at its ``len(w)`` ``columns`` (flat, increasing
    within a row, as consecutive strips and cells are), built without a COO sort."""
    rows = columns.size // len(w)
    return sp.csr_matrix((np.tile(w, rows), columns.reshape(-1).astype(np.int32, copy=False),
                          np.arange(rows + 1) * len(w)),
                         shape=(rows, n_columns), dtype=np.float32)


def kernel_matrices(pixels: np.ndarray, W: int, p: int, blur):
    """(K_y, K_x, cells): the separable blur from the cells (flat in the (H·p, W·p) grid) to ``pixels``."""
    first, w = blur_kernel(blur, p)
    taps = np.arange(len(w))
    py, px = np.divmod(pixels, W)
    # K_y: pixel <- (cell row, pixel column) partial sums; K_x: partial sum <- cells of its row.
    pairs = ((p * py)[:, None] + first + taps) * W + px[:, None]
    strips, strip_of = _unique_inverse(pairs)
    Ky = _rows_of_taps(w, strip_of, len(strips))
    sy, sx = np.divmod(strips, W)
    # A strip reads len(w) consecutive cells, all of them used, so their rows among the used cells
    # are consecutive too: marking each strip's run is enough (no lookup per tap).
    start = sy * (W * p) + p * sx + first
    lo = int(start.min()) if len(start) else 0
    span = int(start.max()) - lo + len(w) + 1 if len(start) else 1
    runs = np.cumsum(np.bincount(start - lo, minlength=span) - np.bincount(start - lo + len(w), minlength=span))
    used = runs > 0
    row_of_cell = np.cumsum(used, dtype=np.int32) - 1
    cells = np.flatnonzero(used) + lo
    Kx = _rows_of_taps(w, row_of_cell[start - lo][:, None] + taps, len(cells))
    return Ky, Kx, cells


def kernel_sums(cells: np.ndarray, p: int, blur) -> np.ndarray:
    """Each LR pixel's kernel-weighted sum of a (H·p, W·p, …) grid of per-cell values (nothing beyond the frame)."""
    H, W = cells.shape[0] // p, cells.shape[1] // p
    if is_box(blur):
        return cells.reshape(H, p, W, p, *cells.shape[2:]).mean(axis=(1, 3))
    first, w = blur_kernel(blur, p)
    for axis, n in ((1, W), (0, H)):
        pad = [(0, 0)] * cells.ndim
        pad[axis] = (-first, len(w))
        padded = np.moveaxis(np.pad(cells, pad), axis, 0)
        cells = np.moveaxis(sum(wk * padded[k:k + p * n:p] for k, wk in enumerate(w)), 0, axis)
    return cells


def _hit_fraction(hit: np.ndarray, q: int, p: int) -> np.ndarray:
    """Per cell 1/p of an LR pixel wide: the share of its samples (``hit``, the q×q raster's) on the surface."""
    m = q // p
    return hit.reshape(hit.shape[0] // m, m, hit.shape[1] // m, m).mean(axis=(1, 3), dtype=np.float32)


def background_pixels(hit: np.ndarray, q: int) -> np.ndarray:
    """LR pixels that see only the background: none of their samples within BACKGROUND_GAP pixels hits
    the surface (nor lies beyond the frame)."""
    H, W = hit.shape[0] // q, hit.shape[1] // q
    near = hit.reshape(H, q, W, q).any(axis=(1, 3))
    return binary_erosion(~near, structure=np.ones((2 * BACKGROUND_GAP + 1,) * 2, bool), border_value=0)


def background(image: np.ndarray, hit: np.ndarray, q: int) -> np.ndarray:
    """(H, W, 3) radiance behind the surface: the photo where it sees only the background, filled in
    toward the silhouettes (push-pull; zero where no pixel sees the background)."""
    from .layout import push_pull        # layout builds on this module

    far = background_pixels(hit, q)
    image = np.asarray(image[..., :3], np.float32)
    return push_pull(np.where(far[..., None], image, 0.0).astype(np.float32), far)


def off_surface(behind: np.ndarray, hit: np.ndarray, q: int, p: int, blur) -> np.ndarray:
    """(H·W, 3): what the background ``behind`` adds to each LR pixel through the parts of its kernel
    (on cells 1/p of a pixel wide) that miss the surface; the rows of ``A`` hold the rest."""
    missed = 1.0 - _hit_fraction(hit, q, p)
    cells = missed[..., None] * np.repeat(np.repeat(behind, p, 0), p, 1)
    return kernel_sums(cells, p, blur).reshape(-1, 3)


def usable_pixels(mesh: TriMesh, camera: Camera, ras, q: int, blur=0.0):
    """(flat pixel indices, confidence c) of the LR pixels that get a row, from the q×q raster ``ras``.

    The box needs every sample on the surface. A blurred pixel needs MIN_SHARE of its kernel's weight
    on the surface (and its kernel inside the frame), where the photo tells the background (else the
    whole kernel must stay on the surface); the background is moved to the data side, and the row
    weighs by its on-surface share, so that a wrong background costs little. A kernel may cross an
    occlusion edge, which the samples resolve."""
    H, W = camera.height, camera.width
    hit = ras.hit.reshape(H, q, W, q)
    surface = hit.all(axis=(1, 3))
    valid = surface.copy()
    edge = surface & ~binary_erosion(surface & ~_depth_jumps(ras.depth, q), iterations=1, border_value=0)
    share = np.ones((H, W), np.float32)
    reach = blur_reach(blur)
    if reach and background_pixels(ras.hit, q).any():
        p = cells_per_pixel(blur, q)
        share = np.minimum(kernel_sums(_hit_fraction(ras.hit, q, p), p, blur), 1.0)
        framed = np.zeros((H, W), bool)
        framed[reach:H - reach, reach:W - reach] = True
        valid = framed & hit.any(axis=(1, 3)) & (share >= MIN_SHARE)
    elif reach:
        valid &= binary_erosion(surface, structure=np.ones((2 * reach + 1,) * 2, bool), border_value=0)

    # Viewing angle per face (normal against the ray to its centroid; faces are small next to
    # their distance), averaged over each LR pixel's samples on the surface.
    nf = mesh.face_normals()
    rays = mesh.vertices.astype(np.float64)[mesh.faces].mean(1) - camera.center
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-30)
    face_cos = np.append(np.abs(np.einsum("ij,ij->i", nf, rays)), 0.0).astype(np.float32)
    cos_sum = face_cos[ras.face.reshape(-1)].reshape(H, q, W, q).sum(axis=(1, 3))   # face −1 reads the appended 0
    cos_lr = cos_sum / np.maximum(hit.sum(axis=(1, 3)), 1)
    weight = np.where(cos_lr >= np.cos(np.radians(GRAZING_DEG)), cos_lr ** WEIGHT_EXPONENT, 0.0)
    weight = np.where(edge | ~surface, weight * EDGE_WEIGHT, weight) * share
    pixels = np.flatnonzero(valid & (weight > 0))
    return pixels, weight.reshape(-1)[pixels].astype(np.float32)


def build_view_operator(mesh: TriMesh, camera: Camera, size: int, q: int,
                        image: Optional[np.ndarray] = None, blur=0.0) -> ViewOperator:
    """Sparse operator of one view for a ``size``² texture, sampled q×q per LR pixel, with a camera
    blur of ``blur`` LR pixels (0: the pixel's box alone) or a :class:`BlackmanHarris` window."""
    H, W = camera.height, camera.width
    ras, _ = rasterize_view(mesh, camera.scaled(q))     # the virtual sensor q times finer (spec §2.1)
    pixels, weight = usable_pixels(mesh, camera, ras, q, blur)
    if not is_box(blur):
        p = cells_per_pixel(blur, q)
        Ky, Kx, cells = kernel_matrices(pixels, W, p, blur)
        # The products run over the texels the view reads, numbered compactly: their accumulators
        # are then a fraction of the texture's size (a quarter faster at 2048²).
        texels, S = _used_columns(cell_matrix(mesh, ras, cells, (H * p, W * p), q // p, size))
        A = multiplied_out(SparseChain([Ky, Kx, S]), PRUNE)
        if isinstance(A, SparseChain):
            A = SparseChain(A.factors[:-1] + [_with_columns(A.factors[-1], texels, size * size)])
        else:
            A = _with_columns(A, texels, size * size)
    else:
        A = cell_matrix(mesh, ras, pixels, (H, W), q, size)
    y = None
    if image is not None:
        y = np.asarray(image, np.float32).reshape(-1, image.shape[-1])[pixels, :3]
        if not is_box(blur) and not ras.hit.all():
            y = y - off_surface(background(image, ras.hit, q), ras.hit, q, p, blur)[pixels]
    return ViewOperator(A, pixels, weight, (H, W), y)


def kernel_width(blur) -> float:
    """Photo pixels that one pixel's kernel spans along an axis."""
    if is_box(blur):
        return 1.0
    if isinstance(blur, BlackmanHarris):
        return 2.0 * blur.width
    return 1.0 + 2.0 * BLUR_SUPPORT * blur


def operator_nnz_estimate(mesh: TriMesh, cameras: List[Camera], size: int, q: int, blur=0.0,
                          visible: Optional[List[np.ndarray]] = None) -> int:
    """Upper bound on the non-zeros of all views' operators, from the mesh's footprint in each photo.

    Per face: its pixels times the entries one pixel's row can hold there, the texels under its
    kernel or the factored chain's taps, whichever is fewer (counting every pixel at the chain's
    taps asked 3-8x the operators' size). ``visible``: per camera, the faces that win the depth
    test; else every face in front of it, capped at the photo's pixels.
    """
    chain = 4 * q * q
    if not is_box(blur):
        p = cells_per_pixel(blur, q)
        chain += (p + 1) * len(blur_kernel(blur, p)[1])
    width = kernel_width(blur)
    if mesh.uv is not None:
        texels = _area(mesh.uv.astype(np.float64) * size)
    else:                        # an unwrap packs the surface at one density, into at most the whole square
        area = _area(mesh.vertices[mesh.faces])
        texels = area * (size * size / max(area.sum(), 1e-30))
    total = 0.0
    for i, camera in enumerate(cameras):
        pixels = projected_areas(mesh, camera, None if visible is None else visible[i])
        seen = pixels > 0
        side = np.sqrt(texels[seen] / pixels[seen])          # texels per photo pixel along an axis
        entries = pixels[seen] @ np.minimum(chain, (side * width + 2.0) ** 2)
        total += entries * min(1.0, camera.width * camera.height / max(pixels.sum(), 1e-30))
    return int(np.ceil(total))


def _stack(factors: list, last: bool):
    return sp.vstack(factors, format="csr", dtype=np.float32) if last else \
        sp.block_diag(factors, format="csr", dtype=np.float32)


@dataclass
class StackedOperator:
    """All views' rows in one matrix (order-invariant sums over views become one product)."""

    A: object
    weight: np.ndarray
    y: Optional[np.ndarray]

    @staticmethod
    def of(ops: List[ViewOperator]) -> "StackedOperator":
        chains = [o.A for o in ops if isinstance(o.A, SparseChain)]
        if chains:
            n = max(len(c.factors) for c in chains)
            padded = [(o.A if isinstance(o.A, SparseChain) else SparseChain([o.A])).padded(n) for o in ops]
            A = SparseChain([_stack([c.factors[k] for c in padded], k == n - 1) for k in range(n)])
        else:
            A = _stack([o.A for o in ops], True)
        w = np.concatenate([o.weight for o in ops])
        y = None if any(o.y is None for o in ops) else np.concatenate([o.y for o in ops])
        return StackedOperator(A, w, y)

    def coverage(self) -> np.ndarray:
        """ω = Σ_i A_iᵀ c_i per texel."""
        return np.asarray(adjoint(self.A, self.weight), np.float32)

    def back_project(self, eps_rel: float = 1e-6) -> np.ndarray:
        """Weighted back-projection t⁰ = Σ Aᵀ C y / ω (the blend), zero where unobserved."""
        omega = self.coverage()
        num = adjoint(self.A, self.weight[:, None] * self.y)
        eps = eps_rel * max(float(omega.max()), 1e-12)
        return (num / (omega[:, None] + eps)).astype(np.float32)


def observed_texels(omega: np.ndarray) -> np.ndarray:
    """Texels some photo constrains: coverage above 1e-3 of the median covered texel's."""
    return omega > 1e-3 * float(np.median(omega[omega > 0])) if (omega > 0).any() else omega > 0


def best_footprint(ops: List[ViewOperator]) -> np.ndarray:
    """f = max_i A_iᵀ 1: LR-pixel area per texel in the best view (1/s² at native scale s)."""
    out = np.zeros(ops[0].n_texels, np.float32)
    for o in ops:
        np.maximum(out, np.asarray(adjoint(o.A, np.ones(o.A.shape[0], np.float32))), out=out)
    return out


def render_view(mesh: TriMesh, camera: Camera, texture: np.ndarray, q: int, blur=0.0) -> np.ndarray:
    """Our own renderer (Route A): area-sample a textured mesh q×q per pixel, black background;
    ``blur`` (LR pixels, or a :class:`BlackmanHarris` window) weighs the samples by its kernel
    instead of the box alone."""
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
    return kernel_sums(out.reshape(H * q, W * q, -1), q, blur).astype(np.float32)


def _area(p: np.ndarray) -> np.ndarray:
    """(F,) areas of triangles given as (F, 3, 2) or (F, 3, 3) corners."""
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    if p.shape[-1] == 2:
        return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def projected_areas(mesh: TriMesh, camera: Camera, visible: Optional[np.ndarray] = None) -> np.ndarray:
    """Per face: its area in ``camera``'s photo, in pixels (0 where not ``visible``). Without it, the
    faces in front of the camera that turn the more common way: on a closed mesh those facing it."""
    xy, z = camera.project(mesh.vertices)
    corners = xy[mesh.faces]
    if visible is None:
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        turn = np.nan_to_num(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        ahead = (z[mesh.faces] > 0).all(axis=1)
        way = np.sign(np.sum(np.where(ahead, np.maximum(turn, 0), 0)) - np.sum(np.where(ahead, np.maximum(-turn, 0), 0)))
        visible = ahead & (np.sign(turn) == (way or 1))
    pix = _area(corners)
    return np.where(visible & np.isfinite(pix), pix, 0.0)


def face_footprints(mesh: TriMesh, camera: Camera, size: int, visible: Optional[np.ndarray] = None) -> np.ndarray:
    """Per face: photo pixels per texel of a ``size``² texture in this view (0 where not visible).

    Cheap native-scale probe (one rasterisation at the photo's resolution, unless ``visible`` gives
    the faces that win the depth test somewhere): projected triangle area over UV triangle area.
    """
    if visible is None:
        xy, z = camera.project(mesh.vertices)
        ras = rasterize(xy, z, mesh.faces, camera.height, camera.width)
        visible = np.bincount(ras.face[ras.hit], minlength=len(mesh.faces)) > 0
    pix = projected_areas(mesh, camera, visible)
    tex = _area(mesh.uv.astype(np.float64) * size)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((pix > 0) & (tex > 0), pix / tex, 0.0)
