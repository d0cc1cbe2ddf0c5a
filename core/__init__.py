"""HiFi 3D core: pure Python (numpy, scipy, torch, xatlas, pymeshlab), never Blender.

Subpackages: ``io`` (views folder, COLMAP, PLY/OBJ), ``fusion`` (semantic depth fusion on finite
elements), ``completion`` (KAPLAN point-cloud completion), ``texture`` (multi-view texture
super-resolution), ``synth`` (procedural data for tests, training and benchmarks).
"""
from .errors import Cancelled, InputError
from .progress import Progress, as_progress
from .types import Camera, PointCloud, SemanticMesh, TriMesh, View, ViewSet

__all__ = ["Cancelled", "InputError", "Progress", "as_progress", "Camera", "PointCloud",
           "SemanticMesh", "TriMesh", "View", "ViewSet"]
