"""The PyTorch installer against a local wheel folder (a tiny dummy torch wheel; nothing downloads).

A fresh bpy process runs without site-packages' own torch (its sys.path is a copy of site-packages
without torch), so it starts where a user starts: PyTorch missing, torch operators disabled.
"""
import json
import os
import pathlib
import subprocess
import sys
import sysconfig
import textwrap

from dummy_wheels import make_wheel

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
DUMMY_VERSION = "2.13.0"

_CHILD = textwrap.dedent(r'''
    import importlib.util, json, os, sys
    site_copy, tools, wheels, empty = sys.argv[1:5]
    sys.path.append(site_copy)
    sys.path.insert(0, tools)
    import blender_dev
    import bpy

    out = {"torch_before": importlib.util.find_spec("torch") is not None}
    mod, name, disable = blender_dev.enable_extension("hifi3d_dev")
    prefs_mod = sys.modules[name + ".addon.preferences"]

    class HIFI3D_TEST_OT_needs_torch(bpy.types.Operator):
        bl_idname = "hifi3d_test.needs_torch"
        bl_label = "Needs Torch"
        @classmethod
        def poll(cls, context):
            return prefs_mod.poll_requires_torch(cls)
        def execute(self, context):
            return {'FINISHED'}
    bpy.utils.register_class(HIFI3D_TEST_OT_needs_torch)

    def call(op, **kw):
        try:
            return sorted(op(**kw))
        except RuntimeError as err:
            return str(err)

    out["available_before"] = prefs_mod.torch_available()
    out["poll_before"] = call(bpy.ops.hifi3d_test.needs_torch)
    out["offline_index"] = call(bpy.ops.hifi3d.install_dependencies)
    out["no_wheel"] = call(bpy.ops.hifi3d.install_dependencies, wheel_source=empty)
    out["install"] = call(bpy.ops.hifi3d.install_dependencies, wheel_source=wheels)
    out["log"] = list(prefs_mod._installer.lines)
    out["target"] = prefs_mod.user_site_packages()
    out["target_on_path"] = out["target"] in sys.path
    out["target_listing"] = sorted(os.listdir(out["target"]))
    out["available_after"] = prefs_mod.torch_available()
    out["version_after"] = prefs_mod.torch_version()
    out["poll_after"] = call(bpy.ops.hifi3d_test.needs_torch)
    import torch
    out["imported"] = [torch.__version__, torch.__file__.startswith(out["target"])]
    out["cuda_command"] = prefs_mod.pip_command("T", "CUDA", "", "c.txt")
    # The UI path: a worker thread runs the command, a timer callback (called by hand here: timers
    # never fire in the bpy module) streams its output and finishes on the main thread.
    import time
    prefs_mod._installer.start([sys.executable, "-c", "print('streamed line')"], dict(os.environ))
    while prefs_mod._poll_installer() is not None:
        time.sleep(0.05)
    out["ui_log"] = list(prefs_mod._installer.lines)
    bpy.utils.unregister_class(HIFI3D_TEST_OT_needs_torch)
    disable()
    print("RESULT " + json.dumps(out))
''')


def site_packages_without_torch(folder: pathlib.Path) -> pathlib.Path:
    """Links to everything in this venv's site-packages except torch and its metadata."""
    site = pathlib.Path(sysconfig.get_paths()["purelib"])
    folder.mkdir()
    for entry in site.iterdir():
        if not entry.name.lower().startswith("torch") and entry.suffix != ".pth":
            (folder / entry.name).symlink_to(entry)
    return folder


def test_installs_from_a_local_wheel_folder_and_poll_turns_true(tmp_path):
    (tmp_path / "wheels").mkdir()
    (tmp_path / "empty").mkdir()
    make_wheel(tmp_path / "wheels", "torch", DUMMY_VERSION,
               files={"torch/__init__.py": f'__version__ = "{DUMMY_VERSION}"\nHIFI3D_DUMMY = True\n'})
    site = site_packages_without_torch(tmp_path / "site")
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "PYTHON"))}
    env.update(BLENDER_USER_RESOURCES=str(tmp_path / "user"), PIP_CONFIG_FILE=os.devnull, PIP_NO_INDEX="1")
    proc = subprocess.run([sys.executable, "-S", str(script), str(site), str(REPO_ROOT / "tools"),
                           str(tmp_path / "wheels"), str(tmp_path / "empty")],
                          env=env, capture_output=True, text=True, timeout=240)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])

    assert not out["torch_before"] and not out["available_before"]
    assert "PyTorch is not installed: open Preferences > Add-ons > HiFi 3D and click Install Dependencies" \
        in out["poll_before"]
    # bpy runs with online access off: the default (index) install says how to proceed.
    assert out["offline_index"].startswith("Error: Online access is disabled: allow it in Preferences > System > "
                                           "Network, or set Wheel Source to a local folder")
    assert out["no_wheel"].startswith("Error: Installing PyTorch failed (pip exit code 1): ")
    assert "No matching distribution found for torch" in out["no_wheel"] and "local folder" in out["no_wheel"]

    assert out["install"] == ["FINISHED"], out["log"][-10:]
    assert any(f"Successfully installed torch-{DUMMY_VERSION}" in line for line in out["log"])
    command = out["log"][0]
    assert "--target " + out["target"] in command and "--constraint" in command and "--no-index" in command
    assert out["target"].endswith(os.path.join("hifi3d_dev", "hifi3d", "site-packages"))
    assert "torch" in out["target_listing"] and not any(n.startswith("numpy") for n in out["target_listing"])
    assert out["target_on_path"] and out["available_after"] and out["version_after"] == DUMMY_VERSION
    assert out["poll_after"] == ["FINISHED"]  # no restart needed
    assert out["imported"] == [DUMMY_VERSION, True]
    assert "https://download.pytorch.org/whl/cu126" in out["cuda_command"]
    assert "streamed line" in out["ui_log"] and out["ui_log"][-1].startswith(f"PyTorch {DUMMY_VERSION} installed into ")
