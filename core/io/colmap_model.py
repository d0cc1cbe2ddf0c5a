"""COLMAP sparse models: ``cameras`` and ``images`` in COLMAP's text and binary formats.

Hand-written because no library in the dependency set reads them (pycolmap is not a dependency);
the layouts follow COLMAP's ``src/colmap/scene/reconstruction_io`` and ``scripts/python/
read_write_model.py``. Binary files are parsed from memory with bounds checks, so truncated or
corrupt files raise InputError instead of ``struct.error``.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Tuple

import numpy as np

from ..errors import InputError
from .atomic import atomic_write
from .binary import ByteReader
from .paths import is_file

# model id -> (name, number of parameters), as COLMAP numbers them.
CAMERA_MODELS: Dict[int, Tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
MODEL_IDS = {name: (mid, n) for mid, (name, n) in CAMERA_MODELS.items()}


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # float64, COLMAP's parameter order for ``model``


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # (w, x, y, z) rotation camera_from_world
    tvec: np.ndarray  # translation camera_from_world
    camera_id: int
    name: str


# --------------------------------------------------------------------------------------- binary


def _count(buf: ByteReader, min_record: int, what: str) -> int:
    (n,) = buf.unpack("Q", f"the number of {what}")
    buf.need(n * min_record, f"{n} {what}")
    return n


def _read_cameras_bin(path: Path) -> Dict[int, ColmapCamera]:
    buf, cameras = ByteReader(path), {}
    for i in range(_count(buf, 24, "cameras")):
        cam_id, model_id, width, height = buf.unpack("iiQQ", f"camera {i}")
        if model_id not in CAMERA_MODELS:
            raise InputError(f"{path}: camera {cam_id}: unknown camera model id {model_id}")
        name, n_params = CAMERA_MODELS[model_id]
        params = np.array(buf.unpack("d" * n_params, f"camera {cam_id} parameters"), np.float64)
        cameras[cam_id] = _checked_camera(path, cam_id, name, width, height, params)
    return cameras


def _read_images_bin(path: Path) -> Dict[int, ColmapImage]:
    buf, images = ByteReader(path), {}
    for i in range(_count(buf, 64 + 1 + 8, "images")):
        values = buf.unpack("idddddddi", f"image {i}")
        name = buf.cstring(f"image {values[0]} name")
        (n_points,) = buf.unpack("Q", f"image {values[0]} point count")
        buf.skip(24 * n_points, f"image {values[0]} points")
        images[values[0]] = _checked_image(path, values[0], values[1:5], values[5:8], values[8], name)
    return images


def _write_cameras_bin(path: Path, cameras) -> None:
    out = [struct.pack("<Q", len(cameras))]
    for cam in cameras:
        out.append(struct.pack("<iiQQ", cam.id, MODEL_IDS[cam.model][0], cam.width, cam.height))
        out.append(struct.pack("<" + "d" * len(cam.params), *cam.params))
    with atomic_write(path) as tmp:
        tmp.write_bytes(b"".join(out))


def _write_images_bin(path: Path, images) -> None:
    out = [struct.pack("<Q", len(images))]
    for im in images:
        out.append(struct.pack("<idddddddi", im.id, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode("utf-8") + b"\x00" + struct.pack("<Q", 0))
    with atomic_write(path) as tmp:
        tmp.write_bytes(b"".join(out))


# ----------------------------------------------------------------------------------------- text


def _text_lines(path: Path):
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start})") from err


def _parse(path: Path, line_no: int, token: str, kind, what: str):
    try:
        return kind(token)
    except (ValueError, OverflowError) as err:
        raise InputError(f"{path}: line {line_no}: {what} must be a {kind.__name__}, got {token!r}") from err


def _read_cameras_txt(path: Path) -> Dict[int, ColmapCamera]:
    cameras = {}
    for no, line in enumerate(_text_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise InputError(f"{path}: line {no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {line!r}")
        cam_id = _parse(path, no, tok[0], int, "CAMERA_ID")
        width, height = (_parse(path, no, t, int, k) for t, k in ((tok[2], "WIDTH"), (tok[3], "HEIGHT")))
        params = np.array([_parse(path, no, t, float, "a camera parameter") for t in tok[4:]], np.float64)
        cameras[cam_id] = _checked_camera(path, cam_id, tok[1], width, height, params, f"line {no}: ")
    return cameras


def _read_images_txt(path: Path) -> Dict[int, ColmapImage]:
    images, lines, i = {}, _text_lines(path), 0
    while i < len(lines):
        line, no = lines[i].strip(), i + 1
        i += 1
        if not line or line.startswith("#"):
            continue
        tok = line.split(maxsplit=9)
        if len(tok) < 10:
            raise InputError(f"{path}: line {no}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                             f"got {line!r}")
        image_id = _parse(path, no, tok[0], int, "IMAGE_ID")
        pose = [_parse(path, no, t, float, "QW QX QY QZ TX TY TZ") for t in tok[1:8]]
        camera_id = _parse(path, no, tok[8], int, "CAMERA_ID")
        images[image_id] = _checked_image(path, image_id, pose[:4], pose[4:], camera_id, tok[9].strip(),
                                          f"line {no}: ")
        i += 1  # the POINTS2D line that follows every image line
    return images


def _write_cameras_txt(path: Path, cameras) -> None:
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    lines += [" ".join([str(c.id), c.model, str(c.width), str(c.height)] + [repr(float(p)) for p in c.params])
              for c in cameras]
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _write_images_txt(path: Path, images) -> None:
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(images)}, mean observations per image: 0"]
    for im in images:
        values = [repr(float(x)) for x in (*im.qvec, *im.tvec)]
        lines += [" ".join([str(im.id), *values, str(im.camera_id), im.name]), ""]
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------------- validation


def _checked_camera(path, cam_id, model, width, height, params, where="") -> ColmapCamera:
    prefix = f"{path}: {where}camera {cam_id}"
    if model not in MODEL_IDS:
        raise InputError(f"{prefix}: unknown camera model {model!r}")
    n = MODEL_IDS[model][1]
    if len(params) != n:
        raise InputError(f"{prefix}: model {model} has {n} parameters, got {len(params)}")
    if not 1 <= width < 1 << 31 or not 1 <= height < 1 << 31:
        raise InputError(f"{prefix}: image size {width}x{height} must be positive")
    if not np.isfinite(params).all():
        raise InputError(f"{prefix}: parameters contain NaN or infinite values")
    return ColmapCamera(cam_id, model, int(width), int(height), params)


def _checked_image(path, image_id, qvec, tvec, camera_id, name, where="") -> ColmapImage:
    prefix = f"{path}: {where}image {image_id}"
    qvec, tvec = np.array(qvec, np.float64), np.array(tvec, np.float64)
    if not (np.isfinite(qvec).all() and np.isfinite(tvec).all()):
        raise InputError(f"{prefix}: pose contains NaN or infinite values")
    norm = float(np.linalg.norm(qvec))
    if not norm > 1e-8 or not math.isfinite(norm):
        raise InputError(f"{prefix}: rotation quaternion (QW QX QY QZ) must be non-zero")
    if not name or name != name.strip() or "\x00" in name:
        raise InputError(f"{prefix}: image NAME must be a non-empty file name, got {name!r}")
    parts = Path(name).parts
    if Path(name).is_absolute() or ".." in parts:
        raise InputError(f"{prefix}: image NAME must be relative to the images folder, got {name!r}")
    return ColmapImage(image_id, qvec / norm, tvec, camera_id, name)


# ---------------------------------------------------------------------------------------- model


def _model_file(model_dir: Path, stem: str) -> Path:
    for suffix in (".bin", ".txt"):
        if is_file(model_dir / f"{stem}{suffix}"):
            return model_dir / f"{stem}{suffix}"
    raise InputError(f"{model_dir}: no {stem}.bin or {stem}.txt (a COLMAP sparse model)")


def has_model(model_dir: Path) -> bool:
    """Whether ``model_dir`` holds cameras and images files (binary or text)."""
    return all(any(is_file(model_dir / f"{s}{x}") for x in (".bin", ".txt")) for s in ("cameras", "images"))


def read_model(model_dir: Path):
    """(cameras by id, images by id, cameras file, images file) of a sparse model folder;
    binary files are preferred over text ones, as COLMAP does."""
    cam_file, img_file = _model_file(model_dir, "cameras"), _model_file(model_dir, "images")
    cameras = (_read_cameras_bin if cam_file.suffix == ".bin" else _read_cameras_txt)(cam_file)
    images = (_read_images_bin if img_file.suffix == ".bin" else _read_images_txt)(img_file)
    return cameras, images, cam_file, img_file


def write_model(model_dir: Path, cameras, images, binary: bool) -> None:
    """Write cameras, images and an empty points3D file in the chosen format."""
    if binary:
        _write_cameras_bin(model_dir / "cameras.bin", cameras)
        _write_images_bin(model_dir / "images.bin", images)
        with atomic_write(model_dir / "points3D.bin") as tmp:
            tmp.write_bytes(struct.pack("<Q", 0))
    else:
        _write_cameras_txt(model_dir / "cameras.txt", cameras)
        _write_images_txt(model_dir / "images.txt", images)
        with atomic_write(model_dir / "points3D.txt") as tmp:
            tmp.write_text("# 3D point list with one line of data per point:\n# Number of points: 0\n",
                           encoding="utf-8")
