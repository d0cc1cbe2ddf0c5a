"""One small run of every job operator, for the tests that cancel or interrupt them (sync and modal).

Each case is (id, operator name in ``bpy.ops.hifi3d``, scene set-up, keyword arguments); set-up and
arguments take the folder of tiny inputs (``tiny_inputs.write_views``).
"""
import functools
import importlib

import bpy
import pytest

import tiny_inputs  # noqa: E402  (tests/blender, on sys.path via conftest)

ADDON = "bl_ext.hifi3d_test.hifi3d"
FAST_FUSE = dict(discretisation='grid', resolution=1000, iterations=10)
BAKE = dict(source='FOLDER', size='1024', method='blend')


@pytest.fixture
def quick_fusion(hifi3d_addon, monkeypatch):
    """Fusion without output smoothing or FEM refinement: the same stages up to the first solve and
    extraction at a fraction of the time (these tests are about the job, not about the mesh)."""
    fusion = importlib.import_module(f"{ADDON}.core.fusion")  # imported lazily by the operator
    monkeypatch.setattr(fusion, "FusionSettings",
                        functools.partial(fusion.FusionSettings, smoothing_steps=0, fem_refinements=0))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("job_inputs")
    tiny_inputs.write_views(root)
    return root


def _link(obj):
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def _nothing(folders):
    pass


def _quad_with_uvs(folders):
    """The quad to bake onto; the scene's texture settings match the call (Bake's invoke reads them)."""
    me = bpy.data.meshes.new("Quad")
    me.from_pydata(tiny_inputs.QUAD.tolist(), [], [(0, 1, 2, 3)])
    me.uv_layers.new(name="UVMap").uv.foreach_set("vector", tiny_inputs.QUAD_UV)
    _link(bpy.data.objects.new("Quad", me))
    for name, value in _bake_arguments(folders).items():
        setattr(bpy.context.scene.hifi3d.texture, name, value)


def _bake_arguments(folders):
    return dict(folder=str(folders / "quad"), **BAKE)


def _scan(folders):
    me = bpy.data.meshes.new("Scan")
    me.from_pydata(tiny_inputs.scan_points().tolist(), [], [])
    _link(bpy.data.objects.new("Scan", me))


def box_scene(folders):
    """Two cameras over a cube at a tiny render size (the scene source renders them first)."""
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 24, 18, 100
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5))
    bpy.ops.mesh.primitive_plane_add(size=6.0)
    for name, x in (("A", -0.6), ("B", 0.6)):
        cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
        cam.location, cam.rotation_euler = (x, -3.0, 2.5), (0.95, 0.0, 0.0)
        bpy.context.scene.collection.objects.link(cam)


JOBS = [
    ("import_views", "import_views", _nothing, lambda f: dict(directory=str(f / "box"))),
    ("add_procedural_city", "add_procedural_city", _nothing, lambda f: dict(size='SMALL', n_views=2, width=32,
                                                                              height=24)),
    ("fuse_depth-folder-grid", "fuse_depth", _nothing, lambda f: dict(source='FOLDER', folder=str(f / "box"),
                                                                      **FAST_FUSE)),
    ("fuse_depth-folder-fem", "fuse_depth", _nothing, lambda f: dict(source='FOLDER', folder=str(f / "box"),
                                                                     discretisation='fem', resolution=1000,
                                                                     iterations=5)),
    ("fuse_depth-scene", "fuse_depth", box_scene, lambda f: dict(source='SCENE', **FAST_FUSE)),
    ("complete_point_cloud", "complete_point_cloud", _scan, lambda f: {}),
    ("bake_texture-folder", "bake_texture", _quad_with_uvs, _bake_arguments),
    ("run_pipeline", "run_pipeline", box_scene, lambda f: dict(discretisation='grid', resolution=1000,
                                                                complete=False, texture=False)),
]
IDS = [job[0] for job in JOBS]


def fresh(setup, folders):
    """An empty scene with the case's set-up."""
    bpy.ops.wm.read_homefile(use_empty=True)
    setup(folders)
    bpy.context.view_layer.update()


def skip_unless_ready(name):
    """Skip a case whose operator or learned weights are not there yet."""
    from hifi3d.core.completion.pipeline import WEIGHTS as KAPLAN_WEIGHTS

    rna = f"HIFI3D_OT_{name}"
    if not hasattr(bpy.types, rna):
        pytest.skip(f"{rna} is not registered yet")
    if name == "complete_point_cloud" and not KAPLAN_WEIGHTS.with_suffix(".json").exists():
        pytest.skip("the KAPLAN weights and their card are not in core/completion/weights yet")
