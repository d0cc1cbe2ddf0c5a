"""The camera blur setting and its estimation from the views (hold-out prediction).

The blur is the Gaussian (sigma in photo pixels) that the image-formation operator convolves with
the pixel's box. One photo cannot tell a blurred camera from a blurred texture, but views that see
the same surface at other scales and angles can: a texture reconstructed from some views with the
right sigma predicts the others best. The estimate holds views out in turn, on a square of the
texture where many views see detail, at about two texels per photo pixel and 4×4 samples per
pixel, with a weak smoothness term only (a stronger prior absorbs blur into the texture and the
estimate reads low). Where the views share too little of one square (small views of an object
seen from around, whose kernels must stay on the surface), it solves on blobs of the texels two
views share instead, the texels their kernels read around them included (across chart borders
too), and tests narrower blurs only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Union

import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize_scalar

from ..errors import InputError
from ..types import Camera, TriMesh, View
from .formation import (MAX_BLUR, SparseChain, StackedOperator, ViewOperator, blur_reach, cell_matrix,
                        kernel_matrices, rasterize_view, texel_coords, usable_pixels)

Blur = Union[str, float]      # "auto", or sigma in LR pixels (0 = the pixel's box alone)
WINDOW = 64                   # texels per side of the square the estimate solves for, or in blobs
MU = 3e-4                     # smoothness weight relative to the mean coverage
CG_ITERATIONS = 150           # at most, per solve
CG_TOLERANCE = 2e-3           # relative residual where a solve stops
FOLDS = 4
COARSE = (0.0, 0.5, 1.0, 1.5, 2.0)   # sigmas tried first (scaled to the widest tested)
# In turn until the views share enough pixels to score: (the views share much of a square, the
# widest blur tested). Small views of a curved object share little once the kernel must stay on
# the surface, the less the wider it is.
ATTEMPTS = ((True, MAX_BLUR), (False, MAX_BLUR), (False, 1.0), (False, 0.6))
TOLERANCE = 0.015             # LR pixels: the search's tolerance in sigma
MIN_PIXELS = 200              # held-out pixels the estimate needs to score
NOISE_SAMPLES = 3             # columns of unit noise sent through each solve
SAMPLES = 4                   # per photo pixel and axis in the estimate


def parse_blur(text) -> Blur:
    """``auto``, ``box`` or ``gaussian:SIGMA`` (also a bare number) -> the ``blur`` setting."""
    if not isinstance(text, str):
        return check_blur(text)
    word = text.strip().lower()
    if word in ("auto", "box"):
        return "auto" if word == "auto" else 0.0
    number = word[len("gaussian:"):] if word.startswith("gaussian:") else word
    try:
        sigma = float(number)
    except ValueError:
        raise InputError(f"blur '{text}' is not understood; use auto, box or gaussian:SIGMA (SIGMA in photo "
                         f"pixels, 0 to {MAX_BLUR:g})") from None
    return check_blur(sigma)


def check_blur(blur) -> Blur:
    """The ``blur`` setting, checked: "auto" or a sigma in [0, MAX_BLUR] LR pixels."""
    if isinstance(blur, str):
        if blur == "auto":
            return blur
        return parse_blur(blur)
    try:
        sigma = float(blur)
    except (TypeError, ValueError):
        raise InputError(f"blur {blur!r} must be 'auto' or a sigma in photo pixels") from None
    if not (0.0 <= sigma <= MAX_BLUR):
        raise InputError(f"blur sigma {sigma:g} is out of range; choose 0 (box) to {MAX_BLUR:g} photo pixels")
    return sigma


@dataclass
class BlurEstimate:
    """The sigma used, how it was found ("given", "estimated", or why it could not be) and the
    hold-out errors of the sigmas tried (relative to the best)."""

    sigma: float
    how: str
    tried: List[tuple] = field(default_factory=list)


def _cells(sigma: float) -> int:
    """Cells per photo pixel and axis for ``sigma``: each sample its own while the kernel is narrow,
    half as many from 1 px on (where the kernel is long and the difference small)."""
    return SAMPLES if sigma < 1.0 else SAMPLES // 2


def _levels(widest: float):
    """Each cell size with the widest sigma it serves, up to ``widest``."""
    return ((SAMPLES, min(widest, 1.0)),) + (((SAMPLES // 2, widest),) if widest >= 1.0 else ())


@dataclass
class _Probe:
    """One view's pixels the estimate uses: per cell size, the cells of the widest blur it serves
    and their texel taps."""

    pixels: np.ndarray
    width: int
    cells: dict                # cells per pixel -> (cell indices, cells × unknown texels CSR)
    y: np.ndarray
    c: np.ndarray

    def operator(self, sigma: float):
        p = _cells(sigma)
        known, S = self.cells[p]
        Ky, Kx, cells = kernel_matrices(self.pixels, self.width, p, sigma)
        at = np.searchsorted(known, cells)
        Kx = sp.csr_matrix((Kx.data, at[Kx.indices], Kx.indptr), shape=(Kx.shape[0], len(known)))
        return Ky, Kx, S


def _crop(camera: Camera, x0: int, y0: int, x1: int, y1: int) -> Camera:
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(K, camera.world_from_camera, x1 - x0, y1 - y0)


def _cell_taps(mesh, ras, pixels, grid, p: int, sigma: float, size: int, region: np.ndarray):
    """(cells of ``pixels``' kernels at ``sigma``, their texel taps as CSR over the ``size``²
    texture, the pixels whose kernel reads only texels of ``region``)."""
    H, W = grid
    Ky, Kx, cells = kernel_matrices(pixels, W, p, sigma)
    S = cell_matrix(mesh, ras, cells, (H * p, W * p), SAMPLES // p, size)
    outside = (S @ (~region.reshape(-1)).astype(np.float32)) > 0
    return cells, S, (Ky @ (Kx @ outside.astype(np.float32))) == 0


def _raster(mesh: TriMesh, view: View, faces: np.ndarray):
    """(view cropped to where ``faces`` project, its SAMPLES× raster, the crop's corner) or None."""
    cam = view.camera
    xy, z = cam.project(mesh.vertices[np.unique(mesh.faces[faces])])
    xy = xy[z > 0]
    if len(xy) == 0:
        return None
    margin = blur_reach(MAX_BLUR) + 2
    lo = np.maximum(np.floor(xy.min(0)) - margin, 0).astype(int)
    hi = np.minimum(np.ceil(xy.max(0)) + margin + 1, [cam.width, cam.height]).astype(int)
    if np.any(hi - lo < 3):
        return None
    crop = _crop(cam, lo[0], lo[1], hi[0], hi[1])
    return crop, rasterize_view(mesh, crop.scaled(SAMPLES))[0], lo


def _probe(mesh: TriMesh, view: View, raster, size: int, region: np.ndarray, widest: float,
           strict: bool) -> Optional[_Probe]:
    """The view's pixels whose ``widest`` kernel stays on the surface and reads only texels of the
    region (``strict``), or whose box reads some: their kernels then read texels around it, across
    chart borders too, and those are solved for as well."""
    crop, ras, (x0, y0) = raster
    pixels, c = usable_pixels(mesh, crop, ras, SAMPLES, widest)
    grid = (crop.height, crop.width)
    if strict:
        keep = np.ones(len(pixels), bool)
        for p, sigma in _levels(widest):
            keep &= _cell_taps(mesh, ras, pixels, grid, p, sigma, size, region)[2]
    else:
        box = cell_matrix(mesh, ras, pixels, grid, SAMPLES, size).tocoo()
        keep = np.bincount(box.row[region.reshape(-1)[box.col]], minlength=len(pixels)) > 0
    if not keep.any():
        return None
    pixels, c = pixels[keep], c[keep]
    cells = {p: _cell_taps(mesh, ras, pixels, grid, p, sigma, size, region)[:2] for p, sigma in _levels(widest)}
    image = np.asarray(view.image[y0:y0 + crop.height, x0:x0 + crop.width, :3], np.float32)
    return _Probe(pixels, crop.width, cells, image.reshape(-1, 3)[pixels], c)


def _unknowns(probes: List[_Probe], size: int) -> sp.csr_matrix:
    """Restrict the probes' taps to the texels any of them reads (in place), and return GᵀG for
    forward differences between those texels' grid neighbours."""
    texels = np.unique(np.concatenate([S.indices for p in probes for _, S in p.cells.values()]))
    for p in probes:
        for level, (cells, S) in p.cells.items():
            p.cells[level] = (cells, sp.csr_matrix((S.data, np.searchsorted(texels, S.indices), S.indptr),
                                                   shape=(S.shape[0], len(texels))))
    pairs = []
    for step, ok in ((1, texels % size < size - 1), (size, texels < size * (size - 1))):
        at = np.searchsorted(texels, texels + step).clip(max=len(texels) - 1)
        both = ok & (texels[at] == texels + step)
        pairs.append((np.flatnonzero(both), at[both]))
    a, b = (np.concatenate(x) for x in zip(*pairs))
    m = len(a)
    G = sp.csr_matrix((np.r_[-np.ones(m), np.ones(m)].astype(np.float32), (np.r_[np.arange(m), np.arange(m)], np.r_[a, b])),
                      shape=(m, len(texels)))
    return (G.T @ G).tocsr()


def _score(size: int, detail: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Per texel of the ``size``² texture: detail times the views that see it (``detail`` and
    ``seen`` are given on a coarser square grid), 0 where fewer than two do."""
    g = detail.shape[0]
    cell = np.minimum((np.arange(size) + 0.5) * g / size, g - 1).astype(int)
    return (detail * np.minimum(seen, 8) * (seen >= 2))[np.ix_(cell, cell)]


def _window(score: np.ndarray) -> np.ndarray:
    """The WINDOW² square (a texel mask) where the views see the most detail."""
    from scipy.ndimage import uniform_filter

    size = score.shape[0]
    n = min(WINDOW, size)
    cy, cx = np.unravel_index(int(np.argmax(uniform_filter(score, n, mode="constant"))), score.shape)
    y0, x0 = (int(np.clip(c - n // 2, 0, size - n)) for c in (cy, cx))
    region = np.zeros_like(score, bool)
    region[y0:y0 + n, x0:x0 + n] = True
    return region


def _blobs(score: np.ndarray) -> np.ndarray:
    """The WINDOW² texels (a mask, in blobs anywhere) where the views see the most detail: where
    views overlap little (small views of an object seen from around), what two views share is
    strips across charts, which no square holds."""
    from scipy.ndimage import uniform_filter

    score = uniform_filter(score, WINDOW // 8, mode="constant")
    budget = min(WINDOW * WINDOW, int((score > 0).sum()))
    if budget == 0:
        return np.zeros_like(score, bool)
    return score >= np.partition(score.reshape(-1), -budget)[-budget]


def _faces_in(mesh: TriMesh, size: int, region: np.ndarray) -> np.ndarray:
    """Faces whose texel bounding box holds a texel of ``region`` (a summed-area table)."""
    x, y = texel_coords(mesh.uv, size)
    table = np.pad(region.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    x0, x1 = (np.clip(np.floor(f(1)), 0, size - 1).astype(int) for f in (x.min, x.max))
    y0, y1 = (np.clip(np.floor(f(1)), 0, size - 1).astype(int) for f in (y.min, y.max))
    x1, y1 = x1 + 1, y1 + 1
    return np.flatnonzero(table[y1, x1] - table[y0, x1] - table[y1, x0] + table[y0, x0] > 0)


class _Stack:
    """Some views' operators stacked (one product per factor), with the transposes made once."""

    def __init__(self, probes: List[_Probe], chains: List[SparseChain]):
        st = StackedOperator.of([ViewOperator(a, p.pixels, p.c, (0, 0)) for p, a in zip(probes, chains)])
        self.A, self.At, self.c = st.A, st.A.T, st.weight[:, None]

    def forward(self, t):
        return self.A @ t

    def adjoint(self, r):
        return self.At @ r


class _Folds:
    """Hold-out prediction error of a sigma: reconstruct from the other views, predict the held-out."""

    def __init__(self, probes: List[_Probe], laplacian: sp.csr_matrix, widest: float):
        self.probes, self.laplacian = probes, laplacian
        n = len(probes)
        self.folds = [list(range(k, n, min(FOLDS, n))) for k in range(min(FOLDS, n))]
        self.solved = [dict() for _ in self.folds]     # per fold: sigma -> reconstruction
        # Unit noise goes through the same solves: see ``error``.
        rng = np.random.default_rng(0)
        self.data = [np.concatenate([p.y, rng.standard_normal((len(p.y), NOISE_SAMPLES), np.float32)], 1)
                     for p in probes]
        # The held-out pixels scored are the same for every sigma (else the error jumps as they change):
        # those whose widest kernel reads only texels the other views cover well.
        chains = [SparseChain(p.operator(widest)) for p in probes]
        self.good = []
        for held in self.folds:
            train = _Stack([probes[i] for i in range(n) if i not in held],
                           [chains[i] for i in range(n) if i not in held])
            cover = train.adjoint(train.c)[:, 0]
            known = (cover > 0.3 * np.median(cover[cover > 0])).astype(np.float32)
            held_op = _Stack([probes[h] for h in held], [chains[h] for h in held])
            self.good.append(held_op.forward(known[:, None])[:, 0] > 0.999)
        self.scored = sum(int(g.sum()) for g in self.good)

    def _solve(self, op: _Stack, data: np.ndarray, mu: float, x: np.ndarray) -> np.ndarray:
        """Jacobi-preconditioned CG on (AᵀCA + μ GᵀG) t = AᵀC y (each column), warm-started at ``x``."""
        def H(v):
            return op.adjoint(op.c * op.forward(v)) + mu * (self.laplacian @ v)
        b = op.adjoint(op.c * data)
        m_inv = 1.0 / (op.adjoint(op.c) + mu * self.laplacian.diagonal()[:, None] + 1e-12)
        r = b - H(x)
        z = m_inv * r
        d = z
        rz = (r * z).sum(0)
        stop = CG_TOLERANCE * np.linalg.norm(b, axis=0)
        for _ in range(CG_ITERATIONS):
            if np.all(np.linalg.norm(r, axis=0) <= stop):     # every column: data and noise differ in scale
                break
            Hd = H(d)
            alpha = rz / np.maximum((d * Hd).sum(0), 1e-30)
            x = x + alpha * d
            r = r - alpha * Hd
            z = m_inv * r
            rz_new = (r * z).sum(0)
            d = z + rz_new / np.maximum(rz, 1e-30) * d
            rz = rz_new
        return x

    def error(self, sigma: float) -> float:
        """The held-out prediction error over what noise alone would leave: the error is the
        texture's misfit plus the photos' noise σn² times (1 + u), u being what the reconstruction
        carries of the others' noise into the prediction; u shrinks as sigma grows (a wider kernel
        averages it away), which alone pulls the estimate up on smooth textures. Unit noise sent
        through the same solve measures u; the misfit vanishing at the true sigma, that sigma
        minimises error / (1 + u) whatever σn."""
        chains = [SparseChain(p.operator(sigma)) for p in self.probes]
        everything = _Stack(self.probes, chains)
        omega = everything.adjoint(everything.c)[:, 0]
        mu = MU * float(omega[omega > 0].mean())
        err = weight = noise = 0.0
        for k, held in enumerate(self.folds):
            train = [i for i in range(len(chains)) if i not in held]
            op = _Stack([self.probes[i] for i in train], [chains[i] for i in train])
            # Warm-started at the nearest sigma solved so far, and solved to a tolerance, so that the
            # error does not depend on the order in which sigmas are tried.
            near = min(self.solved[k], key=lambda s: abs(s - sigma), default=None)
            x0 = np.zeros((self.laplacian.shape[0], 3 + NOISE_SAMPLES), np.float32) if near is None else self.solved[k][near]
            t = self._solve(op, np.concatenate([self.data[i] for i in train]), mu, x0)
            self.solved[k][sigma] = t
            held_op = _Stack([self.probes[h] for h in held], [chains[h] for h in held])
            good = self.good[k]
            predicted = held_op.forward(t)[good]
            r = predicted[:, :3] - np.concatenate([self.probes[h].y for h in held])[good]
            c = held_op.c[good]
            err += float((c * r * r).sum())
            noise += 3 / NOISE_SAMPLES * float((c * predicted[:, 3:] ** 2).sum())
            weight += 3 * float(c.sum())
        return err / (weight + noise)


def estimate_blur(mesh: TriMesh, views: List[View], size: int, detail: np.ndarray, seen: np.ndarray,
                  progress=None) -> BlurEstimate:
    """Estimate the camera blur on part of the ``size``² texture (about two texels per photo
    pixel); ``detail`` and ``seen`` (per texel of a coarser square grid: contrast, and how many
    views see it) choose the part."""
    if len(views) < 2:
        return BlurEstimate(0.0, "box: one view cannot tell camera blur from texture blur")
    score = _score(size, detail, seen)
    for i, (shared, widest) in enumerate(ATTEMPTS):
        if i == 0 or shared != ATTEMPTS[i - 1][0]:
            region = (_window if shared else _blobs)(score)
            faces = _faces_in(mesh, size, region)
            rasters = []
            for k, v in enumerate(views):
                if progress is not None:
                    progress(0.2 * k / len(views), f"estimating the camera blur: view {k + 1}/{len(views)}")
                rasters.append(_raster(mesh, v, faces))
        probes = [p for p in (_probe(mesh, v, r, size, region, widest, shared) for v, r in zip(views, rasters)
                              if r is not None) if p is not None]
        if len(probes) < 2:
            continue
        folds = _Folds(probes, _unknowns(probes, size), widest)
        if folds.scored >= MIN_PIXELS:
            break
    else:
        return BlurEstimate(0.0, "box: too few views see the same detail to estimate the blur")
    coarse = [widest * s / MAX_BLUR for s in COARSE]
    tried = {}

    def error(sigma):
        sigma = round(float(sigma), 4)
        if sigma not in tried:
            if progress is not None:
                progress(0.2 + 0.8 * min(len(tried) / 12, 1.0), f"estimating the camera blur: sigma {sigma:.2f}")
            tried[sigma] = folds.error(sigma)
        return tried[sigma]

    k = int(np.argmin([error(s) for s in coarse]))
    # Brent's parabolic steps inside the coarse bracket (the error is smooth in sigma).
    minimize_scalar(error, bounds=(coarse[max(k - 1, 0)], coarse[min(k + 1, len(coarse) - 1)]), method="bounded",
                    options={"xatol": TOLERANCE})
    best = min(tried, key=tried.get)
    lowest = tried[best]
    how = "estimated" if widest == MAX_BLUR else f"estimated up to {widest:g} px: the views share too little to test wider"
    return BlurEstimate(float(best), how, sorted((s, e / lowest) for s, e in tried.items()))
