"""addon/jobs.py JobOperator: failures or cancels (Esc, Ctrl-C) in gather, compute or apply leave bpy.data exactly
as it was."""
import sys
import threading

import bpy
import numpy as np
import pytest

from scene_digest import digest

ADDON = "bl_ext.hifi3d_test.hifi3d"


def addon_module(name):
    """A module of the enabled extension. Its jobs.py catches the exceptions of *its* core, which are
    other classes than those of the editable ``hifi3d`` install."""
    return sys.modules[f"{ADDON}.{name}"]


@pytest.fixture(scope="module")
def probe(hifi3d_addon):
    """A JobOperator whose ``mode`` picks where it fails."""
    jobs, errors = addon_module("addon.jobs"), addon_module("core.errors")

    class HIFI3D_TEST_OT_job_probe(jobs.JobOperator, bpy.types.Operator):
        bl_idname = "hifi3d_test.job_probe"
        bl_label = "Job Probe"
        bl_options = {'REGISTER', 'UNDO'}
        job_label = "Job Probe"
        mode: bpy.props.EnumProperty(items=[(m, m, "") for m in (
            'OK', 'GATHER_INPUT', 'GATHER_INTERRUPT', 'GATHER_CRASH', 'GATHER_NO_MODULE', 'NO_TORCH', 'CANCEL', 'INTERRUPT', 'INPUT', 'CRASH', 'APPLY_CRASH',
            'APPLY_INPUT', 'APPLY_INTERRUPT')])

        def gather(self, context):
            if self.mode == 'GATHER_INPUT':
                raise errors.InputError("object 'Probe' has no field 'depth'; add it and try again")
            if self.mode == 'GATHER_INTERRUPT':
                raise KeyboardInterrupt
            if self.mode == 'GATHER_CRASH':
                raise ValueError("unexpected state while reading the scene")
            if self.mode == 'GATHER_NO_MODULE':
                import hifi3d_no_such_bundled_module  # noqa: F401  (a wheel missing from the zip)
            return {"mode": self.mode, "n": 5}

        @staticmethod
        def compute(inputs, progress):
            progress(0.1, "start")
            mode = inputs["mode"]
            if mode == 'CANCEL':
                raise errors.Cancelled("stopped by the user")
            if mode == 'INTERRUPT':
                raise KeyboardInterrupt  # Ctrl-C in the console during the computation
            if mode == 'NO_TORCH':
                raise ModuleNotFoundError("No module named 'torch'", name="torch")
            if mode == 'INPUT':
                raise errors.InputError("views folder '/nowhere' has no views.json; pick another folder")
            if mode == 'CRASH':
                raise ZeroDivisionError("division by zero in the solver")
            progress(1.0, "done")
            return np.arange(inputs["n"] * 3, dtype=np.float32).reshape(-1, 3)

        def apply(self, context, result):
            collection = bpy.data.collections.new("Probe Collection")
            context.scene.collection.children.link(collection)
            mesh = bpy.data.meshes.new("Probe Mesh")
            mesh.from_pydata(result.tolist(), [], [])
            obj = bpy.data.objects.new("Probe Object", mesh)
            collection.objects.link(obj)
            context.scene.collection.objects.link(bpy.data.objects.new("Probe Empty", None))
            mesh.materials.append(bpy.data.materials.new("Probe Material"))
            bpy.data.images.new("Probe Image", 4, 4)
            bpy.data.pointclouds.new("Probe Points")
            cam = bpy.data.objects.new("Probe Camera", bpy.data.cameras.new("Probe Camera"))
            collection.objects.link(cam)
            collection.objects.link(bpy.data.objects.new("Probe Sun", bpy.data.lights.new("Probe Sun", 'SUN')))
            context.scene.world = bpy.data.worlds.new("Probe Sky")
            if self.mode == 'APPLY_CRASH':
                raise KeyError("attribute 'missing' in apply")
            if self.mode == 'APPLY_INPUT':
                raise errors.InputError("mesh 'Probe Mesh' has no UV map 'hifi3d_uv'; unwrap it first")
            if self.mode == 'APPLY_INTERRUPT':
                raise KeyboardInterrupt
            return f"Probe added {len(mesh.vertices)} points"

    bpy.utils.register_class(HIFI3D_TEST_OT_job_probe)
    yield bpy.ops.hifi3d_test.job_probe
    bpy.utils.unregister_class(HIFI3D_TEST_OT_job_probe)


@pytest.fixture
def populated(scene):
    """A scene with some pre-existing user data that must survive untouched."""
    bpy.ops.mesh.primitive_cube_add()
    bpy.data.materials.new("User Material")
    bpy.data.images.new("User Image", 2, 2)
    bpy.context.scene.collection.children.link(bpy.data.collections.new("User Collection"))
    return scene


def test_success_applies_the_result(probe, populated, capfd):
    before = digest()
    assert probe(mode='OK') == {'FINISHED'}
    after = digest()
    assert "Probe added 5 points" in capfd.readouterr().out
    assert set(after["objects"]) - set(before["objects"]) == {("Probe Object", 'MESH'), ("Probe Empty", 'EMPTY'),
                                                              ("Probe Camera", 'CAMERA'), ("Probe Sun", 'LIGHT')}
    assert set(after["scene"]["children"]) - set(before["scene"]["children"]) == {"Probe Collection"}
    mesh = bpy.data.objects["Probe Object"].data
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co, np.arange(15, dtype=np.float32))
    assert mesh.materials[0].name == "Probe Material"


@pytest.mark.parametrize("mode, message", [
    ('GATHER_INPUT', r"^Error: object 'Probe' has no field 'depth'; add it and try again"),
    ('INPUT', r"^Error: views folder '/nowhere' has no views.json; pick another folder"),
    ('CRASH', r"^Error: Job Probe failed: ZeroDivisionError: division by zero in the solver \(details in the console\)"),
    ('APPLY_CRASH', r"^Error: Job Probe failed: KeyError: .attribute 'missing' in apply. \(details in the console\)"),
    ('APPLY_INPUT', r"^Error: mesh 'Probe Mesh' has no UV map 'hifi3d_uv'; unwrap it first"),
    ('GATHER_CRASH', r"^Error: Job Probe failed: ValueError: unexpected state while reading the scene \(details in"),
    ('GATHER_NO_MODULE', r"^Error: Job Probe needs the Python module 'hifi3d_no_such_bundled_module', which this "
                         r"Blender lacks; reinstall the HiFi 3D zip built for your platform"),
    ('NO_TORCH', r"^Error: Job Probe needs the Python module 'torch', which this Blender lacks; install it with "
                 r"Install Dependencies"),
])
def test_errors_report_clearly_and_leave_data_untouched(probe, populated, mode, message):
    before = digest()
    with pytest.raises(RuntimeError, match=message):
        probe(mode=mode)
    assert digest() == before


@pytest.mark.parametrize("mode", ['CANCEL', 'INTERRUPT', 'GATHER_INTERRUPT', 'APPLY_INTERRUPT'])
def test_cancel_and_ctrl_c_warn_and_leave_data_untouched(probe, populated, capfd, mode):
    before = digest()
    assert probe(mode=mode) == {'CANCELLED'}
    assert "Job Probe cancelled; nothing was changed" in capfd.readouterr().out
    assert digest() == before


def test_worker_turns_a_cancel_request_into_cancelled(hifi3d_addon):
    """The threaded path: the cancel event makes the next progress call raise inside the worker."""
    jobs, errors = addon_module("addon.jobs"), addon_module("core.errors")
    calls = []

    def compute(inputs, progress):
        progress(0.25, "first chunk")
        calls.append("first")
        inputs.wait(5)
        progress(0.5, "second chunk")
        calls.append("second")

    go = threading.Event()
    state = jobs.JobState("Probe")
    worker = jobs._Worker(compute, go, state)
    worker.start()
    while not calls:
        worker.join(0.01)
    worker.cancel_event.set()
    go.set()
    worker.join(5)
    assert not worker.is_alive() and calls == ["first"]
    assert isinstance(worker.error, errors.Cancelled) and worker.result is None
    assert state.fraction == 0.25 and state.message == "first chunk"
