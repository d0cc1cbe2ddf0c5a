"""Training pairs (input descriptor of a holed scan, target descriptor of the complete surface).

Only procedurally generated shapes (``core.synth.shapes``) are used: the meshes that ship with
pymeshlab and Blender are evaluation data. Per shape: a dense ground-truth sample (targets), then
several hole variants of a scanner-like input sample (``core.synth.holes``). Queries mimic what the
pipeline asks the network: points of the input near a hole, points inside a hole (where a coarser
level put its points), and a share of intact points so "nothing missing" is learnt too.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..completion import descriptor
from ..synth import holes, shapes

RADII = (0.2, 0.1, 0.05)
GT_POINTS = 60_000


@dataclass(frozen=True)
class GeneratorConfig:
    variants: int = 3              # hole variants per shape
    queries_per_radius: int = 16   # per variant and radius
    input_points: tuple = (8_000, 40_000)


def shape_pairs(seed_sequence: np.random.SeedSequence, cfg: GeneratorConfig, dcfg: descriptor.DescriptorConfig,
                families=shapes.TRAIN_FAMILIES):
    """All pairs of one shape: dict of V_in, D_in, V_gt, D_gt (uint8 / float16) and radius."""
    rng = np.random.default_rng(seed_sequence)
    mesh = shapes.random_shape(rng, str(rng.choice(families)))
    gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
    out = {"V_in": [], "D_in": [], "V_gt": [], "D_gt": [], "radius": []}
    gt_levels = {}
    for r in RADII:
        sub = gt[descriptor.voxel_subsample(gt, descriptor.level_spacing(r, dcfg))]
        gt_levels[r] = (sub, cKDTree(sub))
    for _ in range(cfg.variants):
        scan, _ = shapes.sample_surface(mesh, int(rng.integers(*cfg.input_points)), rng)
        removed = holes.random_holes(scan, rng)
        observed = holes.degrade(scan[~removed], rng)
        missing_tree = cKDTree(scan[removed])
        for r in RADII:
            sub = observed[descriptor.voxel_subsample(observed, descriptor.level_spacing(r, dcfg))]
            candidates = sub[descriptor.voxel_subsample(sub, r / 2)]
            near = missing_tree.query(candidates, distance_upper_bound=r)[0] < r
            m = cfg.queries_per_radius
            picks = [_pick(rng, candidates[near], m // 2), _pick(rng, candidates[~near], m // 4),
                     _pick(rng, scan[removed], m - m // 2 - m // 4)]
            queries = np.concatenate(picks).astype(np.float32)
            V_in, D_in = descriptor.compute(sub, cKDTree(sub), queries, r, dcfg)
            V_gt, D_gt = descriptor.compute(*gt_levels[r], queries, r, dcfg)
            for name, a in (("V_in", V_in), ("D_in", D_in), ("V_gt", V_gt), ("D_gt", D_gt)):
                out[name].append(a.astype(np.uint8 if name[0] == "V" else np.float16))
            out["radius"].append(np.full(len(queries), r, np.float32))
    return {k: np.concatenate(v) for k, v in out.items()}


def _pick(rng, points, count):
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    return points[rng.choice(len(points), size=min(count, len(points)), replace=False)]


def _worker(args):
    seed_sequence, cfg, dcfg, families = args
    return shape_pairs(seed_sequence, cfg, dcfg, families)


def generate(seed: int, count: int, cfg: GeneratorConfig, dcfg: descriptor.DescriptorConfig,
             families=shapes.TRAIN_FAMILIES, workers: int = 1, progress=None):
    """Pairs of ``count`` shapes; shape i uses child i of ``SeedSequence(seed)`` (order-independent)."""
    children = np.random.SeedSequence(seed).spawn(count)
    jobs = [(c, cfg, dcfg, tuple(families)) for c in children]
    if workers > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(workers) as pool:
            results = []
            for i, res in enumerate(pool.imap(_worker, jobs)):
                results.append(res)
                if progress:
                    progress((i + 1) / count, f"shape {i + 1}/{count}")
    else:
        results = []
        for i, job in enumerate(jobs):
            results.append(_worker(job))
            if progress:
                progress((i + 1) / count, f"shape {i + 1}/{count}")
    return {k: np.concatenate([r[k] for r in results]) for k in results[0]}
