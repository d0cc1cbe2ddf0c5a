"""Run Full Pipeline: fuse the scene, complete the selected point clouds, texture the selected meshes.

The thesis' three methods in one job, on the user's own scene: the scene's cameras are rendered
and fused into a semantic mesh; every selected point cloud is completed; every selected mesh gets a
super-resolved texture from the cameras that carry a photo (background image). Each stage runs its
own operator's gather / compute / apply functions with the panel's settings (plus this operator's
own choices), so the pipeline behaves exactly like running them one by one, but as one job: one
progress bar, one Esc, one undo step, and nothing is applied unless every stage succeeded.
"""
from dataclasses import dataclass
from typing import Any, Callable

import bpy
from bpy.props import BoolProperty

from ..addon.jobs import JobOperator
from ..addon.preferences import compute_device, poll_requires_torch
from ..addon.properties import HIFI3D_PG_fusion, HIFI3D_PG_texture, copy_unset
from ..core.errors import InputError
from ..core.progress import Progress
from .complete import HIFI3D_OT_complete_point_cloud as Complete, apply_complete, compute_complete, gather_complete
from .fuse import HIFI3D_OT_fuse_depth as Fuse, apply_fuse, compute_fuse, fusion_settings, gather_fuse
from .texture import (HIFI3D_OT_bake_texture as Bake, apply_bake, blur_setting, compute_bake, gather_bake,
                      size_setting)

_FUSION = HIFI3D_PG_fusion.__annotations__
_TEXTURE = HIFI3D_PG_texture.__annotations__


@dataclass
class Stage:
    """One operator's step of the job: its gathered inputs, its compute and its apply."""
    label: str
    inputs: Any
    compute: Callable   # (inputs, progress) -> result; worker thread
    apply: Callable     # (context, result) -> summary; main thread


def _has_photos(scene) -> bool:
    return any(o.type == 'CAMERA' and any(b.image is not None for b in o.data.background_images)
               for o in scene.objects)


class HIFI3D_OT_run_pipeline(JobOperator, bpy.types.Operator):
    """Fuse the scene's cameras into a semantic mesh, complete the selected point clouds and texture the selected meshes"""

    bl_idname = "hifi3d.run_pipeline"
    bl_label = "Run Full Pipeline"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Full Pipeline"

    fuse: BoolProperty(name="Fuse Scene", default=True, description="Render the scene's cameras and fuse them")
    # The panel's Fusion and Texture settings, except where these are set.
    discretisation: _FUSION["discretisation"]
    resolution: _FUSION["resolution"]
    cell_size: _FUSION["cell_size"]
    complete: BoolProperty(name="Complete Selected Point Clouds", default=True,
                           description="Fill the holes of every selected point cloud (a new object each)")
    texture: BoolProperty(name="Texture Selected Meshes", default=True,
                          description="Bake a super-resolved texture from the cameras' photos")
    size: _TEXTURE["size"]
    custom_size: _TEXTURE["custom_size"]
    method: _TEXTURE["method"]
    blur: _TEXTURE["blur"]
    blur_sigma: _TEXTURE["blur_sigma"]

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        copy_unset(self, context.scene.hifi3d.fusion, ("discretisation", "resolution", "cell_size"))
        copy_unset(self, context.scene.hifi3d.texture, ("size", "custom_size", "method", "blur", "blur_sigma"))
        return super().invoke(context, event)

    def gather(self, context):
        """Each stage's own gather; the fusion's, which renders the cameras, last so that the others refuse first."""
        scene = context.scene
        stages = []
        selected = sorted(context.selected_objects, key=lambda o: o.name)
        if self.complete:
            also_mesh = scene.hifi3d.completion.also_mesh
            stages += [Stage(Complete.job_label, gather_complete(context, obj, also_mesh), compute_complete,
                             apply_complete) for obj in selected if obj.type == 'POINTCLOUD']
        if self.texture and _has_photos(scene):
            size, blur = size_setting(self.size, self.custom_size), blur_setting(self.blur, self.blur_sigma)
            stages += [Stage(Bake.job_label, gather_bake(context, obj, 'SCENE', "", size, self.method, blur),
                             compute_bake, apply_bake) for obj in selected if obj.type == 'MESH']
        if self.fuse:
            settings = fusion_settings(scene.hifi3d.fusion, compute_device(context),
                                       discretisation=self.discretisation, resolution=self.resolution,
                                       cell_size=self.cell_size)
            stages.insert(0, Stage(Fuse.job_label, gather_fuse(context, 'SCENE', "", settings), compute_fuse,
                                   apply_fuse))
        if not stages:
            raise InputError("Run Full Pipeline: nothing to do; the scene needs cameras to fuse, or select point "
                             "clouds to complete, or meshes to texture (with photos as camera background images)")
        return stages

    @staticmethod
    def compute(stages, progress):
        results = []
        for k, stage in enumerate(stages):
            span = progress.sub(k / len(stages), (k + 1) / len(stages))
            # The stage makes the first progress call itself, so a cancel finds its inputs' clean-up in place.
            stage_progress = Progress(lambda fraction, message, span=span, label=stage.label:
                                      span(fraction, f"{label}: {message}"))
            results.append((stage, stage.compute(stage.inputs, stage_progress)))
        return results

    def apply(self, context, results):
        summaries = [stage.apply(context, result) for stage, result in results]
        return f"{len(results)} stages: " + "; ".join(s for s in summaries if s)


classes = (HIFI3D_OT_run_pipeline,)
