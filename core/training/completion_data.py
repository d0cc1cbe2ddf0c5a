"""Training pairs (input descriptor of a holed scan, target descriptor of the complete surface).

Only generated shapes are used (procedural families and deformed Blender-like primitives,
``core.synth.shapes``): the meshes that ship with pymeshlab and Blender are evaluation data. Per
shape: a dense ground-truth sample (targets), then several hole variants of a scanner-like input
sample: most with a scanner's occlusion shadow plus ball holes (``completion_eval.scanner_holes``,
the kind the validation measures), the rest with ``core.synth.holes.random_holes``; every input is
thinned and given noise up to 0.3 % of the diagonal (``holes.degrade``). Queries mimic what the
pipeline asks the network: points of the input near a hole, points inside a hole (where a coarser
level put its points), and a share of intact points so "nothing missing" is learnt too.

Pairs are generated once into npz shards of ``shard_size`` shapes under a data directory, so later
runs (or a GPU) reuse them; shape i always uses child i of ``SeedSequence(seed)``, so a larger
``count`` only adds shards.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..completion import descriptor
from ..errors import InputError
from ..synth import holes, shapes
from .completion_eval import scanner_holes

RADII = (0.2, 0.1, 0.05)
GT_POINTS = 60_000
FIELDS = ("V_in", "D_in", "V_gt", "D_gt", "radius")


@dataclass(frozen=True)
class GeneratorConfig:
    variants: int = 3                 # hole variants per shape
    queries_per_radius: int = 16      # per variant and radius
    input_points: tuple = (8_000, 40_000)
    primitive_share: float = 0.35     # shapes that are deformed primitives rather than procedural families
    scanner_share: float = 0.65       # variants with an occlusion shadow and ball holes, as the validation has
    shadow_fraction: tuple = (0.03, 0.12)


def training_shape(rng: np.random.Generator, cfg: GeneratorConfig, families=shapes.TRAIN_FAMILIES):
    """A procedural shape of ``families`` or, with ``cfg.primitive_share``, a deformed primitive (a
    share of 0 draws nothing, so the pairs of a procedural-only generator are reproduced)."""
    if cfg.primitive_share and rng.random() < cfg.primitive_share:
        return shapes.deformed_primitive(rng)
    return shapes.random_shape(rng, str(rng.choice(families)))


def hole_mask(scan, normals, occluders, rng, cfg: GeneratorConfig) -> np.ndarray:
    """Removed mask of one variant: scanner shadow + balls, or ``random_holes`` (a share of 0 draws nothing)."""
    if cfg.scanner_share and rng.random() < cfg.scanner_share:
        return scanner_holes(scan, normals, occluders, rng, cfg.shadow_fraction)
    return holes.random_holes(scan, rng)


def shape_pairs(seed_sequence: np.random.SeedSequence, cfg: GeneratorConfig, dcfg: descriptor.DescriptorConfig,
                families=shapes.TRAIN_FAMILIES):
    """All pairs of one shape: dict of V_in, D_in, V_gt, D_gt (uint8 / float16) and radius."""
    rng = np.random.default_rng(seed_sequence)
    mesh = training_shape(rng, cfg, families)
    gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
    out = {name: [] for name in FIELDS}
    gt_levels = {}
    for r in RADII:
        sub = gt[descriptor.voxel_subsample(gt, descriptor.level_spacing(r, dcfg))]
        gt_levels[r] = (sub, cKDTree(sub))
    for _ in range(cfg.variants):
        scan, normals = shapes.sample_surface(mesh, int(rng.integers(*cfg.input_points)), rng)
        removed = hole_mask(scan, -normals, gt, rng, cfg)  # the shapes' meshes wind inward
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


def _concat(results):
    return {k: np.concatenate([r[k] for r in results]) for k in FIELDS}


def generate(seed: int, count: int, cfg: GeneratorConfig, dcfg: descriptor.DescriptorConfig,
             families=shapes.TRAIN_FAMILIES, workers: int = 1, first: int = 0):
    """Pairs of shapes ``first .. count - 1``; shape i uses child i of ``SeedSequence(seed)``."""
    children = np.random.SeedSequence(seed).spawn(count)[first:]
    jobs = [(c, cfg, dcfg, tuple(families)) for c in children]
    if workers > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(workers) as pool:
            return _concat(pool.map(_worker, jobs))
    return _concat([_worker(job) for job in jobs])


@dataclass(frozen=True)
class DataSet:
    """Where one cached set lives and what defines it: shards ``{name}_{k:04d}.npz`` of ``shard_size``
    shapes, drawn from ``seed`` with ``families``."""

    directory: Path
    name: str
    seed: int
    families: tuple
    cfg: GeneratorConfig
    dcfg: descriptor.DescriptorConfig
    shard_size: int = 20

    def manifest(self) -> dict:
        return {"seed": self.seed, "families": list(self.families), "shard_size": self.shard_size,
                "generator": json.loads(json.dumps(asdict(self.cfg))), "descriptor": asdict(self.dcfg),
                "radii": list(RADII), "gt_points": GT_POINTS}

    def _check_manifest(self):
        path = self.directory / f"{self.name}.json"
        if path.exists():
            if json.loads(path.read_text()) != self.manifest():
                raise InputError(f"the cached data in {path.parent} was generated with other settings than "
                                 f"{self.name} asks for ({path.name}); use another data directory or the same "
                                 "seed and generator settings")
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(self.manifest(), indent=2) + "\n")

    def shard_path(self, k: int) -> Path:
        return self.directory / f"{self.name}_{k:04d}.npz"

    def build(self, count: int, workers: int = 1, deadline: float | None = None, progress=None) -> int:
        """Generate the missing shards of the first ``count`` shapes (until ``deadline``, a
        ``time.time()``); returns the number of shapes cached in contiguous shards."""
        self._check_manifest()
        shards = -(-count // self.shard_size)
        for k in range(shards):
            path = self.shard_path(k)
            if path.exists():
                continue
            if deadline is not None and time.time() > deadline:
                break
            stop = min((k + 1) * self.shard_size, count)
            pairs = generate(self.seed, stop, self.cfg, self.dcfg, self.families, workers, first=k * self.shard_size)
            partial = path.with_name(path.stem + ".partial.npz")
            np.savez_compressed(partial, shapes=np.array([k * self.shard_size, stop]), **pairs)
            os.replace(partial, path)
            if progress:
                progress(f"{self.name} shapes {stop}/{count}")
        return self.cached_shapes()

    def cached_shapes(self) -> int:
        shapes_done, k = 0, 0
        while self.shard_path(k).exists():
            with np.load(self.shard_path(k)) as shard:
                shapes_done = int(shard["shapes"][1])
            k += 1
        return shapes_done

    def load(self, max_shapes: int | None = None) -> dict:
        """The contiguous cached shards (at most ``max_shapes`` shapes), concatenated."""
        results, k = [], 0
        while self.shard_path(k).exists() and (max_shapes is None or k * self.shard_size < max_shapes):
            with np.load(self.shard_path(k)) as shard:
                results.append({name: shard[name] for name in FIELDS})
            k += 1
        if not results:
            raise InputError(f"no cached {self.name} data in {self.directory}; generate it first (give more "
                             "data minutes)")
        return _concat(results)
