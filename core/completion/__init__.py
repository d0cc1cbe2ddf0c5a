"""KAPLAN point-cloud completion (Richard et al., 3DV 2020): descriptor, U-Net, coarse-to-fine pipeline.

``complete(points, settings, progress) -> (points, is_new)`` returns the input points unchanged and
in order, followed by the new points that fill the cloud's holes; ``hole_regions(points, is_new)``
numbers the filled holes (0 = input point) for display.
"""
from .pipeline import CompletionSettings, complete, hole_regions

__all__ = ["CompletionSettings", "complete", "hole_regions"]
