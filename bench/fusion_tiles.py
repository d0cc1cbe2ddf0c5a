"""City-scale fusion in tiles: seams against the untiled solve, a generated district, 1 km² on paper.

    .venv/bin/python bench/fusion_tiles.py [--seed 31] [--overlaps 2 4 8 16] [--blocks 4 4] [--workers 1 2]
        [--no-seams] [--no-size] [--city DIR] [--district DIR] [--cell-size H] [--tiles NxM]

Seams: one city as bench/fusion.py renders it (MEDIUM, 32 views, 320x240, its degradations), fused by
the command line at its defaults untiled (--tiles 1x1), in 2x2 and 3x3 tiles, and in 2x2 at each
overlap; scored as bench/fusion.py scores (F and semantic accuracy at 0.5 % of the focus-box
diagonal against the truth samples some view sees), with watertightness, boundary edges (a crack
along a seam shows as boundary edges), non-manifold edges and duplicate faces.
Size: a district of --blocks such cities side by side (core.synth.city.generate_district, 32 views
per block), 16x the city's area for 4 x 4, at the city's untiled cell size, one tile per block, on
a LocalCluster of each --workers count. On paper: 1 km² at 0.25 m from the district's measured cost
per tile cell. Every run is its own ``python -m hifi3d fuse`` process, timed from outside.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tools"))

import fusion as bench_fusion  # noqa: E402  (bench/fusion.py: the city, its degradations and its scoring)

VIEWS_PER_BLOCK = 32


def _fuse(views, out: pathlib.Path, tiles: str, workers: int = 0, cell_size: float = 0.0, overlap: int = 0):
    """One CLI run: (statistics, wall seconds, coordinator peak MB)."""
    cmd = ["/usr/bin/time", "-f", "MAXRSS %M", sys.executable, "-m", "hifi3d", "--quiet", "fuse", str(views),
           "--output", str(out), "--tiles", tiles]
    if workers:
        cmd += ["--workers", str(workers)]
    if cell_size:
        cmd += ["--cell-size", repr(cell_size)]
    if overlap:
        cmd += ["--tile-overlap", str(overlap)]
    start = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if res.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-3000:]}")
    rss = [float(l.split()[1]) / 1024 for l in res.stderr.splitlines() if l.startswith("MAXRSS ")]
    return json.loads(out.with_suffix(".json").read_text()), wall, (rss[-1] if rss else None)


def mesh_checks(mesh) -> dict:
    """Watertightness, boundary and non-manifold edges, and faces repeated (the same three vertices)."""
    _, counts = mesh.edge_counts()
    faces = np.sort(mesh.faces, 1)
    return {"watertight": bool(mesh.is_watertight()), "boundary_edges": int((counts == 1).sum()),
            "nonmanifold_edges": int((counts > 2).sum()),
            "duplicate_faces": int(len(faces) - len(np.unique(faces, axis=0)))}


def score(mesh, samples, labels, lo, hi) -> dict:
    """F and semantic accuracy at 0.5 % of the focus-box diagonal, as bench/fusion.py scores its methods."""
    from hifi3d.core import metrics

    th = 0.005 * float(np.linalg.norm(hi - lo))
    pred, _ = metrics.sample_mesh(mesh, 300_000, np.random.default_rng(0))
    pred = pred[np.all((pred > lo) & (pred < hi), 1)]
    return {"f@0.5": metrics.fscore(pred, samples, th)["fscore"],
            "sem@0.5": metrics.semantic_accuracy(samples, labels, mesh, mesh.face_labels, th)}


def seams(city: pathlib.Path, overlaps, tmp: pathlib.Path):
    from hifi3d.core.fusion.tile_job import DEFAULT_OVERLAP
    from hifi3d.core.io import read_semantic_mesh

    _, truth, lo, hi, meta = bench_fusion._load_city(city)
    samples, labels = bench_fusion._truth_samples(city, truth, lo, hi)
    runs = [("untiled", "1x1", 0), ("2x2", "2x2", 0), ("3x3", "3x3", 0)]
    runs += [(f"2x2, overlap {k}", "2x2", k) for k in overlaps if k != DEFAULT_OVERLAP]
    rows = {}
    for name, tiles, k in runs:
        out = tmp / f"seams_{tiles}_{k}.ply"
        stats, wall, rss = _fuse(city / "views", out, tiles, overlap=k)
        mesh = read_semantic_mesh(out)
        rows[name] = {**score(mesh, samples, labels, lo, hi), **mesh_checks(mesh), "faces": len(mesh.faces),
                      "overlap": stats.get("overlap_cells", "-"), "cell_size": stats["cell_size"], "wall": wall,
                      "peak_mb": max(stats["per_tile_peak_mb"]), "process_mb": rss}
        print(f"  {name}: {json.dumps(rows[name])}", flush=True)
    base = rows["untiled"]
    print(f"\nseams: {city.name} (seed {meta.get('seed')}, {meta['views']} views {meta['width']}x{meta['height']}, "
          f"bench/fusion.py's degradations), cell size {base['cell_size']} m, default overlap {DEFAULT_OVERLAP} "
          "cells; F and semantic accuracy at 0.5 % of the focus-box diagonal; differences to untiled")
    cols = ("f@0.5", "sem@0.5", "dF", "dsem", "watertight", "boundary_edges", "nonmanifold_edges", "duplicate_faces",
            "faces", "peak_mb", "wall")
    print("| run | overlap | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    for name, r in rows.items():
        r["dF"], r["dsem"] = r["f@0.5"] - base["f@0.5"], r["sem@0.5"] - base["sem@0.5"]
        cells = [f"{r[c]:+.4f}" if c in ("dF", "dsem") else bench_fusion._fmt(r[c], 1 if c in ("peak_mb", "wall")
                                                                            else 4) for c in cols]
        print(f"| {name} | {r['overlap']} | " + " | ".join(cells) + " |")
    return base["cell_size"]


def make_district(out: pathlib.Path, seed: int, blocks, views_per_block: int):
    """Child process (bpy): render the district's views (depth and classes, no photos), degrade them as
    bench/fusion.py degrades its city, and write them to ``out``."""
    import blender_dev

    blender_dev.isolate_user_resources()
    import importlib

    import bpy

    _, module, disable = blender_dev.enable_extension("hifi3d_district")
    try:
        city = importlib.import_module(module + ".core.synth.city")
        convert = importlib.import_module(module + ".addon.convert")
        render = importlib.import_module(module + ".addon.render")
        core_io = importlib.import_module(module + ".core.io")
        degrade = importlib.import_module(module + ".core.synth.degrade")
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        district = city.generate_district(seed, tuple(blocks))
        cameras = [cam for k, b in enumerate(district)
                   for cam in city.aerial_cameras(views_per_block, 320, 240, b.focus_bounds, seed=seed + k)]
        collection = bpy.data.collections.new("district")
        scene.collection.children.link(collection)
        for b in district:
            for name, mesh, class_name in b.objects:
                obj = convert.trimesh_to_object(name, mesh, collection)
                obj["hifi3d_class"] = class_name
        objects = [convert.camera_from_core(c, f"cam_{k:04d}", collection, scene, frame=cameras[0])
                   for k, c in enumerate(cameras)]
        convert.match_scene_to_camera(scene, cameras[0])
        views = render.render_viewset(scene, bpy.context.view_layer, objects, photos=False)
        core_io.write_views_folder(out, degrade.degrade_views(views, seed, depth_noise=0.005, outliers=0.01,
                                                              wrong_class=0.15, soft_classes=True))
    finally:
        disable()


_BURN = "import numpy as np\na = np.random.default_rng(0).random((600, 600))\nfor _ in range(60): a = np.tanh(a @ a.T / 600)"
# A memory-bound process: three 128 MB float32 arrays, far beyond the caches, added for a fixed amount of work.
_STREAM = ("import numpy as np\na = np.ones(32_000_000, np.float32)\nb = np.ones_like(a)\nc = np.empty_like(a)\n"
           "for _ in range(150): np.add(a, b, out=c)")


def parallel_ceiling(script: str = _BURN) -> float:
    """What two single-threaded processes running ``script`` get over one on this machine now: the most two
    workers can give to compute-bound work (the numpy burner) or to memory-bound work (the stream), the
    other users' load included."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")

    def burn(n):
        start = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", script], env=env) for _ in range(n)]
        for proc in procs:
            proc.wait()
        return time.perf_counter() - start

    return 2 * burn(1) / burn(2)


def size(district: pathlib.Path, blocks, cell_size: float, worker_counts, tmp: pathlib.Path, tiles: str = ""):
    tiles = tiles or f"{blocks[0]}x{blocks[1]}"
    rows = {}
    for w in worker_counts:
        stats, wall, rss = _fuse(district, tmp / f"district_{w}.ply", tiles, workers=w, cell_size=cell_size)
        rows[w] = {"wall": wall, "coordinator_mb": rss, **{k: stats[k] for k in (
            "tiles", "per_tile_seconds", "per_tile_peak_mb", "per_tile_views", "elements", "watertight",
            "cell_size", "domain_min", "domain_max")}}
        print(f"  {w} worker(s): {json.dumps(rows[w])}", flush=True)
    first = rows[worker_counts[0]]
    secs, peaks = np.array(first["per_tile_seconds"]), np.array(first["per_tile_peak_mb"])
    print(f"\nsize: a {tiles}-block district ({len(first['per_tile_views'])} tiles, {first['elements']:,} cells at "
          f"{first['cell_size']} m, {sum(first['per_tile_views'])} tile-view loads of "
          f"{blocks[0] * blocks[1] * VIEWS_PER_BLOCK} views); load average at the end "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"two single-threaded processes get {parallel_ceiling():.2f}x one on this machine now when compute-bound, "
          f"{parallel_ceiling(_STREAM):.2f}x when they stream memory")
    print("| workers | wall s | speed-up | per-tile s (median / max) | per-tile peak MB (median / max) | "
          "coordinator MB | watertight |")
    print("|---|---|---|---|---|---|---|")
    for w, r in rows.items():
        s, p = np.array(r["per_tile_seconds"]), np.array(r["per_tile_peak_mb"])
        print(f"| {w} | {r['wall']:.0f} | {first['wall'] / r['wall']:.2f} | {np.median(s):.1f} / {s.max():.1f} | "
              f"{np.median(p):.0f} / {p.max():.0f} | {r['coordinator_mb'] or 0:.0f} | "
              f"{bench_fusion._fmt(r['watertight'])} |")
    # On paper: tiles of the district's size (core cells; the same overlap), so the same time and memory each.
    extent = np.subtract(first["domain_max"], first["domain_min"])
    tile_cells = first["elements"] / len(secs)
    km_cells = (1000 / 0.25) ** 2 * (extent[2] / 0.25)
    n_tiles = int(np.ceil(km_cells / tile_cells))
    print(f"\non paper: 1 km² at 0.25 m over the district's height ({extent[2]:.1f} m) is {km_cells:,.0f} cells: "
          f"{n_tiles:,} tiles of the district's {tile_cells:,.0f} core cells, {n_tiles * secs.mean() / 3600:,.1f} "
          f"worker-hours at its mean {secs.mean():.1f} s per tile, {peaks.max():,.0f} MB per worker (its largest "
          "tile's peak)")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=31, help="the seams city's seed; the district's blocks follow it")
    p.add_argument("--city", type=pathlib.Path, help="a make_city_views output folder (default: render one)")
    p.add_argument("--district", type=pathlib.Path, help="a district views folder (default: render one)")
    p.add_argument("--overlaps", type=int, nargs="+", default=[2, 4, 8, 16], help="overlaps measured on 2x2")
    p.add_argument("--blocks", type=int, nargs=2, default=[4, 4])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="LocalCluster sizes of the district runs")
    p.add_argument("--cell-size", type=float, default=0.0, help="the district's cell size (default: the seams city's)")
    p.add_argument("--tiles", default="", help="the district's tiles, NxM (default: one per block)")
    p.add_argument("--out", type=pathlib.Path, help="folder for the cities and meshes (default: a new temporary one)")
    p.add_argument("--no-seams", action="store_true")
    p.add_argument("--no-size", action="store_true")
    p.add_argument("--make-district", type=pathlib.Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.make_district:
        make_district(args.make_district, args.seed, args.blocks, VIEWS_PER_BLOCK)
        return 0
    tmp = args.out or pathlib.Path(tempfile.mkdtemp(prefix="hifi3d-tiles-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}; outputs in {tmp}", flush=True)
    h = args.cell_size
    if not args.no_seams:
        city = args.city or bench_fusion._make_city(tmp / f"city{args.seed}", args.seed, "MEDIUM", 32)
        h = seams(city, args.overlaps, tmp) if not h else h
    if not args.no_size:
        if not h:
            p.error("--no-seams needs --cell-size for the district")
        district = args.district
        if district is None:
            district = tmp / "district"
            start = time.perf_counter()
            subprocess.run([sys.executable, __file__, "--make-district", str(district), "--seed", str(args.seed),
                            "--blocks", *map(str, args.blocks)], check=True, capture_output=True)
            print(f"district rendered in {time.perf_counter() - start:.0f} s: {district}", flush=True)
        size(district, args.blocks, h, args.workers, tmp, args.tiles)
    return 0


if __name__ == "__main__":
    sys.exit(main())
