"""Complete Point Cloud: fill the holes of the active point cloud (or mesh vertices) with KAPLAN.

gather: the active object's points in world space. compute: ``core.completion.complete`` and,
optionally, a screened Poisson mesh of the result. apply: a new point-cloud object next to the
source with the BOOLEAN point attribute ``hifi3d_is_new``, the INT point attribute ``hifi3d_hole``
(0 on input points, 1..K numbering the filled holes, largest first) and a material that colours
new points differently (Material Preview / Rendered); optionally a second, meshed object. The
source object is never modified.
"""
from dataclasses import dataclass
from typing import List, Optional

import bpy
import numpy as np

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.materials import add_input_node, link_base_colour, principled_material
from ..addon.preferences import compute_device, poll_requires_torch
from ..addon.properties import HIFI3D_PG_completion, copy_unset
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
    warnings: List[str]


def _is_new_material(name: str):
    """A material mixing two colours by the ``hifi3d_is_new`` attribute."""
    mat = principled_material(name, NEW_COLOUR)  # Solid mode object colour hints that this object holds new points
    attr = add_input_node(mat, "ShaderNodeAttribute", 2)
    attr.attribute_type, attr.attribute_name = 'GEOMETRY', IS_NEW
    mix = add_input_node(mat, "ShaderNodeMix", 1)
    mix.data_type = 'RGBA'
    mix.inputs["A"].default_value = OBSERVED_COLOUR
    mix.inputs["B"].default_value = NEW_COLOUR
    mat.node_tree.links.new(attr.outputs["Fac"], mix.inputs["Factor"])
    link_base_colour(mat, mix.outputs["Result"])
    return mat


def gather_complete(context, obj, also_mesh: bool) -> CompleteInputs:
    """Main thread: the points of ``obj`` (a point cloud, or a mesh's vertices) in world space."""
    from ..core.completion.pipeline import validate_points

    if obj is None:
        raise InputError("Complete Point Cloud: no active object; select a point cloud or a mesh")
    if obj.type not in {'POINTCLOUD', 'MESH'}:
        raise InputError(f"Complete Point Cloud: object '{obj.name}' is a {obj.type.lower()}; "
                         "select a point cloud or a mesh (its vertices are used)")
    points = convert.points_from_object(obj, context.evaluated_depsgraph_get(), world=True)
    validate_points(points, f"Complete Point Cloud: object '{obj.name}'")
    return CompleteInputs(obj.name, points, also_mesh, compute_device(context))


def compute_complete(inputs: CompleteInputs, progress) -> CompleteResult:
    """Worker thread: KAPLAN completion, the hole numbering and optionally a Poisson mesh (no bpy)."""
    from ..core import completion

    settings = completion.CompletionSettings(device=inputs.device)
    warned = []     # the core's warnings come as progress messages; the report repeats them

    def noting(fraction, message):
        if message.startswith("warning: "):
            warned.append(message[len("warning: "):])
        stage(fraction, message)

    stage = progress.sub(0.0, 0.8 if inputs.also_mesh else 1)
    points, is_new = completion.complete(inputs.points, settings, noting)
    hole = completion.hole_regions(points, is_new)
    mesh = None
    if inputs.also_mesh:
        from ..core.completion.meshing import poisson_mesh

        progress(0.8, "meshing (screened Poisson)")
        mesh = poisson_mesh(points)
    return CompleteResult(inputs, points, is_new, hole, mesh, warned)


def apply_complete(context, result: CompleteResult) -> str:
    """Main thread: the completed cloud (and its mesh) as new objects beside the source; returns the summary."""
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
    if added:
        summary = (f"added {added:,} points in {holes:,} hole{'s' if holes != 1 else ''} to "
                   f"{len(result.points) - added:,} in '{obj.name}'")
    else:
        summary = f"nothing needed filling: no holes found; '{obj.name}' holds the {len(result.points):,} input points"
    if result.mesh is not None:
        mesh_obj = convert.trimesh_to_object(f"{name}_mesh", result.mesh, collection)
        summary += f"; meshed as '{mesh_obj.name}' ({len(result.mesh.faces):,} faces)"
    return "; ".join([summary] + [f"warning: {w}" for w in result.warnings])


class HIFI3D_OT_complete_point_cloud(JobOperator, bpy.types.Operator):
    """Fill the holes of the active point cloud (or mesh vertices) with KAPLAN shape completion"""

    bl_idname = "hifi3d.complete_point_cloud"
    bl_label = "Complete Point Cloud"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Complete Point Cloud"

    also_mesh: HIFI3D_PG_completion.__annotations__["also_mesh"]

    compute = staticmethod(compute_complete)

    @classmethod
    def poll(cls, context):
        return poll_requires_torch(cls)

    def invoke(self, context, event):
        copy_unset(self, context.scene.hifi3d.completion, ("also_mesh",))
        return super().invoke(context, event)

    def gather(self, context) -> CompleteInputs:
        return gather_complete(context, context.active_object, self.also_mesh)

    def apply(self, context, result: CompleteResult):
        return apply_complete(context, result)


classes = (HIFI3D_OT_complete_point_cloud,)
