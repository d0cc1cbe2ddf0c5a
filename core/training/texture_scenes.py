"""Training scenes: a procedural texture on a generated relief patch, seen by N LR views.

Route A views are rendered by our own area-sampling renderer (fast, exact; an "inverse crime");
Route B views of the same kind of scene are rendered by Blender (tools/render_texture_scenes.py),
so the network also learns Cycles' sampling noise and filtering. Degraded Route A scenes
(:func:`make_degraded_scene`) photograph through what real cameras add to that: Cycles' pixel window,
a lens blur, exposure differences, sensor noise, JPEG and a residual pose error, while the operator
assumes the blur the product would estimate. Each scene holds, per view, the
HR operator (texture size P, q = s) and the LR operator (texture P/s, q = 2) with their data, so
a training step can pick any view subset.
"""
from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass
from functools import reduce
from typing import List, Optional

import numpy as np

from ..colour import linear_to_srgb, srgb_to_linear
from ..synth.textures import procedural_texture
from ..texture.formation import MAX_BLUR, BlackmanHarris, ViewOperator, build_view_operator, render_view
from ..types import Camera, TriMesh, look_at


# The patch lies in z = 0: image up follows +y (+x for a view along y).
PATCH_UP, PATCH_UP_FALLBACK = (0.0, 1.0, 0.0), ((1.0, 0.0, 0.0), 0.9)


def relief_patch(rng, grid: int = 17, amplitude: float = 0.0) -> TriMesh:
    """The unit square z = h(x, y) (smooth random bumps), UVs = (x, y) + 0.5, v up."""
    g = np.linspace(-0.5, 0.5, grid)
    X, Y = np.meshgrid(g, g)
    Z = np.zeros_like(X)
    for _ in range(3):
        c = rng.uniform(-0.5, 0.5, 2)
        r = rng.uniform(0.1, 0.4)
        Z += rng.uniform(-1, 1) * np.exp(-((X - c[0]) ** 2 + (Y - c[1]) ** 2) / (2 * r * r))
    V = np.stack([X, Y, amplitude * Z], -1).reshape(-1, 3)
    i = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uv = (V[:, :2] + 0.5)[faces]
    return TriMesh(V, faces, uv)


def patch_cameras(rng, n: int, texels: int, scale: int, max_tilt_deg: float = 55.0) -> List[Camera]:
    """Views of the unit patch whose LR pixel covers ≈ ``scale`` texels (±20 %), sub-pixel jitter."""
    cams = []
    for _ in range(n):
        tilt = np.radians(rng.uniform(0, max_tilt_deg))
        phi = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(1.8, 2.6)
        centre = d * np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
        target = np.append(rng.uniform(-0.08, 0.08, 2), 0.0)
        f = d * texels / scale * rng.uniform(0.8, 1.2)
        size = int(np.ceil(texels / scale * rng.uniform(0.85, 1.25))) + 4
        cx, cy = (size - 1) / 2 + rng.uniform(-0.5, 0.5, 2)
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
        pose = look_at(centre, target, PATCH_UP, rng.uniform(-np.pi, np.pi), PATCH_UP_FALLBACK)
        cams.append(Camera(K, pose, size, size))
    return cams


def add_noise(image: np.ndarray, rng, sigma_srgb: float = 1.0 / 255) -> np.ndarray:
    """Gaussian noise of ``sigma_srgb`` in display space, as in 8-bit photos."""
    noisy = linear_to_srgb(image, clip=True) + rng.normal(0, sigma_srgb, image.shape).astype(np.float32)
    return srgb_to_linear(noisy, clip=True)


def solid_texture(mesh: TriMesh, size: int, seed: int) -> np.ndarray:
    """A ``size``² texture of ``mesh`` that is continuous on the surface: a seeded 3D pattern
    (Voronoi cells with sharp borders, times band-limited sinusoids) evaluated at each texel's
    surface point, so UV seams are invisible in a render, as on a real object. Gutter texels take
    the point their nearest triangle's plane puts there. Linear RGB, row 0 = v 1."""
    from scipy.ndimage import distance_transform_edt
    from scipy.spatial import cKDTree

    from ..texture.formation import texel_coords
    from ..texture.raster import rasterize

    rng = np.random.default_rng(seed)
    x, y = texel_coords(mesh.uv.reshape(-1, 2), size)
    tri = np.stack([x, y], 1).reshape(-1, 3, 2).astype(np.float64)
    ras = rasterize(tri.reshape(-1, 2), np.ones(len(x)), np.arange(len(x)).reshape(-1, 3), size, size)
    _, (iy, ix) = distance_transform_edt(~ras.hit, return_indices=True)
    face = ras.face[iy, ix]
    gy, gx = np.mgrid[0:size, 0:size].astype(np.float64)
    # Barycentrics of every texel centre in its (nearest) triangle, extrapolated outside it.
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    e1, e2, d = b - a, c - a, np.stack([gx, gy], -1) - a
    det = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    det = np.where(np.abs(det) < 1e-12, 1e-12, det)
    l1 = (d[..., 0] * e2[..., 1] - d[..., 1] * e2[..., 0]) / det
    l2 = (e1[..., 0] * d[..., 1] - e1[..., 1] * d[..., 0]) / det
    V = mesh.vertices.astype(np.float64)[mesh.faces[face]]
    p = V[..., 0, :] * (1 - l1 - l2)[..., None] + V[..., 1, :] * l1[..., None] + V[..., 2, :] * l2[..., None]
    lo, hi = mesh.bounds()
    p = (p - lo) / max(float(np.max(hi - lo)), 1e-12)
    sites = rng.random((int(rng.integers(20, 60)), 3))
    colours = rng.random((len(sites), 3))
    nearest = cKDTree(sites).query(p.reshape(-1, 3))[1].reshape(size, size)
    srgb = colours[nearest]
    for _ in range(4):
        k = rng.normal(size=3) * rng.uniform(5, 60)
        srgb = srgb * (1 + 0.25 * np.sin(p @ k + rng.uniform(0, 2 * np.pi)))[..., None]
    return srgb_to_linear(np.clip(srgb, 0, 1).astype(np.float32), clip=True)


@dataclass
class PatchScene:
    texture: np.ndarray                 # (P, P, 3) linear HR ground truth
    hr: List[ViewOperator]              # texture size P, q = scale
    lr: List[ViewOperator]              # texture size P / scale, q = 2


def patch_geometry(seed: int, texels: int, scale: int, n_views: int, texture=None):
    """The texture (procedural unless given), relief patch and cameras of training scene ``seed``."""
    rng = np.random.default_rng(seed)
    texture = procedural_texture(texels, seed) if texture is None else texture
    mesh = relief_patch(rng, amplitude=rng.uniform(0.0, 0.15) if rng.random() < 0.5 else 0.0)
    return texture, mesh, patch_cameras(rng, n_views, texels, scale), rng


def explicit(op: ViewOperator) -> ViewOperator:
    """The operator with a blurred camera's chain ``K_y K_x S`` multiplied out (patches are small,
    and a training batch stacks the views' matrices)."""
    factors = getattr(op.A, "factors", None)
    return op if factors is None else dataclasses.replace(op, A=reduce(lambda a, b: a @ b, factors).tocsr())


def patch_scene(texture: np.ndarray, mesh: TriMesh, cameras: List[Camera], images, scale: int,
                blur=0.0) -> PatchScene:
    """The HR and LR operators of a scene from its photos (ours or Blender's); the HR operator
    assumes the camera blur ``blur``, the LR one (the blend's) the pixel's box."""
    texels = texture.shape[0]
    hr = [explicit(build_view_operator(mesh, cam, texels, scale, im, blur)) for cam, im in zip(cameras, images)]
    lr = [build_view_operator(mesh, cam, texels // scale, 2, im) for cam, im in zip(cameras, images)]
    return PatchScene(texture, hr, lr)


def make_patch_scene(seed: int, texels: int, scale: int, n_views: int, texture=None) -> PatchScene:
    """Route A: photos by our own renderer plus 8-bit-like noise."""
    texture, mesh, cameras, rng = patch_geometry(seed, texels, scale, n_views, texture)
    images = [add_noise(render_view(mesh, cam, texture, q=scale + 2), rng) for cam in cameras]
    return patch_scene(texture, mesh, cameras, images, scale)


CYCLES_WINDOW = BlackmanHarris(1.5)    # Cycles' default pixel filter


@dataclass(frozen=True)
class Degradation:
    """How the photos of one scene depart from the box model, and the blur the operator assumes."""

    window: object = 0.0            # the pixel filter rendered with: 0 (box) or a BlackmanHarris
    lens: float = 0.0               # Gaussian lens blur applied to the photo (LR pixels, linear light)
    model_blur: object = 0.0        # the blur the HR operator assumes (a Gaussian sigma or a window)
    jpeg: Optional[int] = None      # JPEG quality, None: 8-bit-like noise only
    noise: float = 1.0 / 255        # sensor noise (sRGB sigma)
    exposure: float = 0.0           # per-view gains drawn from 1 ± exposure
    jitter: float = 0.0             # residual pose error: principal point shift up to ± jitter px


def random_degradation(rng) -> Degradation:
    """Box, Blackman-Harris 1.5 px or that plus a lens blur of 0.3-1.5 px (a third each). The operator
    assumes what the blur estimate reads (a Gaussian of the photo's spread, off by up to -40 / +10 %,
    or the window itself); JPEG 75-95 on two thirds of the scenes, noise 0.5-2/255, exposure ±0-8 %,
    residual pose error up to 0.15 px (what the per-view alignment leaves)."""
    kind = int(rng.integers(3))
    window = 0.0 if kind == 0 else CYCLES_WINDOW
    lens = float(rng.uniform(0.3, 1.5)) if kind == 2 else 0.0
    spread = float(np.hypot(0.0 if kind == 0 else CYCLES_WINDOW.sigma, lens))
    if kind == 1 and rng.random() < 0.5:
        model_blur = CYCLES_WINDOW
    elif kind == 0 and rng.random() < 0.5:
        model_blur = 0.0
    else:
        model_blur = float(np.clip((spread or 0.1) * rng.uniform(0.6, 1.1), 0.05, MAX_BLUR))
    return Degradation(window, lens, model_blur, int(rng.integers(75, 96)) if rng.random() < 2 / 3 else None,
                       float(rng.uniform(0.5, 2.0)) / 255, float(rng.uniform(0.0, 0.08)), float(rng.uniform(0, 0.15)))


def jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """The linear photo through an 8-bit sRGB JPEG at ``quality`` and back."""
    from PIL import Image

    srgb = np.round(linear_to_srgb(image, clip=True) * 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(srgb).save(buffer, format="JPEG", quality=quality)
    decoded = np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"), np.float32) / 255
    return srgb_to_linear(decoded, clip=True)


def degraded_photo(mesh: TriMesh, camera: Camera, texture: np.ndarray, scale: int, d: Degradation, rng):
    """One photo under ``d``: rendered from a slightly shifted camera through the window, lens-blurred,
    exposed, noisy and (maybe) JPEG-compressed."""
    from scipy.ndimage import gaussian_filter

    K = camera.K.copy()
    K[:2, 2] += rng.uniform(-d.jitter, d.jitter, 2)
    image = render_view(mesh, dataclasses.replace(camera, K=K), texture, scale + 2, d.window)
    if d.lens > 0:
        image = gaussian_filter(image, (d.lens, d.lens, 0))
    image = image * np.float32(1 + rng.uniform(-d.exposure, d.exposure))
    image = add_noise(image, rng, d.noise)
    return jpeg(image, d.jpeg) if d.jpeg else image


def make_degraded_scene(seed: int, texels: int, scale: int, n_views: int, texture=None,
                        degradation: Optional[Degradation] = None) -> PatchScene:
    """Degraded Route A: the scene's photos under a random :class:`Degradation` (or the given one)."""
    texture, mesh, cameras, rng = patch_geometry(seed, texels, scale, n_views, texture)
    d = random_degradation(rng) if degradation is None else degradation
    images = [degraded_photo(mesh, cam, texture, scale, d, rng) for cam in cameras]
    return patch_scene(texture, mesh, cameras, images, scale, d.model_blur)
