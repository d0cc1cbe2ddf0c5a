"""The camera blur setting and its estimation from the views (hold-out prediction).

The blur is the Gaussian (sigma in photo pixels) that the image-formation operator convolves with
the pixel's box, or, given, the Blackman-Harris window Cycles renders with by default. One photo cannot tell a blurred camera from a blurred texture, but views that see
the same surface at other scales and angles can: a texture reconstructed from some views with the
right sigma predicts the others best. The estimate holds views out in turn, on a window of the
texture where many views see detail, at about two texels per photo pixel and 4×4 samples per
pixel, with a weak smoothness term only (a stronger prior absorbs blur into the texture: at 1 % of
the coverage a first version read 0.15 px for 0.3 and 1.15 for 1.5, at 0.03 % 0.30 and 1.45).
Where the views share too few pixels there (small views of an object seen from around), it solves
on windows two and four times as wide; pixels whose kernel reaches off the object count, with the
photo's background on the data side (see formation). Where no background shows beside the object,
kernels must stay on the surface, and the last window tests blurs up to NARROW_BLUR only.
On generated relief patches at x4 (8 views, 8-bit-like noise, 49 cases of 0 to 2 px) it was within
0.1 px in 46; smooth fbm noise textures read up to 0.24 px for an unblurred camera. Cycles' default
pixel filter (a Blackman-Harris window, about as wide as box ⊛ Gaussian 0.3) is tried too and kept
when it predicts better: on such patches seen through that window it won in 2 of 4, and lost (to
Gaussian 0.22-0.29) in the others; through box ⊛ Gaussian 0 / 0.3 / 0.5 it lost in all 4.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Union

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..types import Camera, TriMesh, View
from .formation import (MAX_BLUR, MAX_WINDOW, BlackmanHarris, SparseChain, StackedOperator, ViewOperator, background,
                        blur_reach, cell_matrix, kernel_matrices, multiplied_out, off_surface, rasterize_view,
                        texel_coords, usable_pixels)

Blur = Union[str, float, BlackmanHarris]   # "auto", sigma in LR pixels (0 = the pixel's box alone), or a window
FORMS = ("auto, box or gaussian:SIGMA (SIGMA in photo pixels, 0 to {:g}), or blackman-harris:WIDTH (Cycles' "
         "filter width in photo pixels, above 0 up to {:g}; Cycles renders with 1.5)").format(MAX_BLUR, MAX_WINDOW)
WINDOW = 64                   # texels per side of the window the estimate solves for
# (texels per side of the window, the widest sigma tested) in turn, until enough held-out pixels score.
# Small views of a sphere (49² pixels, x4, 8 Cycles views, lens blur 1 px + JPEG 85, spread of
# Gaussian 1.04) score too few on the first; on the second or third they read 0.97 and 1.13. Where
# the photos show no background beside the object, only kernels that stay on the surface count,
# and the last tests narrow ones.
NARROW_BLUR = 0.6
ATTEMPTS = ((WINDOW, MAX_BLUR), (2 * WINDOW, MAX_BLUR), (4 * WINDOW, MAX_BLUR), (4 * WINDOW, NARROW_BLUR))
MU = 3e-4                     # smoothness weight relative to the mean coverage
CG_ITERATIONS = 150           # at most, per solve
CG_TOLERANCE = 2e-3           # relative residual where a solve stops
FOLDS = 4
COARSE = (0.0, 0.5, 1.0, 1.5, 2.0)
TOLERANCE = 0.03              # LR pixels: the search stops when its bracket is this narrow
MIN_PIXELS = 200              # held-out pixels the estimate needs to score
NOISE_SAMPLES = 3             # columns of unit noise sent through each solve
SAMPLES = 4                   # per photo pixel and axis in the estimate
CYCLES_FILTER = BlackmanHarris(1.5)   # Cycles' default pixel filter, tried besides the Gaussians


def parse_blur(text) -> Blur:
    """``auto``, ``box``, ``gaussian:SIGMA`` (also a bare number) or ``blackman-harris:WIDTH`` -> the
    ``blur`` setting."""
    if not isinstance(text, str):
        return check_blur(text)
    word = text.strip().lower()
    if word in ("auto", "box"):
        return "auto" if word == "auto" else 0.0
    window = word.startswith("blackman-harris:")
    number = word.partition(":")[2] if window or word.startswith("gaussian:") else word
    try:
        value = float(number)
    except ValueError:
        raise InputError(f"blur '{text}' is not understood; use {FORMS}") from None
    return check_blur(BlackmanHarris(value) if window else value)


def check_blur(blur) -> Blur:
    """The ``blur`` setting, checked: "auto", a sigma in [0, MAX_BLUR] LR pixels, or a Blackman-Harris
    window of width in (0, MAX_WINDOW]."""
    if isinstance(blur, str):
        if blur == "auto":
            return blur
        return parse_blur(blur)
    if isinstance(blur, BlackmanHarris):
        if not (0.0 < blur.width <= MAX_WINDOW):        # also NaN
            raise InputError(f"blur blackman-harris width {blur.width:g} is out of range; choose above 0 up to "
                             f"{MAX_WINDOW:g} photo pixels (Cycles renders with 1.5)")
        return blur
    try:
        sigma = float(blur)
    except (TypeError, ValueError):
        raise InputError(f"blur {blur!r} must be 'auto' or a sigma in photo pixels") from None
    if not (0.0 <= sigma <= MAX_BLUR):       # also NaN
        raise InputError(f"blur sigma {sigma:g} is out of range; choose 0 (box) to {MAX_BLUR:g} photo pixels")
    return sigma


def describe_blur(blur) -> str:
    """The camera kernel in words, for reports."""
    if isinstance(blur, BlackmanHarris):
        return f"Blackman-Harris window of filter width {blur.width:.2f} px"
    return f"Gaussian sigma {blur:.2f} px over the pixel's box" if blur > 0 else "the pixel's box"


def blur_sigma(blur) -> float:
    """The Gaussian sigma of the camera kernel (for a window: of the box ⊛ Gaussian as wide)."""
    return blur.sigma if isinstance(blur, BlackmanHarris) else float(blur)


def blur_setting(blur) -> str:
    """The camera kernel as the setting that gives it (``box``, ``gaussian:SIGMA``, ``blackman-harris:WIDTH``)."""
    if isinstance(blur, BlackmanHarris):
        return str(blur)
    return f"gaussian:{blur:.3g}" if blur > 0 else "box"


@dataclass
class BlurEstimate:
    """The blur used (a sigma, or a window given), how it was found ("given", "estimated", or why it
    could not be) and the hold-out errors of the sigmas tried (relative to the best)."""

    sigma: Union[float, BlackmanHarris]
    how: str
    tried: List[tuple] = field(default_factory=list)


def _cells(blur) -> int:
    """Cells per photo pixel and axis for ``blur``: each sample its own while the kernel is narrow,
    half as many from 1 px on (where the kernel is long and the difference small)."""
    return SAMPLES if blur_sigma(blur) < 1.0 else SAMPLES // 2


# Each cell size with the widest sigma it serves.
_LEVELS = ((SAMPLES, 1.0), (SAMPLES // 2, MAX_BLUR))


@dataclass
class _Probe:
    """One view's pixels inside the window: per cell size, the cells of the widest blur it serves
    and their texel taps; the radiance behind the surface, for kernels that reach off it."""

    pixels: np.ndarray
    width: int
    cells: dict                # cells per pixel -> (cell indices, cells × window texels CSR)
    y: np.ndarray
    c: np.ndarray
    hit: np.ndarray            # the crop's samples on the surface (SAMPLES per pixel and axis)
    behind: np.ndarray         # (crop H, W, 3) background radiance

    def data(self, blur) -> np.ndarray:
        """The photo less what the background adds through the kernel of ``blur``."""
        if self.hit.all():
            return self.y
        return self.y - off_surface(self.behind, self.hit, SAMPLES, _cells(blur), blur)[self.pixels]

    def operator(self, blur):
        p = _cells(blur)
        known, S = self.cells[p]
        Ky, Kx, cells = kernel_matrices(self.pixels, self.width, p, blur)
        at = np.searchsorted(known, cells)
        Kx = sp.csr_matrix((Kx.data, at[Kx.indices], Kx.indptr), shape=(Kx.shape[0], len(known)))
        return Ky, Kx, S


def _crop(camera: Camera, x0: int, y0: int, x1: int, y1: int) -> Camera:
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(K, camera.world_from_camera, x1 - x0, y1 - y0)


def _window_cells(mesh, ras, pixels, grid, p: int, sigma: float, size: int, window):
    """(cells, their taps inside the window as CSR, pixels whose kernel reads only window texels)."""
    x0, y0, n = window
    H, W = grid
    Ky, Kx, cells = kernel_matrices(pixels, W, p, sigma)
    S = cell_matrix(mesh, ras, cells, (H * p, W * p), SAMPLES // p, size).tocoo()
    tx, ty = S.col % size - x0, S.col // size - y0
    inside = (tx >= 0) & (tx < n) & (ty >= 0) & (ty < n)
    outside = np.bincount(S.row[~inside], minlength=len(cells)) > 0
    keep = (Ky @ (Kx @ outside.astype(np.float32))) == 0
    S = sp.csr_matrix((S.data[inside], (S.row[inside], ty[inside] * n + tx[inside])), shape=(len(cells), n * n),
                      dtype=np.float32)
    return cells, S, keep


def _probe(mesh: TriMesh, view: View, size: int, window, faces: np.ndarray, widest: float) -> Optional[_Probe]:
    """The view cropped to where the window's faces project, its pixels whose kernel of the
    ``widest`` sigma tested reads only window texels, on the surface or the background
    (:func:`~.formation.usable_pixels`)."""
    cam = view.camera
    xy, z = cam.project(mesh.vertices[np.unique(mesh.faces[faces])])
    xy = xy[z > 0]
    if len(xy) == 0:
        return None
    margin = blur_reach(MAX_BLUR) + 2
    lo = np.maximum(np.floor(xy.min(0)) - margin, 0).astype(int)
    hi = np.minimum(np.ceil(xy.max(0)) + margin + 1, [cam.width, cam.height]).astype(int)
    if np.any(hi - lo < 2 * margin + 1):
        return None
    crop = _crop(cam, lo[0], lo[1], hi[0], hi[1])
    ras, _ = rasterize_view(mesh, crop.scaled(SAMPLES))
    pixels, c = usable_pixels(mesh, crop, ras, SAMPLES, widest)
    grid = (crop.height, crop.width)
    levels = [(p, min(sigma, widest)) for p, sigma in _LEVELS]
    # A cell with a tap outside the window reads texels not solved for.
    found = {p: _window_cells(mesh, ras, pixels, grid, p, sigma, size, window) for p, sigma in levels}
    keep = np.logical_and.reduce([k for _, _, k in found.values()])
    if not keep.any():
        return None
    pixels, c = pixels[keep], c[keep]
    cells = {}
    for p, sigma in levels:     # the kept pixels' cells are among those found: their rows, not a second build
        every, S, _ = found[p]
        used = kernel_matrices(pixels, crop.width, p, sigma)[2]
        cells[p] = (used, S[np.searchsorted(every, used)])
    image = np.asarray(view.image[lo[1]:hi[1], lo[0]:hi[0], :3], np.float32)
    return _Probe(pixels, crop.width, cells, image.reshape(-1, 3)[pixels], c, ras.hit,
                  background(image, ras.hit, SAMPLES))


def _window(mesh: TriMesh, size: int, detail: np.ndarray, seen: np.ndarray, side: int):
    """(x0, y0, n): the top-left texel and side of the n² square (n = ``side`` at most, in the
    ``size``² texture) where the views see the most detail: ``detail`` and ``seen`` (views per
    texel) are given on a coarser square grid."""
    from scipy.ndimage import uniform_filter

    n = min(side, size)
    g = detail.shape[0]
    w = max(1, int(round(n * g / size)))
    score = uniform_filter(detail * np.minimum(seen, 8) * (seen >= 2), w, mode="constant")
    cy, cx = np.unravel_index(int(np.argmax(score)), score.shape)
    half = n / 2
    x0 = int(np.clip(round((cx + 0.5) * size / g - half), 0, size - n))
    y0 = int(np.clip(round((cy + 0.5) * size / g - half), 0, size - n))
    return x0, y0, n


def _faces_in(mesh: TriMesh, size: int, window) -> np.ndarray:
    x, y = texel_coords(mesh.uv, size)
    x0, y0, n = window
    hit = (x.max(1) >= x0 - 1) & (x.min(1) <= x0 + n) & (y.max(1) >= y0 - 1) & (y.min(1) <= y0 + n)
    return np.flatnonzero(hit)


def _compact(probes: List[_Probe], n: int) -> sp.csr_matrix:
    """Keep only the window texels some probe reads (in place), so that CG spends no iterations
    smoothing texels no photo constrains; returns GᵀG of the forward differences between kept grid
    neighbours (the smoothness term)."""
    used = np.zeros(n * n, bool)
    for p in probes:
        for _, S in p.cells.values():
            used[S.indices] = True
    cols = np.flatnonzero(used)
    for p in probes:
        p.cells = {k: (cells, S[:, cols]) for k, (cells, S) in p.cells.items()}
    at = np.full(n * n, -1)
    at[cols] = np.arange(len(cols))
    grid = at.reshape(n, n)
    pairs = np.concatenate([np.stack([grid[:, :-1].ravel(), grid[:, 1:].ravel()], 1),
                            np.stack([grid[:-1].ravel(), grid[1:].ravel()], 1)])
    pairs = pairs[(pairs >= 0).all(1)]
    rows = np.repeat(np.arange(len(pairs)), 2)
    G = sp.csr_matrix((np.tile(np.float32([-1, 1]), len(pairs)), (rows, pairs.ravel())),
                      shape=(len(pairs), len(cols)), dtype=np.float32)
    return (G.T @ G).tocsr()


class _Stack:
    """Some views' operators stacked (one product per factor), with the transposes made once."""

    def __init__(self, probes: List[_Probe], chains: list):
        st = StackedOperator.of([ViewOperator(a, p.pixels, p.c, (0, 0)) for p, a in zip(probes, chains)])
        self.A, self.At, self.c = st.A, st.A.T, st.weight[:, None]

    def forward(self, t):
        return self.A @ t

    def adjoint(self, r):
        return self.At @ r


class _Folds:
    """Hold-out prediction error of a sigma: reconstruct from the other views, predict the held-out."""

    def __init__(self, probes: List[_Probe], side: int, widest: float):
        self.probes, self.smooth = probes, _compact(probes, side)
        n = len(probes)
        self.folds = [list(range(k, n, min(FOLDS, n))) for k in range(min(FOLDS, n))]
        self.solved = [dict() for _ in self.folds]     # per fold: blur -> reconstruction
        # Unit noise goes through the same solves: see ``error``.
        rng = np.random.default_rng(0)
        self.noise = [rng.standard_normal((len(p.y), NOISE_SAMPLES), np.float32) for p in probes]
        # The held-out pixels scored are the same for every sigma (else the error jumps as they change):
        # those whose widest kernel reads only texels the other views cover well.
        widest = [multiplied_out(SparseChain(p.operator(widest))) for p in probes]
        self.good = []
        for held in self.folds:
            train = _Stack([probes[i] for i in range(n) if i not in held],
                           [widest[i] for i in range(n) if i not in held])
            cover = train.adjoint(train.c)[:, 0]
            known = (cover > 0.3 * np.median(cover[cover > 0])).astype(np.float32)
            held_op = _Stack([probes[h] for h in held], [widest[h] for h in held])
            # A row reaching off the surface sums to its on-surface share.
            rows = held_op.forward(np.stack([known, np.ones_like(known)], 1))
            self.good.append(rows[:, 0] > 0.999 * rows[:, 1])
        self.scored = sum(int(g.sum()) for g in self.good)

    def _solve(self, op: _Stack, data: np.ndarray, mu: float, x: np.ndarray) -> np.ndarray:
        """Jacobi-preconditioned CG on (AᵀCA + μ GᵀG) t = AᵀC y (each column), warm-started at ``x``."""
        def H(v):
            return op.adjoint(op.c * op.forward(v)) + mu * (self.smooth @ v)
        b = op.adjoint(op.c * data)
        m_inv = 1.0 / (op.adjoint(op.c) + 8 * mu)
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

    def error(self, sigma) -> float:
        """The held-out prediction error over what noise alone would leave: the error is the
        texture's misfit plus the photos' noise σn² times (1 + u), u being what the reconstruction
        carries of the others' noise into the prediction; u shrinks as sigma grows (a wider kernel
        averages it away), which alone pulls the estimate up on smooth textures. Unit noise sent
        through the same solve measures u; the misfit vanishing at the true sigma, that sigma
        minimises error / (1 + u) whatever σn. ``sigma`` may also be a window."""
        # Multiplied out where smaller: at about two texels per pixel the narrow kernels' products are
        # a third of their factors, and each sigma's solves apply them hundreds of times.
        chains = [multiplied_out(SparseChain(p.operator(sigma))) for p in self.probes]
        data = [np.concatenate([p.data(sigma), noise], 1) for p, noise in zip(self.probes, self.noise)]
        everything = _Stack(self.probes, chains)
        omega = everything.adjoint(everything.c)[:, 0]
        mu = MU * float(omega[omega > 0].mean())
        err = weight = noise = 0.0
        for k, held in enumerate(self.folds):
            train = [i for i in range(len(chains)) if i not in held]
            op = _Stack([self.probes[i] for i in train], [chains[i] for i in train])
            # Warm-started at the nearest sigma solved so far, and solved to a tolerance, so that the
            # error does not depend on the order in which sigmas are tried.
            near = min(self.solved[k], key=lambda s: abs(blur_sigma(s) - blur_sigma(sigma)), default=None)
            x0 = np.zeros((self.smooth.shape[0], 3 + NOISE_SAMPLES), np.float32) if near is None else self.solved[k][near]
            t = self._solve(op, np.concatenate([data[i] for i in train]), mu, x0)
            self.solved[k][sigma] = t
            held_op = _Stack([self.probes[h] for h in held], [chains[h] for h in held])
            good = self.good[k]
            predicted = held_op.forward(t)[good]
            r = predicted[:, :3] - np.concatenate([data[h][:, :3] for h in held])[good]
            c = held_op.c[good]
            err += float((c * r * r).sum())
            noise += 3 / NOISE_SAMPLES * float((c * predicted[:, 3:] ** 2).sum())
            weight += 3 * float(c.sum())
        return err / (weight + noise)


def _folds(mesh, views, size: int, detail, seen, side: int, widest: float, progress) -> Optional[_Folds]:
    """The hold-out folds on the square of at most ``side`` texels where the views see the most
    detail, for blurs up to ``widest``; None where fewer than MIN_PIXELS held-out pixels score."""
    window = _window(mesh, size, detail, seen, side)
    faces = _faces_in(mesh, size, window)
    probes = []
    for i, v in enumerate(views):
        if progress is not None:
            progress(0.2 * i / len(views), f"estimating the camera blur: view {i + 1}/{len(views)}")
        p = _probe(mesh, v, size, window, faces, widest)
        if p is not None:
            probes.append(p)
    if len(probes) < 2:
        return None
    folds = _Folds(probes, window[2], widest)
    return folds if folds.scored >= MIN_PIXELS else None


def estimate_blur(mesh: TriMesh, views: List[View], size: int, detail: np.ndarray, seen: np.ndarray,
                  progress=None) -> BlurEstimate:
    """Estimate the camera blur on a window of the ``size``² texture (about two texels per photo
    pixel); ``detail`` and ``seen`` (per texel of a coarser square grid: contrast, and how many
    views see it) choose the window."""
    if len(views) < 2:
        return BlurEstimate(0.0, "box: one view cannot tell camera blur from texture blur")
    for side, widest in ATTEMPTS:
        folds = _folds(mesh, views, size, detail, seen, side, widest, progress)
        if folds is not None:
            break
    else:
        return BlurEstimate(0.0, "box: too few views see the same detail to estimate the blur")
    coarse = tuple(s * widest / MAX_BLUR for s in COARSE)
    tried = {}

    def error(sigma):
        sigma = round(float(sigma), 4)
        if sigma not in tried:
            if progress is not None:
                progress(0.2 + 0.8 * min(len(tried) / 12, 1.0), f"estimating the camera blur: sigma {sigma:.2f}")
            tried[sigma] = folds.error(sigma)
        return tried[sigma]

    k = int(np.argmin([error(s) for s in coarse]))
    a, b = coarse[max(k - 1, 0)], coarse[min(k + 1, len(coarse) - 1)]
    golden = (5 ** 0.5 - 1) / 2
    c, d = b - golden * (b - a), a + golden * (b - a)
    while b - a > TOLERANCE:
        if error(c) < error(d):
            b, d = d, c
            c = b - golden * (b - a)
        else:
            a, c = c, d
            d = a + golden * (b - a)
    best = min(tried, key=tried.get)
    # Cycles renders through its window, which no box ⊛ Gaussian matches: it is a candidate too.
    window = folds.error(CYCLES_FILTER)
    lowest = min(tried[best], window)
    scores = sorted((s, e / lowest) for s, e in tried.items()) + [(CYCLES_FILTER, window / lowest)]
    how = "estimated" if widest == MAX_BLUR else \
        f"estimated among blurs up to {widest:g} px (the views share too few pixels for wider kernels)"
    return BlurEstimate(CYCLES_FILTER if window < tried[best] else float(best), how, scores)
