"""Command line: ``python -m hifi3d fuse | complete | texture``.

These subcommands, their options and their file formats are a contract that scripts and the
independent checks rely on: keep them stable. Bad input exits with code 2 and one line on stderr,
output paths are checked before any work; Ctrl-C exits with code 130 and one line. Nothing is
written unless the job succeeds (outputs are written atomically).
"""
from __future__ import annotations

import argparse
import re
import sys
import time
import warnings
from pathlib import Path

from .errors import Cancelled, InputError


class _StderrProgress:
    """Prints ``[ 42%] message`` lines to stderr when the message or the tenth changes."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.last = None

    def __call__(self, fraction: float, message: str) -> None:
        key = (int(fraction * 10), message)
        if self.quiet or key == self.last:
            return
        self.last = key
        print(f"[{fraction * 100:3.0f}%] {message}", file=sys.stderr, flush=True)


def _statistics(args) -> Path:
    """The statistics file beside the output (fuse's mesh, texture's image)."""
    return Path(args.output).with_suffix(".json")


# Each command's outputs as (path, accepted suffixes, what), checked before any input is read.
def _fuse_outputs(args):
    return [(args.output, (".ply",), "mesh"), (_statistics(args), (".json",), "statistics")]


def _complete_outputs(args):
    return [(args.output, (".ply",), "point cloud")]


def _texture_outputs(args):
    return [(args.output, (".png",), "texture"), (_statistics(args), (".json",), "statistics")]


# The core names its settings; on the command line they read as the flags that set them.
_FUSE_FLAGS = {"cell_size": "--cell-size", "max_elements": "--max-elements", "scheduler": "--scheduler",
               "workers": "--workers", "tile_overlap": "--tile-overlap"}
_FUSE_SETTING = re.compile(r"\b(" + "|".join(_FUSE_FLAGS) + r")\b")


def _cmd_fuse(args, progress) -> None:
    from .cluster import tile_runner
    from .io.atomic import atomic_writes

    scene = Path(args.scene_dir).resolve()
    scene = scene.parent if scene.is_file() else scene        # the folder the tile tasks read
    try:
        # The cluster first (this imports neither torch nor the scene): an address that does not answer
        # fails at once.
        with tile_runner(args.workers, args.scheduler, scene) as runner:
            from . import fusion, io
            from .fusion.pipeline import check_viewset
            from .fusion.tile_job import DEFAULT_OVERLAP, fuse_tiles

            viewset = io.read_scene(args.scene_dir, photos=False)
            try:
                check_viewset(viewset)
            except InputError as err:
                raise InputError(f"{args.scene_dir}: {err}") from None
            settings = fusion.FusionSettings(discretisation=args.discretisation, max_elements=args.max_elements,
                                             iterations=args.iterations, device=args.device,
                                             cell_size=args.cell_size, labels=args.labels)
            mesh = fuse_tiles(viewset, scene, settings, args.tiles, args.tile_overlap or DEFAULT_OVERLAP, runner,
                              progress)
    except InputError as err:
        raise InputError(_FUSE_SETTING.sub(lambda m: _FUSE_FLAGS[m.group(0)], str(err))) from None
    # Mesh and statistics are renamed into place together, so a failed run never leaves a new mesh
    # beside old statistics (or replaces a previous good output).
    with atomic_writes(args.output, _statistics(args)) as (mesh_tmp, json_tmp):
        io.write_semantic_mesh(mesh_tmp, mesh)
        io.write_json(json_tmp, {"class_names": list(mesh.class_names), **mesh.info})


def _cmd_complete(args, progress) -> None:
    from . import completion, io

    cloud = io.read_point_cloud(args.input)
    settings = completion.CompletionSettings(device=args.device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        points, is_new = completion.complete(cloud.points, settings, progress)
    for w in caught:      # one line each, in the CLI's own format
        print(f"hifi3d complete: warning: {w.message}", file=sys.stderr)
    io.write_point_cloud(args.output, points, {"is_new": is_new.astype("u1")})


def _texture_size(text: str):
    """``--size``: a number of texels or ``auto``."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a size; give a number of texels or auto") from None


def _cmd_texture(args, progress) -> None:
    from . import io, texture
    from .io.atomic import atomic_writes
    from .texture.blur import blur_setting, blur_sigma, describe_blur

    blur = texture.parse_blur(args.blur)
    mesh = io.read_obj(args.mesh)
    if mesh.uv is None:
        raise InputError(f"{args.mesh}: the mesh has no 'vt' texture coordinates; the texture is laid out in the "
                         "mesh's UVs, so unwrap it first (e.g. UV > Smart UV Project in Blender) and export with UVs")
    try:
        texture.check_mesh(mesh)
    except InputError as err:
        raise InputError(f"{args.mesh}: {err}") from None
    viewset = io.read_scene(args.scene_dir)
    # Views without a photo (a COLMAP workspace missing some images) are left out; with none at all
    # the pipeline names the first view that lacks one.
    photos = [v for v in viewset.views if v.image is not None] or viewset.views
    settings = texture.TextureSettings(device=args.device, blur=blur)
    result = texture.super_resolve(mesh, photos, args.size, args.method, settings, progress)
    size = len(result.texture)
    if args.size == "auto" and not args.quiet:
        print(f"hifi3d texture: size: {size}x{size} (automatic: the largest at or below x4)", file=sys.stderr)
    for name, why in result.left_out.items():
        print(f"hifi3d texture: warning: view '{name}' left out: {why}", file=sys.stderr)
    if not args.quiet:
        print(f"hifi3d texture: camera blur: {describe_blur(result.blur)} ({result.blur_how})", file=sys.stderr)
        if result.focal_change:
            print(f"hifi3d texture: focal length corrected by {100 * result.focal_change:+.2f} % (the views' alignment)", file=sys.stderr)
    shifts = {name: [round(d, 3) for d in shift] for name, shift in result.shifts.items()}
    stats = {"method": result.method, "size": size, "scale": round(result.scale, 3),
             "blur_sigma": round(blur_sigma(result.blur), 3),
             "blur_setting": blur_setting(result.blur), "blur": result.blur_how, "views": len(photos) - len(result.left_out),
             "views_left_out": result.left_out, "view_shifts_px": shifts,
             "view_focal_scales": {name: round(f, 5) for name, f in result.focal_scales.items()}, "seconds": round(result.seconds, 2)}
    with atomic_writes(args.output, _statistics(args)) as (png_tmp, json_tmp):
        io.write_texture_png(png_tmp, result.texture)
        io.write_json(json_tmp, stats)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hifi3d",
                                description="HiFi 3D: semantic depth fusion, KAPLAN point-cloud completion "
                                            "and multi-view texture super-resolution.")
    p.add_argument("--quiet", action="store_true", help="do not print progress to stderr")
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fuse", help="fuse depth maps (+ class scores) into a watertight semantic mesh")
    f.add_argument("scene_dir", help="views folder (views.json) or COLMAP dense workspace")
    f.add_argument("--output", required=True, help="output .ply (face property 'label'); a .json with "
                                                   "statistics is written beside it")
    f.add_argument("--discretisation", choices=("auto", "band", "fem", "grid"), default="auto",
                   help="grid: every cell; band: the grid on cells twice as large, then the finest cells only "
                        "where a surface can be; fem: adaptive tetrahedra; auto: band where the grid at the cell "
                        "size would hold more cells than the measured crossover of their times, grid otherwise "
                        "and wherever band cannot run (OUT.json names the one that ran)")
    f.add_argument("--cell-size", type=float, default=None, metavar="METRES",
                   help="finest cell or element size h_min (default: automatic, from the element target and "
                        "the views' pixel footprint)")
    f.add_argument("--max-elements", type=int, default=None,
                   help="element budget (tetrahedra or voxels): the automatic cell size coarsens to fit it, a "
                        "grid at --cell-size over it is refused")
    f.add_argument("--iterations", type=int, default=None, help="primal-dual iteration cap")
    f.add_argument("--labels", choices=("views", "volume"), default="views",
                   help="face classes: views (the views' class maps at full resolution, depth-tested, with the "
                        "volume's label as a prior; the default) or volume (the volumetric solve's labels)")
    f.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    f.add_argument("--tiles", default="auto", metavar="auto|NxM",
                   help="solve the domain in N x M tiles of one lattice, welded into one mesh (auto, the default: "
                        "tiles only when the single solve would not fit in memory; 1x1: never)")
    f.add_argument("--workers", type=int, default=0, metavar="N",
                   help="solve the tiles on a local Dask cluster of N single-threaded worker processes (without "
                        "dask and distributed installed they run one after another in this process)")
    f.add_argument("--tile-overlap", type=int, default=0, metavar="CELLS",
                   help="cells each tile is solved beyond its core on every side (default: 0 = the measured 4)")
    f.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="solve the tiles on an existing Dask cluster (tcp://host:port); its workers read SCENE_DIR "
                        "by path, so it must be on a filesystem they share")
    f.set_defaults(run=_cmd_fuse, outputs=_fuse_outputs)

    c = sub.add_parser("complete", help="fill the holes of a point cloud (KAPLAN)")
    c.add_argument("input", help="input .ply (vertices are the cloud; faces are ignored)")
    c.add_argument("--output", required=True, help="output .ply: input vertices first, in order, then new "
                                                   "points; vertex property 'is_new' (uchar)")
    c.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    c.set_defaults(run=_cmd_complete, outputs=_complete_outputs)

    t = sub.add_parser("texture", help="bake a super-resolved texture from calibrated photos")
    t.add_argument("mesh", help="input .obj with vt UVs")
    t.add_argument("scene_dir", help="views folder (views.json) or COLMAP workspace (a dense workspace or a "
                                     "project with dense/0); views without a photo are left out")
    t.add_argument("--size", type=_texture_size, required=True, metavar="N|auto",
                   help="output texture size N (N x N), or auto: the largest size at or below x4 the photos' "
                        "own resolution on the mesh")
    t.add_argument("--output", required=True, help="output .png, sRGB, OBJ UV convention; a .json with "
                                                   "statistics (camera blur, views left out) is written beside it")
    t.add_argument("--blur", default="auto", help="camera blur: auto (estimated from the views, the default), box "
                                                 "(the pixel's area alone), gaussian:SIGMA (a Gaussian of SIGMA "
                                                 "photo pixels, 0 to 2, over the pixel's area) or "
                                                 "blackman-harris:WIDTH (Cycles' default pixel filter, filter width "
                                                 "WIDTH photo pixels, up to 3; Cycles renders with 1.5)")
    t.add_argument("--method", choices=("learned", "variational", "blend"), default="learned")
    t.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    t.set_defaults(run=_cmd_texture, outputs=_texture_outputs)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    progress = _StderrProgress(args.quiet)
    start = time.perf_counter()
    try:
        from .io.atomic import check_output

        for path, suffixes, what in args.outputs(args):
            check_output(path, suffixes, what)
        args.run(args, progress)
    except InputError as err:
        print(f"hifi3d {args.command}: error: {err}", file=sys.stderr)
        return 2
    except (Cancelled, KeyboardInterrupt):
        print(f"hifi3d {args.command}: interrupted; nothing was written", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"hifi3d {args.command}: done in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0
