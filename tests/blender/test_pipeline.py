"""Run Full Pipeline on a small scene: a fused semantic mesh and a completed point cloud in one job."""

import bpy
import numpy as np
import pytest

pytest.importorskip("torch")

from hifi3d.core.synth import shapes  # noqa: E402



def _box_scene():
    bpy.ops.mesh.primitive_plane_add(size=6.0)
    bpy.context.active_object["hifi3d_class"] = "ground"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5))
    bpy.context.active_object["hifi3d_class"] = "building"
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 48, 36, 100
    for k in range(4):
        a = k * np.pi / 2 + 0.3
        bpy.ops.object.camera_add(location=(3.5 * np.cos(a), 3.5 * np.sin(a), 3.0))
        cam = bpy.context.active_object
        direction = -np.array(cam.location)
        cam.rotation_euler = __import__("mathutils").Vector(direction).to_track_quat('-Z', 'Y').to_euler()


def _hole_cloud():
    rng = np.random.default_rng(5)
    sphere = shapes.normalise_mesh(shapes.random_shape(rng, "blob"))
    points, _ = shapes.sample_surface(sphere, 4000, rng)
    keep = np.linalg.norm(points - points[0], axis=1) > 0.12
    mesh = bpy.data.meshes.new("scan")
    mesh.from_pydata((points[keep] + [0, 0, 3]).tolist(), [], [])
    obj = bpy.data.objects.new("Scan", mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    bpy.ops.object.select_all(action='DESELECT')
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.convert(target='POINTCLOUD')
    return bpy.context.active_object, int(keep.sum())


def test_pipeline_fuses_and_completes_in_one_job(scene):
    _box_scene()
    cloud, count = _hole_cloud()
    before = set(bpy.data.objects)
    result = bpy.ops.hifi3d.run_pipeline(discretisation='grid', resolution=3000, texture=False)
    assert result == {'FINISHED'}
    new = [o for o in bpy.data.objects if o not in before]
    fused = [o for o in new if o.type == 'MESH' and "hifi3d_class" in o.data.attributes]
    completed = [o for o in new if o.type == 'POINTCLOUD' and "hifi3d_is_new" in o.data.attributes]
    assert len(fused) == 1 and len(completed) == 1
    labels = np.zeros(len(fused[0].data.polygons), np.int32)
    fused[0].data.attributes["hifi3d_class"].data.foreach_get("value", labels)
    assert set(np.unique(labels)) >= {1, 2}  # ground and building
    is_new = np.zeros(len(completed[0].data.points), bool)
    completed[0].data.attributes["hifi3d_is_new"].data.foreach_get("value", is_new)
    assert (~is_new).sum() == count and is_new.sum() > 0
    assert len(cloud.data.points) == count  # the source is untouched


def test_pipeline_with_nothing_to_do_changes_nothing(scene):
    before = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="nothing to do"):
        bpy.ops.hifi3d.run_pipeline(fuse=False)
    assert len(bpy.data.objects) == before


def test_fusion_stage_takes_the_panel_settings_and_the_operators_own(scene, core_settings):
    _box_scene()
    seen = core_settings
    panel = scene.hifi3d.fusion
    panel.max_elements, panel.iterations, panel.prior_model, panel.decimation = 50_000, 30, 'non_metric', 0.5
    panel.resolution, panel.cell_size, panel.labels = 7000, 0.2, 'volume'
    assert bpy.ops.hifi3d.run_pipeline(resolution=3000, complete=False, texture=False) == {'CANCELLED'}
    assert bpy.ops.hifi3d.run_pipeline(complete=False, texture=False) == {'CANCELLED'}
    assert [(s.resolution, s.cell_size, s.max_elements, s.iterations, s.prior_model, s.labels, s.decimation)
            for s in seen] == [(3000, None, 50_000, 30, "non-metric", "volume", 0.5),
                               (None, None, 50_000, 30, "non-metric", "volume", 0.5)]


def test_a_refused_texture_stage_refuses_before_rendering(scene, private_tmp):
    """The texture stage's refusal (a photo of the wrong size) comes before the cameras are rendered."""
    _box_scene()
    cam = next(o for o in scene.objects if o.type == 'CAMERA')
    cam.data.background_images.new().image = bpy.data.images.new("photo", 8, 8)
    bpy.ops.object.select_all(action='DESELECT')
    scene.objects["Cube"].select_set(True)
    with pytest.raises(RuntimeError, match="Resolution"):
        bpy.ops.hifi3d.run_pipeline(complete=False)
    assert not list(private_tmp.iterdir()), "the fusion stage rendered (or left a folder behind) before the refusal"


def test_a_texture_size_the_photos_cannot_serve_refuses_before_rendering(scene, private_tmp):
    """The texture stage's scale check runs in the gather, so no fusion work is thrown away."""
    _box_scene()
    for cam in (o for o in scene.objects if o.type == 'CAMERA'):
        cam.data.background_images.new().image = bpy.data.images.new(f"photo_{cam.name}", 48, 36)
    bpy.ops.object.select_all(action='DESELECT')
    scene.objects["Cube"].select_set(True)
    with pytest.raises(RuntimeError, match=r"mesh 'Cube': the photos see too little.*texture size of about \d+"):
        bpy.ops.hifi3d.run_pipeline(complete=False, size='8192')
    assert not list(private_tmp.iterdir()), "the fusion stage rendered (or left a folder behind) before the refusal"
