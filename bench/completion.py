"""Hole-filling benchmark: KAPLAN vs screened Poisson as a hole filler, on clouds nothing was tuned on.

    nice -n 10 python bench/completion.py [--validation 16] [--noisy 6] [--depths 7,8,9] [--sections 1,2,3,4]

Printed in this order (every choice is made on the generated sets; the evaluation meshes come last
and are reported only after that):

1. generated validation: procedural shapes and deformed Blender-like primitives on seeds no
   training set uses, 20k points, one scanner's occlusion shadow (3-12 % of the surface) and two
   ball holes (``core.training.completion_eval.validation_cases``); screened Poisson at each octree
   depth of ``--depths`` (the sweep is printed; the best mean F1@0.5 % is used below);
2. the first ``--noisy`` of them with Gaussian noise of 0, 0.1 % and 0.25 % of the diagonal;
3. generated open range scans (``fringe``: new points within 2 spacings of the open border and
   outside every hole), clouds without holes, and low-poly clouds (the 2.8k vertices of decimated
   generated shapes, a ball hole at the end of a thin part);
4. the evaluation meshes that ship with pymeshlab (bunny, cow, airplane, bone) and Blender's
   Suzanne, 20k points, the same kind of holes.

Metrics: ``core/training/completion_eval.py``; lengths in units of the bounding-box diagonal.
Poisson fills holes with samples of its mesh farther than 3 median input spacings from the input
and within 0.1 of it. ``x Poisson`` = KAPLAN's seconds / Poisson's at the chosen depth, per shape.
Torch runs on 2 threads.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import bpy  # noqa: F401  (must precede pymeshlab)
import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.completion import CompletionSettings, complete
from hifi3d.core.completion.descriptor import voxel_subsample
from hifi3d.core.completion.meshing import poisson_mesh
from hifi3d.core.errors import InputError
from hifi3d.core.synth import shapes
from hifi3d.core.training import completion_eval
from hifi3d.core.types import TriMesh

EVAL_SEED = 2027
COLUMNS = ("hole_recall@1%", "new_precision@1%", "stray", "f1@0.5%", "f1@1%", "chamfer_l1_x1000", "seconds")


def pymeshlab_meshes():
    import pymeshlab

    folder = Path(os.path.dirname(pymeshlab.__file__)) / "tests" / "sample_meshes"
    for name in ("bunny.obj", "cow.obj", "airplane.obj", "bone.ply"):
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(str(folder / name))
        m = ms.current_mesh()
        yield Path(name).stem, TriMesh(m.vertex_matrix(), m.face_matrix())


def suzanne() -> TriMesh:
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add()
    me = bpy.context.active_object.data
    me.calc_loop_triangles()
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    tris = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    return TriMesh(co.reshape(-1, 3), tris.reshape(-1, 3))


def evaluation_cases():
    """The evaluation meshes with one occlusion shadow and two ball holes (outward-wound meshes)."""
    for i, (name, mesh) in enumerate(list(pymeshlab_meshes()) + [("suzanne", suzanne())]):
        rng = np.random.default_rng([EVAL_SEED, i])
        mesh = shapes.normalise_mesh(mesh)
        scan, normals = shapes.sample_surface(mesh, 20_000, rng)
        gt, _ = shapes.sample_surface(mesh, completion_eval.GT_POINTS, rng)
        dense, _ = shapes.sample_surface(mesh, completion_eval.DENSE_POINTS, rng)
        removed = completion_eval.scanner_holes(scan, normals, dense, rng)
        yield completion_eval.Case(name, scan[~removed], scan[removed], gt, dense)


def poisson_fill(observed: np.ndarray, depth: int):
    """Screened Poisson mesh of the input, sampled where the input has no points."""
    mesh = poisson_mesh(observed, depth=depth)
    spacing = float(np.median(cKDTree(observed).query(observed, k=2)[0][:, 1]))
    samples, _ = shapes.sample_surface(mesh, 4 * len(observed), np.random.default_rng(0))
    d = cKDTree(observed).query(samples)[0]
    fill = samples[(d > 3 * spacing) & (d < 0.1)]
    fill = fill[voxel_subsample(fill, spacing)] if len(fill) else fill
    points = np.concatenate([observed, fill])
    is_new = np.zeros(len(points), bool)
    is_new[len(observed):] = True
    return points, is_new


def timed(fn, *args):
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            points, is_new = fn(*args)
        except InputError as err:
            return None, str(err)
    return (points, is_new, time.perf_counter() - t), "; ".join(str(w.message) for w in caught)


def metrics(case, result):
    points, is_new, seconds = result
    removed = case.removed if len(case.removed) else np.zeros((0, 3), np.float32)
    m = completion_eval.hole_metrics(points, is_new, removed, case.gt, case.dense, border=case.border)
    m["seconds"] = seconds
    m["new_share"] = float(is_new.sum() / max(len(case.observed), 1))
    return m


def fmt(value):
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def table(title, rows, extra=()):
    """rows: (shape, method, metrics, note)."""
    columns = COLUMNS + tuple(extra)
    print(f"\n### {title}\n")
    header = "| shape | method | " + " | ".join(columns) + " | x Poisson | new pts | note |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    poisson_seconds = {shape: m["seconds"] for shape, method, m, _ in rows if m and method.startswith("poisson")}
    by_method = {}
    for shape, method, m, note in rows:
        if m is None:
            print(f"| {shape} | {method} | " + " | ".join("-" for _ in columns) + f" | - | - | {note[:120]} |")
            continue
        ratio = m["seconds"] / poisson_seconds[shape] if method == "kaplan" and shape in poisson_seconds else None
        m = dict(m, ratio=ratio)
        by_method.setdefault(method, []).append(m)
        print(f"| {shape} | {method} | " + " | ".join(fmt(m.get(c, float('nan'))) for c in columns)
              + f" | {fmt(ratio) if ratio else '-'} | {m['new_points']} | {note[:120]} |")
    for method, ms in by_method.items():
        mean = {c: float(np.nanmean([m.get(c, np.nan) for m in ms])) for c in columns}
        worst = max(m["stray"] for m in ms)
        ratios = [m["ratio"] for m in ms if m["ratio"]]
        print(f"| **mean** | {method} | " + " | ".join(fmt(mean[c]) for c in columns)
              + f" | {fmt(max(ratios)) + ' max' if ratios else '-'} | | worst stray {worst:.3f} |")
    sys.stdout.flush()


def compare(cases, settings, depth):
    rows = []
    for case in cases:
        result, note = timed(complete, case.observed, settings)
        rows.append((case.name, "kaplan", metrics(case, result) if result else None, note))
        if depth:
            result, _ = timed(poisson_fill, case.observed, depth)
            rows.append((case.name, f"poisson d{depth}", metrics(case, result), ""))
        print(f"# {case.name} done", file=sys.stderr, flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description="KAPLAN hole-filling benchmark")
    p.add_argument("--validation", type=int, default=16, help="generated validation shapes")
    p.add_argument("--noisy", type=int, default=6, help="validation shapes for the noise rows")
    p.add_argument("--depths", default="7,8,9", help="screened Poisson octree depths to sweep")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sections", default="1,2,3,4",
                   help="sections to print; without 1, Poisson runs at the last of --depths, unswept")
    args = p.parse_args(argv)
    sections = {int(s) for s in args.sections.split(",")}
    import torch

    torch.set_num_threads(args.threads)
    settings = CompletionSettings()
    cases = list(completion_eval.validation_cases(args.validation))

    # 1. generated validation, with the Poisson depth sweep
    rows, best = [], int(args.depths.split(",")[-1])
    if 1 in sections:
        sweep, rows = {}, compare(cases, settings, 0)
        for depth in (int(d) for d in args.depths.split(",")):
            for case in cases:
                result, _ = timed(poisson_fill, case.observed, depth)
                m = metrics(case, result)
                sweep.setdefault(depth, []).append(m)
                rows.append((case.name, f"poisson d{depth}", m, ""))
        print("### Screened Poisson depth sweep (generated validation, mean)\n")
        print("| depth | " + " | ".join(COLUMNS) + " |\n|" + "---|" * (len(COLUMNS) + 1))
        for depth, ms in sweep.items():
            print(f"| {depth} | " + " | ".join(fmt(float(np.mean([m[c] for m in ms]))) for c in COLUMNS) + " |")
        best = max(sweep, key=lambda d: np.mean([m["f1@0.5%"] for m in sweep[d]]))
        print(f"\nbest depth by F1@0.5 %: {best}")
        table("1. Generated validation", [r for r in rows if r[1] in ("kaplan", f"poisson d{best}")])
    else:
        print(f"\nscreened Poisson at depth {best} (not swept: section 1 not run)")

    # 2. noise (sigma 0: the validation rows of the same shapes)
    if 2 in sections:
        first = {c.name for c in cases[:args.noisy]}
        clean = [r for r in rows if r[0] in first and r[1] in ("kaplan", f"poisson d{best}")] if rows \
            else compare(cases[:args.noisy], settings, best)
        table(f"2. Noise sigma = 0 ({args.noisy} validation shapes)", clean)
        for sigma in (0.001, 0.0025):
            noisy = list(completion_eval.validation_cases(args.noisy, noise=sigma))
            table(f"2. Noise sigma = {100 * sigma:g} % of the diagonal ({args.noisy} validation shapes)",
                  compare(noisy, settings, best))

    # 3. open scans, clouds without holes, sparse clouds
    if 3 in sections:
        table("3a. Open range scans (generated)", compare(completion_eval.open_scan_cases(), settings, best),
              extra=("fringe",))
        table("3b. No holes (generated)", compare(completion_eval.no_hole_cases(), settings, 0), extra=("new_share",))
        table("3c. Low-poly vertices (generated, 2.8k points)", compare(completion_eval.sparse_cases(), settings, best))

    # 4. evaluation meshes, reported after every choice above was made
    if 4 in sections:
        table("4. Evaluation meshes (never used to choose anything)", compare(evaluation_cases(), settings, best))
    print("\nLengths in units of the bounding-box diagonal; F1/Chamfer-L1 against 16,384 surface samples; "
          "new-point precision against 200k samples; stray = new points > 0.02 from every removed sample; "
          f"torch threads = {args.threads}.")


if __name__ == "__main__":
    main()
