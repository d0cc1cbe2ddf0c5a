"""Do the mesh and the cameras agree? Views that see nothing of the mesh, and axis mix-ups.

A bake from cameras that do not look at the mesh as it is placed still "works" and writes a wrong
texture, so the inputs are checked first, on small copies of the views: the mesh's projected
depths must match the views' depth maps where they have one, and its projected silhouettes the
photos' foreground where the photos have a plain background. When they do not, the mesh turned
the other ways an exporter's up axis would turn it is tried too, so the refusal can name the fix.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.ndimage import binary_fill_holes

from ..colour import linear_to_srgb
from ..errors import InputError
from ..types import Camera, TriMesh, View
from .raster import rasterize

EVIDENCE_SIDE = 128       # longest side of the views' small copies
DEPTH_TOLERANCE = 0.05    # depth agreement: within this fraction of the mesh's bounding-box diagonal
BACKGROUND_SHARE = 0.8    # a plain background: this share of the border pixels has one colour
COLOUR_TOLERANCE = 0.08   # sRGB distance to the background colour that still counts as background
SUSPECT = 0.8             # below this agreement the other orientations are tried
MARGIN = 0.25             # how much better another orientation must agree to be named
POOR = 0.3                # a view this far below the others has a wrong pose


def _rotation(axis: str, degrees: int) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return np.round(R)


# The rotation about the origin that undoes an export with another up axis (Blender's OBJ export
# with its default "Y up" stores (x, z, -y)): (its up axis, the rotation that brings it to +Z).
UP_AXES = (("Y", "X", 90), ("-Y", "X", -90), ("X", "Y", -90), ("-X", "Y", 90), ("-Z", "X", 180))
_REEXPORT = "Re-export it with Z up (Blender: OBJ export, Up Axis Z, Forward Axis Y), or rotate it to match the cameras"


def _turned(mesh: TriMesh, about: str, degrees: int) -> TriMesh:
    v = np.asarray(mesh.vertices, np.float64) @ _rotation(about, degrees).T
    return TriMesh(v, mesh.faces)


@dataclass
class Agreement:
    """How well the mesh matches the views: per view a score in [0, 1], or None without evidence."""

    scores: List[Optional[float]]
    kind: List[str]            # per view: "depth", "silhouette" or "" (no evidence)

    @property
    def score(self) -> Optional[float]:
        known = [s for s in self.scores if s is not None]
        return float(np.mean(known)) if known else None


def _small(camera: Camera) -> Camera:
    factor = min(1.0, EVIDENCE_SIDE / max(camera.width, camera.height))
    return camera if factor == 1.0 else camera.scaled(factor)


def _foreground(image: np.ndarray) -> Optional[np.ndarray]:
    """The photo's non-background pixels (holes filled), or None when its border is not one colour."""
    srgb = linear_to_srgb(np.clip(image[..., :3], 0.0, 1.0), clip=True)
    border = np.concatenate([srgb[0], srgb[-1], srgb[:, 0], srgb[:, -1]])
    colour = np.median(border, axis=0)
    if np.mean(np.linalg.norm(border - colour, axis=1) < COLOUR_TOLERANCE) < BACKGROUND_SHARE:
        return None
    return binary_fill_holes(np.linalg.norm(srgb - colour, axis=2) >= COLOUR_TOLERANCE)


@dataclass
class _Evidence:
    """One view's small camera with what can be compared there: depth map or photo foreground."""

    camera: Camera
    depth: Optional[np.ndarray]
    foreground: Optional[np.ndarray]


def _evidence(view: View) -> _Evidence:
    from ..io.images import resize_image

    cam = _small(view.camera)
    depth = foreground = None
    if view.depth is not None:
        d = np.asarray(view.depth, np.float32)
        # Nearest sample at the small pixels' centres (averaging would blend depths across edges).
        ys = np.clip(np.round((np.arange(cam.height) + 0.5) * d.shape[0] / cam.height - 0.5).astype(int), 0,
                     d.shape[0] - 1)
        xs = np.clip(np.round((np.arange(cam.width) + 0.5) * d.shape[1] / cam.width - 0.5).astype(int), 0,
                     d.shape[1] - 1)
        d = d[ys][:, xs]
        if np.any(np.isfinite(d) & (d > 0)):
            depth = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if depth is None and view.image is not None:
        image = view.image[..., :3]
        if (cam.width, cam.height) != (view.camera.width, view.camera.height):
            image = resize_image(np.asarray(image, np.float32), cam.width, cam.height)
        foreground = _foreground(image)
    return _Evidence(cam, depth, foreground)


def _score(vertices: np.ndarray, faces: np.ndarray, ev: _Evidence, tolerance: float) -> Optional[float]:
    """Depth agreement over the mesh's pixels, or the silhouettes' intersection over union."""
    if ev.depth is None and ev.foreground is None:
        return None
    xy, z = ev.camera.project(vertices)
    ras = rasterize(xy, z, faces, ev.camera.height, ev.camera.width)
    hit = ras.hit
    if ev.depth is not None:
        if not hit.any():
            return 0.0
        return float(np.mean(np.abs(ras.depth[hit] - ev.depth[hit]) <= tolerance))
    union = int((hit | ev.foreground).sum())
    return float((hit & ev.foreground).sum() / union) if union else None


def measure(mesh: TriMesh, evidence: List[_Evidence]) -> Agreement:
    """The agreement of ``mesh`` with each view."""
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    tolerance = DEPTH_TOLERANCE * float(np.linalg.norm(hi - lo))
    scores = [_score(v, mesh.faces, ev, tolerance) for ev in evidence]
    kind = ["depth" if ev.depth is not None else "silhouette" if ev.foreground is not None else ""
            for ev in evidence]
    return Agreement(scores, kind)


def visible_faces(mesh: TriMesh, camera: Camera) -> np.ndarray:
    """(F,) bool: the faces that win the depth test at some pixel of ``camera``'s photo."""
    xy, z = camera.project(mesh.vertices)
    ras = rasterize(xy, z, mesh.faces, camera.height, camera.width)
    return np.bincount(ras.face[ras.hit], minlength=len(mesh.faces)) > 0


def check_agreement(mesh: TriMesh, views: List[View], progress=None) -> Tuple[List[View], Dict[str, str],
                                                                             List[np.ndarray]]:
    """(views kept, {left-out view: why}, visible faces per kept view), or InputError.

    Left out: views that see nothing of the mesh, and views whose depth map or silhouette
    disagrees with the mesh (below ``POOR``) where the others agree with it. Refused: a mesh
    that no view sees, whose depths or silhouettes agree with the views only when turned to
    another up axis (``UP_AXES``, named in the message), or whose depths disagree with the depth
    maps throughout.
    """
    kept, left_out, visible = [], {}, []
    for i, view in enumerate(views):
        if progress is not None:
            progress(i / len(views), f"checking that view {i + 1}/{len(views)} sees the mesh")
        seen = visible_faces(mesh, view.camera)
        if seen.any():
            kept.append(view)
            visible.append(seen)
        else:
            left_out[view.name] = "nothing of the mesh is visible in it (check its pose)"
    if not kept:
        turn = _best_turn(mesh, views, [_evidence(v) for v in views], None)
        hint = "" if turn is None else (f"; every view sees it when rotated by {turn[2]} degrees about {turn[1]}: "
                                        f"was it exported with {turn[0]} up? {_REEXPORT}")
        raise InputError(f"none of the {len(views)} views sees the mesh (check camera poses and that the photos "
                         f"show the object, and that mesh and cameras share one frame){hint}")
    evidence = [_evidence(v) for v in kept]
    here = measure(mesh, evidence)
    if here.score is None:
        return kept, left_out, visible
    if here.score < SUSPECT:
        what = "depth maps" if "depth" in here.kind else "photos' silhouettes"
        turn = _best_turn(mesh, kept, evidence, here.score + MARGIN)
        if turn is not None:
            raise InputError(f"the mesh does not match the cameras (its projection agrees with the views' {what} "
                             f"at {here.score:.0%}), but it does at {turn[3]:.0%} when rotated by {turn[2]} degrees "
                             f"about {turn[1]}: was it exported with {turn[0]} up? {_REEXPORT}")
        if "depth" in here.kind and here.score < POOR:
            raise InputError(f"the mesh does not match the cameras: where it projects, the views' depth maps agree "
                             f"with it at {here.score:.0%} only; check that the mesh and the cameras share one frame "
                             "and scale")
    else:
        poor = [i for i, s in enumerate(here.scores) if s is not None and s < POOR]
        for i in poor:
            what = "depth map" if here.kind[i] == "depth" else "photo's silhouette"
            left_out[kept[i].name] = (f"its {what} does not match the mesh ({here.scores[i]:.0%} agree, the other "
                                      "views agree well): check its pose")
        kept = [v for i, v in enumerate(kept) if i not in poor]
        visible = [v for i, v in enumerate(visible) if i not in poor]
    return kept, left_out, visible


def _best_turn(mesh: TriMesh, views: List[View], evidence: List[_Evidence], at_least: Optional[float]):
    """(up axis, rotation axis, degrees, agreement) of the other up axis the views agree with best,
    or None. With ``at_least`` None, only turns that every view sees count, and their agreement
    (0 without evidence) only ranks them; ties go to the likelier export (``UP_AXES`` order)."""
    found = []
    for axis, about, degrees in UP_AXES:
        turned = _turned(mesh, about, degrees)
        if at_least is None and not all(visible_faces(turned, v.camera).any() for v in views):
            continue
        score = measure(turned, evidence).score
        found.append((axis, about, degrees, 0.0 if score is None else score))
    if not found:
        return None
    best = max(f[3] for f in found)
    if at_least is not None and best < at_least:
        return None
    return next(f for f in found if f[3] >= best - 0.05)
