"""Semantic fusion benchmark: voxel grid, narrow band and adaptive FEM vs Open3D TSDF + per-face label voting.

    .venv/bin/python bench/fusion.py [--city DIR ...] [--seeds 23 24] [--no-fem] [--no-scaling]
        [--finer] [--band] [--crop 0.125] [--cache DIR] [--floor-only] [--crossover ROUNDS]

DIR is what tools/make_city_views.py writes (views/, views_clean/, ground_truth.ply/.json); without
--city the script renders one city per seed (MEDIUM, 32 views, 320x240, 0.5 % depth noise, 1 %
outliers, 15 % wrong and soft classes). Per city: the metric's ceiling (:func:`ceiling`); the grid
and the FEM at the command line's defaults, each scored with its volumetric labels and with the
view labels (face_labels.view_labels, what ``fuse`` applies by default); TSDF at its best: at 0.5x,
1x and 2x the views' pixel footprint and at the grid's cell size, each row with ratios to the best
TSDF. ``--finer`` adds the automatic, 2x finer and pixel-footprint cell sizes on the central
``--crop`` of the focus box, extrapolated to the full city; ``--band`` the narrow band against the
grid at those three sizes on the crop and on the full city (:func:`band_table`); ``--crossover`` only the
band against the grid by cell count (:func:`crossover_table`). Every method runs in its own child
process; its peak memory is that process's peak during the method. ``--cache`` keeps the fused
grid/FEM meshes, so a rerun only relabels and scores. Then a scaling table and the solver
iteration time against the machine's memory-bandwidth floor.

Needs open3d-cpu (bench/requirements.txt; Debian's libusb-1.0-0). Open3D 0.20's legacy
ScalableTSDFVolume returns empty meshes for float depth, so the baseline uses VoxelBlockGrid.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
TSDF_FOOTPRINTS = (0.5, 1.0, 2.0)
TILE_CELLS = 72 ** 3        # the solver floor's second grid: about one automatic city or one district tile
DEGRADE = ["--depth-noise", "0.005", "--outliers", "0.01", "--wrong-class", "0.15", "--soft-classes", "--no-photos"]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _load_city(city: pathlib.Path):
    from hifi3d.core.io import read_scene, read_semantic_mesh

    meta = json.loads((city / "ground_truth.json").read_text())
    lo, hi = (np.asarray(b, float) for b in meta["focus_bounds"])
    return read_scene(city / "views"), read_semantic_mesh(city / "ground_truth.ply"), lo, hi, meta


def _subset(viewset, count):
    from hifi3d.core import ViewSet

    idx = np.linspace(0, len(viewset) - 1, count).round().astype(int)
    return ViewSet([viewset.views[i] for i in idx], viewset.class_names)


# -- methods (child processes) ------------------------------------------------------------------

def _tsdf(viewset, lo, hi, voxel):
    """Open3D TSDF fusion (VoxelBlockGrid) of every view, cropped to the focus box, with per-face label
    voting (:func:`_vote_labels`). info's seconds are the fusion's alone: the voting runs on the
    project's numpy rasteriser, many times slower than Open3D's ray casting, which would flatter the
    ratios to TSDF."""
    import open3d as o3d
    import open3d.core as o3c

    from hifi3d.core import SemanticMesh
    from hifi3d.core.fusion.pipeline import surface_points

    start = time.perf_counter()
    dev = o3c.Device("CPU:0")
    block = 8 * voxel
    # Room for every block the truncation band touches: the observed points' blocks and their neighbours.
    points, _ = surface_points(viewset, len(viewset.labels) - 1)
    blocks = len(np.unique(np.floor(points / block).astype(np.int64), axis=0))
    grid = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
                                         attr_channels=((1), (1)), voxel_size=voxel, block_resolution=8,
                                         block_count=max(20_000, 4 * blocks), device=dev)
    depth_max = float(max(np.linalg.norm(v.camera.center - (lo + hi) / 2) for v in viewset.views) * 2)
    for v in viewset.views:
        depth = np.where(v.valid_depth(), v.depth, 0).astype(np.float32)
        img = o3d.t.geometry.Image(o3c.Tensor(depth))
        K = o3c.Tensor(v.camera.K, o3c.float64)
        T = o3c.Tensor(v.camera.camera_from_world, o3c.float64)
        coords = grid.compute_unique_block_coordinates(img, K, T, depth_scale=1.0, depth_max=depth_max,
                                                       trunc_voxel_multiplier=4.0)
        grid.integrate(coords, img, K, T, depth_scale=1.0, depth_max=depth_max, trunc_voxel_multiplier=4.0)
    legacy = grid.extract_triangle_mesh().to_legacy()
    verts, faces = np.asarray(legacy.vertices), np.asarray(legacy.triangles)
    keep = np.all((verts[faces].mean(1) > lo - voxel) & (verts[faces].mean(1) < hi + voxel), 1)
    faces = faces[keep]
    voxels = int(grid.hashmap().size()) * 512
    info = {"elements": voxels, "unknowns": 2 * voxels, "h_min": voxel, "seconds": time.perf_counter() - start}
    start = time.perf_counter()
    mesh = SemanticMesh(verts, faces, face_labels=_vote_labels(viewset, verts, faces, voxel),
                        class_names=viewset.labels, info=info)
    info["label_seconds"] = time.perf_counter() - start
    return mesh


def _vote_labels(viewset, verts, faces, voxel):
    """Each face takes the class most probable over the views that see its centre, depth-tested
    against the mesh's own rasterised depth within one voxel (face_labels.class_evidence: summed
    probabilities); faces no view sees take the label of the nearest seen face."""
    from hifi3d.core.fusion.face_labels import class_evidence, nearest_seen

    votes, count = class_evidence(verts, faces, viewset, voxel, every_pixel=False)
    return nearest_seen(verts[faces].mean(1), 1 + votes.argmax(1), count > 0)


def _crop(lo, hi, share):
    """The focus box's central part holding ``share`` of its ground area (full height)."""
    if share >= 1:
        return lo, hi
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * np.r_[np.sqrt(share), np.sqrt(share), 1.0]
    return mid - half, mid + half


def _auto_pick(city, viewset, cell_size, crop):
    """(what discretisation 'auto' runs, the grid's cells) on the domain a child fuses at ``cell_size`` (0 =
    automatic) on the central ``crop`` of the focus box: decided from the domain alone, before any data term."""
    import torch

    from hifi3d.core.fusion import FusionSettings
    from hifi3d.core.fusion.pipeline import FusionProblem

    meta = json.loads((city / "ground_truth.json").read_text())
    lo, hi = _crop(*(np.asarray(b, float) for b in meta["focus_bounds"]), crop)
    bounds = (lo.tolist(), hi.tolist()) if crop < 1 else None
    problem = FusionProblem(viewset, FusionSettings(discretisation="auto", cell_size=cell_size or None, bounds=bounds),
                            torch.device("cpu"))
    return problem.info["discretisation"], int(np.prod(problem.size))


def _fused(args, viewset, lo, hi):
    """(mesh with the volumetric labels, its statistics): fused with labels='volume' (the view labels are
    applied after, as fuse does with labels='views'), or read from --cache."""
    from hifi3d.core import SemanticMesh
    from hifi3d.core.fusion import FusionSettings, fuse

    key = f"{args.city[0].name}_{args.method}_{args.cell_size:.4f}_{args.crop:g}.npz"
    path = args.cache / key if args.cache else None
    if path is not None and path.exists():
        z = np.load(path)
        info = json.loads(str(z["info"]))
        info["peak_mb"] = info["peak_memory_mb"]
        return SemanticMesh(z["vertices"], z["faces"], face_labels=z["labels"]), info
    bounds = (lo.tolist(), hi.tolist()) if args.crop < 1 else None
    mesh = fuse(viewset, FusionSettings(discretisation=args.method, cell_size=args.cell_size or None, bounds=bounds,
                                        labels="volume"))
    info = {k: v for k, v in mesh.info.items() if isinstance(v, (int, float, str)) or k == "stage_cpu_seconds"}
    info["peak_mb"] = info["peak_memory_mb"]
    mesh = SemanticMesh(mesh.vertices.astype(np.float64) + mesh.offset, mesh.faces, face_labels=mesh.face_labels)
    if path is not None:
        args.cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, vertices=mesh.vertices, faces=mesh.faces, labels=mesh.face_labels, info=json.dumps(info))
    return mesh, info


def _scores(mesh, label_sets, samples, truth_labels, lo, hi, diag, class_names):
    """Per labelling in ``label_sets``: F and semantic accuracy at 0.5 % and 1 % of ``diag``, overall and
    per class; the accuracy is metrics.semantic_accuracy's (the same 200,000 mesh samples, seed 0), its
    nearest-sample search done once for all labellings and classes."""
    from scipy.spatial import cKDTree

    from hifi3d.core import metrics

    pred, _ = metrics.sample_mesh(mesh, 300_000, np.random.default_rng(0))
    pred = pred[np.all((pred > lo) & (pred < hi), 1)]
    pts, faces = metrics.sample_mesh(mesh, 200_000, np.random.default_rng(0))
    dist, idx = cKDTree(pts).query(samples, workers=-1)
    outs = []
    for labels in label_sets:
        out = {}
        for pct in (0.5, 1.0):
            th = pct / 100 * diag
            out[f"f@{pct}"] = metrics.fscore(pred, samples, th)["fscore"]
            right = (dist < th) & (np.asarray(labels)[faces[idx]] == truth_labels)
            out[f"sem@{pct}"] = float(right.mean())
            for c in np.unique(truth_labels):        # per class: the same score over that class's truth samples
                out[f"{class_names[c]}@{pct}"] = float(right[truth_labels == c].mean())
        outs.append(out)
    return outs


def _run_method(args):
    """Child: fuse with one method, evaluate, print one JSON line. Grid and FEM runs are scored with both
    label sources: the volumetric labels and the view labels (face_labels.view_labels)."""
    import torch

    torch.set_num_threads(int(os.environ.get("HIFI3D_BENCH_THREADS", "2")))
    from hifi3d.core.fusion import FusionSettings, fuse
    from hifi3d.core.fusion.face_labels import view_labels
    from hifi3d.core.memory import PeakMemory

    city = args.city[0]
    viewset, truth, lo, hi, _ = _load_city(city)
    diag = float(np.linalg.norm(hi - lo))
    lo, hi = _crop(lo, hi, args.crop)
    if args.views:
        viewset = _subset(viewset, args.views)
    labelled = {}
    if args.method == "tsdf":
        with PeakMemory() as peak:
            mesh = _tsdf(viewset, lo, hi, args.cell_size)
        info = {**mesh.info, "peak_mb": peak.mb}
    elif args.resolution:       # the scaling table: a fixed number of cells over the focus box
        settings = FusionSettings(discretisation=args.method, resolution=args.resolution,
                                  bounds=(lo.tolist(), hi.tolist()), iterations=args.iterations or None)
        if args.iterations:
            settings.tol_gap = settings.tol_energy = 0.0
        base = _rss_mb()
        start = time.perf_counter()
        mesh = fuse(viewset, settings)
        info = {**mesh.info, "seconds": time.perf_counter() - start, "peak_mb": _rss_mb() - base}
    else:                       # the command line's defaults (automatic domain), at --cell-size if given
        mesh, info = _fused(args, viewset, lo, hi)
        start, cpu = time.perf_counter(), time.process_time()
        labelled["views"] = view_labels(mesh, viewset, info["cell_size"])
        info["label_seconds"] = time.perf_counter() - start
        info["stage_cpu_seconds"] = {**info.get("stage_cpu_seconds", {}), "view labels": time.process_time() - cpu}
    out = {"method": args.method, "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight()),
           **{k: info.get(k) for k in ("seconds", "label_seconds", "stage_cpu_seconds", "peak_mb", "elements",
                                       "unknowns", "iterations", "coarse_iterations", "gap", "h_min", "cell_size")}}
    if args.evaluate:
        samples, labels = _truth_samples(city, truth, lo, hi)
        scores = _scores(mesh, [mesh.face_labels, *labelled.values()], samples, labels, lo, hi, diag, viewset.labels)
        out.update(scores[0])
        out.update(zip(labelled, scores[1:]))
    print("RESULT " + json.dumps(out), flush=True)


def _truth_scene(truth):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(truth.vertices.astype(np.float32)),
                        o3d.core.Tensor(truth.faces.astype(np.uint32)))
    return scene


def _sees(scene, camera, pts):
    """Which ``pts`` the camera sees: inside the image, and the ray from its centre hits the truth mesh
    (``scene``) no earlier than 2 cm before the point."""
    import open3d as o3d

    uv, z = camera.project(pts)
    ok = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < camera.width - 0.5) & (uv[:, 1] > -0.5) & \
        (uv[:, 1] < camera.height - 0.5)
    ray = pts[ok] - camera.center
    dist = np.linalg.norm(ray, axis=1)
    rays = np.c_[np.broadcast_to(camera.center, ray.shape), ray / dist[:, None]].astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    seen = np.zeros(len(pts), bool)
    seen[np.nonzero(ok)[0][hit >= dist - 0.02]] = True
    return seen


def _truth_samples(city, truth, lo, hi, count=150_000):
    """Area-uniform samples of the ground truth inside the focus box that some view sees (:func:`_sees`
    with the exact views). (A depth-map tolerance would also keep hidden faces within it of a visible
    one, such as the top of a building's walls under its 0.4 m flat-roof slab, with the label of the
    hidden face.)"""
    from hifi3d.core import metrics
    from hifi3d.core.io import read_scene

    pts, faces = metrics.sample_mesh(truth, count, np.random.default_rng(1))
    labels = truth.face_labels[faces]
    inside = np.all((pts > lo) & (pts < hi), 1)
    pts, labels = pts[inside], labels[inside]
    scene = _truth_scene(truth)
    views = read_scene(city / ("views_clean" if (city / "views_clean").is_dir() else "views"))
    seen = np.zeros(len(pts), bool)
    for v in views.views:
        seen |= _sees(scene, v.camera, pts)
    return pts[seen], labels[seen]


def ceiling(city):
    """What the semantic score allows on this city: the truth mesh with its own labels, and the truth
    samples labelled by the (degraded) views' class maps alone with perfect geometry and visibility
    (each sample takes the class of the largest summed probability, or log-probability clipped at
    0.05, over the views that see it; no smoothing)."""
    from hifi3d.core import metrics

    viewset, truth, lo, hi, _ = _load_city(city)
    diag = float(np.linalg.norm(hi - lo))
    samples, labels = _truth_samples(city, truth, lo, hi)
    n_classes = len(viewset.labels) - 1
    scene = _truth_scene(truth)
    prob, logp = np.zeros((len(samples), n_classes)), np.zeros((len(samples), n_classes))
    for v in viewset.views:
        seen = np.nonzero(_sees(scene, v.camera, samples))[0]
        uv, _ = v.camera.project(samples[seen])
        c = np.clip(np.rint(uv[:, 0]).astype(int), 0, v.camera.width - 1)
        r = np.clip(np.rint(uv[:, 1]).astype(int), 0, v.camera.height - 1)
        p = v.class_probabilities(n_classes)[r, c].astype(np.float64)
        known = p.sum(1) > 0
        prob[seen[known]] += p[known]
        logp[seen[known]] += np.log(np.maximum(p[known], 0.05))
    own = {pct: metrics.semantic_accuracy(samples, labels, truth, truth.face_labels, pct / 100 * diag)
           for pct in (0.5, 1.0)}
    return {"truth mesh, own labels": own, "perfect geometry, views' summed probabilities":
            float(np.mean(1 + prob.argmax(1) == labels)),
            "perfect geometry, views' log-probabilities": float(np.mean(1 + logp.argmax(1) == labels))}


CACHE = None    # --cache: fused grid/FEM meshes are kept there and reused (the labelling and scoring rerun)


def _child(city, method, resolution=0, cell_size=0.0, views=None, iterations=None, evaluate=True, crop=1.0):
    cmd = [sys.executable, __file__, "--worker", method, "--city", str(city), "--resolution", str(resolution),
           "--cell-size", repr(cell_size), "--crop", repr(crop)]
    if views:
        cmd += ["--views", str(views)]
    if iterations:
        cmd += ["--iterations", str(iterations)]
    if evaluate:
        cmd += ["--evaluate"]
    if CACHE:
        cmd += ["--cache", str(CACHE)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    line = [l for l in res.stdout.splitlines() if l.startswith("RESULT ")]
    if res.returncode or not line:
        raise RuntimeError(f"{method} failed:\n{res.stderr[-3000:]}")
    return json.loads(line[-1][7:])


# -- bandwidth floor ----------------------------------------------------------------------------

def _copy_bandwidth() -> float:
    """Bytes per second of a large torch copy (read + write), best of 5."""
    import torch

    a = torch.ones(32 << 20)
    b = torch.empty_like(a)
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        b.copy_(a)
        best = min(best, time.perf_counter() - t)
    return 2 * a.numel() * 4 / best


def _iteration_floor(resolution: int):
    """One solver iteration on a cubic grid of about ``resolution`` cells (the urban priors, as fuse
    prunes them), by the grid's slicing stencil and by the sparse (FEM) path on the same elements,
    against the memory-bandwidth floor. Per iteration: the best of the intervals between the solver's
    gap checks (every 25 iterations, the check included, as fuse runs it), so the set-up is left out."""
    import dataclasses

    import torch

    from hifi3d.core.fusion.grid import grid_elements
    from hifi3d.core.fusion.solver import bytes_per_iteration, floor_bytes_per_iteration, solve
    from hifi3d.core.fusion.wulff import URBAN_PRIORS, ShapeBank, pair_shapes, redundant_pairs

    labels = ["free", "ground", "building", "roof", "vegetation"]
    n = int(round(np.cbrt(resolution)))
    el = grid_elements((n, n, n), "cpu")
    shapes = pair_shapes(labels, URBAN_PRIORS, 0.3)
    bank = ShapeBank(shapes, "cpu", skip=redundant_pairs(shapes, len(labels)))
    P = len(bank.order)
    rho = torch.randn(el.n_vertices, len(labels), generator=torch.Generator().manual_seed(0))

    def per_iteration(elements, every=25, checks=3):
        stamps = []
        solve(elements, rho, bank, every * checks, tol_gap=0, tol_energy=0, check_every=every,
              progress=lambda *_: stamps.append(time.perf_counter()))
        return min(b - a for a, b in zip(stamps, stamps[1:])) / every

    grid = per_iteration(el)
    sparse = per_iteration(dataclasses.replace(el, grid_shape=None))
    touched = bytes_per_iteration(el.n, len(labels), P)
    floor = floor_bytes_per_iteration(el.n_vertices, el.n, len(labels), P)
    return el.n, grid, sparse, touched, floor, _copy_bandwidth()


def _print_floors(resolution: int):
    """The iteration against the floor on the --resolution grid and on one of about a district tile's size."""
    import torch

    for cells in sorted({resolution, TILE_CELLS}):
        n, grid, sparse, touched, floor, bw = _iteration_floor(cells)
        print(f"solver iteration on a {n:,}-voxel grid (5 labels, {torch.get_num_threads()} threads): "
              f"{grid * 1e3:.1f} ms (sparse path {sparse * 1e3:.1f} ms). Copy bandwidth {bw / 1e9:.2f} GB/s. "
              f"Estimated traffic {touched / 2**20:.0f} MiB -> {touched / bw * 1e3:.1f} ms "
              f"({grid / (touched / bw):.1f}x); floor (every array streamed once) {floor / 2**20:.0f} MiB -> "
              f"{floor / bw * 1e3:.1f} ms ({grid / (floor / bw):.1f}x)")


# -- main ---------------------------------------------------------------------------------------

def _make_city(out: pathlib.Path, seed: int, size: str, views: int):
    cmd = [sys.executable, str(ROOT / "tools" / "make_city_views.py"), str(out), "--seed", str(seed), "--size", size,
           "--views", str(views), "--width", "320", "--height", "240", *DEGRADE]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def _fmt(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)) or (isinstance(x, float) and x >= 1000):
        return f"{int(x):,}"
    return f"{x:.{nd}f}"


COLUMNS = ["f@0.5", "f@1.0", "sem@0.5", "sem@1.0", "ground", "building", "roof", "vegetation", "h_min", "elements",
           "unknowns", "peak_mb", "seconds"]
CLASSES = ("ground", "building", "roof", "vegetation")


def _cell(row, column):
    """A table cell; per-class accuracy as '@0.5 % / @1 %'."""
    if column in CLASSES:
        return " / ".join(_fmt(row.get(f"{column}@{pct}")) for pct in (0.5, 1.0))
    return _fmt(row.get(column), {"seconds": 1, "peak_mb": 0}.get(column, 3))


def _ratio(a, b, column):
    if column in CLASSES:
        return " / ".join(_ratio(a, b, f"{column}@{pct}") for pct in (0.5, 1.0))
    x, y = a.get(column), b.get(column)
    return f"{x / y:.2f}" if isinstance(x, (int, float)) and isinstance(y, (int, float)) and y else "-"


def _label_rows(name, r):
    """A grid/FEM run as two rows: its volumetric labels, and the view labels (seconds incl. the labelling)."""
    views = {**r, **r.pop("views"), "seconds": r["seconds"] + r["label_seconds"]}
    return {f"{name}, volume labels": r, f"{name}, view labels": views}


def _print_table(rows, best):
    print("| method | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(_cell(r, c) for c in COLUMNS) + " |")
    for name, r in rows.items():
        if r is not best:
            print(f"| {name} / best TSDF | " + " | ".join(_ratio(r, best, c) for c in COLUMNS) + " |")


def city_table(city: pathlib.Path, fem: bool, finer: bool, crop: float):
    """Grid (and FEM) at the command line's defaults, with volumetric and with view labels; TSDF at 0.5x,
    1x, 2x the pixel footprint and at the grid's cell size; the best TSDF (semantic accuracy @1 %, then
    F@0.5 %) is marked, and every other row gets its ratios to it. With ``finer``: the grid (and FEM)
    at the automatic cell size, 2x finer and the pixel footprint on the central ``crop`` of the focus
    box (a finer full city takes hours and up to 8 GB on this machine), against the best TSDF on
    the same crop; their cost is extrapolated to the full city."""
    from hifi3d.core.fusion.domain import pixel_footprint
    from hifi3d.core.io import read_scene

    meta = json.loads((city / "ground_truth.json").read_text())
    footprint = pixel_footprint(read_scene(city / "views"))
    methods = ("grid", "fem") if fem else ("grid",)
    full = {m: _child(city, m) for m in methods}
    rows = {}
    for m in methods:
        rows.update(_label_rows(f"{m} (defaults)", dict(full[m])))
    grid_h = full["grid"]["cell_size"]
    tsdf = {f"TSDF {k:g}x footprint": (k * footprint, _child(city, "tsdf", cell_size=k * footprint))
            for k in TSDF_FOOTPRINTS}
    tsdf["TSDF at the grid's cell size"] = (grid_h, _child(city, "tsdf", cell_size=grid_h))
    best = max(tsdf, key=lambda k: (round(tsdf[k][1]["sem@1.0"], 3), tsdf[k][1]["f@0.5"]))
    rows.update({(f"**{k} (best)**" if k == best else k): r for k, (_, r) in tsdf.items()})
    print(f"\n{city.name}: seed {meta.get('seed')}, {meta['views']} views {meta['width']}x{meta['height']}, degradation "
          f"{meta.get('degradation')}; pixel footprint (median GSD) {footprint:.3f} m; F and semantic accuracy at "
          f"% of the focus-box diagonal, per class @0.5 % / @1 %; ratios to the best TSDF")
    _print_table(rows, tsdf[best][1])
    if not finer:
        return rows
    crop_rows = {}
    crop_best = _child(city, "tsdf", cell_size=tsdf[best][0], crop=crop)
    for m in methods:
        auto_h = full[m]["cell_size"]
        runs = {"automatic": _child(city, m, cell_size=auto_h, crop=crop)}
        runs["2x finer"] = _child(city, m, cell_size=auto_h / 2, crop=crop)
        runs["pixel footprint"] = _child(city, m, cell_size=footprint, crop=crop)
        auto, scale = runs["automatic"], full[m]["elements"] / runs["automatic"]["elements"]
        for name, r in runs.items():
            crop_rows.update(_label_rows(f"{m} {name} (crop)", r))
            # What the finer size adds over the automatic one on the crop, times the full/crop size ratio.
            row = {k: full[m][k] + (r[k] - auto[k]) * scale for k in ("elements", "unknowns", "peak_mb")}
            row["seconds"] = sum(full[m][k] + (r[k] - auto[k]) * scale for k in ("seconds", "label_seconds"))
            crop_rows[f"{m} {name}: full city, extrapolated"] = {"h_min": r["h_min"], **row}
    crop_rows[f"TSDF {best[5:]} (crop)"] = crop_best
    print(f"\n{city.name}, central {crop:g} of the focus box's ground area (scores on it; the extrapolated rows add "
          f"the crop's cost over its automatic run, times the full/crop element ratio, to the full automatic run; "
          f"view-label seconds included):")
    _print_table(crop_rows, crop_best)
    return rows


def band_table(city: pathlib.Path, rows: dict, crop: float):
    """The narrow band against the grid at the same h_min: both at the automatic cell size, 2x finer and
    the pixel footprint on the central ``crop`` of the focus box, and on the whole city at the
    automatic size (the grid's run in ``rows``) and at the pixel footprint (both measured: about 4 GB
    for the grid). Then band / grid: unknowns and seconds (view labelling included) as ratios, F and
    semantic accuracy as differences (view labels, the default; volume labels in brackets), and
    the iterations of the finest level and of the coarser ones."""
    from hifi3d.core.fusion.domain import pixel_footprint
    from hifi3d.core.io import read_scene

    grid_full, grid_views = rows["grid (defaults), volume labels"], rows["grid (defaults), view labels"]
    grid_full = {**grid_full, "views": {k: grid_views[k] for k in grid_views if "@" in k}}
    auto_h = grid_full["cell_size"]
    viewset = read_scene(city / "views")
    sizes = {"automatic": auto_h, "2x finer": auto_h / 2, "pixel footprint": pixel_footprint(viewset)}
    runs = {(m, name): _child(city, m, cell_size=h, crop=crop) for name, h in sizes.items() for m in ("grid", "band")}
    table, pairs = {}, {}
    for (m, name), r in runs.items():
        table.update(_label_rows(f"{m} {name} (crop)", dict(r)))
        pairs.setdefault(name + " (crop)", {})[m] = r
    for name in ("automatic", "pixel footprint"):
        band = _child(city, "band", cell_size=sizes[name])
        table.update(_label_rows(f"band {name}: full city", dict(band)))
        if name == "automatic":
            grid = grid_full
            table["grid automatic: full city (volume-label scores, seconds with the view labels)"] = {
                **grid, "seconds": grid["seconds"] + grid["label_seconds"]}
        else:
            grid = _child(city, "grid", cell_size=sizes[name])
            table.update(_label_rows(f"grid {name}: full city", dict(grid)))
        pairs[name + " (full city)"] = {"band": band, "grid": grid, "crop": 1.0, "h": sizes[name]}
    for name, h in sizes.items():
        pairs[name + " (crop)"].update(crop=crop, h=h)
    print(f"\n{city.name}: narrow band against the grid, on the central {crop:g} of the focus box and on the full city "
          "(volume-label seconds are the fusion's, view-label ones include the labelling):")
    print("| method | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for name, r in table.items():
        print(f"| {name} | " + " | ".join(_cell(r, c) for c in COLUMNS) + " |")
    print("\n| band / grid at the same h_min | h_min | unknowns | seconds | F@0.5 % - grid | sem@0.5 % - grid | "
          "sem@1 % - grid | iterations band / grid: finest (coarser) | auto picks |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, p in pairs.items():
        b, g = p["band"], p["grid"]
        seconds = (b["seconds"] + b["label_seconds"]) / (g["seconds"] + g["label_seconds"])

        def diff(k):
            if "views" not in g:
                return "-"
            return f"{b['views'][k] - g['views'][k]:+.3f} ({b[k] - g[k]:+.3f})"
        steps = " / ".join(f"{r['iterations']} ({r.get('coarse_iterations') or 0})" for r in (b, g))
        pick, cells = _auto_pick(city, viewset, p["h"], p["crop"])
        print(f"| {name} | {_fmt(b['h_min'])} | {b['unknowns'] / g['unknowns']:.3f} | {seconds:.2f} | "
              f"{diff('f@0.5')} | {diff('sem@0.5')} | {diff('sem@1.0')} | {steps} | {pick} ({cells:,} cells) |")
    _print_stages({f"{m} {name}": p[m] for name, p in pairs.items() if "full city" in name for m in ("band", "grid")})


CROSSOVER_CROPS = (0.125, 0.25, 0.5, 0.75, 1.0)        # at the automatic cell size
CROSSOVER_FOOTPRINT_CROPS = (0.0625, 0.125)            # at the pixel footprint


def crossover_table(city: pathlib.Path, rounds: int):
    """Where the band starts to beat the grid, by the grid's cell count: both at the automatic cell size on
    central parts of the focus box (CROSSOVER_CROPS; crop 1 is the whole city's automatic domain) and
    at the pixel footprint on smaller ones; ``rounds`` runs of each, the order alternating (grid, band,
    then band, grid) so that the shared machine's drift hits both; medians of the wall seconds (fusion
    and view labels) and of the CPU seconds, band / grid as the median of each round's ratio with its
    range. The last column is what discretisation 'auto' runs on that domain (domain.BAND_FROM_CELLS,
    set from this table)."""
    from hifi3d.core.fusion import FusionSettings
    from hifi3d.core.fusion.domain import pixel_footprint
    from hifi3d.core.fusion.pipeline import FusionProblem
    from hifi3d.core.io import read_scene

    import torch

    viewset = read_scene(city / "views")
    auto_h = FusionProblem(viewset, FusionSettings(discretisation="grid"), torch.device("cpu")).h
    domains = {f"automatic, crop {c:g}": (auto_h, c) for c in CROSSOVER_CROPS}
    domains.update({f"pixel footprint, crop {c:g}": (pixel_footprint(viewset), c) for c in CROSSOVER_FOOTPRINT_CROPS})
    runs = {name: {"grid": [], "band": []} for name in domains}
    for k in range(rounds):
        for name, (h, crop) in domains.items():
            for m in (("grid", "band") if k % 2 == 0 else ("band", "grid")):
                runs[name][m].append(_child(city, m, cell_size=h, crop=crop))

    def wall(r):
        return r["seconds"] + r["label_seconds"]

    def cpu(r):
        return sum(r["stage_cpu_seconds"].values())
    print(f"\n{city.name}: band against grid by the grid's cell count ({rounds} runs each, alternating; medians; "
          "seconds with the view labels; scores with the view labels):")
    print("| domain | h_min | grid cells | band elements | grid s | band s | band / grid s | grid CPU s | band CPU s | "
          "band / grid CPU | F@0.5 % grid / band | sem@1 % grid / band | auto picks |")
    print("|---" * 13 + "|")
    for name, (h, crop) in domains.items():
        g, b = runs[name]["grid"], runs[name]["band"]
        cells = []
        for f in (wall, cpu):
            ratios = [f(y) / f(x) for x, y in zip(g, b)]
            cells += [f"{np.median([f(r) for r in g]):.1f}", f"{np.median([f(r) for r in b]):.1f}",
                      f"{np.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})"]
        scores = [f"{g[0]['views'][k]:.3f} / {b[0]['views'][k]:.3f}" for k in ("f@0.5", "sem@1.0")]
        pick, _ = _auto_pick(city, viewset, h, crop)
        print(f"| {name} | {g[0]['h_min']:.3f} | {g[0]['elements']:,} | {b[0]['elements']:,} | " +
              " | ".join(cells + scores) + f" | {pick} |")


STAGES = ("data term", "coarser solves", "finest solve", "band set-up", "extraction", "smoothing", "decimation", "other")


def _print_stages(runs: dict):
    """CPU seconds per stage (fuse's stage_cpu_seconds; the view labels as the bench applies them after the
    fusion), the fusion's total without and with them, and band / grid per pair of columns."""
    runs = {name: r["stage_cpu_seconds"] for name, r in runs.items() if r.get("stage_cpu_seconds")}
    if not runs:
        return
    names = list(runs)
    rows = {stage: [runs[n].get(stage, 0.0) for n in names] for stage in STAGES}
    rows["fusion"] = [sum(runs[n].get(stage, 0.0) for stage in STAGES) for n in names]
    rows["view labels"] = [runs[n].get("view labels", 0.0) for n in names]
    rows["fusion + view labels"] = [a + b for a, b in zip(rows["fusion"], rows["view labels"])]
    pairs = [(i, i + 1) for i in range(0, len(names) - 1, 2)]
    print("\nCPU seconds per stage (all threads of the fusing process):")
    print("| stage | " + " | ".join(names) + "".join(f" | band / grid, {names[a].split(' ', 1)[1]}" for a, _ in pairs)
          + " |")
    print("|---" * (1 + len(names) + len(pairs)) + "|")
    for stage, values in rows.items():
        ratios = "".join(f" | {values[a] / values[b]:.2f}" if values[b] else " | -" for a, b in pairs)
        print(f"| {stage} | " + " | ".join(f"{v:.1f}" for v in values) + ratios + " |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--city", type=pathlib.Path, action="append", help="a make_city_views output folder (repeatable)")
    p.add_argument("--seeds", type=int, nargs="+", default=[23, 24], help="cities to render without --city")
    p.add_argument("--city64", type=pathlib.Path, help="a city with 64 views (for the scaling table)")
    p.add_argument("--resolution", type=int, default=30_000, help="finest cells over the focus box (scaling table)")
    p.add_argument("--no-fem", action="store_true", help="leave the FEM out of the main tables")
    p.add_argument("--no-scaling", action="store_true")
    p.add_argument("--finer", action="store_true",
                   help="also the automatic, 2x finer and pixel-footprint cell sizes on a crop (--crop)")
    p.add_argument("--crop", type=float, default=0.125, help="share of the focus box's ground area for --finer")
    p.add_argument("--cache", type=pathlib.Path, help="folder keeping the fused grid/FEM meshes for reruns")
    p.add_argument("--band", action="store_true",
                   help="also the narrow band against the grid at the automatic, 2x finer and pixel-footprint sizes")
    p.add_argument("--floor-only", action="store_true", help="only the solver iteration against the bandwidth floor")
    p.add_argument("--crossover", type=int, default=0, metavar="ROUNDS",
                   help="only the band against the grid by cell count (crossover_table), ROUNDS runs of each")
    p.add_argument("--worker", choices=("band", "fem", "grid", "tsdf"), help=argparse.SUPPRESS)
    p.add_argument("--cell-size", type=float, default=0.0, help=argparse.SUPPRESS)
    p.add_argument("--views", type=int, help=argparse.SUPPRESS)
    p.add_argument("--iterations", type=int, help=argparse.SUPPRESS)
    p.add_argument("--evaluate", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        args.method = args.worker
        return _run_method(args)

    global CACHE
    CACHE = args.cache
    if args.floor_only:
        import torch

        torch.set_num_threads(int(os.environ.get("HIFI3D_BENCH_THREADS", "2")))
        _print_floors(args.resolution)
        return 0
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="hifi3d-bench-"))
    cities = args.city or [_make_city(tmp / f"city{seed}", seed, "MEDIUM", 32) for seed in args.seeds]
    import torch

    torch.set_num_threads(int(os.environ.get("HIFI3D_BENCH_THREADS", "2")))

    print(f"machine: {os.cpu_count()} CPU cores, {os.sysconf('SC_PHYS_PAGES') * os.sysconf('SC_PAGE_SIZE') / 2**30:.1f} "
          f"GiB RAM, torch {torch.__version__}, {os.environ.get('HIFI3D_BENCH_THREADS', '2')} threads per method")
    if args.crossover:
        for city in cities:
            crossover_table(city, args.crossover)
        return 0
    for city in cities:
        t_city = time.perf_counter()
        print(f"\n{city.name}: the metric's ceiling: {json.dumps(ceiling(city))}")
        rows = city_table(city, not args.no_fem, args.finer, args.crop)
        if args.band:
            band_table(city, rows, args.crop)
        print(f"\n{city.name}: {time.perf_counter() - t_city:.0f} s for its table (child processes incl. evaluation)")

    if not args.no_scaling:
        city64 = args.city64 or _make_city(tmp / "city64", 0, "LARGE", 64)
        print(f"\nscaling (fixed 60 iterations, no early stop; seconds / peak MB; views at "
              f"{args.resolution // 2:,} cells, cells with 32 views):")
        print("| method | 16 views | 32 views | 64 views | 1x cells | 2x cells | 4x cells | 8x cells |")
        print("|---|---|---|---|---|---|---|---|")
        base_res = max(args.resolution // 8, 4000)
        for m in ("fem", "grid"):
            cells = []
            for nv in (16, 32, 64):
                r = _child(city64, m, args.resolution // 2, views=nv, iterations=60, evaluate=False)
                cells.append(f"{r['seconds']:.1f} / {r['peak_mb']:.0f}")
            for k in (1, 2, 4, 8):
                r = _child(city64, m, base_res * k, views=32, iterations=60, evaluate=False)
                cells.append(f"{r['seconds']:.1f} / {r['peak_mb']:.0f} ({r['elements']:,} el)")
            print(f"| {m} | " + " | ".join(cells) + " |")
    print()
    _print_floors(args.resolution)
    return 0


if __name__ == "__main__":
    sys.exit(main())
