"""COLMAP workspaces <-> ViewSet: sparse cameras/poses, dense depth maps and photos (undistorted here
when the model still has its lens distortion, as SfM leaves it).

Conventions converted here: COLMAP puts pixel centres at +0.5 (the top-left pixel covers [0, 1]^2),
ours at integers, so ``cx_ours = cx_colmap - 0.5``; COLMAP stores camera_from_world as a
(w, x, y, z) quaternion plus translation, we store world_from_camera as a 4x4 matrix.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..types import Camera, View, ViewSet
from .colmap_depth import read_colmap_array, write_colmap_array
from .colmap_model import ColmapCamera, ColmapImage, has_model, read_model, write_model
from .colmap_undistort import MODELS, Lens, pinhole_for, undistort
from .paths import is_dir, is_file
from .images import image_size, read_image, resize_image, write_texture_png
from .views_folder import check_depth, check_image

_UNDISTORT_HINT = "run colmap image_undistorter first and use its output workspace"


def find_colmap_workspace(path) -> Optional[Tuple[Path, Path]]:
    """(workspace root, sparse model folder) for ``path``, or None if it is not a COLMAP workspace.

    Accepts the workspace itself (``sparse/`` + ``stereo/``), a project whose ``dense/`` or
    ``dense/<n>/`` holds it, the ``dense/`` folder itself, and ``sparse/0`` models; a bare model
    folder is its own root. In a project (``images/`` + ``sparse/0`` + ``dense/0``) the undistorted
    dense workspace comes first: the project's own ``sparse/0`` holds the distorted SfM cameras.
    """
    path = Path(path)
    dense = path / "dense"
    roots = [*_numbered(dense), dense, path, *_numbered(path)]
    for root in roots:
        for model in (root / "sparse", root / "sparse" / "0"):
            if has_model(model):
                return root, model
    if has_model(path):
        return path, path
    return None


def _numbered(folder: Path) -> list:
    """The sub-folders of ``folder`` named 0, 1, ... in numeric order (COLMAP's reconstructions)."""
    if not is_dir(folder):
        return []
    return sorted((p for p in folder.iterdir() if is_dir(p) and p.name.isdigit()), key=lambda p: int(p.name))


def _lenses(cam: ColmapCamera, cam_file: Path) -> Tuple[Lens, Lens]:
    """The camera's lens and the pinhole camera its views are read onto (the same one if undistorted)."""
    where = f"{cam_file}: camera {cam.id} ({cam.model})"
    if cam.model not in MODELS:
        raise InputError(f"{where}: this camera model is not supported (supported: {', '.join(MODELS)}); "
                         f"{_UNDISTORT_HINT}")
    lens = Lens.of(cam.model, cam.params)
    if not lens.distorted:
        return lens, lens
    try:
        return lens, pinhole_for(lens, cam.width, cam.height)
    except ValueError as err:
        raise InputError(f"{where}: {err}; {_UNDISTORT_HINT}") from None


def _world_from_camera(image: ColmapImage) -> np.ndarray:
    w, x, y, z = image.qvec
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ image.tvec
    return T


def _rescaled(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """K for the image resampled to ``new_width x new_height``, as COLMAP rescales (``mvs::Image::Rescale``:
    focal and principal point scale per axis in its +0.5 convention)."""
    sx, sy = new_width / width, new_height / height
    out = K.copy()
    out[0, 0], out[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out


def _depth_file(root: Path, name: str) -> Optional[Path]:
    for kind in ("geometric", "photometric"):
        path = root / "stereo" / "depth_maps" / f"{name}.{kind}.bin"
        if is_file(path):
            return path
    return None


def _view_names(images) -> list:
    """View names: image names without their extension, or the full names where that collides."""
    stems = [Path(im.name).with_suffix("").as_posix() for im in images]
    return stems if len(set(stems)) == len(stems) else [im.name for im in images]


def read_colmap(path) -> ViewSet:
    """Read a COLMAP (dense) workspace: one view per registered image, with its depth map
    (``.geometric.bin`` preferred over ``.photometric.bin``; None where COLMAP made none) and its
    photo from ``images/`` when present. Views whose depth map COLMAP computed at a reduced size get
    the camera (and photo) rescaled to the depth map."""
    found = find_colmap_workspace(path)
    if found is None:
        raise InputError(f"{path}: not a COLMAP workspace (no cameras and images files in sparse/, sparse/0, "
                         "dense/sparse or dense/<n>/sparse)")
    root, model_dir = found
    cameras, images, cam_file, img_file = read_model(model_dir)
    ordered = [images[k] for k in sorted(images)]
    if not ordered:
        raise InputError(f"{img_file}: the model has no registered images")
    views = []
    for image, name in zip(ordered, _view_names(ordered)):
        where = f"{img_file}: image {image.id} ({image.name})"
        if image.camera_id not in cameras:
            raise InputError(f"{where}: CAMERA_ID {image.camera_id} is not in {cam_file.name}")
        cam = cameras[image.camera_id]
        lens, pinhole = _lenses(cam, cam_file)
        K, width, height = pinhole.K(), cam.width, cam.height
        depth_path, photo_path = _depth_file(root, image.name), root / "images" / image.name
        depth = image_linear = None
        if is_file(photo_path):
            w, h = image_size(photo_path, "photo")
            if (w, h) != (width, height):
                raise InputError(f"{photo_path}: photo is {w}x{h} but camera {cam.id} is {width}x{height}; "
                                 f"{_UNDISTORT_HINT}")
            image_linear = read_image(photo_path, "photo")
            if lens.distorted:
                image_linear = undistort(image_linear, lens, pinhole)
        if depth_path is not None:
            depth = read_colmap_array(depth_path)
            if depth.ndim != 2:
                raise InputError(f"{depth_path}: depth map must have one channel, got {depth.shape[2]}")
            dh, dw = depth.shape
            if lens.distorted:
                if (dw, dh) != (width, height):
                    raise InputError(f"{depth_path}: a {dw}x{dh} depth map of a distorted {width}x{height} camera "
                                     f"cannot be undistorted; {_UNDISTORT_HINT}")
                depth = undistort(depth, lens, pinhole, nearest=True)
            if (dw, dh) != (width, height):
                K, width, height = _rescaled(K, width, height, dw, dh), dw, dh
                if image_linear is not None:
                    image_linear = resize_image(image_linear, dw, dh)
            depth = check_depth(depth, height, width, f"{depth_path}: depth map")
        try:
            camera = Camera(K, _world_from_camera(image), width, height)
        except InputError as err:
            raise InputError(f"{where}: {err}") from err
        views.append(View(name=name, camera=camera, depth=depth, image=image_linear))
    return ViewSet(views)


def write_colmap(path, viewset: ViewSet, binary: bool = True) -> None:
    """Write a COLMAP dense workspace (``sparse/``, ``stereo/depth_maps/<name>.png.geometric.bin``,
    ``images/<name>.png``) holding PINHOLE cameras; each file is written atomically."""
    root = Path(path)
    cameras, images = [], []
    for i, view in enumerate(viewset.views, 1):
        cam, where = view.camera, f"view {view.name!r}"
        if cam.K[0, 1] != 0:
            raise InputError(f"{where}: COLMAP cameras cannot hold a skewed K (K[0][1] = {cam.K[0, 1]})")
        image_name = f"{view.name}.png"
        if Path(image_name).is_absolute() or ".." in Path(image_name).parts:
            raise InputError(f"{where}: the name must be a relative file name for COLMAP")
        params = np.array([cam.K[0, 0], cam.K[1, 1], cam.K[0, 2] + 0.5, cam.K[1, 2] + 0.5])
        cameras.append(ColmapCamera(i, "PINHOLE", cam.width, cam.height, params))
        T = cam.camera_from_world
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        images.append(ColmapImage(i, np.array([w, x, y, z]), T[:3, 3].copy(), i, image_name))
        if view.depth is not None:
            depth = check_depth(np.asarray(view.depth), cam.height, cam.width, where)
            write_colmap_array(root / "stereo" / "depth_maps" / f"{image_name}.geometric.bin", depth)
        if view.image is not None:
            check_image(np.asarray(view.image), cam.height, cam.width, where)
            write_texture_png(root / "images" / image_name, view.image)
    write_model(root / "sparse", cameras, images, binary)
