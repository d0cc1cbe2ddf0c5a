"""Test set-up shared by core and Blender tests.

bpy is imported first, before anything can import pymeshlab (pymeshlab bundles an older Embree;
the other order fails with ``undefined symbol: rtcGetSceneTraversable``). Blender's user folders
point into a temporary directory so tests never touch a developer's configuration.
"""
import os
import pathlib
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="hifi3d-blender-user-"))

import bpy  # noqa: E402  (must precede pymeshlab)
import addon_utils  # noqa: E402
import pytest  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
ADDON_MODULE = "bl_ext.hifi3d_test.hifi3d"


@pytest.fixture(scope="session")
def hifi3d_addon():
    """The extension enabled from this source tree under its real ``bl_ext.*`` name."""
    src_parent = pathlib.Path(tempfile.mkdtemp(prefix="hifi3d-src-"))
    (src_parent / "hifi3d").symlink_to(REPO_ROOT)
    repos = bpy.context.preferences.extensions.repos
    repo = repos.new(name="HiFi3D Test", module="hifi3d_test", custom_directory=str(src_parent), source='USER')
    mod = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=None)
    assert mod is not None, "the extension failed to enable"
    yield mod
    addon_utils.disable(ADDON_MODULE, default_set=True)
    repos.remove(repo)


@pytest.fixture
def scene(hifi3d_addon):
    """An empty scene with the extension enabled."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(1234)
