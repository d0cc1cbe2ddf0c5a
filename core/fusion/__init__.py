"""Semantic depth-map fusion: convex multi-label volumetric fusion on a grid or on adaptive P1 elements.

``fuse(viewset, settings, progress)`` turns calibrated depth maps (plus optional class maps) into a
watertight mesh of the free/occupied interface whose faces carry the class of their occupied
side. Pipeline (pipeline.py, settings in settings.py): domain from the observed points (domain.py)
-> data term (data_term.py) on voxel centres or tet vertices -> primal-dual solve (solver.py) with
Wulff-shape class-pair priors (wulff.py) -> for FEM, adaptive refinement and re-solve (fem.py) ->
marching tetrahedra (extraction.py) -> face labels from the views that see each face (face_labels.py).
Beyond one process: tiles on one global lattice (tiling.py, tile_job.py).
"""
from .data_term import DataTermParameters
from .pipeline import fuse
from .settings import FusionSettings
from .wulff import URBAN_PRIORS, WulffShape, ball, cylinder

__all__ = ["FusionSettings", "fuse", "DataTermParameters", "WulffShape", "ball", "cylinder", "URBAN_PRIORS"]
