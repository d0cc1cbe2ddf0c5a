"""The settings of one fusion job, checked before any work (``FusionSettings.validate``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

from ..errors import InputError
from .data_term import DataTermParameters
from .wulff import URBAN_PRIORS, WulffShape

DISCRETISATIONS = ("auto", "band", "fem", "grid")
PRIOR_MODELS = ("metric", "non-metric")
LABEL_SOURCES = ("views", "volume")


@dataclass
class FusionSettings:
    """Everything ``fuse`` needs besides the views.

    ``cell_size``: the finest cell or element size h_min in metres (``voxel_size`` is its earlier
    name, still accepted); ``resolution``: number of finest cells the domain is divided into (sets
    the cell size unless ``cell_size`` is given); both None = automatic: 300,000 cells (at most
    450,000 with the margins), but at least ``min_cell_footprints`` median pixel footprints wide
    (finer cells than the depth maps resolve only cost time); ``max_elements``: budget of voxels
    (grid) or tetrahedra (FEM): the automatic cell size coarsens to fit it, a grid at a chosen
    ``cell_size`` or ``resolution`` over it is refused with the cell size that fits;
    ``iterations``: primal-dual cap per solve (None = automatic); ``regularisation``: global weight
    of the class-pair surface costs (per finest-cell face); ``priors``: Wulff shape per (from, to)
    class pair, by class name; ``prior_model``: 'metric' (jump fields, the fast default; priors that
    break the triangle inequality act as their metric closure) or 'non-metric' (edge couplings: each
    pair pays its own cost; about 4x the memory per element); ``smoothing_steps``: label-preserving Taubin smoothing of the output
    (pymeshlab; 0 = raw marching tetrahedra); ``decimation``: share of the faces to keep after a
    label-preserving quadric decimation (pymeshlab; 1 = none); ``up``: 'auto' solves scenes whose
    upright cameras say that up is more than 30° from +z (a COLMAP frame, a y-up export) in a frame
    rotated to z up (without ``bounds`` only), 'z' always takes +z as up; ``labels``: 'views' labels
    the final faces from the views' class maps at full image resolution, depth-tested, with the
    volumetric label as a prior (face_labels.py), 'volume' keeps the solver's labels.

    ``discretisation``: 'grid' (every cell), 'fem' (adaptive tetrahedra) or 'band' (the grid on cells
    2^``band_levels`` times as large, then each finer level solved only in the band where a surface
    can be: cells whose prolonged solution is fractional (largest share under ``band_share``), at a
    label change, or where the views' mean signed distance changes sign, dilated by ``band_cells``
    cells; the cells outside keep the coarser solution) or 'auto': the band where the grid at h_min would
    hold more than ``domain.BAND_FROM_CELLS`` cells, the grid below that and wherever the band cannot
    run (non-metric priors, a tile of a larger job, a grid that does not fit in memory as one solve);
    decided from the domain's cell count before any data term (``domain.automatic_discretisation``).
    """
    discretisation: str = "auto"
    max_elements: Optional[int] = None
    iterations: Optional[int] = None
    device: str = "cpu"
    resolution: Optional[int] = None
    min_cell_footprints: float = 2.0
    cell_size: Optional[float] = None
    voxel_size: Optional[float] = None
    bounds: Optional[Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = None
    regularisation: float = 0.3
    priors: Dict[Tuple[str, str], WulffShape] = field(default_factory=lambda: dict(URBAN_PRIORS))
    prior_model: str = "metric"
    data: DataTermParameters = field(default_factory=DataTermParameters)
    boundary_bias: float = 0.3
    margin_cells: float = 2.0
    fem_coarse_level: int = 3
    fem_fine_level: int = 1
    fem_refinements: int = 2
    band_levels: int = 1
    band_cells: int = 2
    band_share: float = 0.99
    tol_gap: float = 1e-3
    tol_energy: float = 2e-4
    smoothing_steps: int = 10
    decimation: float = 1.0
    seed: int = 0
    up: str = "auto"
    labels: str = "views"

    @property
    def chosen_cell_size(self) -> Optional[float]:
        """The finest cell size the caller asked for, by either name (None = from ``resolution``/automatic)."""
        return self.voxel_size if self.cell_size is None else self.cell_size

    def validate(self):
        if self.discretisation not in DISCRETISATIONS:
            raise InputError(f"discretisation must be one of {DISCRETISATIONS}, got '{self.discretisation}'")
        if self.discretisation in ("auto", "band"):
            if not 1 <= self.band_levels <= 3:
                raise InputError(f"band_levels is the number of coarser levels under the band, 1 to 3, got "
                                 f"{self.band_levels}")
            if int(self.band_cells) != self.band_cells or self.band_cells < 0:
                raise InputError(f"band_cells is the band's dilation in cells, a whole number >= 0, got "
                                 f"{self.band_cells}")
            if not 0.5 < self.band_share <= 1.0:
                raise InputError(f"band_share is the largest label share under which a cell is fractional, in "
                                 f"(0.5, 1], got {self.band_share}")
            if self.discretisation == "band" and self.prior_model != "metric":
                raise InputError("discretisation 'band' needs prior_model 'metric' (its warm start carries the "
                                 "jump fields); use discretisation 'grid' for non-metric priors")
        if self.prior_model not in PRIOR_MODELS:
            raise InputError(f"prior_model must be one of {PRIOR_MODELS}, got '{self.prior_model}'")
        if self.max_elements is not None and self.max_elements < 1000:
            raise InputError(f"max_elements must be at least 1000, got {self.max_elements}")
        if self.resolution is not None and self.resolution < 1:
            raise InputError(f"resolution must be a positive number of cells, got {self.resolution}")
        if self.iterations is not None and self.iterations < 1:
            raise InputError(f"iterations must be positive, got {self.iterations}")
        if self.smoothing_steps < 0:
            raise InputError(f"smoothing_steps must be >= 0, got {self.smoothing_steps}")
        if not 0.0 < self.decimation <= 1.0:
            raise InputError(f"decimation is the share of faces to keep, in (0, 1], got {self.decimation}")
        if self.labels not in LABEL_SOURCES:
            raise InputError(f"labels must be 'views' (the views' class maps, the volumetric label as a prior) or "
                             f"'volume' (the solver's labels alone), got '{self.labels}'")
        if self.up not in ("auto", "z"):
            raise InputError(f"up must be 'auto' (from the cameras) or 'z', got '{self.up}'")
        for name in ("cell_size", "voxel_size"):
            size = getattr(self, name)
            if size is not None and not (math.isfinite(size) and size > 0):
                raise InputError(f"{name} must be a positive, finite size in metres, got {size}; leave it unset "
                                 "for the automatic size")
        if None not in (self.cell_size, self.voxel_size) and self.cell_size != self.voxel_size:
            raise InputError(f"cell_size ({self.cell_size}) and voxel_size, its earlier name ({self.voxel_size}), "
                             "differ: give one of them")
