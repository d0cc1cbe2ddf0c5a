"""Complete Point Cloud in Blender: the new object and its attribute, the untouched source, errors."""
import sys

import bpy
import numpy as np
import pytest

from hifi3d.core.synth import shapes
from hifi3d.core.training import completion_eval

ADDON = "bl_ext.hifi3d_test.hifi3d"


@pytest.fixture(scope="module")
def holed_points():
    rng = np.random.default_rng(21)
    mesh = shapes.random_shape(rng, "superquadric")
    observed = completion_eval.holed_sample(mesh, rng, points=4000, hole_count=1, radius_range=(0.12, 0.12))[0]
    return observed * 2.0 + np.float32([3, 0, 1])


def _vertex_object(name, points):
    me = bpy.data.meshes.new(name)
    me.from_pydata(points.tolist(), [], [])
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def _positions(obj):
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def test_completes_into_a_new_object_with_the_flag(scene, holed_points):
    convert = sys.modules[f"{ADDON}.addon.convert"]
    source = _vertex_object("Scan", holed_points)
    before = _positions(source).copy()
    assert bpy.ops.hifi3d.complete_point_cloud(also_mesh=True) == {'FINISHED'}

    result = bpy.data.objects["Scan_completed"]
    assert result.type == 'POINTCLOUD'
    attr = result.data.attributes["hifi3d_is_new"]
    assert attr.data_type == 'BOOLEAN' and attr.domain == 'POINT'
    is_new = convert.read_attribute(result.data.attributes, "hifi3d_is_new")
    points = convert.read_attribute(result.data.attributes, "position")
    n = len(holed_points)
    assert np.array_equal(points[:n], before) and not is_new[:n].any() and is_new[n:].all() and is_new.sum() > 10
    hole = convert.read_attribute(result.data.attributes, "hifi3d_hole")
    assert result.data.attributes["hifi3d_hole"].data_type == 'INT'
    assert not hole[:n].any() and (hole[n:] >= 1).all()
    assert np.mean(hole[n:] == 1) > 0.8                # one wide hole: most new points (measured 0.88) in region 1
    assert set(np.unique(hole[n:])) == set(range(1, hole.max() + 1))
    mat = result.data.materials[0]
    assert any(node.type == 'ATTRIBUTE' and node.attribute_name == "hifi3d_is_new" for node in mat.node_tree.nodes)

    mesh_obj = bpy.data.objects["Scan_completed_mesh"]
    assert mesh_obj.type == 'MESH' and len(mesh_obj.data.polygons) > 1000
    # the source is untouched
    assert np.array_equal(_positions(source), before) and len(source.data.attributes) == len(
        bpy.data.meshes["Scan"].attributes)
    assert "hifi3d_is_new" not in source.data.attributes


def test_errors_are_reported(scene, holed_points):
    with pytest.raises(RuntimeError, match="no active object"):
        bpy.ops.hifi3d.complete_point_cloud()
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    with pytest.raises(RuntimeError, match="is a camera"):
        bpy.ops.hifi3d.complete_point_cloud()
    _vertex_object("Few", holed_points[:50])
    with pytest.raises(RuntimeError, match="at least 100"):
        bpy.ops.hifi3d.complete_point_cloud()
    assert not [o for o in bpy.data.objects if o.name.endswith("_completed")]


def _summary(obj):
    ops = sys.modules[f"{ADDON}.operators.complete"]
    progress = sys.modules[f"{ADDON}.core.progress"].Progress(None)
    inputs = ops.gather_complete(bpy.context, obj, False)
    return ops.apply_complete(bpy.context, ops.compute_complete(inputs, progress))


def test_the_report_says_when_nothing_needed_filling_and_repeats_warnings(scene):
    rng = np.random.default_rng(3)
    sphere = shapes.normalise_mesh(shapes.random_shape(rng, "blob"))
    whole, _ = shapes.sample_surface(sphere, 6000, rng)
    summary = _summary(_vertex_object("Whole", whole))
    assert summary.startswith("nothing needed filling: no holes found; 'Whole_completed' holds the 6,000 input")
    case = next(completion_eval.sparse_cases(count=1))
    summary = _summary(_vertex_object("LowPoly", case.observed * 3.0))
    assert "; warning: " in summary and "points" in summary.split("; warning: ")[1]
