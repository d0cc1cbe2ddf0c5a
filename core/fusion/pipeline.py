"""One fusion job: ``fuse``, its input checks, and the grid and FEM drivers around the shared solver."""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import replace
from functools import cached_property
from typing import Optional

import numpy as np
import torch
from scipy import ndimage

from ..device import torch_device
from ..errors import InputError
from ..memory import PeakMemory, check_memory, usable_bytes
from ..progress import as_progress
from ..types import SemanticMesh, ViewSet
from . import fem, nonmetric, solver
from .solver import SolverState
from .data_term import sample_costs, view_evidence
from .domain import (Lattice, aligned_floor, automatic_discretisation, cell_size, domain_cells, fitting_size,
                     grid_cell_size, observed_bounds, pixel_footprint, round_up, solving_frame, to_local)
from .extraction import decimate, label_by_orientation, marching_tetrahedra, smooth
from .face_labels import view_labels
from .grid import (brick_elements, coarse_costs, coarse_shape, extract_grid, grid_elements, parent_cells,
                   prolong_state, prolong_to_bricks)
from .settings import FusionSettings
from .wulff import ShapeBank, free_interface_shapes, pair_shapes, redundant_pairs

_MAX_SURFACE_POINTS = 200_000
_GRID_ITERATIONS = 800
_GRID_COARSE_MIN = 4       # cells per axis the warm-start grid needs at least
_BAND_BRICK = 4            # the band's bricks (cells per axis): 3-4 pad a thin band least and iterate fastest
_FEM_ITERATIONS = 400
_FEM_COARSE_ITERATIONS = 75


def fuse(viewset: ViewSet, settings: Optional[FusionSettings] = None, progress=None) -> SemanticMesh:
    """Fuse the views' depth (and class) maps into a watertight, labelled, outward-oriented mesh."""
    settings = settings or FusionSettings()
    settings.validate()
    progress = as_progress(progress)
    device = torch_device(settings.device)
    start, cpu = time.perf_counter(), time.process_time()
    with PeakMemory() as peak:
        problem = FusionProblem(viewset, settings, device)
        if problem.settings.discretisation == "grid":
            mesh = problem.solve_grid(progress)
        elif problem.settings.discretisation == "band":
            mesh = problem.solve_band(progress)
        else:
            mesh = problem.solve_fem(progress)
    mesh.info["seconds"] = round(time.perf_counter() - start, 3)
    stages = mesh.info.setdefault("stage_cpu_seconds", {})
    stages["other"] = round(time.process_time() - cpu - sum(stages.values()), 3)
    # measured (the views already loaded included); state_memory_mb is the solver's own estimate
    measured = peak.mb
    mesh.info["peak_memory_mb"] = round(measured if measured is not None else mesh.info["state_memory_mb"], 2)
    progress(1.0, "fusion done")
    return mesh


def check_viewset(viewset: ViewSet):
    """Raise InputError for an empty or inconsistent view set; returns the label names."""
    if viewset is None or len(viewset) == 0:
        raise InputError("the view set is empty: give a views folder, COLMAP workspace or cameras with depth maps")
    labels = viewset.labels
    n_classes = len(labels) - 1
    if "free" in labels[1:]:
        raise InputError(f"class_names: index 0 is free space, so 'free' cannot name an occupied class, got {labels}")
    if not any(v.valid_depth().any() for v in viewset.views):
        raise InputError("no view has a valid depth measurement (all depth maps are missing, zero or NaN)")
    for v in viewset.views:
        shape = (v.camera.height, v.camera.width)
        if v.depth is not None and v.depth.shape != shape:
            raise InputError(f"view '{v.name}': depth has shape {v.depth.shape} but the camera is "
                             f"{v.camera.width}x{v.camera.height}")
        if v.classes is None:
            continue
        if v.classes.shape[:2] != shape:
            raise InputError(f"view '{v.name}': classes have shape {v.classes.shape} but the camera is "
                             f"{v.camera.width}x{v.camera.height}")
        if v.classes.ndim == 3 and v.classes.shape[2] != n_classes:
            raise InputError(f"view '{v.name}': classes have {v.classes.shape[2]} channels but class_names "
                             f"lists {n_classes} occupied classes {labels[1:]}")
        if v.classes.ndim == 2:
            bad = (v.classes > n_classes) & (v.classes != 255)
            if bad.any():
                raise InputError(f"view '{v.name}': class labels up to {int(v.classes[bad].max())} but "
                                 f"class_names has only {len(labels)} entries")
    return labels


def surface_points(viewset: ViewSet, n_classes: int, limit: int = _MAX_SURFACE_POINTS):
    """Observed 3D points (a regular subsample of every view's valid pixels) and their (N, n_classes)
    class probabilities (uniform where a view has no class map)."""
    total = sum(int(v.valid_depth().sum()) for v in viewset.views)
    stride = max(1, int(np.ceil(total / limit)))
    points, scores = [], []
    for v in viewset.views:
        valid = v.valid_depth()
        pix = v.camera.pixel_grid()[valid][::stride]
        points.append(v.camera.unproject(pix, v.depth[valid][::stride]))
        scores.append(v.class_probabilities(n_classes)[valid][::stride])
    return np.concatenate(points), np.concatenate(scores)


def floor_class(labels, surface: np.ndarray, scores: np.ndarray):
    """The class the domain's bottom is biased to: 'ground' when the class table names it; else, when
    the lowest tenth of the observed points spans at least half of the scene's horizontal extent (a
    floor, not the underside of an object), the occupied class most observed there; else None.

    Without that bias a thin floor band of a class loses to the class under the rest of the scene
    (with the box test's classes renamed from ground/building/... its ground came out 'building' on
    the grid), while under a floating object it would grow a slab where no view looks."""
    if "ground" in labels:
        return labels.index("ground")
    low = surface[:, 2] <= np.quantile(surface[:, 2], 0.1)
    span = np.ptp(surface[low, :2], 0).prod() / max(np.ptp(surface[:, :2], 0).prod(), 1e-20)
    return 1 + int(np.argmax(scores[low].sum(0))) if span >= 0.5 else None


def _mean_sdf(sdf_sum: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Mean of the views' truncated signed distances, NaN where no view's band holds the sample."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, sdf_sum / count, np.nan)


def views_with_depth(viewset: ViewSet) -> ViewSet:
    """The views that carry a depth map. A COLMAP workspace often lacks some (images its stereo step
    skipped or failed on); they hold no evidence, so they are left out rather than refused."""
    return ViewSet([v for v in viewset.views if v.depth is not None], viewset.class_names)


def _lumped_mass(mesh) -> np.ndarray:
    """Each vertex's share of the volume (sum of |T|/4 over its tets): s^3 on a lattice of spacing s."""
    return np.bincount(mesh.tets.reshape(-1), np.repeat(mesh.vol / 4, 4), len(mesh.vertices))


class FusionProblem:
    def __init__(self, viewset: ViewSet, settings, device, lattice: Optional[Lattice] = None):
        """``lattice``: the grid of a larger job this problem is one tile of (tile_job.py), in place of
        the frame, bounds, cell size and floor class that these views alone would give."""
        # Index 0 is free space whatever the views call it; the prior table knows it as 'free'.
        self.class_names = check_viewset(viewset)
        self.labels = ["free"] + self.class_names[1:]
        kept = views_with_depth(viewset)
        skipped = len(viewset) - len(kept)
        self.world_origin, self.world_rotation = (solving_frame(kept, settings) if lattice is None
                                                  else (lattice.world_origin, lattice.rotation))
        viewset = to_local(kept, self.world_origin, self.world_rotation)
        self.viewset, self.settings, self.device = viewset, settings, device
        self.L = len(self.labels)
        self.surface, scores = surface_points(viewset, self.L - 1)
        if lattice is not None:
            lo, hi = lattice.origin, lattice.origin + np.asarray(lattice.size) * lattice.h
        elif settings.bounds is not None:
            lo, hi = (np.asarray(b, float) - self.world_origin for b in settings.bounds)
            if not np.all(hi > lo):
                raise InputError(f"bounds must have min < max on every axis, got {settings.bounds}")
        else:
            lo, hi = observed_bounds(self.surface)
        self.extent = np.maximum(hi - lo, 1e-6)
        footprint = pixel_footprint(viewset) if lattice is None else lattice.footprint
        self.h = h = cell_size(self.extent, footprint, settings) if lattice is None else lattice.h
        # The grid's unknowns sit at cell centres, half a cell off the bounds, and its vertical layers
        # follow the dominant horizontal planes (aligned_floor). The FEM lattice keeps its vertices
        # half a cell off the bounds: its small-object test (1.4-cell trees) lost 5 of 9 trees with the
        # aligned floor, a shift of 0.1 cells, so its refinement is too sensitive to that phase yet.
        fem_offset = 0.5 * (settings.discretisation == "fem")
        self.origin = lo - (settings.margin_cells + fem_offset) * h
        if settings.discretisation != "fem":
            self.origin[2] = aligned_floor(self.origin[2], h, self.surface[:, 2])
        self.size = np.ceil((hi - self.origin) / h + settings.margin_cells + fem_offset)
        if lattice is not None:     # the job's own cells: its margins and floor alignment are already in
            self.origin, self.size = lattice.origin.copy(), np.asarray(lattice.size, float)
        shapes = pair_shapes(self.labels, settings.priors, settings.regularisation)
        skip = redundant_pairs(shapes, self.L) if settings.prior_model == "metric" else []
        self.shapes = ShapeBank(shapes, device, skip=skip)
        self.P = len(self.shapes.order)
        self.floor = floor_class(self.labels, self.surface, scores) if lattice is None else lattice.floor
        choice = {}
        if settings.discretisation == "auto":
            cells = int(np.prod(self.size))
            # the band's worst case: bricks over every cell, and its finest solution besides
            fits = self.state_bytes(cells, cells) + self._band_solution_bytes(cells) <= usable_bytes()
            resolved, why = automatic_discretisation(settings, cells, lattice is not None, fits)
            self.settings = settings = replace(settings, discretisation=resolved)
            choice = {"discretisation_choice": f"automatic: {why}"}
        # The domain is that of the solving frame (axis-aligned there), placed at the world origin.
        self.info = {"discretisation": settings.discretisation, **choice, "cell_size": round(h, 6),
                     "pixel_footprint": round(footprint, 6),
                     "domain_min": (self.world_origin + self.origin).round(4).tolist(),
                     "domain_max": (self.world_origin + self.origin + self.size * h).round(4).tolist(),
                     "views_without_depth": skipped, "up": self.world_rotation[2].round(6).tolist()}

    # -- shared pieces --------------------------------------------------------------------------
    @cached_property
    def evidence(self):
        """The views' data-term inputs (data_term.view_evidence), shared by every level's samples."""
        return view_evidence(self.viewset, self.L, self.settings.data)

    @contextmanager
    def _stage(self, name):
        """Adds the block's CPU time (all threads) to info['stage_cpu_seconds'][name]: on a shared machine
        the wall time measures the waiting too."""
        start = time.process_time()
        try:
            yield
        finally:
            stages = self.info.setdefault("stage_cpu_seconds", {})
            stages[name] = round(stages.get(name, 0.0) + time.process_time() - start, 3)

    def _samples(self, points, cell, progress, spacing=None):
        """data_term.sample_costs of ``points`` (the solving frame) at ``cell``, on the prepared views."""
        with self._stage("data term"):
            return sample_costs(points, self.viewset, self.L, cell, self.settings.data, progress, spacing,
                                self.evidence)

    def _costs(self, points_normalised, progress, spacing=None):
        """(rho, summed band signed distance, its view count) of the samples (``spacing``: see sample_costs)."""
        rho, _, sdf, sdf_count = self._samples(self.origin + points_normalised * self.h, self.h, progress, spacing)
        return rho, sdf, sdf_count

    def _boundary_bias(self, rho, points, mass, height=None):
        """Weak prior where nothing is seen: free at the top of the domain (``height`` cells tall, None =
        this problem's), the floor class at the bottom."""
        b = self.settings.boundary_bias * mass
        top = points[:, 2] > (self.size[2] if height is None else height) - 1.5
        rho[top, 0] -= b[top]
        if self.floor is not None:
            bottom = points[:, 2] < 1.5
            rho[bottom, self.floor] -= b[bottom]
        return rho

    @property
    def _solver(self):
        return nonmetric if self.settings.prior_model == "non-metric" else solver

    def state_bytes(self, n_vertices: int, n_elements: int) -> int:
        """The solver's estimate for this problem's labels, prior model and discretisation (the grid and
        the band's bricks apply their stencils by slicing, only the FEM builds the CSR matrices)."""
        if self._solver is solver:
            return solver.state_bytes(n_vertices, n_elements, self.L, self.P,
                                      sliced=self.settings.discretisation != "fem")
        return nonmetric.state_bytes(n_vertices, n_elements, self.L, self.P)

    def _band_solution_bytes(self, cells: int) -> int:
        """The band's finest-lattice solution besides its solver state: x, its copy for extraction and
        the padded volume (float32)."""
        return 3 * 4 * self.L * cells

    def _check_memory(self, n_vertices, n_elements):
        """The solver's state estimate, refused over the memory with the cell size that fits: exact for
        the grid (cells scale as h^-3); for the FEM, whose elements crowd near the surfaces (about
        h^-2), an estimate from that scaling."""
        est = self.state_bytes(n_vertices, n_elements)
        if self.settings.discretisation == "grid":
            cells = int(usable_bytes() // self.state_bytes(1, 1))
            fit = f"{round_up(grid_cell_size(self.extent, self.h, self.settings.margin_cells, max(cells, 1)))} m"
        else:
            fit = f"about {round_up(self.h * np.sqrt(max(est / usable_bytes(), 1.0)))} m"
        check_memory(est, f"semantic fusion ({n_elements:,} elements, {self.L} labels)",
                     f"a cell_size of {fit} or more fits")
        return est

    def _solve(self, el, rho, state, cap, progress, finest=True):
        with self._stage("finest solve" if finest else "coarser solves"):
            return self._solver.solve(el, torch.as_tensor(rho, dtype=torch.float32, device=self.device), self.shapes,
                                      cap, state, self.settings.tol_gap, self.settings.tol_energy, progress=progress)

    def _unknowns(self, n_vertices, n_elements):
        if self.settings.prior_model == "non-metric":
            return nonmetric.unknowns(n_vertices, n_elements, self.L, self.P)
        return int(n_vertices * self.L + n_elements * 3 * (self.L + self.P))

    def _finish(self, mesh: SemanticMesh, shares, x, n_vertices, n_elements, iterations, result, est, evidence=None):
        """Smooth, label the faces by their final normals (extraction.label_by_orientation), relabel them
        from the views with that label as a prior (settings.labels; ``evidence`` as in
        face_labels.view_labels), decimate."""
        with self._stage("smoothing"):
            mesh = smooth(mesh, self.settings.smoothing_steps)
        with self._stage("extraction"):
            mesh = label_by_orientation(mesh, shares, free_interface_shapes(self.labels, self.settings.priors))
        if self.settings.labels == "views":
            start = time.perf_counter()
            with self._stage("view labels"):
                mesh.face_labels = view_labels(mesh, self.viewset, self.h, evidence=evidence)
            self.info["label_seconds"] = round(time.perf_counter() - start, 3)
        with self._stage("decimation"):
            mesh = decimate(mesh, self.settings.decimation)
        mesh.class_names = list(self.class_names)
        mesh.vertices = (mesh.vertices @ self.world_rotation).astype(np.float32)   # R^T v, row-wise
        mesh.offset = self.world_origin
        undecided = float((x.max(1) < 0.9).mean())
        self.info.update(elements=int(n_elements), vertices=int(n_vertices),
                         unknowns=self._unknowns(n_vertices, n_elements), iterations=int(iterations),
                         gap=float(result.gap), energy=float(result.energy), undecided_fraction=round(undecided, 5),
                         state_memory_mb=round(est / 2**20, 2), watertight=bool(mesh.is_watertight()))
        if self.device.type == "cuda":
            self.info["peak_gpu_memory_mb"] = round(torch.cuda.max_memory_allocated(self.device) / 2**20, 2)
        mesh.info = self.info
        return mesh

    # -- voxel grid -----------------------------------------------------------------------------
    def solve_grid_block(self, progress):
        """The grid's solution before extraction, (x (*shape, L), mean SDF (*shape), result, state
        estimate): tiles crop and weld it themselves."""
        shape = tuple(int(s) for s in self.size)
        n = int(np.prod(shape))
        est = self._check_memory(n, n)
        centres = np.stack(np.meshgrid(*[np.arange(s) + 0.5 for s in shape], indexing="ij"), -1).reshape(-1, 3)
        rho, sdf, sdf_count = self._costs(centres, progress.sub(0.0, 0.2))
        rho = self._boundary_bias(rho, centres, np.ones(n))
        result = self._warm_grid_solve(shape, rho, progress.sub(0.2, 1.0))
        x = result.state.x.cpu().numpy().reshape(*shape, self.L)
        return x, _mean_sdf(sdf, sdf_count).reshape(shape), result, est

    def _warm_grid_solve(self, shape, rho, progress, finest=True):
        """Solve the grid ``shape`` on data ``rho``, warm-started from cells twice as large where that
        grid is big enough (1/8 of the cost per iteration; the metric solver's state): on the benchmark
        city 100 coarse + 125 fine iterations instead of 175 fine, F@0.5 % 0.976 -> 0.981."""
        cap = self.settings.iterations or _GRID_ITERATIONS
        state, coarse, start = None, coarse_shape(shape), 0.0
        if min(coarse) >= _GRID_COARSE_MIN and self._solver is solver:
            warm = self._solve(grid_elements(coarse, self.device), coarse_costs(rho, shape), None, cap,
                               progress.sub(0.0, 0.15), finest=False)
            state, start = prolong_state(warm.state, shape), 0.15
            self.info["coarse_iterations"] = int(warm.iterations)
        return self._solve(grid_elements(shape, self.device), rho, state, cap, progress.sub(start, 1.0), finest)

    def solve_grid(self, progress):
        shape = tuple(int(s) for s in self.size)
        n = int(np.prod(shape))
        x, sdf, result, est = self.solve_grid_block(progress.sub(0.0, 0.95))
        x = x.reshape(n, self.L)
        with self._stage("extraction"):
            mesh, shares = extract_grid(x, shape, self.labels, self.h, self.origin, sdf.reshape(-1))
        self.info.update(levels=1, h_min=round(self.h, 6), h_max=round(self.h, 6))
        return self._finish(mesh, shares, x, n, n, result.iterations, result, est)

    # -- narrow band on the grid ---------------------------------------------------------------
    def _level_costs(self, shape, level, cells, progress, view_scale=None):
        """(rho, mean signed distance, median view count) at the centres of ``cells`` (flat ids, None =
        all) of the lattice ``shape`` of cells 2^level h on this problem's origin, in that lattice's
        units; ``view_scale``: the view count to normalise by (None = these samples' own median, as a
        full grid has it), so that a band's data weigh as they would in the whole lattice."""
        h = self.h * 2 ** level
        ids = np.arange(int(np.prod(shape))) if cells is None else cells
        centres = np.stack(np.unravel_index(ids, shape), -1) + 0.5
        rho, count, sdf, sdf_count = self._samples(self.origin + centres * h, h, progress)
        seen = count[count > 0]
        own = float(np.median(seen)) if len(seen) else 1.0
        if view_scale is not None:
            rho *= own / view_scale
        rho = self._boundary_bias(rho, centres, np.ones(len(ids)), height=shape[2])
        return rho, _mean_sdf(sdf, sdf_count), own

    def _band(self, x, sdf, shape) -> np.ndarray:
        """The flat ids of the cells of ``shape`` to solve, from the prolonged solution x (n, L) and mean
        signed distance (n,): fractional cells, the cells on either side of a label change or of a
        sign change of the signed distance, dilated by ``band_cells``."""
        s = self.settings
        x = x.reshape(*shape, self.L)
        mark = x.max(-1) < s.band_share
        label, sdf = x.argmax(-1), sdf.reshape(shape)
        for axis in range(3):
            lo, hi = (slice(None),) * axis + (slice(None, -1),), (slice(None),) * axis + (slice(1, None),)
            with np.errstate(invalid="ignore"):
                cut = (label[lo] != label[hi]) | (np.sign(sdf[lo]) * np.sign(sdf[hi]) < 0)
            mark[lo] |= cut
            mark[hi] |= cut
        if s.band_cells:
            mark = ndimage.binary_dilation(mark, np.ones((3, 3, 3), bool), iterations=int(s.band_cells))
        return np.flatnonzero(mark)

    def solve_band(self, progress):
        """The grid on cells 2^band_levels times as large, then each finer level solved only in its band
        (:meth:`_band`), the cells outside fixed at the coarser solution; extracted on the finest lattice."""
        s = self.settings
        shapes = [tuple(int(n) for n in self.size)]
        for _ in range(s.band_levels):
            shapes.append(coarse_shape(shapes[-1]))
        n_fine, top = int(np.prod(shapes[0])), len(shapes) - 1
        n_top = int(np.prod(shapes[top]))
        # Refused before any work: the coarsest grid's state and the finest lattice's solution.
        fine_bytes = self._band_solution_bytes(n_fine)
        est = solver.state_bytes(n_top, n_top, self.L, self.P, sliced=True) + fine_bytes
        fit = round_up(self.h * float(np.cbrt(max(est / usable_bytes(), 1.0))))
        check_memory(est, f"semantic fusion ({n_top:,} coarse cells, {n_fine:,} finest cells, {self.L} labels)",
                     f"a cell_size of {fit} m or more fits")
        cap = s.iterations or _GRID_ITERATIONS
        levels = progress.sub(0.0, 0.95)
        rho, sdf, view_scale = self._level_costs(shapes[top], top, None, levels.sub(0.0, 0.1))
        result = self._warm_grid_solve(shapes[top], rho, levels.sub(0.1, 0.4), finest=False)
        state = result.state
        history = [{"cells": n_top, "iterations": result.iterations, "gap": round(result.gap, 6)}]
        for level in range(top - 1, -1, -1):
            shape, stage = shapes[level], levels.sub(0.4 + 0.6 * (top - 1 - level) / top,
                                                     0.4 + 0.6 * (top - level) / top)
            with self._stage("band set-up"):
                n = int(np.prod(shape))
                parents = parent_cells(shape, torch.arange(n, device=self.device))
                x, up = state.x[parents], parents.cpu().numpy()
                sdf, rho = sdf[up], rho[up]
                band = self._band(x.cpu().numpy(), sdf, shape)
                free = torch.as_tensor(band, device=self.device)
                el, gid, at = brick_elements(shape, free, _BAND_BRICK)
                est = max(est, self._check_memory(el.n, el.n) + fine_bytes)
            rho_band, sdf_band, _ = self._level_costs(shape, level, band, stage.sub(0.0, 0.3), view_scale)
            with self._stage("band set-up"):
                # The cells outside the band add their data energy, the coarser level's data standing in
                # for theirs, so that the gap is relative to the whole lattice's energy as on the grid.
                rho[band], sdf[band] = rho_band, sdf_band
                outside = np.ones(n, bool)
                outside[band] = False
                el.fixed_energy = float((rho[outside] * x.cpu().numpy()[outside]).sum())
                gid_np, live = gid.cpu().numpy(), ~el.fixed
                rho_vertices = rho[gid_np] * live.cpu().numpy()[:, None]
                warm = prolong_to_bricks(state, shape, gid, at)
            result = self._solve(el, rho_vertices, warm, cap, stage.sub(0.3, 1.0), finest=level == 0)
            with self._stage("band set-up"):
                x[gid[live]] = result.state.x[live]
                if level:       # the whole level's state, for the next one's prolongation and warm start
                    full = prolong_state(state, shape)
                    full.y[:, :, gid[at]] = result.state.y[:, :, at]
                    full.lam[:, :, gid[at]] = result.state.lam[:, :, at]
                    state = SolverState(x, full.y, full.lam)
            history.append({"cells": n, "band_cells": len(band), "elements": len(at), "brick_cells": el.n,
                            "iterations": result.iterations,
                            "gap": round(result.gap, 6)})
        x = x.cpu().numpy()
        with self._stage("extraction"):
            mesh, shares = extract_grid(x, shapes[0], self.labels, self.h, self.origin, sdf)
        # As on the grid, ``iterations`` counts the finest level's and ``coarse_iterations`` the coarser ones'.
        coarse_iterations = self.info.get("coarse_iterations", 0) + sum(lv["iterations"] for lv in history[:-1])
        self.info.update(levels=history, h_min=round(self.h, 6), h_max=round(self.h * 2 ** top, 6),
                         band_share=round(len(band) / n_fine, 5), coarse_iterations=coarse_iterations)
        return self._finish(mesh, shares, x, len(band), len(at), result.iterations, result, est)

    # -- adaptive FEM ---------------------------------------------------------------------------
    def _nodal_costs(self, mesh, progress):
        """Data at the vertices, each standing for its lumped mass (sum of |T|/4 over its tets), and the
        views' mean truncated signed distance there (NaN = unobserved), as the grid has both at its
        voxel centres. Nodal quadrature (mass lumping of rho_v = int rho phi_v) instead of random
        samples splatted over the one-ring, which blurred small objects away (half of the benchmark
        city's trees) and the one-cell class band: semantic accuracy 0.842 / 0.910 -> 0.869 / 0.923
        there, with one data-term pass per level instead of two. A vertex's spacing (the cube root of
        its mass: s^3 on a lattice of spacing s) widens its class band, so coarse vertices still
        catch the class of a surface between them."""
        mass = _lumped_mass(mesh)
        rho, sdf, sdf_count = self._costs(mesh.vertices, progress, spacing=np.cbrt(mass))
        return self._boundary_bias(rho * mass[:, None], mesh.vertices, mass), _mean_sdf(sdf, sdf_count)

    def solve_fem(self, progress):
        s = self.settings
        rng = np.random.default_rng(s.seed)
        surf = (self.surface - self.origin) / self.h
        # Refuse before building anything: the coarse lattice alone has ~6 tets per coarse cell, and the
        # vertex search scans the finest lattice (about 64 bytes per candidate point).
        def lattice(h, level):
            return np.ceil(domain_cells(self.extent, h, s.margin_cells) / 2.0 ** level)

        def coarse_tets(h):
            return 6.0 * float(np.prod(lattice(h, s.fem_coarse_level)))

        def fine_candidates(h):
            return float(np.prod(lattice(h, s.fem_fine_level) + 1))
        if s.max_elements and coarse_tets(self.h) > s.max_elements:
            fit = round_up(fitting_size(coarse_tets, self.h, s.max_elements))
            raise InputError(f"the coarsest tetrahedral mesh alone would have about {coarse_tets(self.h):,.0f} "
                             f"elements, over max_elements ({s.max_elements:,}); a cell_size of {fit} m or more "
                             "fits, or raise max_elements")
        fit = round_up(fitting_size(lambda h: 64.0 * fine_candidates(h), self.h, usable_bytes()))
        check_memory(64.0 * fine_candidates(self.h),
                     f"the adaptive FEM vertex search ({fine_candidates(self.h):,.0f} lattice points)",
                     f"a cell_size of {fit} m or more fits")
        verts = fem.adaptive_vertices(self.size, surf, s.fem_coarse_level, s.fem_fine_level)
        mesh = fem.triangulate(verts, rng, np.ones(len(verts)))
        cap = s.iterations or _FEM_ITERATIONS
        state, total_it, est, history = None, 0, 0, []
        levels = s.fem_refinements + 1
        for level in range(levels):
            if s.max_elements and len(mesh.tets) > s.max_elements:
                fit = round_up(self.h * np.sqrt(len(mesh.tets) / s.max_elements))
                raise InputError(f"the initial tetrahedral mesh has {len(mesh.tets):,} elements, over max_elements "
                                 f"({s.max_elements:,}); a cell_size of about {fit} m or more fits, or raise "
                                 "max_elements")
            est = max(est, self._check_memory(len(mesh.vertices), len(mesh.tets)))
            stage = progress.sub(0.97 * level / levels, 0.97 * (level + 1) / levels)
            rho, sdf = self._nodal_costs(mesh, stage.sub(0.0, 0.3))
            el = mesh.elements(self.device)
            level_cap = cap if level == levels - 1 else min(cap, _FEM_COARSE_ITERATIONS)
            result = self._solve(el, rho, state, level_cap, stage.sub(0.3, 0.95), finest=level == levels - 1)
            state, total_it = result.state, total_it + result.iterations
            history.append({"elements": len(mesh.tets), "vertices": len(mesh.vertices),
                            "iterations": result.iterations, "gap": round(result.gap, 6)})
            if level == levels - 1:
                break
            x = state.x.cpu().numpy()
            marked = fem.mark(mesh, x, min_edge=1.9, observed_sdf=sdf)
            if not marked.any():
                break
            new, parents = fem.refine(mesh, marked, rng, min_edge=1.9)
            if s.max_elements and len(new.tets) > s.max_elements:
                self.info["budget_reached"] = True
                break
            state = fem.transfer(mesh, new, parents, state, self.device)
            mesh = new
        x = state.x.cpu().numpy()
        occ = 1.0 - x[:, 0]
        occ[mesh.boundary_vertices] = 0.0
        with self._stage("extraction"):
            out, shares = marching_tetrahedra(mesh.vertices, mesh.tets, occ, x[:, 1:], self.labels, self.h,
                                              self.origin, sdf=sdf)
        # Element sizes as the vertices' spacings (the 1st / 99th percentiles: the extremes are Delaunay
        # slivers and the domain's corners).
        spacing = np.percentile(np.cbrt(_lumped_mass(mesh)), [1, 99]) * self.h
        self.info.update(levels=history, h_min=round(float(spacing[0]), 6), h_max=round(float(spacing[1]), 6))
        return self._finish(out, shares, x, len(mesh.vertices), len(mesh.tets), total_it, result, est)
