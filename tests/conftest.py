"""Test set-up shared by core and Blender tests.

bpy is imported first, before anything can import pymeshlab (pymeshlab bundles an older Embree;
the other order fails with ``undefined symbol: rtcGetSceneTraversable``). Blender's user folders
point into a temporary directory so tests never touch a developer's configuration.
"""
import pathlib
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tools"))
sys.path.insert(0, str(REPO_ROOT / "tests" / "blender"))  # shared test helpers (dummy_wheels)

import blender_dev  # noqa: E402

blender_dev.isolate_user_resources()

import bpy  # noqa: E402,F401  (must precede pymeshlab)
import pytest  # noqa: E402

ADDON_MODULE = "bl_ext.hifi3d_test.hifi3d"


@pytest.fixture(scope="session")
def hifi3d_addon():
    """The extension enabled from this source tree under its real ``bl_ext.*`` name."""
    mod, name, disable = blender_dev.enable_extension("hifi3d_test")
    assert name == ADDON_MODULE
    yield mod
    disable()


@pytest.fixture
def scene(hifi3d_addon):
    """An empty scene with the extension enabled."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(1234)
