"""Bake Super-Resolved Texture: photos (camera background images or a views folder) -> a new image.

gather: the active mesh (triangulated, world space), its UVs (or the core's xatlas unwrap when it
has none: the per-loop UVs are fixed here so the texture matches what Blender will show), and the
calibrated photos. compute: ``core.texture.super_resolve``. apply: a packed float image
``<object>_hifi3d``, a new material that reads it on the UV map, the new UV map ``hifi3d_uv`` (only
if the mesh had none) and the material in object-linked slots, so the user's materials, images
and mesh material assignments stay untouched.
"""
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import bpy
import numpy as np

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.materials import add_input_node, link_base_colour, principled_material
from ..addon.preferences import compute_device, poll_requires_torch
from ..addon.properties import HIFI3D_PG_texture, copy_unset
from ..core.errors import InputError
from ..core.types import TriMesh, View

UV_NAME = "hifi3d_uv"
SETTINGS = ("source", "folder", "size", "custom_size", "method", "blur", "blur_sigma")
CYCLES_FILTER = "blackman-harris:1.5"   # Cycles' default pixel filter, as the core's blur setting
_PG = HIFI3D_PG_texture.__annotations__


@dataclass
class BakeInputs:
    object_name: str
    mesh: TriMesh
    loops: Optional[np.ndarray]     # (F, 3) loop index of each triangle corner when UVs are new
    uv_name: str
    views: List[View]
    size: int
    method: str
    blur: object        # the core's blur setting: "auto", a Gaussian sigma in photo pixels, or a window
    device: str


def camera_photo_views(context) -> List[View]:
    """Scene cameras that carry a background image, as calibrated views with linear photos."""
    scene = context.scene
    cameras = sorted((o for o in scene.objects if o.type == 'CAMERA'), key=lambda o: o.name)
    if not cameras:
        raise InputError(f"scene '{scene.name}' has no cameras; add cameras with the photos as background "
                         "images, or bake from a views folder")
    width, height = convert.render_size(scene)
    views = []
    for cam in cameras:
        images = [b.image for b in cam.data.background_images if b.source == 'IMAGE' and b.image is not None]
        if not images:
            continue
        photo = convert.image_to_linear(images[0])
        if photo.shape[:2] != (height, width):
            raise InputError(f"camera '{cam.name}': its background image '{images[0].name}' is "
                             f"{photo.shape[1]}x{photo.shape[0]} but the scene renders {width}x{height}; set "
                             "Output Properties > Resolution to the photo size (at 100 %)")
        views.append(View(cam.name, convert.camera_to_core(cam, scene), image=photo))
    if not views:
        raise InputError(f"none of the {len(cameras)} cameras in scene '{scene.name}' has a photo; add one as the "
                         "camera's background image (Camera > Background Images)")
    return views


def folder_views(folder: str) -> List[View]:
    from ..core import io

    if not folder:
        raise InputError("Bake Texture: no views folder given; set Folder to a views folder with images")
    views = io.read_scene(Path(bpy.path.abspath(folder))).views
    missing = [v.name for v in views if v.image is None]
    if missing:
        raise InputError(f"views folder '{folder}': views {', '.join(missing[:5])} have no 'image'; every view "
                         "used for baking needs a photo")
    return views


@contextmanager
def _about(obj):
    """The core's refusals of a mesh name the object it came from."""
    try:
        yield
    except InputError as err:
        raise InputError(f"mesh '{obj.name}': {err}") from None


def _unwrap(obj, mesh: TriMesh, size: int):
    """The core's unwrap made per loop (Blender stores one UV per face corner of a polygon)."""
    from ..core.texture import unwrap

    me = obj.data
    me.calc_loop_triangles()
    if len(me.loop_triangles) != len(mesh.faces):
        raise InputError(f"mesh '{obj.name}' has no UV map and modifiers change its topology; apply the modifiers "
                         "or add a UV map first")
    loops = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("loops", loops)
    loops = loops.reshape(-1, 3)
    with _about(obj):
        corner_uv = unwrap(mesh, size).uv
    per_loop = np.zeros((len(me.loops), 2), np.float32)
    per_loop[loops.reshape(-1)] = corner_uv.reshape(-1, 2)  # an n-gon's shared corners take one UV
    return TriMesh(mesh.vertices, mesh.faces, per_loop[loops]), loops


def _material(name: str, image, uv_name: str):
    mat = principled_material(name)
    tex = add_input_node(mat, "ShaderNodeTexImage", 1)
    tex.image, tex.interpolation, tex.extension = image, 'Linear', 'EXTEND'
    uvmap = add_input_node(mat, "ShaderNodeUVMap", 2)
    uvmap.uv_map = uv_name
    mat.node_tree.links.new(uvmap.outputs["UV"], tex.inputs["Vector"])
    link_base_colour(mat, tex.outputs["Color"])
    return mat


def size_setting(size: str, custom_size: int):
    """The Texture Size choice as the core takes it: a number of texels, or "auto"."""
    return "auto" if size == 'AUTO' else int(custom_size) if size == 'CUSTOM' else int(size)


def blur_setting(blur: str, sigma: float):
    """The Camera Blur choice as the core takes it: "auto", a Gaussian sigma (0 = the pixel's box), or
    Cycles' default pixel filter."""
    if blur == 'BLACKMAN_HARRIS':
        return CYCLES_FILTER
    return "auto" if blur == 'AUTO' else 0.0 if blur == 'BOX' else float(sigma)


def gather_bake(context, obj, source: str, folder: str, size, method: str, blur="auto") -> BakeInputs:
    """Main thread: ``obj``'s triangles in world space with UVs (the core's unwrap if it has none), and the photos.

    The texture size is settled (or refused) here, from the photos, before the unwrap and the solve."""
    from ..core.texture import check_blur, check_mesh, texture_size

    if obj is None or obj.type != 'MESH':
        raise InputError("Bake Texture: the active object must be a mesh")
    mesh = convert.mesh_to_trimesh(obj, context.evaluated_depsgraph_get(), world=True, uv=True)
    with _about(obj):
        check_mesh(mesh)
    blur = check_blur(blur)
    views = camera_photo_views(context) if source == 'SCENE' else folder_views(folder)
    with _about(obj):
        size = texture_size(mesh, [v.camera for v in views], size)
    loops, uv_name = None, UV_NAME
    if mesh.uv is None:
        mesh, loops = _unwrap(obj, mesh, size)
    else:
        uv_name = obj.data.uv_layers.active.name
    return BakeInputs(obj.name, mesh, loops, uv_name, views, size, method, blur, compute_device(context))


def compute_bake(inputs: BakeInputs, progress):
    """Worker thread: ``core.texture.super_resolve`` (no bpy)."""
    from ..core import texture

    settings = texture.TextureSettings(device=inputs.device, blur=inputs.blur)
    return inputs, texture.super_resolve(inputs.mesh, inputs.views, inputs.size, inputs.method, settings, progress)


def apply_bake(context, result) -> str:
    """Main thread: the image, its material and (if new) the UV map on the object; returns the summary."""
    from ..core.texture.blur import describe_blur

    inputs, res = result
    obj = bpy.data.objects.get(inputs.object_name)
    if obj is None:
        raise InputError(f"object '{inputs.object_name}' was removed while baking")
    name = f"{obj.name}_hifi3d"
    image = convert.linear_to_image(name, res.texture, float_buffer=True)
    mat = _material(name, image, inputs.uv_name)
    # Changes to existing data last, once nothing can fail any more.
    me = obj.data
    if inputs.loops is not None:
        per_loop = np.zeros((len(me.loops), 2), np.float32)
        per_loop[inputs.loops.reshape(-1)] = inputs.mesh.uv.reshape(-1, 2)
        layer = me.uv_layers.new(name=UV_NAME)
        layer.uv.foreach_set("vector", per_loop.reshape(-1))
    if len(obj.material_slots) == 0:
        me.materials.append(mat)
    else:
        for slot in obj.material_slots:
            slot.link = 'OBJECT'
            slot.material = mat
    kernel = f"{res.blur:.2f} px" if isinstance(res.blur, float) else describe_blur(res.blur)
    blur = "" if res.method == "blend" else f", camera blur {kernel} ({res.blur_how})"
    left_out = f"; views left out: {', '.join(res.left_out)}" if res.left_out else ""
    if res.shifts:
        blur += f", views aligned by up to {max(np.hypot(*s) for s in res.shifts.values()):.2f} px"
    if res.focal_change:
        blur += f", focal length corrected by {100 * res.focal_change:+.2f} %"
    return (f"baked a {inputs.size}x{inputs.size} texture ({res.method}, x{res.scale:.1f}{blur}, "
            f"{res.observed.mean():.0%} observed) into image '{image.name}'{left_out}")


class HIFI3D_OT_bake_texture(JobOperator, bpy.types.Operator):
    """Bake a super-resolved texture onto the active mesh from calibrated photos"""

    bl_idname = "hifi3d.bake_texture"
    bl_label = "Bake Super-Resolved Texture"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Bake Texture"

    # The same settings as the panel's (scene.hifi3d.texture).
    source: _PG["source"]
    folder: _PG["folder"]
    size: _PG["size"]
    custom_size: _PG["custom_size"]
    method: _PG["method"]
    blur: _PG["blur"]
    blur_sigma: _PG["blur_sigma"]

    compute = staticmethod(compute_bake)

    @classmethod
    def poll(cls, context):
        if not poll_requires_torch(cls):
            return False
        obj = context.active_object
        if obj is None or obj.type != 'MESH':
            cls.poll_message_set("select a mesh object to bake onto")
            return False
        return True

    def invoke(self, context, event):
        copy_unset(self, context.scene.hifi3d.texture, SETTINGS)
        return super().invoke(context, event)

    def gather(self, context) -> BakeInputs:
        return gather_bake(context, context.active_object, self.source, self.folder,
                           size_setting(self.size, self.custom_size), self.method,
                           blur_setting(self.blur, self.blur_sigma))

    def apply(self, context, result):
        return apply_bake(context, result)


classes = (HIFI3D_OT_bake_texture,)
