"""Render a procedural city block into a views folder, optionally degraded, plus its ground truth.

    .venv/bin/python tools/make_city_views.py OUT_DIR --seed S --views N --width W --height H
        [--size SMALL|MEDIUM|LARGE] [--depth-noise 0.005 --outliers 0.01 --wrong-class 0.15 --soft-classes]
        [--no-photos] [--photo-samples 16]

Writes ``OUT_DIR/views/`` (what the fusion benchmark and the demo fuse), ``OUT_DIR/views_clean/``
(the exact render, only when a degradation is asked for), ``OUT_DIR/ground_truth.ply`` (all city
meshes in one PLY whose face ``label`` indexes the urban class names) and
``OUT_DIR/ground_truth.json`` (seed, size, bounds, objects). The city is built and rendered by the
extension's own operators (``hifi3d.add_procedural_city``, ``hifi3d.render_views``) in bpy.
"""
import argparse
import pathlib
import shutil
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import blender_dev  # noqa: E402

SIZES = ("SMALL", "MEDIUM", "LARGE")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out_dir", type=pathlib.Path)
    parser.add_argument("--seed", type=int, default=0, help="city and camera seed")
    parser.add_argument("--size", choices=SIZES, default=None,
                        help="city size (default: the smallest whose recommended view count covers --views)")
    parser.add_argument("--views", type=int, default=4, help="number of aerial cameras")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--no-photos", dest="photos", action="store_false", help="render depth and classes only")
    parser.add_argument("--photo-samples", type=int, default=16, help="Cycles samples per photo")
    parser.add_argument("--depth-noise", type=float, default=0.0, help="relative depth noise (sigma), e.g. 0.005")
    parser.add_argument("--outliers", type=float, default=0.0, help="fraction of depth pixels replaced by outliers")
    parser.add_argument("--wrong-class", type=float, default=0.0, help="fraction of pixels with a wrong class")
    parser.add_argument("--soft-classes", action="store_true",
                        help="write class probabilities (argmax = label) instead of one-hot labels")
    parser.add_argument("--degrade-seed", type=int, default=None, help="seed of the degradations (default: --seed)")
    args = parser.parse_args(argv)
    if args.views < 1:
        parser.error("--views must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    blender_dev.isolate_user_resources()
    import bpy
    import importlib

    _, module, disable = blender_dev.enable_extension("hifi3d_city_views")
    core_io = importlib.import_module(module + ".core.io")
    synth = importlib.import_module(module + ".core.synth")
    classes = importlib.import_module(module + ".core.classes")
    degrade = importlib.import_module(module + ".core.synth.degrade")
    size = args.size or next((s for s in SIZES if synth.CITY_SIZES[s].recommended_views >= args.views), "LARGE")
    degraded = bool(args.depth_noise or args.outliers or args.wrong_class or args.soft_classes)

    out = args.out_dir.resolve()
    views_dir = out / "views"
    render_dir = out / "views_clean" if degraded else views_dir
    for folder in {views_dir, render_dir}:
        if folder.exists():
            shutil.rmtree(folder)
    try:
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.hifi3d.add_procedural_city(seed=args.seed, size=size, n_views=args.views, width=args.width,
                                           height=args.height)
        bpy.ops.hifi3d.render_views(directory=str(render_dir), photos=args.photos, photo_samples=args.photo_samples)
        if degraded:
            clean = core_io.read_views_folder(render_dir)
            seed = args.seed if args.degrade_seed is None else args.degrade_seed
            core_io.write_views_folder(views_dir, degrade.degrade_views(
                clean, seed, depth_noise=args.depth_noise, outliers=args.outliers, wrong_class=args.wrong_class,
                soft_classes=args.soft_classes))
        city = synth.generate_city(args.seed, size)
        core_io.write_semantic_mesh(out / "ground_truth.ply", city.as_semantic_mesh())
        core_io.write_json(out / "ground_truth.json", {
            "seed": args.seed, "size": size, "class_names": list(classes.URBAN_CLASS_NAMES),
            "bounds": city.bounds.tolist(), "focus_bounds": city.focus_bounds.tolist(), "views": args.views, "width": args.width, "height": args.height,
            "degradation": {"depth_noise": args.depth_noise, "outliers": args.outliers,
                            "wrong_class": args.wrong_class, "soft_classes": args.soft_classes},
            "objects": [{"name": o.name, "class": o.class_name, "faces": len(o.mesh.faces)} for o in city.objects]})
    finally:
        disable()
    print(f"wrote {views_dir} ({args.views} views of a {size.lower()} city, seed {args.seed}) and "
          f"{out / 'ground_truth.ply'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
