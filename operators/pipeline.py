"""Run Full Pipeline: fuse the scene, complete the selected point clouds, texture the selected meshes.

The thesis' three methods in one job, on the user's own scene: the scene's cameras are rendered
and fused into a semantic mesh; every selected point cloud is completed; every selected mesh gets a
super-resolved texture from the cameras that carry a photo (background image). Each stage reuses
its own operator's gather / compute / apply, so the pipeline behaves exactly like running them one
by one, but as one job: one progress bar, one Esc, one undo step, and nothing is applied unless
every stage succeeded.
"""
from types import SimpleNamespace

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty

from ..addon.jobs import JobOperator
from ..addon.preferences import poll_requires_torch
from ..addon.properties import HIFI3D_PG_texture
from ..core.errors import InputError
from .complete import HIFI3D_OT_complete_point_cloud as Complete
from .fuse import HIFI3D_OT_fuse_depth as Fuse
from .texture import HIFI3D_OT_bake_texture as Bake

_TEXTURE = HIFI3D_PG_texture.__annotations__


def _stage_settings(operator, **values):
    """An operator's property defaults, overridden by ``values``: what its gather/apply read from self."""
    settings = {name: prop.keywords["default"] for name, prop in operator.__annotations__.items()
                if "default" in prop.keywords}
    settings.update(values)
    return SimpleNamespace(**settings)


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
    discretisation: EnumProperty(name="Discretisation", items=Fuse.__annotations__["discretisation"].keywords["items"],
                                 default='grid')
    resolution: IntProperty(name="Resolution", default=Fuse.__annotations__["resolution"].keywords["default"],
                            min=1000, description="Number of finest cells the scene's bounding box is divided into")
    complete: BoolProperty(name="Complete Selected Point Clouds", default=True)
    texture: BoolProperty(name="Texture Selected Meshes", default=True,
                          description="Bake a super-resolved texture from the cameras' photos")
    size: EnumProperty(name="Texture Size", items=_TEXTURE["size"].keywords["items"], default='2048')
    method: EnumProperty(name="Texture Method", items=_TEXTURE["method"].keywords["items"], default='learned')

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        settings = context.scene.hifi3d
        for name, value in (("discretisation", settings.fusion.discretisation), ("size", settings.texture.size),
                            ("method", settings.texture.method)):
            if not self.properties.is_property_set(name):
                setattr(self, name, value)
        return super().invoke(context, event)

    def gather(self, context):
        """Each stage's own gather, in order: (operator, its settings, its inputs)."""
        scene = context.scene
        stages = []
        if self.fuse:
            scene_fusion = scene.hifi3d.fusion
            fuse = _stage_settings(Fuse, source='SCENE', discretisation=self.discretisation, resolution=self.resolution,
                                   max_elements=scene_fusion.max_elements, iterations=scene_fusion.iterations)
            stages.append((Fuse, fuse, Fuse.gather(fuse, context)))
        selected = sorted(context.selected_objects, key=lambda o: o.name)
        if self.complete:
            settings = _stage_settings(Complete, also_mesh=scene.hifi3d.completion.also_mesh)
            for obj in (o for o in selected if o.type == 'POINTCLOUD'):
                with context.temp_override(active_object=obj):
                    stages.append((Complete, settings, Complete.gather(settings, context)))
        if self.texture and _has_photos(scene):
            settings = _stage_settings(Bake, source='SCENE', size=self.size, method=self.method)
            for obj in (o for o in selected if o.type == 'MESH'):
                with context.temp_override(active_object=obj):
                    stages.append((Bake, settings, Bake.gather(settings, context)))
        if not stages:
            raise InputError("Run Full Pipeline: nothing to do; the scene needs cameras to fuse, or select point "
                             "clouds to complete, or meshes to texture (with photos as camera background images)")
        return stages

    @staticmethod
    def compute(stages, progress):
        results = []
        for k, (operator, settings, inputs) in enumerate(stages):
            stage_progress = progress.sub(k / len(stages), (k + 1) / len(stages))
            stage_progress(0.0, operator.job_label)
            results.append((operator, settings, operator.compute(inputs, stage_progress)))
        return results

    def apply(self, context, results):
        summaries = [operator.apply(settings, context, result) for operator, settings, result in results]
        return f"{len(results)} stages: " + "; ".join(s for s in summaries if s)


classes = (HIFI3D_OT_run_pipeline,)
