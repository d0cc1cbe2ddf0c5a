"""Fuse Depth Maps: depth (and class) maps -> a new watertight mesh with one material per class.

gather (main thread): the source; for the scene's cameras, Render Views writes a temporary views
folder first. compute (worker): read the views folder / COLMAP workspace and run
``core.fusion.tile_job.fuse_tiles``: the plain ``fuse`` unless Tiles asks for tiles or the scene does
not fit in memory; with Workers, on a local Dask cluster whose pending tiles Esc cancels. apply
(main thread): a new object whose faces carry the INT attribute
``hifi3d_class`` (index into the class names) and the material of their class. Nothing existing is
modified; a failure or cancel removes whatever apply created (JobOperator).
"""
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.materials import principled_material
from ..addon.preferences import compute_device, poll_requires_torch
from ..addon.properties import HIFI3D_PG_fusion, copy_unset
from ..core.classes import class_colors
from ..core.colour import srgb_to_linear
from ..core.errors import InputError

CLASS_ATTRIBUTE = "hifi3d_class"
_SETTINGS = HIFI3D_PG_fusion.__annotations__
# The fusion settings a user chooses (panel and operator properties alike).
FUSION_PROPERTIES = ("discretisation", "max_elements", "iterations", "resolution", "cell_size", "prior_model",
                     "labels", "decimation")
# How the volume is split and where the tiles run (not FusionSettings: the job's, not the solver's).
TILE_PROPERTIES = ("tiles", "tiles_x", "tiles_y", "workers")
# Class Priors: Blender's identifiers (scripts pass them) -> the core's prior_model names.
PRIOR_MODELS = {'metric': "metric", 'non_metric': "non-metric"}


@dataclass
class FuseInputs:
    source: str
    folder: str
    temporary: bool          # the folder was rendered for this job and is removed after the fusion
    settings: object         # core.fusion.FusionSettings, imported lazily (the core's fusion needs torch)
    tiles: str = "auto"      # 'auto', or 'NxM' ('1x1' = one solve)
    workers: int = 0         # a local Dask cluster of this many worker processes (0 = this process)


def tile_choice(values) -> str:
    """The core's tiles ('auto', '1x1' or 'NxM') from Blender values (an operator or the panel's group)."""
    return {'AUTO': "auto", 'OFF': "1x1"}.get(values.tiles, f"{values.tiles_x}x{values.tiles_y}")


def fusion_settings(values, device: str, **overrides):
    """The core's FusionSettings from Blender values (an operator or ``scene.hifi3d.fusion``); 0 = automatic.

    ``overrides`` replace single values by name, as Run Full Pipeline does with its own.
    """
    from ..core import fusion

    chosen = {name: getattr(values, name) for name in FUSION_PROPERTIES}
    chosen.update(overrides)
    settings = fusion.FusionSettings(discretisation=chosen["discretisation"], max_elements=chosen["max_elements"],
                                     iterations=chosen["iterations"] or None, resolution=chosen["resolution"] or None,
                                     cell_size=chosen["cell_size"] or None,
                                     prior_model=PRIOR_MODELS[chosen["prior_model"]], labels=chosen["labels"],
                                     decimation=chosen["decimation"], device=device)
    settings.validate()
    return settings


def _read_source(inputs: FuseInputs):
    from ..core.io import find_colmap_workspace, read_colmap, read_views_folder

    path = Path(inputs.folder)
    if inputs.source == 'COLMAP':
        if find_colmap_workspace(path) is None:
            raise InputError(f"Fuse Depth Maps: '{path}' is not a COLMAP workspace (no sparse model found); "
                             "set Folder to the workspace or choose Source 'Views Folder'")
        return read_colmap(path)
    if not (path / "views.json").is_file():
        raise InputError(f"Fuse Depth Maps: '{path}' has no views.json; set Folder to a views folder "
                         "(written by Render Views) or choose Source 'COLMAP Workspace'")
    return read_views_folder(path, photos=False)


def gather_fuse(context, source: str, folder: str, settings, tiles: str = "auto", workers: int = 0) -> FuseInputs:
    """Main thread: the views folder to read (rendered from the scene's cameras for source 'SCENE')."""
    if source == 'SCENE':
        folder = tempfile.mkdtemp(prefix="hifi3d-fuse-")
        try:
            bpy.ops.hifi3d.render_views(directory=folder, photos=False)
        except RuntimeError as err:
            shutil.rmtree(folder, ignore_errors=True)
            raise InputError(f"Fuse Depth Maps: rendering the scene's cameras failed: "
                             f"{str(err).removeprefix('Error: ').strip()}") from None
        return FuseInputs(source, folder, True, settings, tiles, workers)
    if not folder:
        raise InputError("Fuse Depth Maps: no Folder given; set it to a views folder or COLMAP workspace")
    folder = bpy.path.abspath(folder)
    if not Path(folder).is_dir():
        raise InputError(f"Fuse Depth Maps: folder '{folder}' does not exist")
    return FuseInputs(source, folder, False, settings, tiles, workers)


def compute_fuse(inputs: FuseInputs, progress):
    """Worker thread: read the views and fuse them (no bpy). Tiles read the folder again, so a rendered
    one is removed only after the fusion."""
    from ..core.cluster import tile_runner
    from ..core.fusion.tile_job import DEFAULT_OVERLAP, fuse_tiles

    try:
        with tile_runner(inputs.workers) as runner:
            return fuse_tiles(_read_source(inputs), inputs.folder, inputs.settings, inputs.tiles, DEFAULT_OVERLAP,
                              runner, progress)
    finally:
        if inputs.temporary:
            shutil.rmtree(inputs.folder, ignore_errors=True)


def apply_fuse(context, mesh) -> str:
    """Main thread: a new object with one material per class; returns the summary."""
    if len(mesh.faces) == 0:
        raise InputError("Fuse Depth Maps: the fused volume has no occupied region (no surface was found); "
                         "check the depth maps and camera poses")
    names = list(mesh.class_names)
    labels = mesh.face_labels.astype(np.int32)
    obj = convert.trimesh_to_object(f"Fused ({mesh.info.get('discretisation', 'fusion')})", mesh,
                                    context.scene.collection, face_int_attributes={CLASS_ATTRIBUTE: labels})
    colours = srgb_to_linear(np.asarray(class_colors(len(names)), np.float32) / 255.0)
    for k in range(1, len(names)):
        obj.data.materials.append(principled_material(names[k], (*colours[k].tolist(), 1.0)))
    obj.data.polygons.foreach_set("material_index", (labels - 1).astype(np.int32))
    obj.data.update()
    info = mesh.info
    tiles = info.get("tiles", [1, 1])
    split = f" in {tiles[0]} x {tiles[1]} tiles" if list(tiles) != [1, 1] else ""
    how = f" ({info['discretisation']}, chosen automatically)" if "discretisation_choice" in info else ""
    return (f"Fused {len(mesh.faces):,} faces, {len(names) - 1} classes: {info.get('elements', 0):,} elements"
            f"{how}{split}, "
            f"{info.get('iterations', 0)} iterations, gap {info.get('gap', 0):.1e}")


class HIFI3D_OT_fuse_depth(JobOperator, bpy.types.Operator):
    """Fuse the depth maps of a views folder, COLMAP workspace or the scene's cameras into a labelled mesh"""

    bl_idname = "hifi3d.fuse_depth"
    bl_label = "Fuse Depth Maps"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Fuse Depth Maps"

    # The same settings as the panel's (scene.hifi3d.fusion), so both always agree.
    source: _SETTINGS["source"]
    folder: _SETTINGS["folder"]
    discretisation: _SETTINGS["discretisation"]
    max_elements: _SETTINGS["max_elements"]
    iterations: _SETTINGS["iterations"]
    resolution: _SETTINGS["resolution"]
    cell_size: _SETTINGS["cell_size"]
    prior_model: _SETTINGS["prior_model"]
    labels: _SETTINGS["labels"]
    decimation: _SETTINGS["decimation"]
    tiles: _SETTINGS["tiles"]
    tiles_x: _SETTINGS["tiles_x"]
    tiles_y: _SETTINGS["tiles_y"]
    workers: _SETTINGS["workers"]

    compute = staticmethod(compute_fuse)

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        copy_unset(self, context.scene.hifi3d.fusion, ("source", "folder") + FUSION_PROPERTIES + TILE_PROPERTIES)
        return super().invoke(context, event)

    def gather(self, context):
        return gather_fuse(context, self.source, self.folder, fusion_settings(self, compute_device(context)),
                           tile_choice(self), self.workers)

    def apply(self, context, mesh):
        return apply_fuse(context, mesh)


classes = (HIFI3D_OT_fuse_depth,)
