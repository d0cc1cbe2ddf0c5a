"""The shippable linux-x64 zip, with its real scipy / xatlas / pymeshlab wheels, installs into a fresh
bpy process and runs one operator per pipeline on tiny data (fusion, completion, texture)."""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("torch")

import build_extension  # noqa: E402  tools/ (on sys.path via conftest)
import tiny_inputs  # noqa: E402  tests/blender (on sys.path via conftest)

PLATFORM = "linux-x64"

_CHILD = textwrap.dedent(r'''
    import json, sys
    import bpy
    import numpy as np

    zip_path, box, quad, scan = sys.argv[1:5]
    out = {"install": sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))}
    import os
    # Blender unpacks the manifest's wheels into the extensions' shared site-packages, on sys.path.
    # (This bpy also sees the venv's own copies; inside Blender the bundled ones are the only ones.)
    sites = [p for p in sys.path if p.startswith(os.environ["BLENDER_USER_RESOURCES"]) and "site-packages" in p]
    out["bundled"] = sorted({name.split("-")[0].split(".")[0] for site in sites for name in os.listdir(site)})

    def link(obj):
        bpy.context.scene.collection.objects.link(obj)
        bpy.context.view_layer.objects.active = obj
        return obj

    def run(name, call):
        before = set(bpy.data.objects)
        out[name] = sorted(call())
        return [o for o in bpy.data.objects if o not in before]

    bpy.ops.wm.read_homefile(use_empty=True)
    new = run("fuse", lambda: bpy.ops.hifi3d.fuse_depth(source='FOLDER', folder=box, discretisation='grid',
                                                       resolution=3000, iterations=120))
    out["fused_has_classes"] = any("hifi3d_class" in o.data.attributes for o in new)

    me = bpy.data.meshes.new("Scan")
    me.from_pydata(np.load(scan).tolist(), [], [])
    link(bpy.data.objects.new("Scan", me))
    new = run("complete", lambda: bpy.ops.hifi3d.complete_point_cloud())
    out["completed_has_flag"] = any("hifi3d_is_new" in o.data.attributes for o in new)

    me = bpy.data.meshes.new("Quad")
    me.from_pydata([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], [], [(0, 1, 2, 3)])
    me.uv_layers.new(name="UVMap").uv.foreach_set("vector", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    link(bpy.data.objects.new("Quad", me))
    run("bake", lambda: bpy.ops.hifi3d.bake_texture(source='FOLDER', folder=quad, size='1024', method='blend'))
    out["image"] = "Quad_hifi3d" in bpy.data.images
    print("RESULT " + json.dumps(out))
''')


def test_linux_zip_with_wheels_runs_every_pipeline(tmp_path):
    local = build_extension.REPO_ROOT / "wheels"
    find_links = local if any(local.glob("pymeshlab-*manylinux*.whl")) else None  # offline when already fetched
    (zip_path,) = build_extension.build(tmp_path / "dist", with_wheels=True, platforms=[PLATFORM],
                                        find_links=find_links, wheel_dir=tmp_path / "wheels")
    tiny_inputs.write_views(tmp_path)
    np.save(tmp_path / "scan.npy", tiny_inputs.scan_points())
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    proc = subprocess.run([sys.executable, str(script), str(zip_path), str(tmp_path / "box"), str(tmp_path / "quad"),
                           str(tmp_path / "scan.npy")], env=env, capture_output=True, text=True, timeout=400)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["install"] == ["FINISHED"]
    assert out["fuse"] == ["FINISHED"] and out["fused_has_classes"]
    assert out["complete"] == ["FINISHED"] and out["completed_has_flag"]
    assert out["bake"] == ["FINISHED"] and out["image"]
    assert {"scipy", "xatlas", "pymeshlab"} <= set(out["bundled"]), out["bundled"]
