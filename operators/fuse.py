"""Fuse Depth Maps: depth (and class) maps -> a new watertight mesh with one material per class.

gather (main thread): the source; for the scene's cameras, Render Views writes a temporary views
folder first. compute (worker): read the views folder / COLMAP workspace and run
``core.fusion.fuse``. apply (main thread): a new object whose faces carry the INT attribute
``hifi3d_class`` (index into the class names) and the material of their class. Nothing existing is
modified; a failure or cancel removes whatever apply created (JobOperator).
"""
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import bpy
import numpy as np

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.preferences import compute_device, poll_requires_torch
from ..addon.properties import HIFI3D_PG_fusion
from ..core.errors import InputError

CLASS_ATTRIBUTE = "hifi3d_class"
_SETTINGS = HIFI3D_PG_fusion.__annotations__


@dataclass
class FuseInputs:
    source: str
    folder: str
    temporary: bool
    discretisation: str
    max_elements: int
    iterations: Optional[int]
    resolution: int
    device: str
    prior_model: str = 'metric'
    decimation: float = 1.0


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
    return read_views_folder(path)


def _class_material(name: str, colour_srgb):
    mat = bpy.data.materials.new(name)
    rgba = (*convert.srgb_to_linear(np.asarray(colour_srgb, np.float32) / 255.0).tolist(), 1.0)
    mat.diffuse_color = rgba
    bsdf = next((n for n in mat.node_tree.nodes if n.type == 'BSDF_PRINCIPLED'), None)
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = rgba
    return mat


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
    prior_model: _SETTINGS["prior_model"]
    decimation: _SETTINGS["decimation"]

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        settings = context.scene.hifi3d.fusion
        for name in ("source", "folder", "discretisation", "max_elements", "iterations", "resolution", "prior_model",
                     "decimation"):
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(settings, name))
        return super().invoke(context, event)

    def gather(self, context):
        temporary = self.source == 'SCENE'
        if temporary:
            folder = tempfile.mkdtemp(prefix="hifi3d-fuse-")
            try:
                bpy.ops.hifi3d.render_views(directory=folder, photos=False)
            except RuntimeError as err:
                shutil.rmtree(folder, ignore_errors=True)
                raise InputError(f"Fuse Depth Maps: rendering the scene's cameras failed: "
                                 f"{str(err).removeprefix('Error: ').strip()}") from None
        else:
            if not self.folder:
                raise InputError("Fuse Depth Maps: no Folder given; set it to a views folder or COLMAP workspace")
            folder = bpy.path.abspath(self.folder)
            if not Path(folder).is_dir():
                raise InputError(f"Fuse Depth Maps: folder '{folder}' does not exist")
        return FuseInputs(self.source, folder, temporary, self.discretisation, self.max_elements,
                          self.iterations or None, self.resolution, compute_device(context), self.prior_model,
                          self.decimation)

    @staticmethod
    def compute(inputs: FuseInputs, progress):
        from ..core import fusion

        try:
            viewset = _read_source(inputs)
        finally:
            if inputs.temporary:
                shutil.rmtree(inputs.folder, ignore_errors=True)
        settings = fusion.FusionSettings(discretisation=inputs.discretisation, max_elements=inputs.max_elements,
                                         iterations=inputs.iterations, device=inputs.device,
                                         resolution=inputs.resolution, prior_model=inputs.prior_model.replace("_", "-"),
                                         decimation=inputs.decimation)
        return fusion.fuse(viewset, settings, progress)

    def apply(self, context, mesh):
        from ..core.io.palette import class_colors

        if len(mesh.faces) == 0:
            raise InputError("Fuse Depth Maps: the fused volume has no occupied region (no surface was found); "
                             "check the depth maps and camera poses")
        names = list(mesh.class_names)
        labels = mesh.face_labels.astype(np.int32)
        obj = convert.trimesh_to_object(f"Fused ({mesh.info.get('discretisation', 'fusion')})", mesh,
                                        context.scene.collection, face_int_attributes={CLASS_ATTRIBUTE: labels})
        colours = class_colors(len(names))
        for k in range(1, len(names)):
            obj.data.materials.append(_class_material(names[k], colours[k]))
        obj.data.polygons.foreach_set("material_index", (labels - 1).astype(np.int32))
        obj.data.update()
        info = mesh.info
        return (f"Fused {len(mesh.faces):,} faces, {len(names) - 1} classes: {info.get('elements', 0):,} elements, "
                f"{info.get('iterations', 0)} iterations, gap {info.get('gap', 0):.1e}")


classes = (HIFI3D_OT_fuse_depth,)
