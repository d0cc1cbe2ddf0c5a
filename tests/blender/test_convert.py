"""addon/convert.py: cameras project like Blender, and meshes, points and images round-trip."""
import importlib

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Euler, Vector

from hifi3d.core.types import Camera, TriMesh


@pytest.fixture
def convert(hifi3d_addon):
    return importlib.import_module(f"{hifi3d_addon.__name__}.addon.convert")


def _blender_pixels(scene, cam_obj, points):
    """Pixels (core convention: centres at integers, row 0 on top) from Blender's own projection."""
    width = scene.render.resolution_x * scene.render.resolution_percentage // 100
    height = scene.render.resolution_y * scene.render.resolution_percentage // 100
    ndc = np.array([world_to_camera_view(scene, cam_obj, Vector(p))[:] for p in points])
    return np.stack([ndc[:, 0] * width - 0.5, (1 - ndc[:, 1]) * height - 0.5], 1), ndc[:, 2]


def _points_in_view(camera: Camera, rng, n=50):
    uv = rng.uniform([0, 0], [camera.width, camera.height], (n, 2))
    return camera.unproject(uv, rng.uniform(0.5, 20, n))


CONFIGS = [  # (sensor fit, resolution x, y, percentage, pixel aspect x, y)
    ('AUTO', 640, 480, 100, 1.0, 1.0),
    ('AUTO', 300, 500, 50, 1.0, 1.3),  # portrait
    ('AUTO', 500, 420, 100, 1.7, 1.0),  # landscape by pixels, portrait once aspect applies
    ('HORIZONTAL', 400, 300, 75, 1.0, 2.0),
    ('VERTICAL', 320, 480, 100, 1.5, 1.0),
    ('VERTICAL', 800, 300, 100, 1.0, 1.0),
]


@pytest.mark.parametrize("fit,rx,ry,pct,ax,ay", CONFIGS)
def test_camera_matches_blender_projection_and_round_trips(scene, convert, rng, fit, rx, ry, pct, ax, ay):
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = rx, ry, pct
    r.pixel_aspect_x, r.pixel_aspect_y = ax, ay
    data = bpy.data.cameras.new("cam")
    data.sensor_fit, data.sensor_width, data.sensor_height = fit, 32.0, 21.0
    data.lens, data.shift_x, data.shift_y = 27.0, 0.13, -0.21
    data.lens_unit = 'FOV'  # display only: the focal length stays cam.lens
    cam = bpy.data.objects.new("cam", data)
    scene.collection.objects.link(cam)
    cam.location = (1.0, -4.0, 2.5)
    cam.rotation_euler = Euler((1.1, 0.2, 0.4))
    cam.scale = (2.0, 0.5, 3.0)  # Blender renders without object scale
    bpy.context.view_layer.update()

    core_cam = convert.camera_to_core(cam, scene)
    assert (core_cam.width, core_cam.height) == (rx * pct // 100, ry * pct // 100)
    points = _points_in_view(core_cam, rng)
    expected, z = _blender_pixels(scene, cam, points)
    got, depth = core_cam.project(points)
    assert np.abs(got - expected).max() < 1e-3
    assert np.allclose(depth, z, atol=1e-4)

    copy = convert.camera_from_core(core_cam, "copy", scene.collection, scene)
    bpy.context.view_layer.update()
    again = convert.camera_to_core(copy, scene)
    assert np.allclose(again.K, core_cam.K, atol=1e-4)
    assert np.allclose(again.world_from_camera, core_cam.world_from_camera, atol=1e-5)
    assert np.abs(_blender_pixels(scene, copy, points)[0] - expected).max() < 1e-3


def test_match_scene_to_camera_reproduces_anisotropic_K(scene, convert, rng):
    K = np.array([[500.0, 0, 301.3], [0, 530.0, 210.7], [0, 0, 1]])
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.3, -2.0, 1.0)
    cam = Camera(K, world_from_camera, 640, 400)
    obj = convert.camera_from_core(cam, "c", scene.collection, scene, frame=cam)  # for the settings set next
    convert.match_scene_to_camera(scene, cam)
    assert (scene.render.pixel_aspect_x, scene.render.pixel_aspect_y) == pytest.approx((530 / 500, 1.0))
    bpy.context.view_layer.update()
    assert np.allclose(convert.camera_to_core(obj, scene).K, K, atol=1e-4)
    points = _points_in_view(cam, rng)
    assert np.abs(_blender_pixels(scene, obj, points)[0] - cam.project(points)[0]).max() < 1e-3


def test_unsupported_cameras_are_rejected_by_name(scene, convert):
    data = bpy.data.cameras.new("ortho")
    data.type = 'ORTHO'
    obj = bpy.data.objects.new("Ortho Cam", data)
    with pytest.raises(convert.InputError, match="Ortho Cam.*perspective"):
        convert.camera_to_core(obj, scene)
    data.type = 'PERSP'
    scene.collection.objects.link(obj)
    obj.scale = (1.0, -1.0, 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(convert.InputError, match="Ortho Cam.*mirrored"):
        convert.camera_to_core(obj, scene)


def test_mesh_round_trip_with_uvs_and_face_attribute(scene, convert, rng):
    vertices = rng.normal(size=(30, 3)).astype(np.float32)
    faces = np.stack([rng.permutation(30)[:3] for _ in range(40)])
    uv = rng.uniform(size=(40, 3, 2)).astype(np.float32)
    labels = rng.integers(1, 5, 40).astype(np.int32)
    obj = convert.trimesh_to_object("m", TriMesh(vertices, faces, uv=uv), scene.collection,
                                    face_int_attributes={"hifi3d_class": labels}, uv_name="hifi3d_uv")
    obj.location = (1.0, 2.0, 3.0)
    bpy.context.view_layer.update()
    back = convert.mesh_to_trimesh(obj, bpy.context.evaluated_depsgraph_get(), world=True, uv="hifi3d_uv")
    assert np.array_equal(back.faces, faces)
    assert np.allclose(back.vertices, vertices + [1, 2, 3], atol=1e-6)
    assert np.allclose(back.uv, uv, atol=1e-7)
    assert np.array_equal(convert.read_attribute(obj.data.attributes, "hifi3d_class"), labels)
    with pytest.raises(convert.InputError, match="no UV map 'other'"):
        convert.mesh_to_trimesh(obj, bpy.context.evaluated_depsgraph_get(), uv="other")


def test_mesh_to_trimesh_triangulates_evaluated_quads(scene, convert):
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    cube = bpy.context.object
    cube.modifiers.new("subdiv", 'SUBSURF').levels = 1
    cube.scale = (1.0, -1.0, 1.0)  # mirrored: faces must still point outwards
    bpy.context.view_layer.update()
    mesh = convert.mesh_to_trimesh(cube, bpy.context.evaluated_depsgraph_get())
    assert len(mesh.faces) == 6 * 4 * 2
    assert mesh.uv is not None and mesh.uv.shape == (48, 3, 2)
    assert mesh.is_watertight()
    centroids = mesh.vertices[mesh.faces].mean(1)
    assert (np.sum(mesh.face_normals() * centroids, axis=1) > 0).all()


def test_pointcloud_round_trip_with_attributes(scene, convert, rng):
    points = rng.normal(size=(100, 3)).astype(np.float32)
    attributes = {"hifi3d_is_new": rng.random(100) < 0.3, "weight": rng.random(100).astype(np.float32),
                  "color": rng.random((100, 3)).astype(np.float32), "label": rng.integers(0, 9, 100)}
    obj = convert.pointcloud_object("pc", points, scene.collection, attributes)
    assert obj.type == 'POINTCLOUD' and obj.name in scene.collection.objects
    assert not bpy.data.meshes  # the temporary mesh is gone
    obj.location = (0.0, 0.0, 1.0)
    bpy.context.view_layer.update()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    assert np.allclose(convert.points_from_object(obj, depsgraph), points + [0, 0, 1], atol=1e-6)
    assert np.allclose(convert.points_from_object(obj, depsgraph, world=False), points)
    data = obj.data.attributes
    assert data["hifi3d_is_new"].data_type == 'BOOLEAN' and data["color"].data_type == 'FLOAT_COLOR'
    assert np.array_equal(convert.read_attribute(data, "hifi3d_is_new"), attributes["hifi3d_is_new"])
    assert np.allclose(convert.read_attribute(data, "weight"), attributes["weight"])
    assert np.allclose(convert.read_attribute(data, "color")[:, :3], attributes["color"])
    assert np.array_equal(convert.read_attribute(data, "label"), attributes["label"])


def test_a_mesh_offset_becomes_the_object_location(scene, convert, rng):
    """Geo-referenced results keep float32 vertices near zero; their world position is the location."""
    vertices = rng.normal(size=(3, 3)).astype(np.float32)
    obj = convert.trimesh_to_object("geo", TriMesh(vertices, [[0, 1, 2]], offset=(452300.0, 5411200.0, 400.0)),
                                    scene.collection)
    assert tuple(obj.location) == (452300.0, 5411200.0, 400.0)
    assert np.allclose(np.array([v.co[:] for v in obj.data.vertices]), vertices)


def test_points_from_mesh_vertices(scene, convert, rng):
    vertices = rng.normal(size=(12, 3)).astype(np.float32)
    obj = convert.trimesh_to_object("cloud", TriMesh(vertices, np.zeros((0, 3))), scene.collection)
    assert np.allclose(convert.points_from_object(obj, bpy.context.evaluated_depsgraph_get()), vertices)


def test_float_image_round_trip_flips_rows(scene, convert, rng):
    linear = rng.random((5, 7, 3)).astype(np.float32) * 3.0  # HDR values survive a float image
    image = convert.linear_to_image("tex", linear)
    assert image.colorspace_settings.name == 'Linear Rec.709' and image.is_float
    pixels = np.empty(5 * 7 * 4, np.float32)
    image.pixels.foreach_get(pixels)
    assert np.allclose(pixels.reshape(5, 7, 4)[0, :, :3], linear[-1])  # Blender row 0 = bottom
    assert np.allclose(convert.image_to_linear(image), linear, atol=1e-6)


def test_byte_image_colour_management(scene, convert, rng):
    linear = rng.random((6, 4, 3)).astype(np.float32)
    image = convert.linear_to_image("photo", linear, float_buffer=False)
    assert not image.is_float and image.colorspace_settings.name == 'sRGB'
    # 8-bit sRGB quantisation: at most half a code step of the encoded value
    decoded = convert.image_to_linear(image)
    assert np.abs(convert.linear_to_srgb(decoded) - convert.linear_to_srgb(linear)).max() < 0.5 / 255 + 1e-6
    assert np.abs(decoded - linear).max() > 1e-4  # ... and it really went through 8 bits
    image.colorspace_settings.name = 'Non-Color'  # data: the stored values are returned as they are
    assert np.allclose(convert.image_to_linear(image), convert.linear_to_srgb(decoded), atol=1e-6)
    image.colorspace_settings.name = 'Rec.2020'
    with pytest.raises(convert.InputError, match="photo.*Rec.2020"):
        convert.image_to_linear(image)


def test_pointcloud_falls_back_to_vertex_mesh_in_edit_mode(scene, convert):
    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        obj = convert.pointcloud_object("pc", np.eye(3), scene.collection, {"hifi3d_is_new": np.array([1, 0, 1], bool)})
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert obj.type == 'MESH' and len(obj.data.vertices) == 3
    assert convert.read_attribute(obj.data.attributes, "hifi3d_is_new").tolist() == [True, False, True]
