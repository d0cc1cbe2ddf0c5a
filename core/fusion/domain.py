"""The fusion domain: the frame the problem is solved in, the bounds of the observed surface, and
the cell size, all decided from the views and the settings before any data term is computed."""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Tuple

import numpy as np

from ..errors import InputError
from ..types import Camera, View, ViewSet, local_origin
from . import fem

# Cells over the observed bounds when the caller sets no size. On two generated cities other than
# the benchmark's (seeds 1, 2; its degradations) 200k / 300k gave F@0.5 % 0.965 / 0.973 and
# 0.961 / 0.970, semantic accuracy@0.5 % 0.938 / 0.950 and 0.938 / 0.948; 400k no more (0.971, 0.951).
AUTO_RESOLUTION = 300_000
# ... and at most this many, margins included: a capture with a far horizon (ground seen to hundreds
# of metres) otherwise fills the domain far beyond it; a city's automatic grid has about 1.35x.
AUTO_MAX_CELLS = 450_000
# Discretisation 'auto' takes the narrow band above this many grid cells at h_min (bench/fusion.py
# --crossover, docs/benchmarks.md "Narrow band"): from 126k cells up the band takes 0.5-0.8 of the
# grid's time, or ties where it holds over half the cells; below, it ties within the run-to-run spread
# or loses (1.06x at 100k cells) and either takes seconds.
BAND_FROM_CELLS = 120_000


def estimated_up(viewset: ViewSet):
    """World up from the cameras, or None when they do not tell.

    Photos are taken upright (little roll), so every camera's x axis is horizontal and up is the
    direction most orthogonal to all of them: the last right-singular vector of the stacked x
    axes, signed like the images' up (camera -y). It needs headings spread over more than about
    60° (three cameras or more; the x axes must span a plane, s1 > 0.3 s0, and nothing else, s2 <
    0.25 s1): cameras of one heading (a forward-facing capture, a nadir lawn-mower flight) leave a
    whole plane of candidates, chosen by noise."""
    if len(viewset) < 3:
        return None
    poses = np.stack([v.camera.world_from_camera[:3, :3] for v in viewset.views])
    _, s, vt = np.linalg.svd(poses[:, :, 0])
    if s[1] < 0.3 * s[0] or s[2] > 0.25 * s[1]:
        return None
    up = vt[2]
    return up if (poses[:, :, 1] @ up).sum() <= 0 else -up


def rotation_onto_z(up: np.ndarray) -> np.ndarray:
    """The rotation (Rodrigues) that takes the unit vector ``up`` onto +z."""
    axis, c = np.cross(up, [0.0, 0.0, 1.0]), float(up[2])
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def solving_frame(viewset: ViewSet, settings):
    """(origin, rotation) of the frame x' = rotation (x - origin) the problem is solved in.

    Geo-referenced scenes are solved near zero (the surface, the cells and the mesh are float32),
    and scenes whose cameras say that up is more than 30° from +z (a COLMAP frame, a y-up export)
    with z up, which the priors, the floor alignment and the boundary biases assume. Explicit
    bounds fix the frame's axes."""
    origin = local_origin(np.stack([v.camera.center for v in viewset.views]))
    up = estimated_up(viewset) if settings.up == "auto" and settings.bounds is None else None
    tilted = up is not None and up[2] < np.cos(np.radians(30))
    return origin, (rotation_onto_z(up) if tilted else np.eye(3))


def to_local(viewset: ViewSet, origin: np.ndarray, rotation: np.ndarray) -> ViewSet:
    """The views in the frame x' = rotation (x - origin)."""
    if not origin.any() and np.array_equal(rotation, np.eye(3)):
        return viewset
    views = []
    for v in viewset.views:
        pose = v.camera.world_from_camera.copy()
        pose[:3, :3] = rotation @ pose[:3, :3]
        pose[:3, 3] = rotation @ (pose[:3, 3] - origin)
        camera = Camera(v.camera.K, pose, v.camera.width, v.camera.height)
        views.append(View(v.name, camera, depth=v.depth, classes=v.classes, image=v.image))
    return ViewSet(views, viewset.class_names)


def observed_bounds(surface: np.ndarray):
    """(lo, hi) of the observed points without isolated depth outliers.

    Outliers scattered along the rays stretch plain percentiles far beyond the scene (on the
    benchmark city with 1 % outliers the 0.5 % quantile of z lay 28 m below the ground, doubling
    the domain and coarsening every cell); the surface is dense, so points alone in their cell of
    1/64 of the extent are dropped first. Then the 0.1 / 99.9 % quantiles keep the tallest roofs,
    which the 99.5 % quantile cut off."""
    lo, hi = np.percentile(surface, 0.5, 0), np.percentile(surface, 99.5, 0)
    dense = fem.consistent_points(surface, float((hi - lo).max()) / 64, 3)
    if len(dense) < 0.5 * len(surface):
        return lo, hi
    return np.percentile(dense, 0.1, 0), np.percentile(dense, 99.9, 0)


def aligned_floor(lo: float, h: float, heights: np.ndarray) -> float:
    """The grid's lowest z at or just below ``lo`` that puts its horizontal layers of cell centres (at
    floor + (i + 1/2) h) a quarter cell above the height where the observed points concentrate (the
    ground, flat roofs), on the planes' free side.

    A layer lying on such a plane sits where depth noise flips the sign of the observed distance,
    and the plane comes out rough and mislabelled. The points' circular mean height modulo h finds
    the planes (scattered surfaces have no preferred phase). Measured with the layer on the ground /
    a quarter cell above / half a cell above: benchmark city with the command line's defaults,
    semantic accuracy@0.5 % 0.757 / 0.898 / 0.896; the box test's wall-foot labels (grid) 0.25 /
    0.99 / 0.82. Vertical planes are not aligned: walls need not follow the axes."""
    phase = float(np.angle(np.exp(2j * np.pi * heights / h).mean())) / (2 * np.pi) * h
    return lo - float(np.mod(lo - (phase - 0.25 * h), h))


def pixel_footprint(viewset: ViewSet) -> float:
    """Median size (metres) of a pixel's footprint on the observed surfaces: z-depth / focal length."""
    sizes = [v.depth[v.valid_depth()][::97] / np.sqrt(v.camera.K[0, 0] * v.camera.K[1, 1]) for v in viewset.views]
    return float(np.median(np.concatenate(sizes)))


def cell_size(extent: np.ndarray, footprint: float, settings) -> float:
    """The finest cell size: ``cell_size`` (or its earlier name ``voxel_size``), else the one dividing
    the domain into ``resolution`` cells, else automatic: AUTO_RESOLUTION cells, at least
    ``min_cell_footprints`` pixel footprints (``footprint``) and at most AUTO_MAX_CELLS or
    ``max_elements`` with the margins. A grid at a chosen size over ``max_elements`` is refused
    here, before anything is allocated, with the size that fits."""
    chosen = settings.chosen_cell_size
    h = chosen or float(np.cbrt(np.prod(extent) / (settings.resolution or AUTO_RESOLUTION)))
    budget = settings.max_elements if settings.discretisation in ("auto", "grid") else None
    if chosen is None and settings.resolution is None:
        # Automatic: finer cells than the data resolve (about two pixel footprints, §8) only cost time.
        h = max(h, settings.min_cell_footprints * footprint)
        return grid_cell_size(extent, h, settings.margin_cells, min(budget or AUTO_MAX_CELLS, AUTO_MAX_CELLS))
    cells = float(np.prod(domain_cells(extent, h, settings.margin_cells)))
    if budget and cells > budget:
        asked = f"cell_size {h:.4g} m" if chosen else f"resolution {settings.resolution:,} (cell size {h:.4g} m)"
        fit = grid_cell_size(extent, h, settings.margin_cells, budget)
        raise InputError(f"{asked} gives {cells:,.0f} grid cells, over max_elements ({budget:,}); a cell_size of "
                         f"{round_up(fit)} m or more fits, or raise max_elements")
    return h


def automatic_discretisation(settings, cells: int, tile: bool, fits: bool) -> Tuple[str, str]:
    """What discretisation 'auto' runs on a domain whose grid at h_min has ``cells`` cells, and why:
    'band' above BAND_FROM_CELLS, else 'grid'; 'grid' too wherever the band cannot run (non-metric
    priors, ``tile``: one tile of a larger job's lattice) and where the grid does not ``fit`` in
    memory as one solve (tiled, or refused with the size that fits, as the grid is)."""
    if settings.prior_model != "metric":
        return "grid", "non-metric priors need the grid"
    if tile:
        return "grid", "a tile is solved on the grid"
    if not fits:
        return "grid", f"{cells:,} grid cells do not fit in memory as one solve"
    if cells > BAND_FROM_CELLS:
        return "band", f"{cells:,} grid cells, over {BAND_FROM_CELLS:,}"
    return "grid", f"{cells:,} grid cells, at most {BAND_FROM_CELLS:,}"


def domain_cells(extent: np.ndarray, h: float, margin: float) -> np.ndarray:
    """Cells per axis of a domain of cell size ``h`` over ``extent``: ``margin`` cells on either side
    and one more for the grid's floor alignment or the FEM lattice's half-cell offset."""
    return np.ceil(extent / h + 2 * margin + 1)


def fitting_size(count, h: float, limit: float) -> float:
    """The smallest size from ``h`` up at which ``count(size)`` (falling about as size^-3, like a
    cell count) is at most ``limit``. Margins do not shrink with the size, so one cube-root rescale
    undershoots on flat domains (a 1,000-cell budget gave 2,268 cells); this repeats it."""
    while count(h) > limit:
        h *= max(1.01, float(np.cbrt(count(h) / limit)))
    return h


def grid_cell_size(extent: np.ndarray, h: float, margin: float, budget: float) -> float:
    """The smallest cell size from ``h`` up whose grid, margins and floor alignment included, has at
    most ``budget`` cells."""
    return fitting_size(lambda size: float(np.prod(domain_cells(extent, size, margin))), h, budget)


def round_up(size: float) -> str:
    """``size`` rounded up to 3 significant digits, so that a size quoted in a message fits as typed."""
    digits = 2 - int(np.floor(np.log10(size)))
    return f"{np.ceil(size * 10.0 ** digits) / 10.0 ** digits:.{max(digits, 0)}f}"


@dataclass(frozen=True)
class Lattice:
    """One job's grid, fixed before any tile is solved, so that every tile's cells are the job's cells:
    the solving frame (x' = ``rotation`` (x - ``world_origin``)), the lower corner ``origin`` of cell
    (0, 0, 0) in that frame (centres at origin + (i + 1/2) h), the cell size ``h``, the cells per axis
    ``size``, the class the domain's bottom is biased to (``floor``), the pixel footprint, and
    ``view_scale``, the job's median number of views per observed sample that normalises the data
    term (a tile's own median differs from its neighbour's, and so would its solution in the overlap)."""
    world_origin: np.ndarray
    rotation: np.ndarray
    origin: np.ndarray
    h: float
    size: Tuple[int, int, int]
    floor: Optional[int]
    footprint: float
    view_scale: float

    def cells(self, lo, hi) -> "Lattice":
        """The sub-lattice of the cells lo <= i < hi (per axis, in this lattice's cells)."""
        lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
        return replace(self, origin=self.origin + lo * self.h, size=tuple(int(n) for n in hi - lo))
