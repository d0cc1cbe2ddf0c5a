"""Route B texture-SR training scenes: generated relief patches rendered by Blender (Cycles).

    .venv/bin/python tools/render_texture_scenes.py OUT_DIR --scale 4 --texels 128 --scenes 150 --seed 200000

The same generated scenes as Route A (core.training.texture_scenes.patch_geometry: procedural texture,
relief patch, N jittered cameras), but photographed by Cycles with the benchmark's emission setup,
so that training also sees Cycles' sampling noise and pixel filter instead of only our own forward
model (the spec's "inverse crime"). One ``scene_<seed>.npz`` per scene: ``texture`` and the
``image_<i>`` photos (linear float32). ``core.training.texture --blender-scenes OUT_DIR`` rebuilds the
geometry from the seed. Generated content only; never the evaluation meshes or images.
"""
import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import blender_dev  # noqa: E402

blender_dev.isolate_user_resources()
import bpy  # noqa: E402,F401
import numpy as np  # noqa: E402

from emission_render import blender_render  # noqa: E402
from hifi3d.core.training.texture_scenes import patch_geometry  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out_dir", type=pathlib.Path)
    p.add_argument("--scale", type=int, choices=(2, 4), default=4)
    p.add_argument("--texels", type=int, default=128)
    p.add_argument("--scenes", type=int, default=150)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--seed", type=int, default=200000, help="first scene seed (Route A uses seed·100000 + i)")
    p.add_argument("--samples", type=int, default=32, help="Cycles samples per photo")
    args = p.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for i in range(args.scenes):
        seed = args.seed + i
        texture, mesh, cameras, _ = patch_geometry(seed, args.texels, args.scale, args.views)
        images = blender_render(mesh, texture, cameras, samples=args.samples)
        np.savez_compressed(args.out_dir / f"scene_{seed}.npz", texture=texture,
                            **{f"image_{k}": im.astype(np.float32) for k, im in enumerate(images)})
        print(f"scene {i + 1}/{args.scenes} (seed {seed})", flush=True)


if __name__ == "__main__":
    main()
