"""The views folder (``views.json`` + depth/classes/images files), read with full validation.

Format (see the architecture document): ``views.json`` lists views with ``name``, ``width``,
``height``, ``K`` (3x3), ``world_from_camera`` (4x4, OpenCV axes), ``depth`` (float32 HxW .npy,
0 or NaN = no measurement) and optionally ``classes`` (float32 HxWxC probabilities over
``class_names[1:]`` as .npy, or uint8 HxW labels as .npy/.png, 255 = unknown) and ``image``
(8-bit sRGB photo). Depth and class maps are needed only for fusion: a reader that imports
cameras and photos skips them. Every problem raises InputError naming the file and the field.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..types import Camera, View, ViewSet
from .arrays import read_npy, read_npy_header, write_npy
from .atomic import write_json
from .paths import is_dir, is_file
from .images import read_image, read_label_png, write_label_png, write_texture_png

VIEWS_JSON = "views.json"
UNKNOWN_LABEL = 255
MAX_IMAGE_SIDE = 1 << 16
PROBABILITY_TOLERANCE = 1e-3


# ----------------------------------------------------------------------------------- validation


def check_depth(depth: np.ndarray, height: int, width: int, where: str) -> np.ndarray:
    """float32 (H, W) z-depth: finite non-negative values or NaN (no measurement)."""
    if depth.ndim != 2 or depth.shape != (height, width):
        raise InputError(f"{where}: depth must be {height}x{width} (height x width), got shape {depth.shape}")
    if depth.dtype.kind != "f":
        raise InputError(f"{where}: depth must be float32 metres, got dtype {depth.dtype}")
    depth = depth.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        bad = np.isinf(depth) | (depth < 0)
    if bad.any():
        raise InputError(f"{where}: depth has {int(bad.sum())} negative or infinite values "
                         "(use 0 or NaN for pixels without a measurement)")
    return depth


def check_classes(classes: np.ndarray, height: int, width: int, class_names: Optional[List[str]],
                  where: str) -> np.ndarray:
    """uint8 (H, W) labels indexing ``class_names`` (255 = unknown) or float (H, W, C) probabilities."""
    if class_names is None:
        raise InputError(f"{where}: class maps need 'class_names' in {VIEWS_JSON} (index 0 = free space)")
    n = len(class_names)
    if classes.ndim == 2:
        if classes.shape != (height, width):
            raise InputError(f"{where}: class labels must be {height}x{width} (height x width), "
                             f"got shape {classes.shape}")
        if classes.dtype != np.uint8:
            raise InputError(f"{where}: class labels must be uint8, got dtype {classes.dtype}")
        bad = (classes >= n) & (classes != UNKNOWN_LABEL)
        if bad.any():
            raise InputError(f"{where}: class label {int(classes[bad].max())} is out of range: labels index "
                             f"class_names (0..{n - 1}) or are {UNKNOWN_LABEL} for unknown")
        return classes
    if classes.ndim == 3:
        if classes.shape != (height, width, n - 1):
            raise InputError(f"{where}: class probabilities must be {height}x{width}x{n - 1} (height x width x "
                             f"classes after 'free'), got shape {classes.shape}")
        if classes.dtype.kind != "f":
            raise InputError(f"{where}: class probabilities must be float32, got dtype {classes.dtype}")
        probs = classes.astype(np.float32, copy=False)
        if not np.isfinite(probs).all():
            raise InputError(f"{where}: class probabilities contain NaN or infinite values")
        if probs.min(initial=0.0) < -PROBABILITY_TOLERANCE or probs.max(initial=0.0) > 1 + PROBABILITY_TOLERANCE:
            raise InputError(f"{where}: class probabilities must lie in [0, 1]")
        err = np.abs(probs.sum(axis=2, dtype=np.float64) - 1.0)
        if err.size and err.max() > PROBABILITY_TOLERANCE:
            r, c = np.unravel_index(int(err.argmax()), err.shape)
            raise InputError(f"{where}: class probabilities must sum to 1 per pixel; pixel (row {r}, column {c}) "
                             f"sums to {probs[r, c].sum():.4f}")
        return probs
    raise InputError(f"{where}: classes must be HxW uint8 labels or HxWxC float probabilities, "
                     f"got shape {classes.shape}")


def check_image(image: np.ndarray, height: int, width: int, where: str) -> np.ndarray:
    if image.shape != (height, width, 3):
        raise InputError(f"{where}: image must be {width}x{height} pixels (width x height) RGB, "
                         f"got array shape {image.shape}")
    return image


# ------------------------------------------------------------------------------------- reading


def _read_json(path: Path):
    if not is_file(path):
        raise InputError(f"{path}: file does not exist (a views folder holds {VIEWS_JSON})")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from err
    except RecursionError as err:
        raise InputError(f"{path}: invalid JSON: nested too deeply") from err


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _matrix(value, rows: int, cols: int, where: str) -> np.ndarray:
    ok = (isinstance(value, list) and len(value) == rows
          and all(isinstance(r, list) and len(r) == cols and all(_is_number(x) for x in r) for r in value))
    if not ok:
        raise InputError(f"{where}: must be {rows}x{cols} numbers (a list of {rows} rows of {cols})")
    try:
        m = np.array([[float(x) for x in r] for r in value], np.float64)
    except OverflowError as err:
        raise InputError(f"{where}: a number is too large") from err
    if not np.isfinite(m).all():
        raise InputError(f"{where}: contains NaN or infinite values")
    return m


def _size(value, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_IMAGE_SIDE:
        raise InputError(f"{where}: must be a whole number of pixels between 1 and {MAX_IMAGE_SIDE}, got {value!r}")
    return value


def _file(folder: Path, entry: dict, key: str, where: str, required: bool) -> Optional[Path]:
    value = entry.get(key)
    if value is None:
        if required:
            raise InputError(f"{where}.{key}: missing (a path relative to the views folder)")
        return None
    if not isinstance(value, str) or not value.strip() or "\x00" in value:
        raise InputError(f"{where}.{key}: must be a path relative to the views folder, got {value!r}")
    path = folder / value
    if not is_file(path):
        raise InputError(f"{where}.{key}: file {value!r} does not exist in {folder}")
    return path


def _class_names(doc: dict, jpath: Path) -> Optional[List[str]]:
    names = doc.get("class_names")
    if names is None:
        return None
    if (not isinstance(names, list) or len(names) < 2 or len(names) > UNKNOWN_LABEL
            or not all(isinstance(n, str) and n.strip() for n in names)):
        raise InputError(f"{jpath}: class_names: must be a list of 2 to {UNKNOWN_LABEL} non-empty names "
                         "(index 0 = free space)")
    if len(set(names)) != len(names):
        raise InputError(f"{jpath}: class_names: names must be unique, got {names}")
    return list(names)


def _load_classes(path: Path, where: str, height: int, width: int, class_names) -> np.ndarray:
    if path.suffix.lower() == ".png":
        labels = read_label_png(path, f"{where} (class labels)")
        return check_classes(labels, height, width, class_names, f"{path}: {where}")
    if path.suffix.lower() == ".npy":
        shape, _ = read_npy_header(path, f"{where} (classes)")
        want = (height, width) if len(shape) == 2 else (height, width, None)
        array = read_npy(path, f"{where} (classes)", want, "uf")
        return check_classes(array, height, width, class_names, f"{path}: {where}")
    raise InputError(f"{path}: {where}: classes must be a .npy or .png file")


def _read_view(folder: Path, jpath: Path, index: int, entry, class_names, with_maps: bool, photos: bool) -> View:
    where = f"{jpath}: views[{index}]"
    if not isinstance(entry, dict):
        raise InputError(f"{where}: must be an object with name, width, height, K, world_from_camera, depth")
    name = entry.get("name")
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{where}.name: must be a non-empty string, got {name!r}")
    width = _size(entry.get("width"), f"{where}.width")
    height = _size(entry.get("height"), f"{where}.height")
    K = _matrix(entry.get("K"), 3, 3, f"{where}.K")
    pose = _matrix(entry.get("world_from_camera"), 4, 4, f"{where}.world_from_camera")
    try:
        camera = Camera(K, pose, width, height)
    except InputError as err:
        raise InputError(f"{where}: {err}") from err
    field = f"views[{index}]"
    depth = classes = image = None
    if with_maps:
        depth_path = _file(folder, entry, "depth", where, required=True)
        depth = read_npy(depth_path, f"{field}.depth", (height, width), "f")
        depth = check_depth(depth, height, width, f"{depth_path}: {field}.depth")
        classes_path = _file(folder, entry, "classes", where, required=False)
        if classes_path is not None:
            classes = _load_classes(classes_path, f"{field}.classes", height, width, class_names)
    image_path = _file(folder, entry, "image", where, required=False) if photos else None
    if image_path is not None:
        image = check_image(read_image(image_path, f"{field}.image"), height, width, f"{image_path}: {field}.image")
    return View(name=name, camera=camera, depth=depth, classes=classes, image=image)


def read_views_folder(path, with_maps: bool = True, only: Optional[Sequence[int]] = None,
                      photos: bool = True) -> ViewSet:
    """Read and validate a views folder; raises InputError naming the file and field of any problem.

    ``with_maps=False`` neither reads nor requires the depth and class maps (cameras and photos only).
    ``only``: the indices of the views to read, in the folder's order; the others are neither read nor
    checked (a tile of a tiled fusion reads just the views that see it). ``photos=False`` neither reads nor
    checks the photos (fusion never looks at them)."""
    folder = Path(path)
    if not is_dir(folder):
        raise InputError(f"{folder}: views folder does not exist")
    jpath = folder / VIEWS_JSON
    doc = _read_json(jpath)
    if not isinstance(doc, dict):
        raise InputError(f"{jpath}: must hold a JSON object with a 'views' list")
    class_names = _class_names(doc, jpath)
    entries = doc.get("views")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{jpath}: views: must be a non-empty list of views")
    views, seen = [], {}
    wanted = range(len(entries)) if only is None else sorted(set(only))
    for i in wanted:
        if not 0 <= i < len(entries):
            raise InputError(f"{jpath}: views[{i}] does not exist (the folder has {len(entries)} views)")
        entry = entries[i]
        view = _read_view(folder, jpath, i, entry, class_names, with_maps, photos)
        if view.name in seen:
            raise InputError(f"{jpath}: views[{i}].name: {view.name!r} is already used by views[{seen[view.name]}]")
        seen[view.name] = i
        views.append(view)
    return ViewSet(views, class_names)


# ------------------------------------------------------------------------------------- writing


def _file_stems(names: List[str]) -> List[str]:
    """File-system-safe, unique stems for view names (the index where sanitising collides)."""
    stems = [re.sub(r"[^A-Za-z0-9._-]", "_", n).lstrip(".") or "view" for n in names]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{i:04d}_{s}" for i, s in enumerate(stems)]


def _json_matrix(m: np.ndarray) -> list:
    return [[float(x) for x in row] for row in np.asarray(m, np.float64)]


def write_views_folder(path, viewset: ViewSet) -> None:
    """Write a views folder; each file is written atomically and ``views.json`` last, so the folder
    only becomes readable once every file it names is complete."""
    folder = Path(path)
    names = [v.name for v in viewset.views]
    if not viewset.views:
        raise InputError("write_views_folder: the view set is empty")
    if len(set(names)) != len(names):
        raise InputError(f"write_views_folder: view names must be unique, got {names}")
    entries = []
    for view, stem in zip(viewset.views, _file_stems(names)):
        cam, where = view.camera, f"view {view.name!r}"
        if view.depth is None:
            raise InputError(f"{where}: has no depth map; every view in a views folder needs one")
        entry = {"name": view.name, "width": cam.width, "height": cam.height, "K": _json_matrix(cam.K),
                 "world_from_camera": _json_matrix(cam.world_from_camera), "depth": f"depth/{stem}.npy"}
        write_npy(folder / entry["depth"], check_depth(np.asarray(view.depth), cam.height, cam.width, where))
        if view.classes is not None:
            classes = check_classes(np.asarray(view.classes), cam.height, cam.width, viewset.class_names, where)
            if classes.ndim == 2:
                entry["classes"] = f"classes/{stem}.png"
                write_label_png(folder / entry["classes"], classes)
            else:
                entry["classes"] = f"classes/{stem}.npy"
                write_npy(folder / entry["classes"], classes.astype(np.float32))
        if view.image is not None:
            check_image(np.asarray(view.image), cam.height, cam.width, where)
            entry["image"] = f"images/{stem}.png"
            write_texture_png(folder / entry["image"], view.image)
        entries.append(entry)
    doc = {"views": entries}
    if viewset.class_names is not None:
        doc = {"class_names": list(viewset.class_names), **doc}
    write_json(folder / VIEWS_JSON, doc)
