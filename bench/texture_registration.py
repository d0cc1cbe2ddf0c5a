"""Per-view alignment: texture quality with jittered camera poses, with and without alignment.

    python bench/texture_registration.py [--seeds 7302 7303] [--jitter 0 0.5 1.0] [--focal 0 0.01]
        [--method variational]

Generated content only (procedural textures on relief patches, photos by the product's own
renderer plus 8-bit noise, x4, 8 views). Each view's principal point is moved by a uniform random
offset of up to ±JITTER photo pixels, as a pose error of that size does to the image, and every
view's focal length is scaled by 1 + FOCAL (one camera, as SfM's focal error). PSNR on 8-bit sRGB
over observed texels.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from hifi3d.core.colour import linear_to_srgb
from hifi3d.core.texture import TextureSettings, super_resolve
from hifi3d.core.texture.formation import render_view
from hifi3d.core.training.texture_scenes import add_noise, patch_geometry
from hifi3d.core.types import Camera, View

TEXELS, SCALE, VIEWS = 256, 4, 8


def psnr(texture, truth, mask) -> float:
    err = ((linear_to_srgb(texture, clip=True) - linear_to_srgb(truth, clip=True)) ** 2)[mask].mean()
    return float(10 * np.log10(1.0 / err))


def jittered_views(cameras, photos, amplitude: float, rng, focal: float = 0.0):
    views = []
    for i, (cam, photo) in enumerate(zip(cameras, photos)):
        K = cam.K.copy()
        K[:2, :2] *= 1 + focal
        K[:2, 2] += rng.uniform(-amplitude, amplitude, 2)
        views.append(View(f"v{i}", Camera(K, cam.world_from_camera, cam.width, cam.height), image=photo))
    return views


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[7302, 7303])
    p.add_argument("--jitter", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    p.add_argument("--focal", type=float, nargs="+", default=[0.0])
    p.add_argument("--method", default="variational")
    args = p.parse_args()
    print(f"x{SCALE}, {VIEWS} views, {args.method}, blur given as the box")
    print("| seed | jitter (px) | focal error | PSNR, cameras as given | PSNR, aligned | gain (dB) | s given | s aligned |")
    print("|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        texture, mesh, cameras, rng = patch_geometry(seed, TEXELS, SCALE, VIEWS)
        photos = [add_noise(render_view(mesh, c, texture, q=SCALE + 2), rng) for c in cameras]
        for focal in args.focal:
            for amplitude in args.jitter:
                views = jittered_views(cameras, photos, amplitude, rng, focal)
                row = []
                for register in (False, True):
                    start = time.perf_counter()
                    result = super_resolve(mesh, views, TEXELS, args.method,
                                           TextureSettings(register=register, blur=0.0))
                    row.append((psnr(result.texture, texture, result.observed), time.perf_counter() - start))
                (a, ta), (b, tb) = row
                print(f"| {seed} | {amplitude:.1f} | {100 * focal:+.1f} % | {a:.2f} | {b:.2f} | {b - a:+.2f} | "
                      f"{ta:.0f} | {tb:.0f} |", flush=True)


if __name__ == "__main__":
    main()
