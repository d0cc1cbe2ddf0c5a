"""hifi3d.add_procedural_city: the core city as Blender objects with classes, materials and cameras."""
import sys

import bpy
import numpy as np
import pytest

from hifi3d.core.synth import aerial_cameras, generate_city

ADDON = "bl_ext.hifi3d_test.hifi3d"


def test_city_objects_classes_and_cameras_match_the_core(scene):
    convert = sys.modules[f"{ADDON}.addon.convert"]
    assert bpy.ops.hifi3d.add_procedural_city(seed=4, size='SMALL', n_views=3, width=200, height=150) == {'FINISHED'}
    city = generate_city(4, "SMALL")
    collection = bpy.data.collections["HiFi3D City Small 4"]
    assert collection.name in scene.collection.children
    meshes = {o.name: o for o in collection.objects if o.type == 'MESH'}
    assert sorted(meshes) == sorted(o.name for o in city.objects)
    for obj in city.objects:
        blender_obj = meshes[obj.name]
        assert blender_obj["hifi3d_class"] == obj.class_name
        assert blender_obj.data.materials[0].name == f"HiFi3D {obj.class_name}"
        assert len(blender_obj.data.polygons) == len(obj.mesh.faces)
        co = np.empty(len(blender_obj.data.vertices) * 3, np.float32)
        blender_obj.data.vertices.foreach_get("co", co)
        np.testing.assert_allclose(co.reshape(-1, 3), obj.mesh.vertices, atol=1e-5)

    expected = aerial_cameras(3, 200, 150, city.focus_bounds, seed=4)
    cameras = sorted(bpy.data.collections["HiFi3D City Small 4 Cameras"].objects, key=lambda o: o.name)
    assert [c.name for c in cameras] == ["city_camera_00", "city_camera_01", "city_camera_02"]
    assert (scene.render.resolution_x, scene.render.resolution_y) == (200, 150) and scene.camera == cameras[0]
    for blender_cam, core_cam in zip(cameras, expected):
        back = convert.camera_to_core(blender_cam, scene)
        np.testing.assert_allclose(back.K, core_cam.K, atol=1e-3)
        np.testing.assert_allclose(back.world_from_camera, core_cam.world_from_camera, atol=1e-4)
    assert scene.world is not None and any(o.type == 'LIGHT' for o in collection.objects)


def test_second_city_reuses_materials_and_keeps_the_scene_camera(scene):
    bpy.ops.hifi3d.add_procedural_city(seed=1, n_views=1, width=64, height=48)
    first_camera = scene.camera
    bpy.ops.hifi3d.add_procedural_city(seed=2, size='MEDIUM', n_views=0)
    assert scene.camera == first_camera
    assert sorted(m.name for m in bpy.data.materials) == [f"HiFi3D {c}" for c in
                                                          ("building", "ground", "roof", "vegetation")]
    assert "HiFi3D City Medium 2 Cameras" not in bpy.data.collections


def test_bad_size_is_a_type_error(scene):
    with pytest.raises(TypeError):
        bpy.ops.hifi3d.add_procedural_city(size='HUGE')
    assert len(bpy.data.objects) == 0
