"""A plain TV texture-SR reference for the bench, built apart from core/texture's operator.

Each photo pixel is the integral of the texture over its footprint: the pixel is supersampled
SUB×SUB through the true camera (the z-buffer is the project's rasteriser; barycentric UVs,
bilinear texel weights with clamped borders and the pixel filter are all assembled here), the
sub-samples are weighted by the true pixel filter (box, box ⊛ Gaussian, or Cycles' Blackman-Harris),
and the rows are one explicit scipy CSR matrix A. The texture minimises ½‖A t − y‖² + λ TV(t)
(vectorial TV between grid neighbours that both carry data) by iteratively reweighted least
squares with conjugate gradients in numpy/scipy: no step size to tune, no shared code with the
product's primal-dual solver. (A preconditioned primal-dual solver needed 2500 iterations here
to come within 0.1 dB of convergence; IRLS gets there in a few hundred CG steps.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr

from hifi3d.core.texture.raster import rasterize

SUB = 4   # sub-samples per pixel and axis


def window_weights(kind: str, sub: int = SUB):
    """(sub-sample offsets from the pixel's first own sub-sample, weights) of a separable pixel window.

    ``kind``: "box", "gaussian:SIGMA" (box ⊛ Gaussian, SIGMA in pixels) or "blackman-harris:WIDTH"
    (Cycles' pixel filter of filter width WIDTH, sampled separably: Cycles doubles the width for this
    window, intern/cycles/scene/film.cpp ``filter_table``, so it spans ±WIDTH pixels)."""
    name, _, arg = kind.partition(":")
    reach = {"box": 0.5, "gaussian": 0.5 + 3.0 * float(arg or 0), "blackman-harris": float(arg or 1.5)}[name]
    n = int(np.ceil(reach * sub))
    k = np.arange(-n, sub + n)
    x = (k + 0.5) / sub - 0.5                    # sub-sample centre, pixels from the pixel centre
    if name == "box":
        w = ((x > -0.5) & (x < 0.5)).astype(np.float64)
    elif name == "gaussian":
        s = float(arg)
        w = ndtr((x + 0.5) / s) - ndtr((x - 0.5) / s) if s > 0 else ((x > -0.5) & (x < 0.5)).astype(np.float64)
    else:
        width = 2.0 * float(arg or 1.5)
        z = 2 * np.pi * (x / width + 0.5)
        w = 0.35875 - 0.48829 * np.cos(z) + 0.14128 * np.cos(2 * z) - 0.01168 * np.cos(3 * z)
        w = np.where(np.abs(x) < width / 2, w, 0.0)
    keep = w > 0
    return k[keep], w[keep] / w[keep].sum()


def lens_taps(sigma: float):
    """(pixel offsets, weights) of the Gaussian lens blur as scipy.ndimage.gaussian_filter applies it
    to a photo (bench/texture_conditions.lens_blur_jpeg): sampled at whole pixels, cut at 4 sigma."""
    r = int(4.0 * sigma + 0.5)
    j = np.arange(-r, r + 1)
    g = np.exp(-0.5 * (j / sigma) ** 2)
    return j, g / g.sum()


def filter_weights(kind: str, sub: int = SUB):
    """(sub-sample offsets, weights) of a photo pixel's filter: a window (see :func:`window_weights`),
    optionally followed by a lens blur applied to the rendered photo, "WINDOW+lens:SIGMA" (pixels):
    the window's taps shifted by whole pixels and weighted by the lens taps, so the kernel is the
    window convolved with the photo's blur, exactly as the photo was made."""
    window, _, lens = kind.partition("+")
    k, w = window_weights(window, sub)
    if not lens:
        return k, w
    name, _, arg = lens.partition(":")
    if name != "lens" or float(arg or 0) <= 0:
        raise ValueError(f"unknown lens blur {lens!r} in pixel filter {kind!r}; use WINDOW+lens:SIGMA, SIGMA > 0")
    j, g = lens_taps(float(arg))
    offsets = (k[None, :] + sub * j[:, None]).reshape(-1)
    weights = (g[:, None] * w[None, :]).reshape(-1)
    out = np.unique(offsets)
    return out, np.bincount(np.searchsorted(out, offsets), weights)


def view_matrix(mesh, camera, size: int, kind: str = "box", silhouettes: bool = False):
    """(A, pixel indices) of one view for a ``size``² texture: rows are pixels whose filter support
    lies on the surface (``silhouettes``: also pixels partly on the black background, which an
    exact model of a black world may keep)."""
    H, W = camera.height, camera.width
    cam = camera.scaled(SUB)
    xy, z = cam.project(mesh.vertices)
    ras = rasterize(xy, z, mesh.faces, cam.height, cam.width)
    face = ras.face.reshape(-1)
    hit = face >= 0
    uv = np.einsum("ij,ijk->ik", ras.bary.reshape(-1, 3)[hit].astype(np.float64), mesh.uv[face[hit]])
    tx, ty = uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5
    x0, y0 = np.floor(tx), np.floor(ty)
    fx, fy = tx - x0, ty - y0
    rows, cols, vals = [], [], []
    sample = np.flatnonzero(hit)
    for dy, dx, w in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
        ix = np.clip(x0 + dx, 0, size - 1).astype(np.int64)
        iy = np.clip(y0 + dy, 0, size - 1).astype(np.int64)
        rows.append(sample), cols.append(iy * size + ix), vals.append(w)
    S = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(face.size, size * size))
    # Pixel filter: pixel (py, px) reads sub-sample (SUB·py + ky, SUB·px + kx) with weight w_y w_x.
    k, w = filter_weights(kind)
    py, px = np.divmod(np.arange(H * W), W)
    ky, kx = np.meshgrid(k, k, indexing="ij")
    wk = np.outer(w, w).reshape(-1)
    sy = SUB * py[:, None] + ky.reshape(-1)
    sx = SUB * px[:, None] + kx.reshape(-1)
    inside = (sy >= 0) & (sy < cam.height) & (sx >= 0) & (sx < cam.width)
    flat = np.where(inside, sy * cam.width + sx, 0)
    on_surface = inside & hit[flat]
    use = on_surface.any(1) if silhouettes else on_surface.all(1)
    pixels = np.flatnonzero(use)
    r = np.repeat(np.arange(len(pixels)), on_surface.shape[1]).reshape(len(pixels), -1)
    m = on_surface[pixels]
    Kmat = sp.csr_matrix((np.broadcast_to(wk, m.shape)[m], (r[m], flat[pixels][m])),
                         shape=(len(pixels), face.size))
    return (Kmat @ S).tocsr().astype(np.float32), pixels


@dataclass
class Reference:
    """The stacked views' A (rows: used pixels), their colours y, and which texels carry data."""

    A: sp.csr_matrix
    y: np.ndarray
    size: int

    @property
    def coverage(self) -> np.ndarray:
        return np.asarray(self.A.sum(0)).reshape(self.size, self.size)

    @property
    def observed(self) -> np.ndarray:
        """Texels with coverage above 1e-3 of the median covered texel's."""
        c = self.coverage
        return c > 1e-3 * np.median(c[c > 0])


def build(mesh, views, size: int, kind: str = "box", silhouettes: bool = False) -> Reference:
    mats, ys = [], []
    for v in views:
        A, pixels = view_matrix(mesh, v.camera, size, kind, silhouettes)
        mats.append(A)
        ys.append(np.asarray(v.image, np.float32)[..., :3].reshape(-1, 3)[pixels])
    return Reference(sp.vstack(mats, format="csr"), np.concatenate(ys), size)


def solve(ref: Reference, lam: float, outer: int = 15, inner: int = 40, eps: float = 1e-3):
    """argmin_t ½‖A t − y‖² + λ·mean(coverage) Σ_p sqrt(‖∇t_p‖² + ε²) by iteratively reweighted
    least squares: each step solves (AᵀA + λ ∇ᵀW∇) t = Aᵀy by Jacobi-preconditioned conjugate
    gradients, W = 1 / sqrt(‖∇t‖² + ε²) from the last step (vectorial over RGB and both axes).

    ``lam`` is relative to the mean coverage of observed texels, so one value serves any view count.
    Returns (texture (R, R, 3) clipped to [0, 1], CG iterations run)."""
    R = ref.size
    cover = ref.coverage
    data = cover > 0
    lam_abs = lam * float(cover[ref.observed].mean())
    # TV between horizontal / vertical grid neighbours that both carry data.
    right = np.zeros((R, R), bool)
    right[:, :-1] = data[:, :-1] & data[:, 1:]
    down = np.zeros((R, R), bool)
    down[:-1] = data[:-1] & data[1:]
    mr, md = right[..., None].astype(np.float32), down[..., None].astype(np.float32)
    A, At = ref.A, ref.A.T.tocsr()
    diag_data = np.asarray(A.multiply(A).sum(0)).reshape(R, R, 1)
    keep = data[..., None]

    def grad(t):   # t: (R, R, 3)
        gx = np.zeros_like(t)
        gy = np.zeros_like(t)
        gx[:, :-1] = t[:, 1:] - t[:, :-1]
        gy[:-1] = t[1:] - t[:-1]
        return gx * mr, gy * md

    def grad_adjoint(px, py):
        px, py = px * mr, py * md
        out = np.zeros_like(px)
        out[:, 1:] += px[:, :-1]
        out[:, :-1] -= px[:, :-1]
        out[1:] += py[:-1]
        out[:-1] -= py[:-1]
        return out

    rhs = (At @ ref.y).reshape(R, R, 3)
    t = np.where(keep, rhs / np.maximum(cover, 1e-12)[..., None], 0).astype(np.float32)
    total = 0
    for _ in range(outer):
        gx, gy = grad(t)
        w = lam_abs / np.sqrt((gx * gx + gy * gy).sum(-1, keepdims=True) + eps * eps)

        def H(v):
            gx, gy = grad(v)
            return (At @ (A @ v.reshape(-1, 3))).reshape(R, R, 3) + grad_adjoint(w * gx, w * gy)

        # Jacobi: diag(AᵀA) + diag(∇ᵀW∇) (a texel's own differences and those that end on it).
        wr, wd = w * mr, w * md
        diag = diag_data + wr + wd
        diag[:, 1:] += wr[:, :-1]
        diag[1:] += wd[:-1]
        m_inv = np.where(keep, 1.0 / np.maximum(diag, 1e-12), 0).astype(np.float32)
        r = np.where(keep, rhs - H(t), 0)
        z = m_inv * r
        p = z.copy()
        rz = (r * z).sum((0, 1))
        for _ in range(inner):
            Hp = H(p)
            alpha = rz / np.maximum((p * Hp).sum((0, 1)), 1e-30)
            t = t + alpha * p
            r = r - alpha * Hp
            z = m_inv * r
            rz_new = (r * z).sum((0, 1))
            p = z + (rz_new / np.maximum(rz, 1e-30)) * p
            rz = rz_new
            total += 1
    return np.clip(t, 0, 1).astype(np.float32), total
