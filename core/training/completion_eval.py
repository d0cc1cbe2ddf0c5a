"""Hole-filling protocol and metrics shared by the benchmark and the tests.

A mesh is normalised (bounding-box diagonal 1), sampled at ``points`` surface points and given
spherical holes; the removed samples are the hole ground truth. Metrics (lengths in units of the
diagonal, as in shared/design/kaplan_completion.md section 6.1):

- hole recall@t: share of removed samples within t of the output (input + new points);
- new-point precision@t: share of new points within t of the true surface (a dense sample);
- stray: share of new points farther than ``stray_distance`` from every removed sample;
- F1@t and Chamfer-L1 (x1000) of the whole output against 16,384 uniform surface samples;
- fringe (open scans): share of new points within 2 input spacings of the scan's open border and
  farther than that from every removed sample.

``validation_cases`` builds the generated validation set that every completion setting is chosen
on: procedural shapes and deformed Blender-like primitives, seeds that no training set uses, each
with a scanner's occlusion shadow (up to 12 % of the surface) and ball holes; ``open_scan_cases``
builds one-sided range scans of the same kind of shapes and ``sparse_cases`` low-poly vertex clouds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..synth import holes, shapes
from ..types import TriMesh

GT_POINTS = 16_384
DENSE_POINTS = 200_000
# Training draws from SeedSequence(0) and SeedSequence(1); validation from these, never trained on.
VALIDATION_SEED = 7_301_955
OPEN_SCAN_SEED = 7_301_956
SPARSE_SEED = 7_301_957
VALIDATION_FAMILIES = shapes.TRAIN_FAMILIES + shapes.HELD_OUT_FAMILIES


@dataclass
class Case:
    """One validation cloud: its name, observed points, the removed samples (hole ground truth),
    the 16,384-point and dense surface samples, and for open scans the open border's points."""

    name: str
    observed: np.ndarray
    removed: np.ndarray
    gt: np.ndarray
    dense: np.ndarray
    border: np.ndarray | None = None

    @property
    def hole_fraction(self) -> float:
        return len(self.removed) / (len(self.removed) + len(self.observed))


def validation_shape(rng: np.random.Generator, i: int) -> tuple[str, TriMesh]:
    """Shape ``i`` of a validation set: procedural families and deformed primitives in turn."""
    if i % 2:
        kind = shapes.PRIMITIVES[(i // 2) % len(shapes.PRIMITIVES)]
        return f"{kind}*", shapes.deformed_primitive(rng, kind)
    family = VALIDATION_FAMILIES[(i // 2) % len(VALIDATION_FAMILIES)]
    return family, shapes.random_shape(rng, family)


def _surface(mesh: TriMesh, rng, points: int):
    """Scan samples with outward normals, GT and dense samples (the shapes' meshes wind inward)."""
    scan, normals = shapes.sample_surface(mesh, points, rng)
    gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
    dense, _ = shapes.sample_surface(mesh, DENSE_POINTS, rng)
    return scan, -normals, gt, dense


def scanner_holes(scan, normals, dense, rng, shadow_fraction=(0.03, 0.12), balls: int = 2,
                  ball_radius=(0.03, 0.07)) -> np.ndarray:
    """Removed mask: one occlusion shadow from a random viewpoint plus ``balls`` ball holes."""
    removed = holes.occlusion_shadow(scan, normals, dense, rng, shadow_fraction)
    if balls:
        removed |= holes.ball_holes(scan, rng, balls, ball_radius)
    return removed


def validation_cases(count: int = 16, points: int = 20_000, seed: int = VALIDATION_SEED, noise: float = 0.0,
                     shadow_fraction=(0.03, 0.12)):
    """``count`` generated validation clouds (``Case``) with an occlusion shadow and two ball holes;
    ``noise`` is the Gaussian sigma added to the observed points (units of the diagonal)."""
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        name, mesh = validation_shape(rng, i)
        scan, normals, gt, dense = _surface(mesh, rng, points)
        removed = scanner_holes(scan, normals, dense, rng, shadow_fraction)
        observed = scan[~removed]
        if noise:
            observed = observed + rng.normal(scale=noise, size=observed.shape).astype(np.float32)
        yield Case(f"v{i}:{name}", observed.astype(np.float32), scan[removed], gt, dense)


def no_hole_cases(count: int = 4, points: int = 20_000, seed: int = VALIDATION_SEED + 10):
    """Complete generated clouds without any hole: a completion should add (almost) nothing."""
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        name, mesh = validation_shape(rng, i)
        scan, _, gt, dense = _surface(mesh, rng, points)
        yield Case(f"n{i}:{name}", scan, np.zeros((0, 3), np.float32), gt, dense)


def open_scan_cases(count: int = 6, points: int = 30_000, seed: int = OPEN_SCAN_SEED, balls: int = 1):
    """One-sided range scans of generated shapes from a random viewpoint, each with ``balls`` ball
    holes inside the scanned side. The scan's own shadows (surface facing the scanner behind an
    overhang) count as holes, like the ball holes; its open border is where it meets surface that
    faces away from the scanner (the silhouette). A completion must leave that border open."""
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        name, mesh = validation_shape(rng, i)
        scan, normals, gt, dense = _surface(mesh, rng, points)
        viewpoint, target = holes.camera(rng, scan)
        facing = holes.front_facing(normals, scan, viewpoint)
        seen = facing & ~holes.occluded_from(scan, normals, dense, viewpoint, target, 0.004, 0.01)
        spacing = float(np.median(cKDTree(scan).query(scan, k=5)[0][:, 4])) / 1.13
        border = scan[seen][cKDTree(scan[~facing]).query(scan[seen])[0] < 1.5 * spacing]
        # interior ball holes only: a ball that reaches the border would merge hole and border
        inside = np.flatnonzero(seen)[cKDTree(border).query(scan[seen])[0] > 0.08]
        removed = facing & ~seen
        if balls and len(inside):
            centres = scan[rng.choice(inside, size=min(balls, len(inside)), replace=False)]
            removed |= seen & holes.ball_holes(scan, rng, balls, (0.03, 0.05), centres=centres)
        yield Case(f"o{i}:{name}", scan[seen & ~removed], scan[removed], gt, dense, border=border)


def low_poly(mesh: TriMesh, vertices: int) -> TriMesh:
    """``mesh`` decimated (pymeshlab's quadric edge collapse) to about ``vertices`` vertices: a
    low-poly model, whose vertices are dense at details and sparse on flat parts."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices.astype(np.float64), face_matrix=mesh.faces))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=2 * vertices, preservenormal=True)
    return TriMesh(ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix())


def sparse_cases(count: int = 4, vertices: int = 2_800, seed: int = SPARSE_SEED):
    """The vertices of low-poly generated shapes (``low_poly``) with a ball hole around the vertex
    farthest from the centre (the end of a thin part where there is one)."""
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        name, mesh = validation_shape(rng, 2 * i)
        mesh = shapes.normalise_mesh(low_poly(mesh, vertices))
        cloud = mesh.vertices.astype(np.float32)
        gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
        dense, _ = shapes.sample_surface(mesh, DENSE_POINTS, rng)
        tip = cloud[np.argmax(np.linalg.norm(cloud - np.median(cloud, 0), axis=1))]
        removed = holes.ball_holes(cloud, rng, 1, (0.06, 0.08), centres=tip[None])
        yield Case(f"s{i}:{name}", cloud[~removed], cloud[removed], gt, dense)


def holed_sample(mesh: TriMesh, rng: np.random.Generator, points: int = 20_000, hole_count: int = 3,
                 radius_range=(0.03, 0.07)):
    """(observed (N, 3), removed (M, 3), ground-truth sample, dense sample) of a normalised mesh."""
    mesh = shapes.normalise_mesh(mesh)
    scan, _ = shapes.sample_surface(mesh, points, rng)
    removed = holes.ball_holes(scan, rng, hole_count, radius_range)
    gt, _ = shapes.sample_surface(mesh, GT_POINTS, rng)
    dense, _ = shapes.sample_surface(mesh, DENSE_POINTS, rng)
    return scan[~removed], scan[removed], gt, dense


def _f1(precision, recall):
    return 2 * precision * recall / max(precision + recall, 1e-12)


def hole_metrics(output: np.ndarray, is_new: np.ndarray, removed: np.ndarray, gt: np.ndarray,
                 dense: np.ndarray, stray_distance: float = 0.02, border: np.ndarray | None = None) -> dict:
    """Metrics of a completed cloud (see the module docstring)."""
    new = output[is_new]
    out_tree = cKDTree(output)
    d_removed = out_tree.query(removed)[0] if len(removed) else np.zeros(0)
    d_new_surface = cKDTree(dense).query(new)[0] if len(new) else np.zeros(0)
    d_new_hole = cKDTree(removed).query(new)[0] if len(new) and len(removed) else np.full(len(new), np.inf)
    d_out_gt = cKDTree(gt).query(output)[0]
    d_gt_out = out_tree.query(gt)[0]
    result = {
        "hole_recall@1%": float(np.mean(d_removed < 0.01)) if len(removed) else 1.0,
        "new_precision@1%": float(np.mean(d_new_surface < 0.01)) if len(new) else float("nan"),
        "stray": float(np.mean(d_new_hole > stray_distance)) if len(new) else 0.0,
        "new_points": int(len(new)),
        "chamfer_l1_x1000": float(500 * (d_out_gt.mean() + d_gt_out.mean())),
    }
    for t, name in ((0.005, "f1@0.5%"), (0.01, "f1@1%")):
        result[name] = _f1(float(np.mean(d_out_gt < t)), float(np.mean(d_gt_out < t)))
    if border is not None:
        observed = output[~is_new]
        spacing = float(np.median(cKDTree(observed).query(observed, k=5)[0][:, 4])) / 1.13
        near_border = cKDTree(border).query(new)[0] < 2 * spacing if len(new) else np.zeros(0, bool)
        result["fringe"] = float(np.mean(near_border & (d_new_hole > 2 * spacing))) if len(new) else 0.0
    return result
