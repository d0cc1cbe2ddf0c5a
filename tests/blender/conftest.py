"""Fixtures shared by the Blender tests (the extension fixtures live in tests/conftest.py)."""
import importlib
import sys
import tempfile

import pytest

ADDON = "bl_ext.hifi3d_test.hifi3d"


@pytest.fixture
def private_tmp(tmp_path, monkeypatch):
    """A temporary-files folder of this test alone, so leftovers are seen (and others' are not)."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


@pytest.fixture
def core_settings(hifi3d_addon, monkeypatch):
    """The FusionSettings each run hands to the core; the run stops there, as a cancel would."""
    fusion = importlib.import_module(f"{ADDON}.core.fusion")
    cancelled = sys.modules[f"{ADDON}.core.errors"].Cancelled
    seen = []

    def fuse(viewset, settings, progress=None):
        seen.append(settings)
        raise cancelled("stopped by the test")

    monkeypatch.setattr(fusion, "fuse", fuse)
    return seen


@pytest.fixture(scope="module")
def views_folder(tmp_path_factory):
    """A views folder of a box on the ground (8 views of 48x36, noisy depth) for the fusion tests."""
    from hifi3d.core.io import write_views_folder
    from hifi3d.core.synth.primitive_views import box_on_ground

    folder = tmp_path_factory.mktemp("box_views")
    write_views_folder(folder, box_on_ground(8, 48, 36, depth_noise=0.005, seed=4))
    return folder
