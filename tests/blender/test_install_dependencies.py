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
    site_copy, tools, wheels, empty, missing = sys.argv[1:6]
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

    def leftovers(before=set(os.listdir(os.environ["TMPDIR"]))):  # Blender's own temp folders are there already
        """Files an attempt left in the temp folder or the extension's user folder."""
        user = os.path.dirname(prefs_mod.user_site_packages())
        kept = set(os.listdir(user)) - {"site-packages"} if os.path.isdir(user) else set()
        return sorted(set(os.listdir(os.environ["TMPDIR"])) - before) + sorted(kept)

    def attempt(name, **kw):
        out[name] = call(bpy.ops.hifi3d.install_dependencies, **kw)
        out[name + "_leftovers"] = leftovers()

    out["available_before"] = prefs_mod.torch_available()
    out["poll_before"] = call(bpy.ops.hifi3d_test.needs_torch)
    attempt("offline_index")
    attempt("missing_folder", wheel_source=missing)
    attempt("no_wheel", wheel_source=empty)
    attempt("install", wheel_source=wheels)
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
    # A pip run killed half-way still removes its constraints file.
    stray = os.path.join(os.environ["TMPDIR"], "constraints.txt")
    open(stray, "w").close()
    prefs_mod._installer.start([sys.executable, "-c", "import os; os.kill(os.getpid(), 9)"], dict(os.environ),
                               remove_after=stray)
    prefs_mod._installer.thread.join()
    out["killed"] = [prefs_mod._installer.returncode, leftovers()]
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
    for name in ("wheels", "empty", "tmp"):
        (tmp_path / name).mkdir()
    make_wheel(tmp_path / "wheels", "torch", DUMMY_VERSION,
               files={"torch/__init__.py": f'__version__ = "{DUMMY_VERSION}"\nHIFI3D_DUMMY = True\n'})
    site = site_packages_without_torch(tmp_path / "site")
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "PYTHON"))}
    env.update(BLENDER_USER_RESOURCES=str(tmp_path / "user"), PIP_CONFIG_FILE=os.devnull, PIP_NO_INDEX="1",
               TMPDIR=str(tmp_path / "tmp"))
    proc = subprocess.run([sys.executable, "-S", str(script), str(site), str(REPO_ROOT / "tools"),
                           str(tmp_path / "wheels"), str(tmp_path / "empty"), str(tmp_path / "missing")],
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
    assert out["missing_folder"].startswith(f"Error: Wheel Source folder '{tmp_path / 'missing'}' does not exist; ")
    assert out["no_wheel"].startswith(f"Error: Installing PyTorch from folder '{tmp_path / 'empty'}' failed "
                                      "(pip exit code 1): No matching distribution found for torch>=2.4; the folder "
                                      "must hold the torch wheel and the wheels it requires")
    # No attempt (refused, failed, succeeded, killed) leaves a file behind.
    assert [out[name + "_leftovers"] for name in ("offline_index", "missing_folder", "no_wheel", "install")] \
        == [[], [], [], []]
    assert out["killed"] == [-9, []]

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
