"""Blender data <-> core types: cameras, meshes, point clouds and images (numpy via foreach_get/set).

This is the only module that knows Blender's conventions: cameras look down -Z with +Y up, sensor
fit and shift decide the intrinsics, image row 0 is the bottom, byte images hold encoded colour.
Core uses OpenCV cameras with pixel centres at integer coordinates, row 0 at the top and linear
float32 colour (see ``core/types.py``).
"""
from __future__ import annotations

import logging
from typing import Dict, Optional, Union

import bpy
import numpy as np
from mathutils import Matrix

from ..core.colour import linear_to_srgb, srgb_to_linear
from ..core.errors import InputError
from ..core.types import Camera, TriMesh

log = logging.getLogger(__name__)

# Blender camera axes (x right, y up, looking down -z) -> OpenCV (x right, y down, z forward).
_BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])

# Byte-image colour spaces whose stored values already are linear Rec.709 (or are data, not colour).
_LINEAR_COLORSPACES = {"Linear Rec.709", "scene_linear", "Non-Color"}

# Float (N, 3) attributes with one of these names become colour attributes (alpha 1).
_COLOR_ATTRIBUTE_NAMES = {"color", "colour", "colors", "colours", "rgb", "col"}


# -- cameras -----------------------------------------------------------------------------------

def render_size(scene) -> tuple:
    """The size in pixels Blender renders ``scene`` at (resolution x percentage, integer maths as in C)."""
    r = scene.render
    return (r.resolution_x * r.resolution_percentage) // 100, (r.resolution_y * r.resolution_percentage) // 100


def _view_factor(cam, scene):
    """Blender's sensor-fit bookkeeping: (sensor size, pixels it spans, y/x pixel aspect)."""
    width, height = render_size(scene)
    aspect_x, aspect_y = scene.render.pixel_aspect_x, scene.render.pixel_aspect_y
    ycor = aspect_y / aspect_x
    fit = cam.sensor_fit
    if fit == 'AUTO':
        fit = 'HORIZONTAL' if aspect_x * width >= aspect_y * height else 'VERTICAL'
        sensor = cam.sensor_width  # AUTO measures the larger side with sensor_width
    else:
        sensor = cam.sensor_height if fit == 'VERTICAL' else cam.sensor_width
    view_pixels = width if fit == 'HORIZONTAL' else ycor * height
    return sensor, view_pixels, ycor


def _rigid_world_matrix(cam_obj) -> np.ndarray:
    """``matrix_world`` with its scale removed, as Blender renders it (columns normalised)."""
    M = np.array(cam_obj.matrix_world, dtype=np.float64)
    R = M[:3, :3] / np.linalg.norm(M[:3, :3], axis=0)
    if np.linalg.det(R) < 0:
        raise InputError(f"camera '{cam_obj.name}' is mirrored (negative scale); clear its scale (Alt+S)")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        raise InputError(f"camera '{cam_obj.name}' is sheared (non-uniform scale under a rotated parent); "
                         "clear the scale of the camera and its parents")
    U, _, Vt = np.linalg.svd(R)  # the nearest exact rotation: float32 matrices are orthonormal to ~1e-7 only
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = M[:3, 3]
    return out


def camera_to_core(cam_obj, scene) -> Camera:
    """The OpenCV camera that ``cam_obj`` renders ``scene`` with (resolution, pixel aspect, sensor fit, shift)."""
    cam = cam_obj.data
    if cam_obj.type != 'CAMERA':
        raise InputError(f"object '{cam_obj.name}' is a {cam_obj.type.lower()}, not a camera")
    if cam.type != 'PERSP':
        raise InputError(f"camera '{cam_obj.name}' is {cam.type.lower()}: only perspective cameras are supported; "
                         "set Camera > Lens > Type to Perspective")
    width, height = render_size(scene)
    sensor, view_pixels, ycor = _view_factor(cam, scene)
    # cam.lens is the focal length in mm whatever lens_unit shows in the UI (FOV is derived from it).
    fx = cam.lens * view_pixels / sensor
    fy = fx / ycor
    cx = width / 2 - 0.5 - cam.shift_x * view_pixels
    cy = height / 2 - 0.5 + cam.shift_y * view_pixels / ycor
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    world_from_camera = _rigid_world_matrix(cam_obj) @ _BLENDER_FROM_OPENCV
    return Camera(K, world_from_camera, width, height)


def _pixel_aspect_for(camera: Camera) -> tuple:
    """(pixel_aspect_x, pixel_aspect_y) giving ``camera``'s fy / fx (Blender's fy / fx = x / y, both >= 1)."""
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    return (fy / fx, 1.0) if fy >= fx else (1.0, fx / fy)


def match_scene_to_camera(scene, camera: Camera) -> None:
    """Set the render size (100 %) and pixel aspect so the scene renders ``camera``'s image exactly.

    Only called when the user asked for it (Import Views); nothing else changes scene settings.
    """
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = camera.width, camera.height, 100
    r.pixel_aspect_x, r.pixel_aspect_y = _pixel_aspect_for(camera)


def camera_from_core(camera: Camera, name: str, collection, scene, frame: Optional[Camera] = None):
    """A new camera object in ``collection`` that renders ``camera`` with the scene's render settings.

    ``frame``: build for the settings ``match_scene_to_camera(scene, frame)`` will set instead (so
    a caller can create everything first and change the scene last). The horizontal field of view
    and principal point are reproduced exactly; ``fy`` follows from the pixel aspect. Rendered at
    another size, the camera is scaled to it, keeping the normalised image frame.
    """
    K = camera.K
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise InputError(f"camera '{name}' has a skewed K (K[0,1] = {K[0, 1]:g}); Blender cameras cannot be skewed")
    if frame is None:
        width, height = render_size(scene)
        aspect_x, aspect_y = scene.render.pixel_aspect_x, scene.render.pixel_aspect_y
    else:
        width, height = frame.width, frame.height
        aspect_x, aspect_y = _pixel_aspect_for(frame)
    sx, sy = width / camera.width, height / camera.height
    fx = K[0, 0] * sx
    cx = (K[0, 2] + 0.5) * sx - 0.5
    cy = (K[1, 2] + 0.5) * sy - 0.5
    ycor = aspect_y / aspect_x
    data = bpy.data.cameras.new(name)
    data.sensor_fit = 'HORIZONTAL'
    data.sensor_width = 36.0
    lens = fx * data.sensor_width / width
    if not 1.0 <= lens <= 5000.0:
        bpy.data.cameras.remove(data)
        raise InputError(f"camera '{name}': focal length {K[0, 0]:.1f} px gives a {lens:.2f} mm lens on a 36 mm "
                         "sensor, outside Blender's 1-5000 mm range")
    data.lens = lens
    data.shift_x = (width / 2 - 0.5 - cx) / width
    data.shift_y = (cy - height / 2 + 0.5) * ycor / width
    obj = bpy.data.objects.new(name, data)
    obj.matrix_world = Matrix((camera.world_from_camera @ _BLENDER_FROM_OPENCV).tolist())
    collection.objects.link(obj)
    return obj


# -- attributes --------------------------------------------------------------------------------

def _attribute_layout(name: str, array: np.ndarray):
    """(Blender data type, foreach field, array to write) for a numpy attribute array."""
    a = np.asarray(array)
    if a.dtype == bool:
        return 'BOOLEAN', 'value', a.reshape(-1)
    if np.issubdtype(a.dtype, np.integer):
        return 'INT', 'value', a.astype(np.int32).reshape(-1)
    a = a.astype(np.float32)
    width = 1 if a.ndim == 1 else a.shape[1]
    if width == 3 and name.lower() in _COLOR_ATTRIBUTE_NAMES:
        a, width = np.hstack([a, np.ones((len(a), 1), np.float32)]), 4
    types = {1: ('FLOAT', 'value'), 2: ('FLOAT2', 'vector'), 3: ('FLOAT_VECTOR', 'vector'), 4: ('FLOAT_COLOR', 'color')}
    if a.ndim > 2 or width not in types:
        raise InputError(f"attribute '{name}' has shape {a.shape}; expected (N,), (N, 2), (N, 3) or (N, 4)")
    return (*types[width], a.reshape(-1))


def write_attribute(attributes, name: str, domain: str, array: np.ndarray) -> None:
    """Add (or replace) attribute ``name`` on ``domain`` from a numpy array (type from dtype and shape)."""
    data_type, field, flat = _attribute_layout(name, array)
    existing = attributes.get(name)
    if existing is not None:
        attributes.remove(existing)
    attributes.new(name, data_type, domain).data.foreach_set(field, flat)


def read_attribute(attributes, name: str) -> np.ndarray:
    """Attribute ``name`` as a numpy array: bool, int32 or float32 with shape (N,) or (N, k)."""
    attr = attributes.get(name)
    if attr is None:
        raise InputError(f"attribute '{name}' not found; available: {', '.join(a.name for a in attributes)}")
    layouts = {'BOOLEAN': (bool, 'value', 1), 'INT': (np.int32, 'value', 1), 'FLOAT': (np.float32, 'value', 1),
               'FLOAT2': (np.float32, 'vector', 2), 'FLOAT_VECTOR': (np.float32, 'vector', 3),
               'FLOAT_COLOR': (np.float32, 'color', 4), 'BYTE_COLOR': (np.float32, 'color', 4),
               'INT8': (np.int32, 'value', 1)}
    if attr.data_type not in layouts:
        raise InputError(f"attribute '{name}' has unsupported type {attr.data_type}")
    dtype, field, width = layouts[attr.data_type]
    out = np.empty(len(attr.data) * width, dtype)
    attr.data.foreach_get(field, out)
    return out if width == 1 else out.reshape(-1, width)


# -- meshes ------------------------------------------------------------------------------------

def _transform(points: np.ndarray, matrix) -> np.ndarray:
    M = np.array(matrix, dtype=np.float64)
    return (points.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32)


def _vertex_positions(mesh) -> np.ndarray:
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def _evaluated_mesh(obj, evaluated, problem: str):
    """``evaluated.to_mesh()`` or an InputError "object 'X' (type) <problem>"; pair with ``to_mesh_clear()``."""
    try:
        mesh = evaluated.to_mesh()
    except RuntimeError as err:
        raise InputError(f"object '{obj.name}' ({obj.type.lower()}) {problem} ({err})") from err
    if mesh is None:
        raise InputError(f"object '{obj.name}' ({obj.type.lower()}) {problem}")
    return mesh


def mesh_to_trimesh(obj, depsgraph, world: bool = True, uv: Union[bool, str] = True) -> TriMesh:
    """The evaluated (modifiers applied), triangulated geometry of ``obj``.

    ``uv``: True for the active UV map (None if the mesh has none), a name for that map, False for none.
    """
    evaluated = obj.evaluated_get(depsgraph)
    mesh = _evaluated_mesh(obj, evaluated, "has no mesh geometry")
    try:
        mesh.calc_loop_triangles()
        vertices = _vertex_positions(mesh)
        n_tris = len(mesh.loop_triangles)
        faces = np.empty(n_tris * 3, np.int32)
        mesh.loop_triangles.foreach_get("vertices", faces)
        faces = faces.reshape(-1, 3)
        uvs = None
        if uv:
            layer = mesh.uv_layers.active if uv is True else mesh.uv_layers.get(uv)
            if layer is None and uv is not True:
                raise InputError(f"mesh '{obj.name}' has no UV map '{uv}'; "
                                 f"available: {', '.join(l.name for l in mesh.uv_layers) or 'none'}")
            if layer is not None:
                loops = np.empty(n_tris * 3, np.int32)
                mesh.loop_triangles.foreach_get("loops", loops)
                corner_uv = np.empty(len(mesh.loops) * 2, np.float32)
                layer.uv.foreach_get("vector", corner_uv)
                uvs = corner_uv.reshape(-1, 2)[loops].reshape(-1, 3, 2)
        matrix = evaluated.matrix_world
    finally:
        evaluated.to_mesh_clear()
    if world:
        vertices = _transform(vertices, matrix)
        if np.linalg.det(np.array(matrix)[:3, :3]) < 0:  # mirrored: keep faces outward-facing
            faces = faces[:, ::-1]
            uvs = None if uvs is None else uvs[:, ::-1]
    return TriMesh(vertices, faces, uv=uvs)


def trimesh_to_object(name: str, mesh: TriMesh, collection, face_int_attributes: Optional[Dict[str, np.ndarray]] = None,
                      uv_name: str = "UVMap"):
    """A new mesh object in ``collection`` built from ``mesh`` (and its vertex/face attribute dicts)."""
    me = bpy.data.meshes.new(name)
    n_faces = len(mesh.faces)
    me.vertices.add(len(mesh.vertices))
    me.vertices.foreach_set("co", mesh.vertices.reshape(-1))
    me.loops.add(3 * n_faces)
    me.loops.foreach_set("vertex_index", mesh.faces.astype(np.int32).reshape(-1))
    me.polygons.add(n_faces)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * n_faces, 3, dtype=np.int32))
    if mesh.uv is not None:
        me.uv_layers.new(name=uv_name).uv.foreach_set("vector", mesh.uv.reshape(-1))
    for attr_name, values in mesh.vertex_attributes.items():
        write_attribute(me.attributes, attr_name, 'POINT', values)
    for attr_name, values in {**mesh.face_attributes, **(face_int_attributes or {})}.items():
        if len(values) != n_faces:
            bpy.data.meshes.remove(me)
            raise InputError(f"face attribute '{attr_name}' has {len(values)} entries for {n_faces} faces")
        write_attribute(me.attributes, attr_name, 'FACE', values)
    me.update(calc_edges=True)
    obj = bpy.data.objects.new(name, me)
    obj.location = mesh.offset.tolist()
    collection.objects.link(obj)
    return obj


# -- point clouds ------------------------------------------------------------------------------

def points_from_object(obj, depsgraph, world: bool = True) -> np.ndarray:
    """(N, 3) float32 positions of a point-cloud object's points or a mesh's vertices (evaluated)."""
    evaluated = obj.evaluated_get(depsgraph)
    if obj.type == 'POINTCLOUD':
        points = read_attribute(evaluated.data.attributes, "position")
    else:
        mesh = _evaluated_mesh(obj, evaluated, "has no points; select a point cloud or mesh")
        points = _vertex_positions(mesh)
        evaluated.to_mesh_clear()
    return _transform(points, evaluated.matrix_world) if world else points


def _convert_to_pointcloud(obj, scene) -> bool:
    """Turn mesh object ``obj`` (its vertices) into a point cloud in place; False where Blender can't here.

    bpy has no API to size a new PointCloud (``points`` cannot grow), so the Convert operator does it;
    it needs the object in the view layer and Object Mode.
    """
    scene.collection.objects.link(obj)
    view_layer = bpy.context.view_layer if scene == bpy.context.scene else scene.view_layers[0]
    try:
        with bpy.context.temp_override(scene=scene, view_layer=view_layer, active_object=obj, object=obj,
                                       selected_objects=[obj], selected_editable_objects=[obj]):
            if not bpy.ops.object.convert.poll():
                return False
            bpy.ops.object.convert(target='POINTCLOUD')
    finally:
        scene.collection.objects.unlink(obj)
    return obj.type == 'POINTCLOUD'


def pointcloud_object(name: str, points: np.ndarray, collection, attributes: Optional[Dict[str, np.ndarray]] = None,
                      scene=None):
    """A new point-cloud object in ``collection`` with per-point ``attributes`` (bool/int/float/colour).

    Falls back to a vertex-only mesh (same attributes on its vertices) where Blender cannot convert,
    e.g. while another object is in Edit Mode; the log says so.
    """
    points = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    attributes = attributes or {}
    for attr_name, values in attributes.items():
        if len(values) != len(points):
            raise InputError(f"point attribute '{attr_name}' has {len(values)} entries for {len(points)} points")
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(points))
    me.vertices.foreach_set("co", points.reshape(-1))
    obj = bpy.data.objects.new(name, me)
    if _convert_to_pointcloud(obj, scene or bpy.context.scene):
        bpy.data.meshes.remove(me)
        owner = obj.data
        selection = owner.attributes.get(".select_vert")
        if selection is not None:
            owner.attributes.remove(selection)
    else:
        log.warning("could not create a point cloud here (Edit Mode?); '%s' is a vertex-only mesh", name)
        owner = me
    for attr_name, values in attributes.items():
        write_attribute(owner.attributes, attr_name, 'POINT', values)
    owner.update_tag()
    collection.objects.link(obj)
    return obj


# -- images ------------------------------------------------------------------------------------

def image_to_linear(image) -> np.ndarray:
    """(H, W, 3) float32 linear RGB, row 0 at the top, from a Blender image of any storage."""
    width, height = image.size
    if width == 0 or height == 0:
        raise InputError(f"image '{image.name}' has no pixels (file '{image.filepath}' missing or unreadable?)")
    flat = np.empty(width * height * image.channels, np.float32)
    image.pixels.foreach_get(flat)
    pixels = flat.reshape(height, width, image.channels)[::-1]
    if image.channels >= 3:
        rgb = pixels[..., :3]
    else:
        rgb = np.repeat(pixels[..., :1], 3, axis=2)
    space = image.colorspace_settings.name
    # Blender converts float buffers to linear on load; byte buffers keep their encoded values.
    if not image.is_float and not image.colorspace_settings.is_data and space not in _LINEAR_COLORSPACES:
        if space != 'sRGB':
            raise InputError(f"image '{image.name}' uses colour space '{space}'; set it to sRGB, Non-Color or a "
                             "linear space in the Image Editor's sidebar")
        rgb = srgb_to_linear(rgb)
    return np.ascontiguousarray(rgb, np.float32)


def linear_to_image(name: str, array: np.ndarray, float_buffer: bool = True):
    """A new Blender image from (H, W, 3|4) linear float RGB(A), row 0 at the top.

    Float images are tagged 'Linear Rec.709' (packed as EXR); byte images get sRGB-encoded values and
    'sRGB' (packed as PNG).
    """
    a = np.asarray(array, np.float32)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"image '{name}' must be (H, W, 3) or (H, W, 4), got {a.shape}")
    height, width = a.shape[:2]
    rgba = np.ones((height, width, 4), np.float32)
    rgba[..., :a.shape[2]] = a
    image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=float_buffer)
    if float_buffer:
        image.colorspace_settings.name = 'Linear Rec.709'
    else:
        image.colorspace_settings.name = 'sRGB'
        rgba[..., :3] = linear_to_srgb(rgba[..., :3], clip=True)
    image.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).reshape(-1))
    image.update()
    image.pack()  # a generated image's pixels would be lost on save (and on a colour-space change)
    return image
