"""Hole-filling benchmark: KAPLAN vs the input unchanged vs screened Poisson as a hole filler.

    nice -n 10 python bench/completion.py [--validation 6] [--scaling 20000,100000,300000,1000000]

(a) generated validation shapes (seeds never used for training, including the held-out family
``torus_knot``); (b) the evaluation meshes that ship in pymeshlab (bunny, cow, airplane, bone)
and Blender's Suzanne. Each is normalised (bounding-box diagonal 1), sampled at 20k points and
given 3 spherical holes (radius 0.03-0.07). Metrics: see ``core/training/completion_eval.py``.
Screened Poisson fills holes with samples of its mesh farther than 3 median input spacings from
the input and within 0.1 of it. Torch runs on 2 threads ("2 CPU cores"). Prints one table.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import bpy  # noqa: F401  (must precede pymeshlab)
import numpy as np
from scipy.spatial import cKDTree

from hifi3d.core.completion import CompletionSettings, complete
from hifi3d.core.completion.descriptor import voxel_subsample
from hifi3d.core.completion.meshing import poisson_mesh
from hifi3d.core.synth import shapes
from hifi3d.core.training import completion_eval
from hifi3d.core.types import TriMesh

EVAL_SEED = 2024
VALIDATION_SEED = 987_654  # training uses SeedSequence(0) and SeedSequence(1)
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


def validation_meshes(count: int):
    families = shapes.TRAIN_FAMILIES + shapes.HELD_OUT_FAMILIES
    for i in range(count):
        rng = np.random.default_rng([VALIDATION_SEED, i])
        family = families[(i * 5) % len(families)] if i else "torus_knot"
        yield f"val{i}:{family}", shapes.random_shape(rng, family)


def poisson_fill(observed: np.ndarray):
    """Screened Poisson mesh of the input, sampled where the input has no points."""
    mesh = poisson_mesh(observed)
    spacing = float(np.median(cKDTree(observed).query(observed, k=2)[0][:, 1]))
    samples, _ = shapes.sample_surface(mesh, 4 * len(observed), np.random.default_rng(0))
    d = cKDTree(observed).query(samples)[0]
    fill = samples[(d > 3 * spacing) & (d < 0.1)]
    fill = fill[voxel_subsample(fill, spacing)] if len(fill) else fill
    points = np.concatenate([observed, fill])
    is_new = np.zeros(len(points), bool)
    is_new[len(observed):] = True
    return points, is_new


def run_methods(observed, settings):
    yield "input", observed, np.zeros(len(observed), bool), 0.0
    t = time.perf_counter()
    points, is_new = complete(observed, settings)
    yield "kaplan", points, is_new, time.perf_counter() - t
    t = time.perf_counter()
    points, is_new = poisson_fill(observed)
    yield "poisson", points, is_new, time.perf_counter() - t


def fmt(value):
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def main(argv=None):
    p = argparse.ArgumentParser(description="KAPLAN hole-filling benchmark")
    p.add_argument("--validation", type=int, default=6, help="generated validation shapes")
    p.add_argument("--scaling", default="20000,100000,300000,1000000", help="cloud sizes for the timing rows")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    settings = CompletionSettings()
    sets = {"(a) generated validation": list(validation_meshes(args.validation)),
            "(b) evaluation meshes": list(pymeshlab_meshes()) + [("suzanne", suzanne())]}
    rows, means = [], {}
    for set_name, meshes in sets.items():
        for i, (name, mesh) in enumerate(meshes):
            rng = np.random.default_rng([EVAL_SEED, i, len(set_name)])
            observed, removed, gt, dense = completion_eval.holed_sample(mesh, rng)
            for method, points, is_new, seconds in run_methods(observed, settings):
                metrics = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
                metrics["seconds"] = seconds
                rows.append((set_name, name, method, metrics))
                means.setdefault((set_name, method), []).append(metrics)
                print(f"# {set_name} {name} {method} " + " ".join(f"{k}={fmt(v)}" for k, v in metrics.items()),
                      file=sys.stderr, flush=True)
    scaling = []
    bunny = dict(pymeshlab_meshes())["bunny"]
    for n in (int(s) for s in args.scaling.split(",") if s):
        rng = np.random.default_rng([EVAL_SEED, n])
        observed, removed, gt, dense = completion_eval.holed_sample(bunny, rng, points=n)
        t = time.perf_counter()
        points, is_new = complete(observed, settings)
        metrics = completion_eval.hole_metrics(points, is_new, removed, gt, dense)
        metrics["seconds"] = time.perf_counter() - t
        scaling.append((f"scaling bunny N={n:,}", "kaplan", metrics))

    header = "| set | shape | method | " + " | ".join(COLUMNS) + " | new pts |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for set_name, name, method, m in rows:
        print(f"| {set_name} | {name} | {method} | " + " | ".join(fmt(m[c]) for c in COLUMNS) + f" | {m['new_points']} |")
    for (set_name, method), ms in means.items():
        mean = {c: float(np.nanmean([m[c] for m in ms])) for c in COLUMNS}
        print(f"| {set_name} | **mean** | {method} | " + " | ".join(fmt(mean[c]) for c in COLUMNS) + " | |")
    for name, method, m in scaling:
        print(f"| timing | {name} | {method} | " + " | ".join(fmt(m[c]) for c in COLUMNS) + f" | {m['new_points']} |")
    print("\nLengths in units of the bounding-box diagonal; F1/Chamfer-L1 against 16,384 surface samples; "
          "new-point precision against 200k samples; stray = new points > 0.02 from every removed sample; "
          f"torch threads = {args.threads}.")


if __name__ == "__main__":
    main()
