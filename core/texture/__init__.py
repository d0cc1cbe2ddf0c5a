"""Multi-view texture super-resolution: ``super_resolve(mesh, views, size, method, settings, progress)``.

Methods: ``blend`` (weighted average of the photos at their own resolution, bicubic to ``size``),
``variational`` (multi-view SR energy with a TV prior, primal-dual) and ``learned`` (MVSR:
single-image prior + unrolled multi-view aggregation through the image-formation operator).
"""
from .blur import check_blur, parse_blur
from .pipeline import METHODS, TextureResult, TextureSettings, check_mesh, super_resolve, unwrap
from .scale import texture_size

__all__ = ["METHODS", "TextureResult", "TextureSettings", "check_blur", "check_mesh", "parse_blur", "super_resolve",
           "texture_size", "unwrap"]
