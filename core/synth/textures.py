"""Procedural HR textures (noise, cells, bricks, stripes, checkers, text, polygons, dead leaves).

Project rule: the texture networks are trained and validated on generated content only, so every
image here comes from a seeded generator. Outputs are float32 (S, S, 3) *linear* RGB in [0, 1]
(drawn in display space, then decoded), row 0 = top.
"""
from __future__ import annotations

import numpy as np

from ..colour import srgb_to_linear

FAMILIES = ("fbm", "cells", "bricks", "stripes", "checkers", "text", "polygons")
# Asked for by name only, so that seeds keep the families they were trained with.
EXTRA_FAMILIES = ("deadleaves",)


def _grid(size: int):
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    return x, y


def _value_noise(size: int, cells: int, rng) -> np.ndarray:
    """Smooth noise: a random lattice upsampled bicubically (scipy zoom), values in ~[0, 1]."""
    from scipy.ndimage import zoom

    lattice = rng.random((cells + 3, cells + 3)).astype(np.float32)
    up = zoom(lattice, size / cells, order=3, mode="grid-wrap", grid_mode=True)
    return up[:size, :size]


def fbm(size: int, rng, octaves: int = 5) -> np.ndarray:
    base = int(rng.integers(2, 8))
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = min(base * 2 ** o, size)
        out += amp * _value_noise(size, cells, rng)
        total += amp
        amp *= float(rng.uniform(0.45, 0.7))
    return out / total


def _ramp(values: np.ndarray, rng) -> np.ndarray:
    """Map a scalar field through a random colour ramp of 2-4 stops."""
    n = int(rng.integers(2, 5))
    stops = np.sort(rng.random(n)).astype(np.float32)
    stops[0], stops[-1] = 0.0, 1.0
    colours = rng.random((n, 3)).astype(np.float32)
    v = (values - values.min()) / max(float(np.ptp(values)), 1e-6)
    return np.stack([np.interp(v, stops, colours[:, k]) for k in range(3)], -1)


def _cells(size, rng):
    from scipy.spatial import cKDTree

    n = int(rng.integers(8, 120))
    pts = rng.random((n, 2))
    x, y = _grid(size)
    d, idx = cKDTree(pts).query(np.stack([x.ravel(), y.ravel()], 1), k=2)
    colours = rng.random((n, 3)).astype(np.float32)
    img = colours[idx[:, 0]].reshape(size, size, 3)
    edge = ((d[:, 1] - d[:, 0]) < rng.uniform(0.002, 0.02)).reshape(size, size)
    img[edge] = rng.random(3).astype(np.float32) * 0.3
    return img


def _bricks(size, rng):
    x, y = _grid(size)
    rows = float(rng.integers(4, 24))
    aspect = float(rng.uniform(1.5, 3.0))
    angle = float(rng.uniform(0, np.pi))
    u = x * np.cos(angle) + y * np.sin(angle)
    v = -x * np.sin(angle) + y * np.cos(angle)
    r = np.floor(v * rows)
    c = np.floor(u * rows / aspect + 0.5 * (r % 2))
    mortar = float(rng.uniform(0.04, 0.15))
    fu, fv = (u * rows / aspect + 0.5 * (r % 2)) % 1.0, (v * rows) % 1.0
    is_mortar = (fu < mortar / aspect) | (fv < mortar)
    h = (np.sin(r * 12.9898 + c * 78.233) * 43758.5453) % 1.0
    brick = _ramp(h, rng)
    brick *= (0.8 + 0.2 * fbm(size, rng, 3))[..., None]
    brick[is_mortar] = rng.random(3).astype(np.float32)
    return brick


def _stripes(size, rng):
    x, y = _grid(size)
    freq = float(rng.uniform(3, size / 6))
    angle = float(rng.uniform(0, np.pi))
    phase = (x * np.cos(angle) + y * np.sin(angle)) * freq
    warp = float(rng.uniform(0, 2)) * fbm(size, rng, 3)
    s = np.sin(2 * np.pi * (phase + warp))
    field = s > 0 if rng.random() < 0.5 else 0.5 + 0.5 * s
    return _ramp(field.astype(np.float32), rng)


def _checkers(size, rng):
    x, y = _grid(size)
    n = float(rng.integers(3, max(4, size // 6)))
    angle = float(rng.uniform(0, np.pi / 2))
    u = x * np.cos(angle) + y * np.sin(angle)
    v = -x * np.sin(angle) + y * np.cos(angle)
    field = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
    return _ramp(field, rng)


def _text(size, rng):
    from PIL import Image, ImageDraw, ImageFont

    bg = tuple(int(c) for c in rng.integers(0, 256, 3))
    img = Image.new("RGB", (size, size), bg)
    draw = ImageDraw.Draw(img)
    alphabet = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 .,:-"))
    for _ in range(int(rng.integers(4, 20))):
        font = ImageFont.load_default(size=float(rng.uniform(size / 40, size / 6)))
        word = "".join(rng.choice(alphabet, int(rng.integers(3, 14))))
        pos = tuple(float(p) for p in rng.uniform(-0.1, 0.95, 2) * size)
        draw.text(pos, word, fill=tuple(int(c) for c in rng.integers(0, 256, 3)), font=font)
    return np.asarray(img, np.float32) / 255.0


def _polygons(size, rng):
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (size, size), tuple(int(c) for c in rng.integers(0, 256, 3)))
    draw = ImageDraw.Draw(img)
    for _ in range(int(rng.integers(5, 40))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        if rng.random() < 0.3:
            pts = [tuple(p) for p in (rng.random((2, 2)) * size).tolist()]
            draw.line(pts, fill=colour, width=int(rng.integers(1, max(2, size // 32))))
        else:
            centre, radius = rng.random(2) * size, rng.uniform(0.02, 0.3) * size
            k = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            pts = [(float(centre[0] + radius * np.cos(a)), float(centre[1] + radius * np.sin(a))) for a in ang]
            draw.polygon(pts, fill=colour)
    return np.asarray(img, np.float32) / 255.0


def _dead_leaves(size, rng):
    """Occluding discs and ellipses with scale-invariant radii (density ∝ r⁻³), drawn at 2x.

    The dead-leaves model reproduces the statistics of natural photographs (1/f spectrum,
    occlusion edges at every scale) that the graphic families lack; colours come from a small
    random palette with jitter, and a slight blur stands in for optics.
    """
    from PIL import Image, ImageDraw
    from scipy.ndimage import gaussian_filter

    big = 2 * size
    hues = rng.random((int(rng.integers(3, 7)), 3))
    grey = hues.mean(1, keepdims=True)
    palette = grey + rng.uniform(0.2, 1.0, (len(hues), 1)) * (hues - grey)   # photos are rarely saturated
    img = Image.new("RGB", (big, big), tuple(int(c) for c in (palette[0] * 255)))
    draw = ImageDraw.Draw(img)
    r_min, r_max = 1.5, big * float(rng.uniform(0.2, 0.6))
    n = int(rng.integers(800, 3000))
    u = rng.random(n)
    radii = (r_min ** -2 - u * (r_min ** -2 - r_max ** -2)) ** -0.5
    centres = rng.random((n, 2)) * big
    aspect = rng.uniform(0.4, 1.0, n)
    colours = np.clip(palette[rng.integers(len(palette), size=n)] + rng.normal(0, 0.08, (n, 3)), 0, 1)
    for (cx, cy), r, a, c in zip(centres, radii, aspect, colours):
        ry = r * a if rng.random() < 0.5 else r
        rx = r * a if ry == r else r
        draw.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=tuple(int(v * 255) for v in c))
    out = np.asarray(img, np.float32).reshape(size, 2, size, 2, 3).mean(axis=(1, 3)) / 255.0
    sigma = float(rng.uniform(0.0, 0.8))
    return gaussian_filter(out, (sigma, sigma, 0)) if sigma > 0.1 else out


_GENERATORS = {
    "fbm": lambda size, rng: _ramp(fbm(size, rng), rng),
    "cells": _cells,
    "bricks": _bricks,
    "stripes": _stripes,
    "checkers": _checkers,
    "text": _text,
    "polygons": _polygons,
    "deadleaves": _dead_leaves,
}


def procedural_texture(size: int, seed: int, family: str | None = None) -> np.ndarray:
    """One seeded texture, linear RGB (size, size, 3); ``family`` None picks one of FAMILIES from the seed."""
    rng = np.random.default_rng(seed)
    if family is None:
        family = FAMILIES[int(rng.integers(len(FAMILIES)))]
    img = _GENERATORS[family](size, rng)
    if rng.random() < 0.4:  # shading-like modulation, as photos of real surfaces have
        img = img * (0.6 + 0.4 * fbm(size, rng, 4))[..., None]
    return srgb_to_linear(img.astype(np.float32), clip=True)
