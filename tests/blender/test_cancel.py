"""Cancelling every JobOperator at several points of its compute leaves the scene exactly as before.

The job's Progress (addon.jobs.Progress, used by both the synchronous and the threaded path) is
replaced by one whose ``cancelled()`` turns true at the k-th progress call of the whole pipeline
(sub-ranges share it). Each operator first runs once uncancelled to count its progress calls; then
it is cancelled at the first, the third and the last of them, and each time bpy.data, the input
files and the temporary folders must be exactly as before.
"""
import functools
import importlib
import sys

import bpy
import pytest

from hifi3d.core.completion.pipeline import WEIGHTS as KAPLAN_WEIGHTS

import tiny_inputs  # noqa: E402  (tests/blender, on sys.path via conftest)
from scene_digest import digest, file_hashes

ADDON = "bl_ext.hifi3d_test.hifi3d"


class Counter:
    """Counts progress calls; from call ``k`` on, reports that the user cancelled."""

    def __init__(self):
        self.k, self.calls, self.messages = None, 0, []

    def reset(self, k=None):
        self.k, self.calls, self.messages = k, 0, []

    def cancelled(self) -> bool:
        self.calls += 1
        return self.k is not None and self.calls >= self.k


@pytest.fixture
def counter(hifi3d_addon, monkeypatch):
    jobs = sys.modules[f"{ADDON}.addon.jobs"]
    count = Counter()

    class CancellingProgress(jobs.Progress):
        def __init__(self, callback=None, cancelled=None, start=0.0, end=1.0):
            def record(fraction, message):
                count.messages.append(message)
                if callback is not None:
                    callback(fraction, message)
            super().__init__(record, count.cancelled, start, end)

    monkeypatch.setattr(jobs, "Progress", CancellingProgress)
    return count


@pytest.fixture
def quick_fusion(hifi3d_addon, monkeypatch):
    """Fusion without output smoothing or FEM refinement: the same stages up to the first solve and
    extraction at a fraction of the time (these tests are about cancelling, not about the mesh)."""
    fusion = importlib.import_module(f"{ADDON}.core.fusion")  # imported lazily by the operator
    monkeypatch.setattr(fusion, "FusionSettings",
                        functools.partial(fusion.FusionSettings, smoothing_steps=0, fem_refinements=0))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("cancel_inputs")
    tiny_inputs.write_views(root)
    return root


def _link(obj):
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def _quad_with_uvs():
    me = bpy.data.meshes.new("Quad")
    me.from_pydata(tiny_inputs.QUAD.tolist(), [], [(0, 1, 2, 3)])
    me.uv_layers.new(name="UVMap").uv.foreach_set("vector", tiny_inputs.QUAD_UV)
    _link(bpy.data.objects.new("Quad", me))


def _scan():
    me = bpy.data.meshes.new("Scan")
    me.from_pydata(tiny_inputs.scan_points().tolist(), [], [])
    _link(bpy.data.objects.new("Scan", me))


def _box_scene():
    """Two cameras over a cube at a tiny render size (the scene source renders them first)."""
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 24, 18, 100
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5))
    bpy.ops.mesh.primitive_plane_add(size=6.0)
    for name, x in (("A", -0.6), ("B", 0.6)):
        cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
        cam.location, cam.rotation_euler = (x, -3.0, 2.5), (0.95, 0.0, 0.0)
        bpy.context.scene.collection.objects.link(cam)


FAST_FUSE = dict(discretisation='grid', resolution=1000, iterations=10)
# (id, RNA name, scene set-up, call with the input folders)
JOBS = [
    ("import_views", "HIFI3D_OT_import_views", lambda: None,
     lambda f: bpy.ops.hifi3d.import_views(directory=str(f / "box"))),
    ("add_procedural_city", "HIFI3D_OT_add_procedural_city", lambda: None,
     lambda f: bpy.ops.hifi3d.add_procedural_city(size='SMALL', n_views=2, width=32, height=24)),
    ("fuse_depth-folder-grid", "HIFI3D_OT_fuse_depth", lambda: None,
     lambda f: bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(f / "box"), **FAST_FUSE)),
    ("fuse_depth-folder-fem", "HIFI3D_OT_fuse_depth", lambda: None,
     lambda f: bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(f / "box"), discretisation='fem',
                                         resolution=1000, iterations=5)),
    ("fuse_depth-scene", "HIFI3D_OT_fuse_depth", _box_scene,
     lambda f: bpy.ops.hifi3d.fuse_depth(source='SCENE', **FAST_FUSE)),
    ("complete_point_cloud", "HIFI3D_OT_complete_point_cloud", _scan,
     lambda f: bpy.ops.hifi3d.complete_point_cloud()),
    ("bake_texture-folder", "HIFI3D_OT_bake_texture", _quad_with_uvs,
     lambda f: bpy.ops.hifi3d.bake_texture(source='FOLDER', folder=str(f / "quad"), size='1024', method='blend')),
]


def _fresh(setup):
    bpy.ops.wm.read_homefile(use_empty=True)
    setup()
    bpy.context.view_layer.update()


@pytest.mark.parametrize("job_id, rna, setup, call", JOBS, ids=[j[0] for j in JOBS])
def test_cancel_at_first_third_and_last_progress_call_changes_nothing(counter, quick_fusion, private_tmp, folders,
                                                                      capfd, job_id, rna, setup, call):
    if not hasattr(bpy.types, rna):
        pytest.skip(f"{rna} is not registered yet")
    if rna == "HIFI3D_OT_complete_point_cloud" and not KAPLAN_WEIGHTS.with_suffix(".json").exists():
        pytest.skip("the KAPLAN weights and their card are not in core/completion/weights yet")
    files = file_hashes(folders)

    _fresh(setup)
    counter.reset()
    assert call(folders) == {'FINISHED'}, "the uncancelled run must succeed"
    total = counter.calls
    assert total >= 2, f"{job_id} reports progress only {total} times"

    _fresh(setup)
    before = digest()
    for k in sorted({1, min(3, total), total}):
        counter.reset(k)
        capfd.readouterr()
        assert call(folders) == {'CANCELLED'}, f"not cancelled at progress call {k} of {total}"
        out = capfd.readouterr().out
        assert "cancelled; nothing was changed" in out, f"k={k}: {out}"
        assert counter.calls == k, f"the job went on after the cancel at call {k} ({counter.calls} calls)"
        assert digest() == before, f"cancelled at call {k}/{total} ({counter.messages[-1:]}) changed bpy.data"
    assert file_hashes(folders) == files, "an input file changed"
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"
