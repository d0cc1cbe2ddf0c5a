"""Bake Super-Resolved Texture in Blender: created data, kept user data, cancel and errors."""
import sys

import bpy
import numpy as np
import pytest

from hifi3d.core.synth.textures import procedural_texture
from hifi3d.core.texture.formation import render_view
from hifi3d.core.types import Camera, TriMesh, look_at

ADDON = "bl_ext.hifi3d_test.hifi3d"
TEXELS, SCALE = 1024, 16     # photos of 64 px across the quad: effective scale x16 at 1K


def _quad_object(name="Quad", uv=True):
    me = bpy.data.meshes.new(name)
    me.from_pydata([(-.5, -.5, 0), (.5, -.5, 0), (.5, .5, 0), (-.5, .5, 0)], [], [(0, 1, 2, 3)])
    if uv:
        layer = me.uv_layers.new(name="UVMap")
        layer.uv.foreach_set("vector", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def _photo_cameras(scene, n=2, size=None, seed=0):
    """Cameras with rendered photos of the textured unit quad as background images."""
    convert = sys.modules[f"{ADDON}.addon.convert"]
    gt = procedural_texture(256, seed)
    v = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    mesh = TriMesh(v, f, (v[:, :2] + 0.5)[f])
    w = TEXELS // SCALE + 8
    for i in range(n):
        fpx = 2.0 * TEXELS / SCALE
        cam = Camera(np.array([[fpx, 0, (w - 1) / 2 + 0.5 * i], [0, fpx, (w - 1) / 2], [0, 0, 1]]),
                     look_at(np.array([0.05 * i, 0, 2.0]), np.zeros(3), up=(0, 1, 0)), w, w)
        convert.match_scene_to_camera(scene, cam)
        obj = convert.camera_from_core(cam, f"Cam{i}", scene.collection, scene)
        photo = render_view(mesh, cam, gt, 4)
        if size is not None:
            photo = np.zeros((size, size, 3), np.float32)
        img = convert.linear_to_image(f"photo{i}", photo)
        bg = obj.data.background_images.new()
        bg.image = img
    return gt


def _user_material(obj):
    mat = bpy.data.materials.new("UserMat")
    img = bpy.data.images.new("UserImg", 4, 4)
    tex = mat.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = img
    obj.data.materials.append(mat)
    return mat, img


def test_bake_creates_image_uv_map_and_material_and_keeps_user_data(scene):
    obj = _quad_object(uv=False)
    mat, img = _user_material(obj)
    _photo_cameras(scene)
    result = bpy.ops.hifi3d.bake_texture(size='1024', method='blend')
    assert result == {'FINISHED'}
    baked = bpy.data.images["Quad_hifi3d"]
    assert tuple(baked.size) == (1024, 1024) and baked.packed_file is not None and baked.is_float
    px = np.empty(1024 * 1024 * 4, np.float32)
    baked.pixels.foreach_get(px)
    rgb = px.reshape(1024, 1024, 4)[..., :3]
    assert rgb.std() > 0.02 and np.isfinite(rgb).all()
    assert "hifi3d_uv" in obj.data.uv_layers
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers["hifi3d_uv"].uv.foreach_get("vector", uv)
    assert uv.min() >= 0 and uv.max() <= 1 and np.ptp(uv) > 0.5
    # The new UV map is the core's unwrap of the mesh, per triangle corner.
    core_mesh = sys.modules[f"{ADDON}.addon.convert"].mesh_to_trimesh(obj, bpy.context.evaluated_depsgraph_get(),
                                                                       world=True, uv=False)
    expected = sys.modules[f"{ADDON}.core.texture"].unwrap(core_mesh, 1024).uv
    obj.data.calc_loop_triangles()
    loops = np.empty(len(obj.data.loop_triangles) * 3, np.int32)
    obj.data.loop_triangles.foreach_get("loops", loops)
    np.testing.assert_allclose(uv.reshape(-1, 2)[loops].reshape(-1, 3, 2), expected, atol=1e-6)
    # The user's material stays on the mesh; the bake shows through an object-linked slot.
    assert obj.data.materials[0] == mat and bpy.data.images.get("UserImg") == img
    slot = obj.material_slots[0]
    assert slot.link == 'OBJECT' and slot.material.name == "Quad_hifi3d"
    nodes = slot.material.node_tree.nodes
    tex = next(n for n in nodes if n.type == 'TEX_IMAGE')
    uvnode = next(n for n in nodes if n.type == 'UVMAP')
    assert tex.image == baked and uvnode.uv_map == "hifi3d_uv"


def test_bake_uses_existing_uv_map_and_orientation(scene):
    obj = _quad_object(uv=True)
    gt = _photo_cameras(scene, n=1)
    assert bpy.ops.hifi3d.bake_texture(size='1024', method='blend') == {'FINISHED'}
    assert list(obj.data.uv_layers.keys()) == ["UVMap"]
    baked = bpy.data.images["Quad_hifi3d"]
    px = np.empty(1024 * 1024 * 4, np.float32)
    baked.pixels.foreach_get(px)
    tex = px.reshape(1024, 1024, 4)[::-1, :, :3]        # Blender row 0 = v 0; core row 0 = v 1
    small = tex.reshape(256, 4, 256, 4, 3).mean((1, 3))
    inner = (slice(16, -16), slice(16, -16))
    assert np.corrcoef(small[inner].ravel(), gt[inner].ravel())[0, 1] > 0.8


def test_cancel_leaves_scene_unchanged(scene, monkeypatch):
    obj = _quad_object(uv=False)
    _photo_cameras(scene)
    pipeline = sys.modules[f"{ADDON}.core.texture.pipeline"]
    cancelled_error = sys.modules[f"{ADDON}.core.errors"].Cancelled

    def cancelled(*args, **kwargs):  # what the job's progress callback raises when the user presses Esc
        raise cancelled_error("cancelled by the test")

    monkeypatch.setattr(pipeline, "_lr_blend", cancelled)
    counts = {k: len(getattr(bpy.data, k)) for k in ("images", "materials", "meshes", "objects")}
    assert bpy.ops.hifi3d.bake_texture(size='1024', method='blend') == {'CANCELLED'}
    assert {k: len(getattr(bpy.data, k)) for k in counts} == counts
    assert len(obj.data.uv_layers) == 0 and len(obj.material_slots) == 0


def test_errors_name_what_to_fix(scene):
    _quad_object()
    with pytest.raises(RuntimeError, match="has no cameras"):
        bpy.ops.hifi3d.bake_texture(size='1024', method='blend')
    bpy.ops.object.camera_add()
    bpy.context.view_layer.objects.active = bpy.data.objects["Quad"]
    with pytest.raises(RuntimeError, match="has a photo"):
        bpy.ops.hifi3d.bake_texture(size='1024', method='blend')
    bpy.data.objects.remove(bpy.data.objects["Camera"])
    _photo_cameras(scene, n=1, size=32)
    with pytest.raises(RuntimeError, match="Resolution"):
        bpy.ops.hifi3d.bake_texture(size='1024', method='blend')


def test_non_manifold_and_zero_area_meshes_are_rejected(scene):
    me = bpy.data.meshes.new("Fan")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)], [], [(0, 1, 2), (0, 1, 3), (0, 1, 4)])
    fan = bpy.data.objects.new("Fan", me)
    scene.collection.objects.link(fan)
    _photo_cameras(scene, n=1)
    bpy.context.view_layer.objects.active = fan
    with pytest.raises(RuntimeError, match="non-manifold"):
        bpy.ops.hifi3d.bake_texture(size='1024', method='blend')
    me2 = bpy.data.meshes.new("Flat")
    me2.from_pydata([(0, 0, 0), (0, 0, 0), (0, 0, 0)], [], [(0, 1, 2)])
    flat = bpy.data.objects.new("Flat", me2)
    scene.collection.objects.link(flat)
    bpy.context.view_layer.objects.active = flat
    with pytest.raises(RuntimeError, match="mesh 'Flat': the mesh has zero surface area"):
        bpy.ops.hifi3d.bake_texture(size='1024', method='blend')


def test_auto_and_custom_sizes_follow_the_photos(scene):
    """Auto is the largest size at or below x4: photos 64 px across the quad give 256; Custom takes any size."""
    _quad_object(uv=True)
    _photo_cameras(scene, n=1)
    assert bpy.ops.hifi3d.bake_texture(size='AUTO', method='blend') == {'FINISHED'}
    assert tuple(bpy.data.images["Quad_hifi3d"].size) == (4 * TEXELS // SCALE,) * 2
    bpy.data.images.remove(bpy.data.images["Quad_hifi3d"])
    assert bpy.ops.hifi3d.bake_texture(size='CUSTOM', custom_size=200, method='blend') == {'FINISHED'}
    assert tuple(bpy.data.images["Quad_hifi3d"].size) == (200, 200)


def test_a_size_the_photos_cannot_serve_is_refused_before_any_work_at_that_size(scene, monkeypatch):
    obj = _quad_object(uv=False)
    _photo_cameras(scene, n=1)
    layout = sys.modules[f"{ADDON}.core.texture.layout"]
    pipeline = sys.modules[f"{ADDON}.core.texture.pipeline"]
    sizes = []
    real = layout.xatlas_unwrap

    def recording(mesh, size, **kwargs):
        sizes.append(size)
        return real(mesh, size, **kwargs)

    monkeypatch.setattr(pipeline, "xatlas_unwrap", recording)
    with pytest.raises(RuntimeError, match=r"mesh 'Quad': the photos see too little.*about \d+ \(or automatic\)"):
        bpy.ops.hifi3d.bake_texture(size='8192', method='blend')
    assert sizes and max(sizes) <= 512, f"unwrapped at {sizes} before refusing"
    assert len(obj.data.uv_layers) == 0 and "Quad_hifi3d" not in bpy.data.images


def test_the_report_gives_the_camera_blur_used(scene):
    texture_ops = sys.modules[f"{ADDON}.operators.texture"]
    obj = _quad_object(uv=True)
    _photo_cameras(scene, n=2)
    inputs = texture_ops.gather_bake(bpy.context, obj, 'SCENE', "", 256, "variational",
                                     texture_ops.blur_setting('GAUSSIAN', 0.5))
    summary = texture_ops.apply_bake(bpy.context, texture_ops.compute_bake(inputs, lambda *a: None))
    assert "baked a 256x256 texture (variational" in summary and "camera blur 0.50 px (given)" in summary
    assert texture_ops.blur_setting('BOX', 0.7) == 0.0 and texture_ops.blur_setting('AUTO', 0.7) == "auto"
    assert texture_ops.size_setting('CUSTOM', 300) == 300 and texture_ops.size_setting('AUTO', 300) == "auto"
