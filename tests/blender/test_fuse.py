"""Fuse Depth Maps in Blender: the object, its class materials and face attribute; errors and cancel."""
import sys

import bpy
import mathutils
import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # the test machine's cores are shared; threads only add contention here


ADDON = "bl_ext.hifi3d_test.hifi3d"
FAST = dict(discretisation='grid', resolution=3000, iterations=120)


def _counts():
    return (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials))


def test_fuse_folder_creates_a_labelled_object(scene, views_folder):
    before = set(bpy.data.objects.keys())
    assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), **FAST) == {'FINISHED'}
    (name,) = set(bpy.data.objects.keys()) - before
    obj = bpy.data.objects[name]
    me = obj.data
    assert [m.name.split(".")[0] for m in me.materials] == ["ground", "building", "roof", "vegetation"]
    colours = {tuple(np.round(m.diffuse_color[:3], 3)) for m in me.materials}
    assert len(colours) == 4
    attr = me.attributes["hifi3d_class"]
    assert attr.domain == 'FACE' and attr.data_type == 'INT'
    labels = np.zeros(len(me.polygons), np.int32)
    attr.data.foreach_get("value", labels)
    mat_index = np.zeros(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", mat_index)
    assert labels.min() >= 1 and np.array_equal(mat_index, labels - 1)
    assert {1, 2, 3} <= set(np.unique(labels).tolist())
    # Roof faces sit on top of the building.
    centres = np.zeros(len(me.polygons) * 3, np.float32)
    me.polygons.foreach_get("center", centres)
    z = centres.reshape(-1, 3)[:, 2]
    assert np.median(z[labels == 3]) > 1.3 and np.median(z[labels == 1]) < 0.3


def test_auto_runs_the_grid_on_a_small_scene_and_names_it(scene, views_folder):
    assert scene.hifi3d.fusion.discretisation == 'auto'
    before = set(bpy.data.objects.keys())
    assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), resolution=3000,
                                     iterations=60) == {'FINISHED'}
    (name,) = set(bpy.data.objects.keys()) - before
    assert name == "Fused (grid)"


def test_bad_sources_report_errors_and_change_nothing(scene, tmp_path):
    before = _counts()
    with pytest.raises(RuntimeError, match="no views.json"):
        bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(tmp_path), **FAST)
    with pytest.raises(RuntimeError, match="not a COLMAP workspace"):
        bpy.ops.hifi3d.fuse_depth(source='COLMAP', folder=str(tmp_path), **FAST)
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(tmp_path / "missing"), **FAST)
    with pytest.raises(RuntimeError, match="rendering the scene's cameras failed"):
        bpy.ops.hifi3d.fuse_depth(source='SCENE', **FAST)          # the empty scene has no cameras
    assert _counts() == before


def test_cancel_leaves_the_scene_unchanged(scene, views_folder):
    op_module = sys.modules[f"{ADDON}.operators.fuse"]
    Cancelled = sys.modules[f"{ADDON}.core.errors"].Cancelled      # the enabled extension's own classes
    Progress = sys.modules[f"{ADDON}.core.progress"].Progress
    settings = sys.modules[f"{ADDON}.core.fusion"].FusionSettings(max_elements=100_000, iterations=50, resolution=3000)
    inputs = op_module.FuseInputs('FOLDER', str(views_folder), False, settings)
    before = _counts()
    with pytest.raises(Cancelled):
        op_module.HIFI3D_OT_fuse_depth.compute(inputs, Progress(None, lambda: True))
    assert _counts() == before


def test_fuse_scene_cameras_renders_then_fuses(scene):
    """Source 'SCENE': a roofed box on a plane, two cameras, rendered by Render Views into a temp folder."""
    bpy.ops.mesh.primitive_plane_add(size=8)
    bpy.context.object["hifi3d_class"] = "ground"
    bpy.ops.mesh.primitive_cube_add(size=2, location=(0, 0, 1))
    bpy.context.object["hifi3d_class"] = "building"
    for loc in [(6, -6, 6), (-6, 6, 6)]:
        bpy.ops.object.camera_add(location=loc)
        cam = bpy.context.object
        cam.rotation_euler = (mathutils.Vector((0, 0, 1)) - mathutils.Vector(loc)).to_track_quat('-Z', 'Y').to_euler()
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 48, 36
    before = set(bpy.data.objects.keys())
    assert bpy.ops.hifi3d.fuse_depth(source='SCENE', **FAST) == {'FINISHED'}
    (name,) = set(bpy.data.objects.keys()) - before
    labels = np.zeros(len(bpy.data.objects[name].data.polygons), np.int32)
    bpy.data.objects[name].data.attributes["hifi3d_class"].data.foreach_get("value", labels)
    assert {1, 2} <= set(np.unique(labels).tolist())


def test_non_metric_priors_and_decimation_reach_the_core(scene, views_folder):
    faces = {}
    for key, extra in (("plain", {}), ("decimated", dict(decimation=0.3)), ("non_metric", dict(prior_model='non_metric'))):
        before = set(bpy.data.objects.keys())
        assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), **FAST, **extra) == {'FINISHED'}
        (name,) = set(bpy.data.objects.keys()) - before
        me = bpy.data.objects[name].data
        labels = np.zeros(len(me.polygons), np.int32)
        me.attributes["hifi3d_class"].data.foreach_get("value", labels)
        assert {1, 2, 3} <= set(np.unique(labels).tolist())
        faces[key] = len(me.polygons)
    assert faces["decimated"] < 0.45 * faces["plain"]
    assert abs(faces["non_metric"] / faces["plain"] - 1) < 0.2


def test_panel_defaults_reach_the_core_as_its_automatic_choices(scene, views_folder, core_settings):
    panel = scene.hifi3d.fusion
    assert (panel.resolution, panel.cell_size, panel.iterations) == (0, 0.0, 0)
    assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder)) == {'CANCELLED'}
    (settings,) = core_settings
    assert settings.resolution is None and settings.cell_size is None and settings.iterations is None  # automatic
    assert (settings.discretisation, settings.max_elements, settings.prior_model, settings.decimation) == \
        ("auto", 400_000, "metric", 1.0)


def test_script_keywords_reach_the_core_under_its_names(scene, views_folder, core_settings):
    assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), discretisation='fem', resolution=3000,
                                     iterations=120, max_elements=50_000, prior_model='non_metric',
                                     decimation=0.5) == {'CANCELLED'}
    assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), cell_size=0.05) == {'CANCELLED'}
    first, second = core_settings
    assert (first.discretisation, first.resolution, first.iterations, first.max_elements, first.prior_model,
            first.decimation, first.device) == ("fem", 3000, 120, 50_000, "non-metric", 0.5, "cpu")
    assert (second.cell_size, second.resolution) == (pytest.approx(0.05), None)
