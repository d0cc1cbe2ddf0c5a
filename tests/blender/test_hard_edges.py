"""Hard edges of every operator: bad contexts and inputs are refused with a message that names the
object or folder, no Python error text, bpy.data exactly as before and no file written.

The digest (scene_digest.py) covers data-blocks by name and type, mesh / point-cloud geometry
hashes, UV maps, attributes, material slots, transforms, scene links and render settings.
"""
import json
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import bpy
import numpy as np
import pytest

from hifi3d.core.io import write_views_folder
from hifi3d.core.synth.primitive_views import box_on_ground
from hifi3d.core.types import Camera, look_at

from scene_digest import digest, file_hashes

ADDON = "bl_ext.hifi3d_test.hifi3d"
# Text that means an exception escaped instead of a message written for the user.
PYTHON_ERRORS = re.compile(r"Traceback|KeyError|AttributeError|TypeError|IndexError|ValueError|ZeroDivisionError|"
                           r"FileNotFoundError|UnboundLocalError|details in the console")
QUAD = [(-.5, -.5, 0), (.5, -.5, 0), (.5, .5, 0), (-.5, .5, 0)]
PHOTO = 72


@dataclass
class Paths:
    inputs: Path     # shared input folders, must stay byte-identical
    out: Path        # an empty folder: the only place an operator may be pointed at for output


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("hard_edges_blender")
    write_views_folder(root / "box", box_on_ground(3, 16, 12, seed=1))
    shutil.copytree(root / "box", root / "box_nan_pose")
    doc = json.loads((root / "box_nan_pose" / "views.json").read_text())
    doc["views"][2]["world_from_camera"][1][3] = float("nan")
    (root / "box_nan_pose" / "views.json").write_text(json.dumps(doc))
    shutil.copytree(root / "box", root / "box_bad_depth")
    np.save(root / "box_bad_depth" / "depth" / "0001.npy", np.ones((16, 12), np.float32))
    (root / "junk").mkdir()
    (root / "junk" / "notes.txt").write_text("holiday photos\n")
    (root / "notes.txt").write_text("a file, not a folder\n")
    (root / "colmap_full_opencv" / "sparse").mkdir(parents=True)
    (root / "colmap_full_opencv" / "sparse" / "cameras.txt").write_text(
        "1 FULL_OPENCV 16 12 20 20 8 6 0 0.01 0 0 0 0 0 0\n")
    (root / "colmap_full_opencv" / "sparse" / "images.txt").write_text("1 1 0 0 0 0 0 3 1 a.png\n\n")
    return root


# -------------------------------------------------------------------------------------- scene set-ups


def _link(obj):
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def _mesh(name, verts, faces=()):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], list(faces))
    return _link(bpy.data.objects.new(name, me))


def _camera(name="Cam", kind='PERSP', location=(0.0, 0.0, 3.0), rotation=(0.0, 0.0, 0.0)):
    cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
    cam.data.type = kind
    cam.location, cam.rotation_euler = location, rotation
    bpy.context.scene.collection.objects.link(cam)
    return cam


def _small_render():
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 16, 12, 100


def _photo_camera(name="Cam0", kind='PERSP'):
    """A camera above the unit quad with a photo of the scene's render size as its background image."""
    convert = sys.modules[f"{ADDON}.addon.convert"]
    scene = bpy.context.scene
    cam = Camera(np.array([[128.0, 0, 35.5], [0, 128.0, 35.5], [0, 0, 1]]),
                 look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3), up=(0, 1, 0)), PHOTO, PHOTO)
    convert.match_scene_to_camera(scene, cam)
    obj = convert.camera_from_core(cam, name, scene.collection, scene)
    obj.data.type = kind
    photo = np.random.default_rng(0).random((PHOTO, PHOTO, 3)).astype(np.float32)
    obj.data.background_images.new().image = convert.linear_to_image(f"{name}_photo", photo)
    return obj


def _quad(name="Quad"):
    obj = _mesh(name, QUAD, [(0, 1, 2, 3)])
    layer = obj.data.uv_layers.new(name="UVMap")
    layer.uv.foreach_set("vector", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    return obj


def _activate(name):
    bpy.context.view_layer.objects.active = bpy.data.objects[name]


def _cloud(name, points):
    convert = sys.modules[f"{ADDON}.addon.convert"]
    obj = convert.pointcloud_object(name, np.asarray(points, np.float32), bpy.context.scene.collection)
    assert obj.type == 'POINTCLOUD'
    bpy.context.view_layer.objects.active = obj
    return obj


def _activate_new_camera():
    _camera()
    _activate("Cam")


def _points(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


def _nan_points():
    pts = _points(300)
    pts[11, 2] = np.nan
    return pts


def _nothing():
    pass


# ---------------------------------------------------------------------------------------------- rows


@dataclass
class Row:
    id: str
    operator: str                       # RNA name, for the skip while an operator is missing
    setup: Callable[[], None]
    call: Callable[[Paths], None]
    match: str                          # the message must match (it names the object or folder)
    error: type = RuntimeError


ops = bpy.ops.hifi3d
RV, IV, CITY = "HIFI3D_OT_render_views", "HIFI3D_OT_import_views", "HIFI3D_OT_add_procedural_city"
FUSE, COMPLETE, BAKE = "HIFI3D_OT_fuse_depth", "HIFI3D_OT_complete_point_cloud", "HIFI3D_OT_bake_texture"
FAST = dict(discretisation='grid', resolution=2000, iterations=20)


def _fuse(source, folder="", **kw):
    return lambda p: ops.fuse_depth(source=source, folder=folder.replace("{in}", str(p.inputs)), **{**FAST, **kw})


def _bake(**kw):
    return lambda p: ops.bake_texture(**{**dict(size='1024', method='blend'), **kw})


def _bake_folder(folder):
    return lambda p: ops.bake_texture(source='FOLDER', folder=folder.replace("{in}", str(p.inputs)), size='1024',
                                      method='blend')


ROWS = [
    # Render Views
    Row("render-no-cameras", RV, lambda: _mesh("Cube", QUAD, [(0, 1, 2, 3)]),
        lambda p: ops.render_views(directory=str(p.out)), r"scene 'Scene' has no cameras"),
    Row("render-orthographic", RV, lambda: (_small_render(), _camera("Ortho", 'ORTHO')),
        lambda p: ops.render_views(directory=str(p.out)), r"camera 'Ortho' is ortho"),
    Row("render-panoramic", RV, lambda: (_small_render(), _camera("Pano", 'PANO')),
        lambda p: ops.render_views(directory=str(p.out)), r"camera 'Pano' is pano"),
    Row("render-directory-is-a-file", RV, lambda: (_small_render(), _camera()),
        lambda p: ops.render_views(directory=str(p.inputs / "notes.txt")), r"notes.txt' is a file"),
    Row("render-no-directory", RV, _camera, lambda p: ops.render_views(directory=""), r"no directory given"),
    Row("render-absurd-resolution", RV,
        lambda: (_camera(), setattr(bpy.context.scene.render, "resolution_x", 60000),
                 setattr(bpy.context.scene.render, "resolution_y", 60000),
                 setattr(bpy.context.scene.render, "resolution_percentage", 100)),
        lambda p: ops.render_views(directory=str(p.out)),
        r"rendering 1 views at 60000x60000 needs about [\d,]+ MiB .*lower the resolution"),
    # Import Views
    Row("import-missing-folder", IV, _nothing, lambda p: ops.import_views(directory=str(p.inputs / "nowhere")),
        r"folder '.*nowhere' does not exist"),
    Row("import-not-views", IV, _nothing, lambda p: ops.import_views(directory=str(p.inputs / "junk")),
        r"junk: neither a views folder"),
    Row("import-nan-pose", IV, _nothing, lambda p: ops.import_views(directory=str(p.inputs / "box_nan_pose")),
        r"box_nan_pose/views.json: views\[2\]\.world_from_camera: contains NaN"),
    Row("import-colmap-unsupported-lens", IV, _nothing,
        lambda p: ops.import_views(directory=str(p.inputs / "colmap_full_opencv")),
        r"cameras.txt: camera 1 \(FULL_OPENCV\): this camera model is not supported"),
    Row("import-no-directory", IV, _nothing, lambda p: ops.import_views(directory=""), r"no directory given"),
    # Add Procedural City: enum values are checked by Blender itself
    Row("city-unknown-size", CITY, _nothing, lambda p: ops.add_procedural_city(size='HUGE'), r"HUGE", TypeError),
    # Fuse Depth Maps
    Row("fuse-no-folder", FUSE, _nothing, _fuse('FOLDER'), r"no Folder given"),
    Row("fuse-missing-folder", FUSE, _nothing, _fuse('FOLDER', "{in}/nowhere"), r"folder '.*nowhere' does not exist"),
    Row("fuse-not-views", FUSE, _nothing, _fuse('FOLDER', "{in}/junk"), r"'.*junk' has no views.json"),
    Row("fuse-not-colmap", FUSE, _nothing, _fuse('COLMAP', "{in}/box"), r"'.*box' is not a COLMAP workspace"),
    Row("fuse-nan-pose", FUSE, _nothing, _fuse('FOLDER', "{in}/box_nan_pose"),
        r"box_nan_pose/views.json: views\[2\]\.world_from_camera: contains NaN"),
    Row("fuse-wrong-depth", FUSE, _nothing, _fuse('FOLDER', "{in}/box_bad_depth"), r"0001.npy: .*must have shape"),
    Row("fuse-colmap-unsupported-lens", FUSE, _nothing, _fuse('COLMAP', "{in}/colmap_full_opencv"),
        r"FULL_OPENCV\): this camera model is not supported"),
    Row("fuse-scene-no-cameras", FUSE, lambda: _mesh("Cube", QUAD, [(0, 1, 2, 3)]), _fuse('SCENE'),
        r"scene 'Scene' has no cameras"),
    Row("fuse-scene-orthographic", FUSE, lambda: (_small_render(), _camera("Ortho", 'ORTHO')), _fuse('SCENE'),
        r"camera 'Ortho' is ortho"),
    Row("fuse-scene-sees-nothing", FUSE, lambda: (_small_render(), _camera("Up", rotation=(3.14159, 0.0, 0.0))),
        _fuse('SCENE'), r"no view has a valid depth measurement"),
    Row("fuse-absurd-budget", FUSE, _nothing, _fuse('FOLDER', "{in}/box", max_elements=2**31 - 1,
                                                    resolution=2**30),
        r"needs about [\d,]+ MiB but only [\d,]+ MiB is available; a cell_size of [\d.]+ m or more fits"),
    Row("fuse-cells-over-budget", FUSE, _nothing, _fuse('FOLDER', "{in}/box", max_elements=2**31 - 1,
                                                        resolution=2**31 - 1),
        r"grid cells, over max_elements \([\d,]+\); a cell_size of [\d.]+ m or more fits"),
    # Complete Point Cloud
    Row("complete-no-active-object", COMPLETE, _nothing, lambda p: ops.complete_point_cloud(), r"no active object"),
    Row("complete-camera", COMPLETE, _activate_new_camera,
        lambda p: ops.complete_point_cloud(), r"object 'Cam' is a camera"),
    Row("complete-empty", COMPLETE, lambda: _link(bpy.data.objects.new("Empty", None)),
        lambda p: ops.complete_point_cloud(), r"object 'Empty' is a empty"),
    Row("complete-light", COMPLETE, lambda: _link(bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", 'SUN'))),
        lambda p: ops.complete_point_cloud(), r"object 'Lamp' is a light"),
    Row("complete-curve", COMPLETE, lambda: _link(bpy.data.objects.new("Path", bpy.data.curves.new("Path", 'CURVE'))),
        lambda p: ops.complete_point_cloud(), r"object 'Path' is a curve"),
    Row("complete-empty-mesh", COMPLETE, lambda: _mesh("Nothing", []), lambda p: ops.complete_point_cloud(),
        r"object 'Nothing' has 0 points"),
    Row("complete-few-points", COMPLETE, lambda: _cloud("Sparse", _points(50)), lambda p: ops.complete_point_cloud(),
        r"object 'Sparse' has 50 points; completion needs at least 100"),
    Row("complete-nan-vertices", COMPLETE, lambda: _mesh("NanScan", _nan_points()),
        lambda p: ops.complete_point_cloud(), r"'NanScan'.*NaN"),
    Row("complete-identical-points", COMPLETE, lambda: _mesh("Dot", np.ones((300, 3))),
        lambda p: ops.complete_point_cloud(), r"'Dot'.*identical"),
    # Bake Texture
    Row("bake-no-active-object", BAKE, _nothing, _bake(), r"select a mesh object to bake onto"),
    Row("bake-camera", BAKE, _activate_new_camera, _bake(),
        r"select a mesh object to bake onto"),
    Row("bake-empty-mesh", BAKE, lambda: (_photo_camera(), _mesh("Nothing", [])), _bake(),
        r"mesh 'Nothing': the mesh has no faces"),
    Row("bake-zero-area", BAKE, lambda: (_photo_camera(), _mesh("Flat", [(0, 0, 0)] * 3, [(0, 1, 2)])), _bake(),
        r"mesh 'Flat': the mesh has zero surface area"),
    Row("bake-nan-vertices", BAKE, lambda: (_photo_camera(), _mesh("NanQuad", [(np.nan, -.5, 0)] + QUAD[1:],
                                                                    [(0, 1, 2, 3)])), _bake(),
        r"'NanQuad'.*(NaN|non-finite|infinite)"),
    Row("bake-no-cameras", BAKE, _quad, _bake(), r"scene 'Scene' has no cameras"),
    Row("bake-cameras-without-photos", BAKE, lambda: (_camera(), _quad()), _bake(),
        r"none of the 1 cameras in scene 'Scene' has a photo"),
    Row("bake-orthographic-camera", BAKE, lambda: (_photo_camera("Ortho", 'ORTHO'), _quad()), _bake(),
        r"camera 'Ortho' is ortho"),
    Row("bake-folder-not-given", BAKE, _quad, _bake_folder(""), r"no views folder given"),
    Row("bake-folder-missing", BAKE, _quad, _bake_folder("{in}/nowhere"), r"nowhere: scene folder does not exist"),
    Row("bake-folder-not-views", BAKE, _quad, _bake_folder("{in}/junk"), r"junk: neither a views folder"),
    Row("bake-views-without-photos", BAKE, _quad, _bake_folder("{in}/box"), r"box': views 0000, 0001, 0002 have no "
                                                                            r"'image'"),
    Row("bake-absurd-size", BAKE, lambda: (_photo_camera(), _quad()), _bake(size='100000'), r"100000", TypeError),
]


@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_bad_input_is_refused_and_changes_nothing(scene, inputs, tmp_path, private_tmp, row):
    if not hasattr(bpy.types, row.operator):
        pytest.skip(f"{row.operator} is not registered yet")
    paths = Paths(inputs, tmp_path / "out")
    paths.out.mkdir()
    row.setup()
    bpy.context.view_layer.update()
    before, files = digest(), file_hashes(inputs)
    with pytest.raises(row.error) as info:
        row.call(paths)
    message = str(info.value)
    assert re.search(row.match, message), f"{message!r} does not match {row.match!r}"
    assert not PYTHON_ERRORS.search(message) or row.error is TypeError, message
    assert digest() == before
    assert not list(paths.out.iterdir()), "an output was written"
    assert file_hashes(inputs) == files, "an input file changed"
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"
