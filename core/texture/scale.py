"""How finely the photos resolve a mesh: the native scale, the sizes it allows, and the automatic size.

Kept apart from the solver so that Blender and the CLI can settle the texture size, and refuse a
size the photos cannot serve, before any unwrap or solve at that size.
"""
from __future__ import annotations

from typing import Union

import numpy as np

from ..errors import InputError
from ..progress import as_progress
from ..types import TriMesh
from .formation import face_footprints

MIN_SCALE = 1.2
# Beyond this one photo pixel spans over a thousand texels: a quad 4 pixels wide in every photo
# (x64) left the base texture unobserved and came out black.
MAX_SCALE = 32.0
MIN_SIZE, MAX_SIZE = 16, 8192
AUTO_SCALE = 4.0        # "auto": the largest size at or below x4, the finest scale the solver has a model for
_PROBE_SIZE = 512       # a mesh without UVs is unwrapped at this size only to measure its scale


def uv_areas(uv: np.ndarray) -> np.ndarray:
    """(F,) area of each face in the UV square (``uv``: (F, 3, 2) corners)."""
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def native_scale(mesh: TriMesh, cameras, size: int, progress=None, visible=None) -> float:
    """Effective scale N / N0 (spec §1): N0 is where one texel covers one photo pixel in the best view.

    ``visible``: per camera, the faces it sees (as ``check_agreement`` found them), else rasterised here."""
    progress = as_progress(progress)
    best = np.zeros(len(mesh.faces))
    for i, cam in enumerate(cameras):
        progress(i / len(cameras), f"measuring view {i + 1}/{len(cameras)}")
        seen = None if visible is None else visible[i]
        np.maximum(best, face_footprints(mesh, cam, size, seen), out=best)
    seen = best > 0
    if not seen.any():
        raise InputError(f"none of the {len(cameras)} views sees the mesh (check camera poses and that the photos "
                         "show the object)")
    # Median over texels, i.e. over faces weighted by their UV area.
    uv_area = uv_areas(mesh.uv)[seen]
    f = best[seen]
    order = np.argsort(f)
    cum = np.cumsum(uv_area[order])
    median = f[order][np.searchsorted(cum, 0.5 * cum[-1])]
    return float(1.0 / np.sqrt(median))


def auto_size(native: float) -> int:
    """The largest size at or below x4 for ``native`` = N0, the size where a texel covers one photo pixel."""
    return int(np.clip(np.floor(AUTO_SCALE * native), MIN_SIZE, MAX_SIZE))


def check_size(size: int) -> None:
    if not MIN_SIZE <= int(size) <= MAX_SIZE:
        raise InputError(f"texture size {size} is out of range; choose {MIN_SIZE} to {MAX_SIZE}")


def check_scale(eff: float, size: int) -> None:
    """InputError when a ``size``² texture at effective scale ``eff`` is not super-resolution the photos can serve."""
    native = size / eff
    if eff < MIN_SCALE:
        raise InputError(f"the photos already resolve a {size}x{size} texture (effective scale x{eff:.2f} < "
                         f"x{MIN_SCALE}); choose a larger texture size (up to {auto_size(native)}, or "
                         "automatic) or use lower-resolution photos")
    if eff > MAX_SCALE:
        raise InputError(f"the photos see too little of the mesh for a {size}x{size} texture (effective scale "
                         f"x{eff:.0f}, at most x{MAX_SCALE:.0f}); choose a texture size of about "
                         f"{auto_size(native)} (or automatic), or closer / higher-resolution photos")


def texture_size(mesh: TriMesh, cameras, size: Union[int, str], progress=None, visible=None) -> int:
    """The texture size to bake: ``size`` checked against the photos, or the automatic one for ``"auto"``.

    Cheap (one rasterisation per view unless ``visible`` gives the faces each camera sees, plus an
    unwrap at a small size when the mesh has no UVs), so callers run it before anything that scales
    with the size."""
    from .pipeline import unwrap    # the unwrap the bake will use (it checks the mesh can be unwrapped)

    if size != "auto":
        check_size(size)
    probe = int(size) if size != "auto" else _PROBE_SIZE
    if mesh.uv is None:
        probe = min(probe, _PROBE_SIZE)
        mesh = unwrap(mesh, probe)
    native = probe / native_scale(mesh, cameras, probe, progress, visible)
    if size == "auto":
        chosen = auto_size(native)
        check_scale(chosen / native, chosen)
        return chosen
    check_scale(int(size) / native, int(size))
    return int(size)
