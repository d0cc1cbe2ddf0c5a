"""Preferences helpers other operators rely on: the device, torch status and the poll message."""
import sys

import bpy
import pytest

ADDON = "bl_ext.hifi3d_test.hifi3d"


@pytest.fixture
def prefs_module(scene):
    return sys.modules[f"{ADDON}.addon.preferences"]


def test_compute_device_follows_the_preference(prefs_module):
    prefs = prefs_module.get_preferences(bpy.context)
    assert prefs == bpy.context.preferences.addons[ADDON].preferences
    assert prefs_module.compute_device(bpy.context) == "cpu"
    prefs.device = 'CUDA'
    try:
        assert prefs_module.compute_device(bpy.context) == "cuda"
    finally:
        prefs.device = 'CPU'


def test_user_site_packages_is_inside_the_extension_user_folder(prefs_module):
    folder = prefs_module.user_site_packages()
    assert folder == bpy.utils.extension_path_user(ADDON, path="site-packages")


def test_poll_requires_torch_explains_what_to_do(prefs_module, monkeypatch):
    class Probe(bpy.types.Operator):
        bl_idname = "hifi3d_test.poll_probe"
        bl_label = "Poll Probe"

        @classmethod
        def poll(cls, context):
            return prefs_module.poll_requires_torch(cls)

        def execute(self, context):
            return {'FINISHED'}

    bpy.utils.register_class(Probe)
    try:
        assert prefs_module.torch_available()  # the test venv has torch
        assert bpy.ops.hifi3d_test.poll_probe() == {'FINISHED'}
        monkeypatch.setitem(prefs_module._torch_status, "found", False)
        with pytest.raises(RuntimeError, match="PyTorch is not installed: open Preferences > Add-ons > HiFi 3D "
                                               "and click Install Dependencies"):
            bpy.ops.hifi3d_test.poll_probe()
    finally:
        bpy.utils.unregister_class(Probe)
