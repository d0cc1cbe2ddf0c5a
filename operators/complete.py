"""Complete Point Cloud: fill the holes of the active point cloud (or mesh vertices) with KAPLAN.

gather: the active object's points in world space. compute: ``core.completion.complete`` and,
optionally, a screened Poisson mesh of the result. apply: a new point-cloud object next to the
source with the BOOLEAN point attribute ``hifi3d_is_new``, the INT point attribute ``hifi3d_hole``
(0 on input points, 1..K numbering the filled holes, largest first) and a material that colours
new points differently (Material Preview / Rendered); optionally a second, meshed object. The
source object is never modified.
"""
from dataclasses import dataclass
from typing import Optional

import bpy
import numpy as np
from bpy.props import BoolProperty

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.preferences import compute_device, poll_requires_torch
from ..core.errors import InputError
from ..core.types import TriMesh

IS_NEW = "hifi3d_is_new"
HOLE = "hifi3d_hole"
OBSERVED_COLOUR = (0.6, 0.6, 0.6, 1.0)
NEW_COLOUR = (1.0, 0.25, 0.02, 1.0)


@dataclass
class CompleteInputs:
    object_name: str
    points: np.ndarray
    also_mesh: bool
    device: str


@dataclass
class CompleteResult:
    inputs: CompleteInputs
    points: np.ndarray
    is_new: np.ndarray
    hole: np.ndarray
    mesh: Optional[TriMesh]


def _is_new_material(name: str):
    """A material mixing two colours by the ``hifi3d_is_new`` attribute."""
    mat = bpy.data.materials.new(name)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next((n for n in nodes if n.type == 'BSDF_PRINCIPLED'), None) or nodes.new("ShaderNodeBsdfPrincipled")
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_type, attr.attribute_name = 'GEOMETRY', IS_NEW
    attr.location = (bsdf.location.x - 420, bsdf.location.y)
    mix = nodes.new("ShaderNodeMix")
    mix.data_type = 'RGBA'
    mix.location = (bsdf.location.x - 220, bsdf.location.y)
    mix.inputs["A"].default_value = OBSERVED_COLOUR
    mix.inputs["B"].default_value = NEW_COLOUR
    links.new(attr.outputs["Fac"], mix.inputs["Factor"])
    links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
    mat.diffuse_color = NEW_COLOUR  # Solid mode object colour hints that this object holds new points
    return mat


class HIFI3D_OT_complete_point_cloud(JobOperator, bpy.types.Operator):
    """Fill the holes of the active point cloud (or mesh vertices) with KAPLAN shape completion"""

    bl_idname = "hifi3d.complete_point_cloud"
    bl_label = "Complete Point Cloud"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Complete Point Cloud"

    also_mesh: BoolProperty(name="Also Mesh the Result", default=False,
                            description="Create a second object: a screened Poisson mesh of the completed cloud")

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        self.also_mesh = context.scene.hifi3d.completion.also_mesh
        return super().invoke(context, event)

    def gather(self, context) -> CompleteInputs:
        from ..core.completion.pipeline import validate_points

        obj = context.active_object
        if obj is None:
            raise InputError("Complete Point Cloud: no active object; select a point cloud or a mesh")
        if obj.type not in {'POINTCLOUD', 'MESH'}:
            raise InputError(f"Complete Point Cloud: object '{obj.name}' is a {obj.type.lower()}; "
                             "select a point cloud or a mesh (its vertices are used)")
        points = convert.points_from_object(obj, context.evaluated_depsgraph_get(), world=True)
        validate_points(points, f"Complete Point Cloud: object '{obj.name}'")
        return CompleteInputs(obj.name, points, self.also_mesh, compute_device(context))

    @staticmethod
    def compute(inputs: CompleteInputs, progress):
        from ..core import completion

        settings = completion.CompletionSettings(device=inputs.device)
        points, is_new = completion.complete(inputs.points, settings, progress.sub(0.0, 0.8 if inputs.also_mesh else 1))
        hole = completion.hole_regions(points, is_new)
        mesh = None
        if inputs.also_mesh:
            from ..core.completion.meshing import poisson_mesh

            progress(0.8, "meshing (screened Poisson)")
            mesh = poisson_mesh(points)
        return CompleteResult(inputs, points, is_new, hole, mesh)

    def apply(self, context, result: CompleteResult):
        source = bpy.data.objects.get(result.inputs.object_name)
        if source is None:
            raise InputError(f"object '{result.inputs.object_name}' was removed while completing")
        collection = source.users_collection[0] if source.users_collection else context.scene.collection
        name = f"{source.name}_completed"
        obj = convert.pointcloud_object(name, result.points, collection, {IS_NEW: result.is_new, HOLE: result.hole},
                                        scene=context.scene)
        obj.data.materials.append(_is_new_material(name))
        added = int(result.is_new.sum())
        holes = int(result.hole.max(initial=0))
        summary = (f"added {added:,} points in {holes:,} hole{'s' if holes != 1 else ''} to "
                   f"{len(result.points) - added:,} in '{obj.name}'")
        if result.mesh is not None:
            mesh_obj = convert.trimesh_to_object(f"{name}_mesh", result.mesh, collection)
            summary += f"; meshed as '{mesh_obj.name}' ({len(result.mesh.faces):,} faces)"
        return summary


classes = (HIFI3D_OT_complete_point_cloud,)
