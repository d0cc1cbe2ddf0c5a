"""Input scenes by layout: a views folder (``views.json``) or a COLMAP workspace."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..types import ViewSet
from .paths import is_dir, is_file
from .colmap import find_colmap_workspace, read_colmap
from .views_folder import VIEWS_JSON, read_views_folder


def read_scene(path, with_maps: bool = True, photos: bool = True) -> ViewSet:
    """Read ``path`` as a views folder if it holds ``views.json`` (or is that file), else as a COLMAP workspace.

    ``with_maps=False``: a views folder's depth and class maps are neither read nor required;
    ``photos=False``: nor its photos."""
    path = Path(path)
    if path.name == VIEWS_JSON and is_file(path):
        path = path.parent
    if not is_dir(path):
        raise InputError(f"{path}: scene folder does not exist")
    if is_file(path / VIEWS_JSON):
        return read_views_folder(path, with_maps, photos=photos)
    if find_colmap_workspace(path) is not None:
        return read_colmap(path)
    raise InputError(f"{path}: neither a views folder (no {VIEWS_JSON}) nor a COLMAP workspace (no sparse model "
                     "with cameras and images files in sparse/, sparse/0, dense/sparse or dense/<n>/sparse)")
