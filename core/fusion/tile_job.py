"""A fusion job in tiles: the job's lattice, the views each tile loads, the tile tasks, and the welded mesh.

The coordinator reads the views once to fix the lattice (frame, cell size, bounds, floor class, the
data term's view count) exactly as the untiled job would, and which views' frusta meet each tile.
A tile task reads only those views from the scene folder, solves its block with the grid solver
on that lattice and keeps its core; a surface task extracts the cubes its tile owns from its core
and its neighbours' (tiling.py). The welded surface is finished (smoothed, labelled, decimated) as
the untiled job finishes its own. Tasks run on a Dask cluster or one after another in this process
(core/cluster.py), with the same result: each tile solves single-threaded either way.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..device import torch_device
from ..errors import InputError
from ..memory import PeakMemory, usable_bytes
from ..progress import as_progress
from ..types import SemanticMesh, ViewSet
from .data_term import sample_costs
from .domain import Lattice, to_local
from .face_labels import class_evidence
from .pipeline import FusionProblem, views_with_depth
from .settings import FusionSettings
from .solver import SolverResult
from .tiling import MAX_TILES, Tile, neighbours, parse_tiles, split, tile_surface, weld

# Cells of overlap on each side of a tile's core: from 2 to 16 the tiled city of bench/fusion_tiles.py stays within
# 0.001 of the untiled F and semantic accuracy (each tile's own stopping point, not the overlap); 4 keeps a margin.
DEFAULT_OVERLAP = 4
# Samples of the lattice that estimate the job's median view count (the data term's normalisation).
_SCALE_SAMPLES = 50_000
# The final face labelling runs as at most this many tasks of at least this many views each: a split fixed by
# the number of views alone, so that every runner sums the same parts; few enough that the per-task copies of
# the welded mesh's scores stay small, enough that a city's 32 views keep two workers busy.
_LABEL_TASKS = 16
_LABEL_MIN_VIEWS = 8


@dataclass
class TileSolution:
    """A tile's core: the solution x (cx, cy, nz, L) and the views' mean band distance, with its cost."""
    index: Tuple[int, int]
    corner: Tuple[int, int]
    x: np.ndarray
    sdf: np.ndarray
    seconds: float
    peak_mb: float
    iterations: int
    gap: float
    energy: float
    state_mb: float
    undecided: int
    views: int


class _TileProblem(FusionProblem):
    """One tile: the job's lattice, and the data term normalised by the job's view count, not the tile's."""

    def __init__(self, viewset, settings, device, lattice: Lattice):
        super().__init__(viewset, settings, device, lattice)
        self.view_scale = lattice.view_scale

    def _costs(self, points_normalised, progress, spacing=None):
        rho, count, sdf, sdf_count = self._samples(self.origin + points_normalised * self.h, self.h, progress, spacing)
        seen = count[count > 0]
        own = float(np.median(seen)) if len(seen) else 1.0
        return rho * (own / self.view_scale), sdf, sdf_count


def imported() -> bool:
    """Task: nothing but this module's import, which a worker then no longer pays on its first tile."""
    return True


def read_tile_views(source: str, indices: Sequence[int]) -> ViewSet:
    """The views ``indices`` of the scene at ``source``: only those, from a views folder."""
    from ..io import read_scene, read_views_folder
    from ..io.views_folder import VIEWS_JSON

    path = Path(source)
    if (path / VIEWS_JSON).is_file():
        return read_views_folder(path, only=indices, photos=False)
    scene = read_scene(path, photos=False)
    return ViewSet([scene.views[i] for i in indices], scene.class_names)


def solve_tile(source: str, settings: FusionSettings, lattice: Lattice, tile: Tile, indices: Sequence[int]):
    """Task: read the tile's views, solve its block single-threaded, keep its core. Errors name the tile."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        with PeakMemory() as peak:
            (sx, sy), nz = tile.solved, lattice.size[2]
            block = lattice.cells((sx[0], sy[0], 0), (sx[1], sy[1], nz))
            problem = _TileProblem(read_tile_views(source, indices), settings, torch_device(settings.device), block)
            x, sdf, result, est = problem.solve_grid_block(as_progress(None))
            cx, cy = tile.crop()
            x, sdf = np.ascontiguousarray(x[cx, cy]), np.ascontiguousarray(sdf[cx, cy])
        return TileSolution(tile.index, (tile.core[0][0], tile.core[1][0]), x, sdf,
                            round(time.perf_counter() - start, 3), round(peak.mb or 0.0, 1),
                            int(result.iterations), float(result.gap), float(result.energy), round(est / 2**20, 2),
                            int((x.max(-1) < 0.9).sum()), len(indices))
    except InputError as err:
        raise InputError(f"{tile.name}: {err}") from None
    except Exception as err:
        raise RuntimeError(f"{tile.name}: {type(err).__name__}: {err}") from err
    finally:
        torch.set_num_threads(threads)


def surface_task(tile: Tile, lattice: Lattice, class_names, *solutions: Optional[TileSolution]):
    """Task: the surface of the cubes ``tile`` owns (solutions in :data:`NEIGHBOURS` order, None beyond
    the lattice), with the tile's own cost figures."""
    blocks = [(s.corner, s.x, s.sdf) for s in solutions if s is not None]
    own = solutions[0]
    stats = dataclasses.replace(own, x=None, sdf=None)
    return tile_surface(tile, lattice.size, blocks, class_names, lattice.h, lattice.origin), stats


def evidence_task(vertices, faces, tolerance, floor, depth_agreement, lattice: Lattice, source: str,
                  indices: Sequence[int]):
    """Task: the class evidence (face_labels.class_evidence) of the views ``indices`` of the scene at ``source``
    that have depth, in the lattice's solving frame (as the untiled job labels with its own views)."""
    views = to_local(views_with_depth(read_tile_views(source, indices)), lattice.world_origin, lattice.rotation)
    return class_evidence(vertices, faces, views, tolerance, floor, depth_agreement=depth_agreement, closed=True)


def label_groups(n_views: int) -> List[List[int]]:
    """The views of each labelling task, in order."""
    per_task = max(_LABEL_MIN_VIEWS, -(-n_views // _LABEL_TASKS))
    return [list(range(k, min(k + per_task, n_views))) for k in range(0, n_views, per_task)]


def evidence_on(runner, lattice: Lattice, source: str, n_views: int):
    """face_labels.view_labels' ``evidence``, summed over groups of the scene's views run as tasks on ``runner``:
    the welded mesh's labelling is spread over the workers instead of rasterising every view here."""
    groups = label_groups(n_views)

    def evidence(vertices, faces, tolerance, floor, depth_agreement):
        scores = count = 0
        for part_scores, part_count in runner.map(evidence_task, (vertices, faces, tolerance, floor, depth_agreement,
                                                                  lattice), [(source, g) for g in groups]):
            scores, count = scores + part_scores, count + part_count      # in order: the same sums on any runner
        return scores, count

    return evidence


# -- planning on the coordinator ----------------------------------------------------------------

def _tile_bytes(problem: FusionProblem, size, counts, overlap: int) -> float:
    """The solver's state for the largest tile of a split (core plus overlap on both sides)."""
    cells = np.prod([min(-(-int(size[a]) // counts[a]) + 2 * overlap, int(size[a])) for a in (0, 1)]) * int(size[2])
    return problem.state_bytes(int(cells), int(cells))


def choose_tiles(problem: FusionProblem, overlap: int, budget: float) -> Tuple[int, int]:
    """The fewest tiles (the squarest of those) whose largest tile fits ``budget`` bytes; (1, 1) when the
    single solve does, or when no split does (the single solve then refuses with the cell size that fits)."""
    size = problem.size
    if problem.state_bytes(int(np.prod(size)), int(np.prod(size))) <= budget:
        return (1, 1)
    fits = [(n * m, abs(np.log(size[0] / n) - np.log(size[1] / m)), (n, m))
            for n in range(1, MAX_TILES + 1) for m in range(1, MAX_TILES + 1)
            if _tile_bytes(problem, size, (n, m), overlap) <= budget]
    return min(fits)[2] if fits else (1, 1)


def job_lattice(problem: FusionProblem, settings: FusionSettings) -> Lattice:
    """The untiled job's lattice, with the median number of views per observed sample estimated on up
    to 50,000 of its cells."""
    origin, size = problem.origin, tuple(int(n) for n in problem.size)
    n = int(np.prod(size))
    pick = np.sort(np.random.default_rng(0).choice(n, min(n, _SCALE_SAMPLES), replace=False))
    centres = origin + (np.stack(np.unravel_index(pick, size), -1) + 0.5) * problem.h
    _, count, _, _ = sample_costs(centres, problem.viewset, problem.L, problem.h, settings.data)
    seen = count[count > 0]
    return Lattice(problem.world_origin, problem.world_rotation, origin, float(problem.h), size, problem.floor,
                   float(problem.info["pixel_footprint"]), float(np.median(seen)) if len(seen) else 1.0)


def views_meeting(viewset: ViewSet, lattice: Lattice, tile: Tile, settings: FusionSettings) -> List[int]:
    """Indices of the views (of ``viewset``, the scene's own order and frame) whose frustum, cut at the
    deepest observation plus its band (uncut where the view sees sky), meets the tile's solved block:
    the views whose pixels the block's samples can project into. A box is outside a frustum when all
    its corners are outside one of the frustum's planes."""
    (sx, sy), nz = tile.solved, lattice.size[2]
    lo = lattice.origin + np.array([sx[0], sy[0], 0]) * lattice.h
    hi = lattice.origin + np.array([sx[1], sy[1], nz]) * lattice.h
    local = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    world = local @ lattice.rotation + lattice.world_origin          # x = R^T x' + origin, row-wise
    band = settings.data
    out = []
    for k, v in enumerate(viewset.views):
        if v.depth is None or not (v.valid_depth().any() or v.sky_mask().any()):
            continue
        cam = v.camera
        c = cam.to_camera(world)
        u = c @ cam.K[0]            # u z = fx x + s y + cx z
        w = c @ cam.K[1]
        z = c[:, 2]
        outside = [z <= 0, u < -0.5 * z, u > (cam.width - 0.5) * z, w < -0.5 * z, w > (cam.height - 0.5) * z]
        if not v.sky_mask().any():
            deepest = float(v.depth[v.valid_depth()].max())
            outside.append(z > deepest + max(band.band_cells * lattice.h, band.band_relative * deepest))
        if not any(o.all() for o in outside):
            out.append(k)
    return out


def _unfit_tile(plan, views, lattice, settings) -> Optional[str]:
    """Why the first tile that cannot be solved cannot be, or None."""
    for t, v in zip(plan, views):
        cells = int(np.prod([b - a for a, b in t.solved]) * lattice.size[2])
        if settings.max_elements and cells > settings.max_elements:
            return (f"{t.name} has {cells:,} cells (overlap included), over max_elements "
                    f"({settings.max_elements:,}); use more tiles or raise max_elements")
        if not v:
            return f"{t.name} is seen by no view; use fewer tiles"
    return None


def fuse_tiles(viewset: ViewSet, source, settings: Optional[FusionSettings] = None, tiles="auto",
               overlap: int = DEFAULT_OVERLAP, runner=None, progress=None) -> SemanticMesh:
    """Fuse ``viewset`` (read from the scene folder ``source``, which the tile tasks read again) in ``tiles``
    ('auto' or (N, M)) on ``runner`` (core/cluster.py; None = one after another in this process). 'auto'
    splits only when the single solve exceeds the memory a worker has, and (1, 1) is the untiled
    fuse. The mesh's info gains tiles, overlap_cells, per_tile_seconds and per_tile_peak_mb."""
    from ..cluster import InProcess

    from .. import fusion

    settings = settings or FusionSettings()
    settings.validate()
    counts = parse_tiles(tiles)
    runner = runner or InProcess()
    progress = as_progress(progress)
    if not isinstance(overlap, int) or overlap < 1:
        raise InputError(f"tile_overlap must be a whole number of cells, at least 1, got {overlap!r}")
    chosen = {}
    if settings.discretisation == "auto" and counts not in ("auto", (1, 1)):
        settings = dataclasses.replace(settings, discretisation="grid")     # tiles share the grid's lattice
        chosen = {"discretisation_choice": "automatic: tiles are solved on the grid"}
    if counts == "auto" and settings.discretisation not in ("auto", "grid"):
        counts = (1, 1)
    if counts not in ("auto", (1, 1)) and settings.discretisation != "grid":
        raise InputError(f"tiles need discretisation 'grid' (the FEM's adaptive mesh has no shared lattice), got "
                         f"'{settings.discretisation}'; set tiles to 1x1 or discretisation to 'grid'")
    start = time.perf_counter()
    auto = counts == "auto"
    if auto:
        # Only what the element budget allows as one solve is split; the untiled run refuses the rest.
        try:
            problem = FusionProblem(viewset, settings, torch_device(settings.device))
        except InputError:
            counts = (1, 1)
        else:       # 'auto' has resolved to the band only where the grid fits as one solve
            counts = (choose_tiles(problem, overlap, runner.memory_per_worker() or usable_bytes())
                      if problem.settings.discretisation == "grid" else (1, 1))
    elif counts != (1, 1):
        # Asked for tiles, the element budget applies to each tile (and the memory guard to each worker).
        problem = FusionProblem(viewset, dataclasses.replace(settings, max_elements=None),
                                torch_device(settings.device))
    if counts != (1, 1):
        progress(0.0, f"{counts[0]}x{counts[1]} tiles: the job's lattice")
        lattice = job_lattice(problem, settings)
        plan = split(lattice.size, counts, overlap)
        views = [views_meeting(viewset, lattice, t, settings) for t in plan]
        unfit = _unfit_tile(plan, views, lattice, settings)
        if unfit and not auto:
            raise InputError(unfit)
        if unfit:
            counts = (1, 1)         # no split serves: the untiled run gives its own answer
    if counts == (1, 1):
        mesh = fusion.fuse(viewset, settings, progress)     # the package's fuse, as every caller sees it
        mesh.info.update(tiles=[1, 1], per_tile_seconds=[mesh.info["seconds"]],
                         per_tile_peak_mb=[mesh.info["peak_memory_mb"]])
        return mesh
    tile_settings = dataclasses.replace(settings, bounds=None, cell_size=lattice.h, voxel_size=None, resolution=None,
                                        max_elements=None)
    results = runner.run(plan, lambda t, k: (solve_tile, str(source), tile_settings, lattice, t, views[k]),
                         lambda t: (surface_task, t, lattice, problem.class_names), neighbours(plan),
                         progress.sub(0.02, 0.9))
    pieces = [r[0] for r in results]
    stats: List[TileSolution] = [r[1] for r in results]
    progress(0.9, "welding the tiles")
    mesh, shares = weld(pieces, problem.class_names)
    cells = int(np.prod(lattice.size))
    problem.info.update(levels=1, h_min=round(lattice.h, 6), h_max=round(lattice.h, 6))
    result = SolverResult(None, max(s.iterations for s in stats), max(s.gap for s in stats),
                          sum(s.energy for s in stats))
    undecided = sum(s.undecided for s in stats)
    mesh = problem._finish(mesh, shares, np.ones((1, problem.L)), cells, cells, result.iterations, result,
                           max(s.state_mb for s in stats) * 2**20,
                           evidence_on(runner, lattice, str(source), len(viewset.views)))
    mesh.info.update(undecided_fraction=round(undecided / cells, 5), tiles=list(counts), overlap_cells=overlap,
                     per_tile_seconds=[s.seconds for s in stats], per_tile_peak_mb=[s.peak_mb for s in stats],
                     per_tile_views=[s.views for s in stats], seconds=round(time.perf_counter() - start, 3),
                     peak_memory_mb=max(s.peak_mb for s in stats), **chosen)
    progress(1.0, "fusion done")
    return mesh
