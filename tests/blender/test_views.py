"""Render Views / Import Views: exact depth, class maps, untouched settings, camera round trips."""
import importlib
import json
import math
import re

import bpy
import numpy as np
import pytest
from mathutils import Vector

from hifi3d.core import InputError
from hifi3d.core.io import read_scene, read_views_folder, write_colmap, write_views_folder
from hifi3d.core.synth.primitive_views import box_on_ground
from hifi3d.core.types import View, ViewSet

from scene_digest import digest, file_hashes

BOX_HALF = 0.2  # cube of side 0.4 standing on the ground plane
BALL_CENTRE, BALL_RADIUS = (0.45, 0.25, 0.1), 0.1


@pytest.fixture
def convert(hifi3d_addon):
    return importlib.import_module(f"{hifi3d_addon.__name__}.addon.convert")


def _add_camera(scene, name, location, rotation):
    cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
    cam.location, cam.rotation_euler = location, rotation
    scene.collection.objects.link(cam)
    return cam


@pytest.fixture
def box_scene(scene):
    """Ground plane (class on the object), a box (class on its collection), an unclassified sphere, two cameras."""
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 128, 96, 50  # renders 64 x 48
    r.pixel_aspect_x = 1.25  # with the shift below: the intrinsics must match what Cycles renders
    bpy.ops.mesh.primitive_plane_add(size=20.0)
    bpy.context.object.name = "Ground"
    bpy.context.object["hifi3d_class"] = "ground"
    buildings = bpy.data.collections.new("Buildings")
    buildings["hifi3d_class"] = "building"
    scene.collection.children.link(buildings)
    bpy.ops.mesh.primitive_cube_add(size=2 * BOX_HALF, location=(0.0, 0.0, BOX_HALF))
    box = bpy.context.object
    box.name = "Box"
    scene.collection.objects.unlink(box)
    buildings.objects.link(box)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=BALL_RADIUS, location=BALL_CENTRE, segments=64, ring_count=32)
    bpy.context.object.name = "Ball"
    bpy.ops.object.light_add(type='SUN', rotation=(0.3, 0.2, 0.0))
    _add_camera(scene, "Nadir", (0.1, 0.05, 1.0), (0.0, 0.0, 0.0))  # the ground is 1 m away
    oblique = _add_camera(scene, "Oblique", (0.3, -2.2, 0.9), (math.radians(76), 0.0, math.radians(8)))  # sees sky
    oblique.data.shift_x, oblique.data.shift_y = 0.05, -0.03
    bpy.context.view_layer.update()
    return scene


def _true_distance(points):
    """Distance of world points to the nearest surface: the ground z = 0, the box or the ball."""
    q = np.abs(points - [0.0, 0.0, BOX_HALF]) - BOX_HALF
    box = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    ball = np.linalg.norm(points - BALL_CENTRE, axis=1) - BALL_RADIUS
    return np.min(np.abs([points[:, 2], box, ball]), axis=0)


def _expected_labels(scene, view, class_names):
    """Per-pixel labels from Blender's own ray cast through the pixel centres."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    origin, dirs = view.camera.rays()
    classes = {"Ground": "ground", "Box": "building"}
    labels = np.zeros(dirs.shape[:2], np.uint8)
    for (row, col), d in np.ndenumerate(dirs[..., 0]):
        hit, _, _, _, obj, _ = scene.ray_cast(depsgraph, Vector(origin), Vector(dirs[row, col]))
        if hit:
            labels[row, col] = class_names.index(classes[obj.name]) if obj.name in classes else 255
    return labels


def _settings_snapshot(scene):
    """Every plain render/cycles/output/view-layer setting, plus what the renderer touches on objects."""
    def plain(struct):
        out = {}
        for prop in struct.bl_rna.properties:
            if prop.type in {'POINTER', 'COLLECTION'} or prop.identifier == "rna_type":
                continue
            value = getattr(struct, prop.identifier)
            out[prop.identifier] = tuple(value) if hasattr(value, "__len__") and not isinstance(value, str) else value
        return out

    return dict(render=plain(scene.render), cycles=plain(scene.cycles), output=plain(scene.render.image_settings),
                layer=plain(bpy.context.view_layer), camera=scene.camera,
                pass_index={o.name: o.pass_index for o in bpy.data.objects},
                dof={c.name: c.dof.use_dof for c in bpy.data.cameras},
                scenes=len(bpy.data.scenes), images=sorted(i.name for i in bpy.data.images))


def test_render_views_exact_depth_classes_and_untouched_settings(box_scene, tmp_path, rng):
    scene = box_scene
    scene.render.engine = 'BLENDER_EEVEE'
    scene.cycles.samples, scene.cycles.filter_width = 77, 1.5
    bpy.data.objects["Ground"].pass_index = 5
    bpy.data.cameras["Oblique"].dof.use_dof = True
    scene.camera = bpy.data.objects["Oblique"]
    before = _settings_snapshot(scene)

    assert bpy.ops.hifi3d.render_views(directory=str(tmp_path), photo_samples=2) == {'FINISHED'}

    assert _settings_snapshot(scene) == before
    viewset = read_views_folder(tmp_path)
    assert viewset.class_names == ["free", "ground", "building", "roof", "vegetation"]
    assert [v.name for v in viewset] == ["Nadir", "Oblique"]
    for view in viewset:
        assert view.depth.dtype == np.float32 and view.depth.shape == (48, 64)
        valid = view.valid_depth()
        rows, cols = np.nonzero(valid)
        points = view.camera.unproject(np.stack([cols, rows], 1), view.depth[valid])
        err = _true_distance(points)
        assert np.median(err) < 1e-3 and np.percentile(err, 99) < 5e-3
        expected = _expected_labels(scene, view, viewset.class_names)
        assert np.mean(view.classes == expected) > 0.99
        assert np.array_equal(valid, expected != 0)  # depth exactly where something was hit
        assert view.image.shape == (48, 64, 3) and view.image[valid].mean() > 0.01
    nadir, oblique = viewset
    ground = nadir.classes == 1
    assert np.abs(nadir.depth[ground] - 1.0).max() < 1e-5  # z-depth, not distance along the ray
    assert {0, 1, 2, 255} <= set(np.unique(oblique.classes))  # sky, ground, box and the ball


def test_render_selected_cameras_only_and_without_classes(scene, tmp_path):
    scene.render.resolution_x, scene.render.resolution_y = 32, 24
    bpy.ops.mesh.primitive_plane_add(size=10.0)
    first = _add_camera(scene, "A", (0, 0, 2.0), (0, 0, 0))
    _add_camera(scene, "B", (0, 0, 3.0), (0, 0, 0))
    bpy.ops.object.select_all(action='DESELECT')
    first.select_set(True)
    assert bpy.ops.hifi3d.render_views(directory=str(tmp_path), selected_only=True, photos=False) == {'FINISHED'}
    doc = json.loads((tmp_path / "views.json").read_text())
    assert [v["name"] for v in doc["views"]] == ["A"]
    assert "class_names" not in doc and "classes" not in doc["views"][0] and "image" not in doc["views"][0]
    view = read_views_folder(tmp_path)[0]
    assert np.allclose(view.depth, 2.0, atol=1e-5)


def test_render_views_bad_inputs(scene, tmp_path):
    with pytest.raises(RuntimeError, match="has no cameras"):
        bpy.ops.hifi3d.render_views(directory=str(tmp_path))
    _add_camera(scene, "A", (0, 0, 2.0), (0, 0, 0))
    with pytest.raises(RuntimeError, match="no directory given"):
        bpy.ops.hifi3d.render_views(directory="")
    bpy.ops.object.select_all(action='DESELECT')
    with pytest.raises(RuntimeError, match="no selected cameras"):
        bpy.ops.hifi3d.render_views(directory=str(tmp_path), selected_only=True)
    bpy.data.cameras["A"].type = 'ORTHO'
    with pytest.raises(RuntimeError, match="'A' is ortho"):
        bpy.ops.hifi3d.render_views(directory=str(tmp_path))
    assert not any(tmp_path.iterdir())
    bpy.data.cameras["A"].type = 'PERSP'
    bpy.data.objects["A"]["hifi3d_class"] = 3
    with pytest.raises(RuntimeError, match="'A'.*must be a class name"):
        bpy.ops.hifi3d.render_views(directory=str(tmp_path))


def test_import_views_round_trip(box_scene, convert, tmp_path):
    assert bpy.ops.hifi3d.render_views(directory=str(tmp_path / "capture"), photo_samples=1) == {'FINISHED'}
    written = read_views_folder(tmp_path / "capture")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    assert bpy.ops.hifi3d.import_views(directory=str(tmp_path / "capture")) == {'FINISHED'}
    collection = bpy.data.collections["capture"]
    assert (scene.render.resolution_x, scene.render.resolution_y) == (64, 48)
    assert scene.camera is not None
    for view in written:
        obj = collection.objects[view.name]
        cam = convert.camera_to_core(obj, scene)
        assert np.allclose(cam.K, view.camera.K, atol=1e-4)
        assert np.allclose(cam.world_from_camera, view.camera.world_from_camera, atol=1e-5)
        background = obj.data.background_images[0].image
        assert np.abs(convert.image_to_linear(background) - view.image).max() < 0.01


def test_import_colmap_workspace(scene, convert, tmp_path):
    K = np.array([[60.0, 0, 31.2], [0, 60.0, 24.1], [0, 0, 1]])
    poses = []
    for angle in (0.0, 0.7):
        pose = np.eye(4)
        pose[:3, :3] = [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
        pose[:3, 3] = (angle, 0.5, -2.0)
        poses.append(pose)
    from hifi3d.core.types import Camera, View
    views = [View(f"img{i}", Camera(K, p, 64, 48), depth=np.ones((48, 64), np.float32)) for i, p in enumerate(poses)]
    write_colmap(tmp_path / "ws", ViewSet(views))
    assert bpy.ops.hifi3d.import_views(directory=str(tmp_path / "ws")) == {'FINISHED'}
    for view in views:
        cam = convert.camera_to_core(bpy.data.objects[view.name], scene)
        assert np.allclose(cam.K, K, atol=1e-4) and np.allclose(cam.world_from_camera, view.camera.world_from_camera,
                                                                  atol=1e-5)


def test_import_views_bad_inputs(scene, tmp_path):
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.hifi3d.import_views(directory=str(tmp_path / "missing"))
    with pytest.raises(RuntimeError, match="neither a views folder"):
        bpy.ops.hifi3d.import_views(directory=str(tmp_path))
    assert not bpy.data.objects and not bpy.data.collections


@pytest.fixture
def photo_views(tmp_path):
    """A views folder of three 16 x 12 views with depth, class labels and a photo each."""
    base = box_on_ground(3, 16, 12, seed=1)
    rng = np.random.default_rng(5)
    views = [View(v.name, v.camera, depth=v.depth, classes=v.classes, image=rng.random((12, 16, 3), np.float32))
             for v in base]
    write_views_folder(tmp_path / "views", ViewSet(views, base.class_names))
    return tmp_path / "views", views


def _edit_views_json(folder, edit):
    doc = json.loads((folder / "views.json").read_text())
    edit(doc)
    (folder / "views.json").write_text(json.dumps(doc))


def test_import_views_needs_only_cameras_and_photos(scene, convert, photo_views):
    """Depth and class maps are for fusion: missing, broken or unnamed ones do not stop Import Views."""
    folder, views = photo_views
    (folder / "depth" / "0000.npy").unlink()
    np.save(folder / "depth" / "0001.npy", np.ones((5, 5), np.float32))
    (folder / "classes" / "0001.png").write_text("not a png")

    def drop_maps(doc):
        del doc["views"][2]["depth"], doc["views"][2]["classes"]
    _edit_views_json(folder, drop_maps)
    with pytest.raises(InputError, match=r"views\[0\]\.depth: file 'depth/0000.npy' does not exist"):
        read_scene(folder)  # fusion still needs every depth map
    assert bpy.ops.hifi3d.import_views(directory=str(folder)) == {'FINISHED'}
    assert sorted(bpy.data.collections["views"].objects.keys()) == ["0000", "0001", "0002"]
    for view in views:
        obj = bpy.data.objects[view.name]
        cam = convert.camera_to_core(obj, scene)
        assert np.allclose(cam.K, view.camera.K, atol=1e-4)
        assert np.allclose(cam.world_from_camera, view.camera.world_from_camera, atol=1e-5)
        photo = convert.image_to_linear(obj.data.background_images[0].image)
        assert np.abs(photo - view.image).max() < 0.01  # 8-bit sRGB round trip


def _replace_photo(name, content):
    def break_folder(folder):
        (folder / "images" / name).write_bytes(content)
    return break_folder


def _small_png():
    import io as _io

    from PIL import Image
    buffer = _io.BytesIO()
    Image.new("RGB", (8, 8)).save(buffer, format="PNG")
    return buffer.getvalue()


# (id, how the folder is broken, regex the message must match): what Import Views does need.
IMPORT_BAD_FOLDERS = [
    ("photo-missing", lambda f: (f / "images" / "0001.png").unlink(),
     r"views\[1\]\.image: file 'images/0001.png' does not exist"),
    ("photo-wrong-size", lambda f: _replace_photo("0000.png", _small_png())(f),
     r"0000.png: views\[0\]\.image: image must be 16x12 pixels"),
    ("photo-not-an-image", _replace_photo("0002.png", b"holiday notes"), r"0002.png: cannot read the views\[2\]\.image"),
    ("camera-without-K", lambda f: _edit_views_json(f, lambda d: d["views"][0].pop("K")),
     r"views.json: views\[0\]\.K: must be 3x3 numbers"),
    ("camera-nan-pose", lambda f: _edit_views_json(f, lambda d: d["views"][2]["world_from_camera"][0].__setitem__(
        3, float("nan"))), r"views\[2\]\.world_from_camera: contains NaN"),
    ("no-views", lambda f: _edit_views_json(f, lambda d: d.__setitem__("views", [])),
     r"views.json: views: must be a non-empty list"),
    ("views-json-not-json", lambda f: (f / "views.json").write_text("{"), r"views.json: invalid JSON at line 1"),
]


@pytest.mark.parametrize("row_id, break_folder, pattern", IMPORT_BAD_FOLDERS, ids=[r[0] for r in IMPORT_BAD_FOLDERS])
def test_import_views_refuses_a_bad_folder_and_changes_nothing(scene, photo_views, row_id, break_folder, pattern):
    """One line naming the file and field; bpy.data and the folder exactly as before."""
    folder, _ = photo_views
    bpy.ops.mesh.primitive_cube_add()
    _add_camera(scene, "Existing", (0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    break_folder(folder)
    bpy.context.view_layer.update()  # world matrices settled before the digest
    before, files = digest(), file_hashes(folder)
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.hifi3d.import_views(directory=str(folder))
    message = str(refused.value).strip()
    assert re.search(pattern, message) and "Traceback" not in message and len(message.splitlines()) == 1, message
    assert digest() == before
    assert file_hashes(folder) == files


def test_import_views_of_different_sizes_keeps_the_field_of_view(scene, convert, tmp_path):
    from hifi3d.core.io import write_views_folder
    from hifi3d.core.types import Camera, View

    big = Camera([[70.0, 0, 32.5], [0, 70.0, 23.0], [0, 0, 1]], np.eye(4), 64, 48)
    small = big.scaled(0.5)
    views = [View(name, cam, depth=np.ones((cam.height, cam.width), np.float32))
             for name, cam in (("big", big), ("small", small))]
    write_views_folder(tmp_path, ViewSet(views))
    assert bpy.ops.hifi3d.import_views(directory=str(tmp_path)) == {'FINISHED'}
    assert (scene.render.resolution_x, scene.render.resolution_y) == (64, 48)
    for name in ("big", "small"):  # the scene renders both at 64 x 48, so both become the big camera
        assert np.allclose(convert.camera_to_core(bpy.data.objects[name], scene).K, big.K, atol=1e-4)


def test_cancelled_render_leaves_the_scene_as_it_was(box_scene, hifi3d_addon):
    render = importlib.import_module(f"{hifi3d_addon.__name__}.addon.render")
    errors = importlib.import_module(f"{hifi3d_addon.__name__}.core.errors")
    before = _settings_snapshot(box_scene)
    messages = []

    def progress(fraction, message):
        messages.append(message)
        if len(messages) == 2:  # after the first camera
            raise errors.Cancelled(message)

    cameras = render.scene_cameras(box_scene, bpy.context.view_layer)
    with pytest.raises(errors.Cancelled, match="Oblique"):
        render.render_viewset(box_scene, bpy.context.view_layer, cameras, photos=False, progress=progress)
    assert messages == ["rendering 'Nadir'", "rendering 'Oblique'"]
    assert _settings_snapshot(box_scene) == before
