"""Packaging: the built zip validates, installs, enables, runs every operator and uninstalls cleanly
in a fresh bpy process, and its root package imports without Blender."""
import json
import os
import subprocess
import sys
import textwrap
import zipfile

import pytest

import build_extension  # tools/ (on sys.path via conftest)
from dummy_wheels import make_wheel

PLATFORM = "linux-x64"

# Runs in a fresh bpy process with its own user folders; prints one "RESULT <json>" line.
_CHILD = textwrap.dedent(r'''
    import json, logging, os, sys, tempfile
    import bpy, addon_utils

    zip_path, empty_wheels = sys.argv[1], sys.argv[2]
    NAME = "bl_ext.user_default.hifi3d"
    out = {}

    class Collect(logging.Handler):
        records = []
        def emit(self, record):
            self.records.append(self.format(record))
    collect = Collect(level=logging.ERROR)  # operators log tracebacks of unexpected exceptions
    logging.getLogger().addHandler(collect)

    def registered():
        return sorted(c for c in dir(bpy.types) if c.startswith("HIFI3D"))

    def operators():
        return sorted(dir(bpy.ops.hifi3d))

    out["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    out["enabled"] = NAME in bpy.context.preferences.addons
    out["has_preferences"] = bpy.context.preferences.addons[NAME].preferences is not None
    out["scene_settings"] = hasattr(bpy.types.Scene, "hifi3d")
    out["classes"] = registered()
    out["operators"] = operators()

    # Every operator on an empty scene with default or minimal keyword arguments.
    MINIMAL = {"install_dependencies": {"wheel_source": empty_wheels},
               "add_procedural_city": {"n_views": 2, "width": 64, "height": 48}}
    calls = {}
    for op_name in operators():
        bpy.ops.wm.read_homefile(use_empty=True)
        collect.records.clear()
        try:
            result = getattr(bpy.ops.hifi3d, op_name)(**MINIMAL.get(op_name, {}))
            calls[op_name] = {"result": sorted(result)}
        except RuntimeError as err:
            calls[op_name] = {"runtime_error": str(err)}
        except BaseException as err:
            calls[op_name] = {"crash": f"{type(err).__name__}: {err}"}
        calls[op_name]["logged_tracebacks"] = [r for r in collect.records if "Traceback" in r]
    out["calls"] = calls
    bpy.ops.wm.read_homefile(use_empty=True)

    cycles = []
    for _ in range(2):
        addon_utils.disable(NAME, default_set=True)
        off = {"classes": registered(), "operators": operators(), "scene_settings": hasattr(bpy.types.Scene, "hifi3d"),
               "enabled": NAME in bpy.context.preferences.addons}
        addon_utils.enable(NAME, default_set=True, handle_error=None)
        cycles.append({"off": off, "on_classes": registered()})
    out["cycles"] = cycles
    out["city_after_cycles"] = sorted(bpy.ops.hifi3d.add_procedural_city(n_views=1, width=64, height=48))

    repos = bpy.context.preferences.extensions.repos
    index = [r.module for r in repos].index("user_default")
    folder = os.path.join(repos[index].directory, "hifi3d")
    out["installed_folder_existed"] = os.path.isdir(folder)
    out["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(repo_index=index, pkg_id="hifi3d"))
    out["folder_after_uninstall"] = os.path.isdir(folder)
    out["classes_after_uninstall"] = registered()
    print("RESULT " + json.dumps(out))
''')


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    zips = build_extension.build(out, platforms=[PLATFORM], bundle_wheels=False)  # the venv has the deps
    assert [z.name for z in zips] == [f"hifi3d-0.1.0-{PLATFORM.replace('-', '_')}.zip"]
    return zips[0]


@pytest.fixture(scope="module")
def fresh_process(built_zip, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fresh")
    (tmp / "wheels").mkdir()
    script = tmp / "child.py"
    script.write_text(_CHILD)
    # Own user folders; pip sees no configured index or wheel folder, only the empty one given.
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    env.update(BLENDER_USER_RESOURCES=str(tmp / "user"), PIP_NO_INDEX="1", PIP_CONFIG_FILE=os.devnull)
    proc = subprocess.run([sys.executable, str(script), str(built_zip), str(tmp / "wheels")], env=env,
                          capture_output=True, text=True, timeout=240)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):]), proc.stdout + proc.stderr


def test_zip_ships_the_package_and_nothing_else(built_zip):
    names = zipfile.ZipFile(built_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "addon/preferences.py" in names and "core/synth/city.py" in names
    leaked = [n for n in names if n.split("/")[0] in {"tests", "tools", "bench", "docs", ".venv", ".git",
                                                      ".pytest_cache", ".hypothesis", "wheels"}
              or n.startswith("core/training/") or "__pycache__" in n or n.endswith(".zip")]
    assert leaked == []


def test_installs_and_enables_in_a_fresh_process(fresh_process):
    out, log = fresh_process
    assert out["install"] == ["FINISHED"] and out["enabled"] and out["has_preferences"], log[-3000:]
    assert out["scene_settings"]
    assert {"HIFI3D_PT_main", "HIFI3D_OT_install_dependencies", "HIFI3D_OT_add_procedural_city"} <= set(out["classes"])
    assert {"install_dependencies", "add_procedural_city"} <= set(out["operators"])
    assert "Traceback" not in log, log[-3000:]


def test_every_operator_runs_headless_without_crashing(fresh_process):
    out, _ = fresh_process
    assert set(out["calls"]) == set(out["operators"])
    for op_name, call in out["calls"].items():
        assert "crash" not in call, (op_name, call)
        assert call["logged_tracebacks"] == [], (op_name, call)
        if "runtime_error" in call:
            message = call["runtime_error"]
            assert "Traceback" not in message and "Python:" not in message, (op_name, message)
            assert message.startswith("Error: ") or "poll()" in message, (op_name, message)
        else:
            assert call["result"] in (["FINISHED"], ["CANCELLED"]), (op_name, call)
    assert out["calls"]["add_procedural_city"]["result"] == ["FINISHED"]
    # No wheel in the offline folder: the installer fails with a message saying what to do.
    message = out["calls"]["install_dependencies"]["runtime_error"]
    assert message.startswith("Error: Installing PyTorch from folder '") and "must hold the torch wheel" in message


def test_disable_enable_cycles_leave_nothing_behind(fresh_process):
    out, _ = fresh_process
    for cycle in out["cycles"]:
        assert cycle["off"] == {"classes": [], "operators": [], "scene_settings": False, "enabled": False}
        assert cycle["on_classes"] == out["classes"]
    assert out["city_after_cycles"] == ["FINISHED"]


def test_uninstall_removes_the_extension(fresh_process):
    out, _ = fresh_process
    assert out["installed_folder_existed"] and out["uninstall"] == ["FINISHED"]
    assert not out["folder_after_uninstall"] and out["classes_after_uninstall"] == []


def test_root_package_imports_without_blender(built_zip, tmp_path):
    zipfile.ZipFile(built_zip).extractall(tmp_path / "hifi3d")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import hifi3d, hifi3d.core, hifi3d.core.synth; "
            "assert hifi3d.__file__.startswith(sys.argv[1]), hifi3d.__file__; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('bpy', 'mathutils', 'addon_utils')))")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_wheels_are_bundled_per_platform_without_touching_the_manifest(tmp_path, monkeypatch):
    """A local folder of (dummy) wheels: each platform zip ships its own wheels, one per bundled package."""
    for key in [k for k in os.environ if k.startswith("PIP_")]:
        monkeypatch.delenv(key)
    monkeypatch.setenv("PIP_CONFIG_FILE", os.devnull)
    links = tmp_path / "links"
    links.mkdir()
    tags = {"linux-x64": "manylinux_2_17_x86_64", "windows-x64": "win_amd64"}
    pure = "plyfile"  # one pure-Python wheel, shared by every platform zip
    for package in build_extension.BUNDLED:
        version = build_extension.pinned(package).split("==")[1]
        for tag in ["py3-none-any"] if package == pure else [f"cp311-cp311-{t}" for t in tags.values()]:
            make_wheel(links, package, version, tag=tag)
    manifest_before = (build_extension.REPO_ROOT / "blender_manifest.toml").read_text()
    zips = build_extension.build(tmp_path / "dist", platforms=list(tags), find_links=links,
                                 wheel_dir=tmp_path / "wheels")
    assert (build_extension.REPO_ROOT / "blender_manifest.toml").read_text() == manifest_before
    assert build_extension.manifest_list(manifest_before, "wheels") == []
    for zip_path, tag in zip(zips, tags.values()):
        archive = zipfile.ZipFile(zip_path)
        shipped = sorted(n for n in archive.namelist() if n.endswith(".whl"))
        assert [n.split("/")[1].split("-")[0] for n in shipped] == sorted(build_extension.BUNDLED)
        assert all(n.endswith(f"-{tag}.whl") or n.startswith(f"wheels/{pure}-") and n.endswith("-any.whl")
                   for n in shipped), shipped
        manifest = archive.read("blender_manifest.toml").decode()
        assert all(f'"./{n}"' in manifest for n in shipped)
