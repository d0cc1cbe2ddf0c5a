"""Fuse Depth Maps in tiles: Tiles and Workers reach the core; a tiled run in Blender, in-process and on
a local Dask cluster (whose workers import the extension under Blender's bl_ext name)."""
import importlib
import sys

import bpy
import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # the test machine's cores are shared; threads only add contention here


ADDON = "bl_ext.hifi3d_test.hifi3d"
FAST = dict(discretisation='grid', resolution=3000, iterations=60)


@pytest.fixture
def tile_calls(hifi3d_addon, monkeypatch):
    """The (tiles, runner, discretisation) each run hands to the core; the run stops there, as a cancel would."""
    tile_job = importlib.import_module(f"{ADDON}.core.fusion.tile_job")
    cancelled = sys.modules[f"{ADDON}.core.errors"].Cancelled
    seen = []

    def fuse_tiles(viewset, source, settings, tiles, overlap, runner, progress):
        seen.append((tiles, type(runner).__name__, settings.discretisation))
        raise cancelled("stopped by the test")

    monkeypatch.setattr(tile_job, "fuse_tiles", fuse_tiles)
    return seen


def test_tiles_and_workers_reach_the_core(scene, views_folder, tile_calls):
    assert scene.hifi3d.fusion.tiles == 'AUTO' and scene.hifi3d.fusion.workers == 0
    for keywords in ({}, dict(tiles='OFF'), dict(tiles='GRID', tiles_x=3, tiles_y=2)):
        assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), **keywords) == {'CANCELLED'}
    # Auto (the default) is decided by the core, a split asked for included (tiles share the grid's lattice).
    assert tile_calls == [("auto", "InProcess", "auto"), ("1x1", "InProcess", "auto"), ("3x2", "InProcess", "auto")]


def _mesh_of(obj):
    me = obj.data
    vertices = np.zeros(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", vertices)
    faces = np.zeros(len(me.polygons) * 3, np.int64)
    me.polygons.foreach_get("vertices", faces)
    labels = np.zeros(len(me.polygons), np.int32)
    me.attributes["hifi3d_class"].data.foreach_get("value", labels)
    return vertices.reshape(-1, 3), faces.reshape(-1, 3), labels


def test_tiled_fusion_in_process_and_on_two_workers_make_the_same_watertight_object(scene, views_folder):
    from hifi3d.core import SemanticMesh

    meshes = []
    for workers in (0, 2):
        before = set(bpy.data.objects.keys())
        assert bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=str(views_folder), tiles='GRID', tiles_x=2,
                                         tiles_y=2, workers=workers, **FAST) == {'FINISHED'}
        (name,) = set(bpy.data.objects.keys()) - before
        meshes.append(_mesh_of(bpy.data.objects[name]))
    (v0, f0, l0), (v1, f1, l1) = meshes
    assert SemanticMesh(v0, f0, face_labels=l0).is_watertight() and {1, 2, 3} <= set(np.unique(l0).tolist())
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1) and np.array_equal(l0, l1)
