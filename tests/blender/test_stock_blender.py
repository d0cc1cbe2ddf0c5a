"""The shippable linux-x64 zip in a stock Blender: a bpy process whose import path holds only bpy's own
distributions and the extension's wheels (``python -I -S`` with a hand-built path, never the venv's
site-packages). PyTorch comes from *Install Dependencies* (offline, a local wheel folder), then every
operator runs on tiny data: Add Procedural City, Render Views -> Fuse -> Import Views -> Bake,
Complete and Run Full Pipeline.
"""
import ast
import importlib.metadata
import importlib.util
import json
import os
import pathlib
import re
import subprocess
import sys
import sysconfig
import textwrap
import zipfile

import bpy
import numpy as np
import pytest

import build_extension  # tools/ (on sys.path via conftest)

PLATFORM = "linux-x64"
SITE = pathlib.Path(sysconfig.get_paths()["purelib"])
# Blender's own Python carries bpy's requirements and pip (Install Dependencies runs it).
BLENDER_DISTRIBUTIONS = ("bpy", "pip")
OPERATORS = {"install_dependencies", "add_procedural_city", "render_views", "fuse_depth", "import_views",
             "bake_texture", "complete_point_cloud", "run_pipeline"}

_CHILD = textwrap.dedent(r'''
    import json, os, sys
    zip_path, bpy_site, torch_wheels, work, bundled = sys.argv[1:6]
    sys.path.insert(0, bpy_site)
    import bpy
    import numpy as np

    out = {}
    def call(name, op, **kw):
        try:
            out[name] = sorted(op(**kw))
        except RuntimeError as err:
            out[name] = str(err).strip()

    call("install", bpy.ops.extensions.package_install_files, filepath=zip_path, repo="user_default",
         enable_on_install=True)
    out["operators"] = sorted(dir(bpy.ops.hifi3d))
    if "fuse_depth" not in out["operators"]:  # the extension did not register (its message is on stderr)
        print("\nRESULT " + json.dumps(out))
        sys.exit(0)
    out["fuse_poll_before_torch"] = bpy.ops.hifi3d.fuse_depth.poll()
    call("install_dependencies", bpy.ops.hifi3d.install_dependencies, wheel_source=torch_wheels)
    import torch
    out["torch"] = [torch.__version__, torch.__file__]

    def select(*objects):
        bpy.ops.object.select_all(action='DESELECT')
        for obj in objects:
            obj.select_set(True)
        bpy.context.view_layer.objects.active = objects[0]

    def new_objects(name, op, **kw):
        before = set(bpy.data.objects)
        call(name, op, **kw)
        return [o for o in bpy.data.objects if o not in before]

    def face_labels(obj):
        labels = np.zeros(len(obj.data.polygons), np.int32)
        obj.data.attributes["hifi3d_class"].data.foreach_get("value", labels)
        return sorted(int(v) for v in np.unique(labels))

    def fused(objects):
        meshes = [o for o in objects if o.type == 'MESH' and "hifi3d_class" in o.data.attributes]
        return {"count": len(meshes), "labels": face_labels(meshes[0]) if meshes else [],
                "faces": len(meshes[0].data.polygons) if meshes else 0}

    def completed(objects, source_count):
        clouds = [o for o in objects if o.type == 'POINTCLOUD' and "hifi3d_is_new" in o.data.attributes]
        if not clouds:
            return {"count": 0}
        is_new = np.zeros(len(clouds[0].data.points), bool)
        clouds[0].data.attributes["hifi3d_is_new"].data.foreach_get("value", is_new)
        return {"count": len(clouds), "kept": int((~is_new).sum()), "new": int(is_new.sum()),
                "source": source_count, "has_hole_ids": "hifi3d_hole" in clouds[0].data.attributes}

    def baked(obj):
        image = bpy.data.images.get(obj.name + "_hifi3d")
        if image is None:
            return {"image": None}
        pixels = np.empty(len(image.pixels), np.float32)
        image.pixels.foreach_get(pixels)
        rgb = pixels.reshape(-1, 4)[:, :3]
        return {"image": list(image.size), "std": float(rgb.std()), "uv_maps": sorted(obj.data.uv_layers.keys())}

    def box_scene(cameras=True):
        """Ground and a box (classes), a sun, and four cameras rendering 48 x 36."""
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 48, 36, 100
        bpy.ops.mesh.primitive_plane_add(size=6.0)
        bpy.context.active_object["hifi3d_class"] = "ground"
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5), calc_uvs=False)
        box = bpy.context.active_object
        box.name, box["hifi3d_class"] = "Box", "building"
        bpy.ops.object.light_add(type='SUN', rotation=(0.4, 0.2, 0.0))
        for k in range(4 if cameras else 0):
            a = k * np.pi / 2 + 0.3
            bpy.ops.object.camera_add(location=(3.5 * np.cos(a), 3.5 * np.sin(a), 3.0))
            cam = bpy.context.active_object
            cam.rotation_euler = __import__("mathutils").Vector(-np.array(cam.location)).to_track_quat(
                '-Z', 'Y').to_euler()
        return box

    def scan_cloud():
        points = np.load(os.path.join(work, "scan.npy"))
        me = bpy.data.meshes.new("Scan")
        me.from_pydata((points + [0, 0, 3]).tolist(), [], [])
        obj = bpy.data.objects.new("Scan", me)
        bpy.context.scene.collection.objects.link(obj)
        select(obj)
        bpy.ops.object.convert(target='POINTCLOUD')
        return bpy.context.active_object, len(points)

    bpy.ops.wm.read_homefile(use_empty=True)
    city = new_objects("add_procedural_city", bpy.ops.hifi3d.add_procedural_city, n_views=2, width=64, height=48)
    out["city"] = {"cameras": sum(o.type == 'CAMERA' for o in city),
                   "classed": sum("hifi3d_class" in o or "hifi3d_class" in o.users_collection[0] for o in city
                                  if o.type == 'MESH')}

    views = os.path.join(work, "rendered")
    box_scene()
    call("render_views", bpy.ops.hifi3d.render_views, directory=views, photo_samples=4)
    out["rendered"] = {sub: sorted(os.listdir(os.path.join(views, sub))) if os.path.isdir(os.path.join(views, sub))
                       else None for sub in ("depth", "classes", "images")}
    out["fused"] = fused(new_objects("fuse_depth", bpy.ops.hifi3d.fuse_depth, source='FOLDER', folder=views,
                                     discretisation='grid', resolution=3000))

    bpy.ops.wm.read_homefile(use_empty=True)
    imported = new_objects("import_views", bpy.ops.hifi3d.import_views, directory=views)
    out["imported"] = {"cameras": sum(o.type == 'CAMERA' for o in imported),
                       "with_photo": sum(o.type == 'CAMERA' and len(o.data.background_images) == 1
                                         and o.data.background_images[0].image is not None for o in imported)}
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, 0.5))
    select(bpy.context.active_object)
    call("bake_texture", bpy.ops.hifi3d.bake_texture, source='SCENE', size='1024', method='blend')
    out["baked"] = baked(bpy.context.active_object)

    bpy.ops.wm.read_homefile(use_empty=True)
    cloud, count = scan_cloud()
    out["completed"] = completed(new_objects("complete_point_cloud", bpy.ops.hifi3d.complete_point_cloud), count)

    # The whole pipeline on one scene: cameras with photos, a UV-less box (unwrapped by xatlas), a scan.
    box = box_scene(cameras=False)
    call("pipeline_import_views", bpy.ops.hifi3d.import_views, directory=views)
    cloud, count = scan_cloud()
    select(box, cloud)
    new = new_objects("run_pipeline", bpy.ops.hifi3d.run_pipeline, discretisation='grid', resolution=3000,
                      size='1024', method='learned')
    out["pipeline"] = {"fused": fused(new), "completed": completed(new, count), "baked": baked(box)}

    out["bundled_from"] = {name: getattr(sys.modules.get(name), "__file__", None) for name in bundled.split(",")}
    out["sys_path"] = list(sys.path)
    out["module_files"] = sorted({getattr(m, "__file__", None) or "" for m in list(sys.modules.values())})
    print("\nRESULT " + json.dumps(out))  # on a line of its own: Blender's reports may not end theirs
''')


def distribution_closure(names) -> list:
    """These installed distributions and, recursively, what they require (markers not evaluated:
    a requirement that is not installed here is skipped, an extra one is harmless)."""
    found, todo = {}, list(names)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in found:
            continue
        try:
            dist = importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            continue
        found[key] = dist
        todo += [re.match(r"[A-Za-z0-9._-]+", r).group(0) for r in dist.requires or () if "extra ==" not in r]
    return list(found.values())


def blender_site(folder: pathlib.Path) -> pathlib.Path:
    """A folder of links to bpy's own distributions only: what a stock Blender's Python holds."""
    folder.mkdir()
    for dist in distribution_closure(BLENDER_DISTRIBUTIONS):
        tops = {pathlib.PurePath(f).parts[0] for f in dist.files or ()} - {"..", "__pycache__"}
        for top in tops:
            if (SITE / top).exists() and not (folder / top).exists():
                (folder / top).symlink_to(SITE / top)
    return folder


def torch_wheel_folder(folder: pathlib.Path) -> pathlib.Path:
    """The installed torch and its requirements as wheels (from pip's configured sources or its cache)."""
    pins = [f"{d.metadata['Name']}=={d.version}" for d in distribution_closure(["torch"])]
    command = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--dest", str(folder),
               "--disable-pip-version-check", "-q", *pins]
    proc = subprocess.run(command, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return folder


def imports_reachable_from_blender() -> dict:
    """Top-level module -> the files that import it, over every module the extension can load: the
    root package, addon/ and operators/ and, transitively, what they import (in functions too)."""
    root = build_extension.REPO_ROOT
    todo = [root / "__init__.py", *root.glob("addon/*.py"), *root.glob("operators/*.py")]
    seen, external = set(), {}

    def module_file(parts):
        for path in (root.joinpath(*parts, "__init__.py"), root.joinpath(*parts).with_suffix(".py")):
            if parts and path.is_file():
                return path

    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        package = list(path.relative_to(root).parent.parts)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[:len(package) - node.level + 1] + (node.module.split(".") if node.module else [])
                names = [base] + [base + [alias.name] for alias in node.names]
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                modules = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
                for name in modules:
                    external.setdefault(name.split(".")[0], set()).add(str(path.relative_to(root)))
                continue
            else:
                continue
            todo += [f for parts in names for k in range(1, len(parts) + 1) if (f := module_file(parts[:k]))]
    return external


def blender_provides(name: str) -> bool:
    """Whether a stock Blender has this module: the standard library, a module built into bpy, or
    one of bpy's own distributions."""
    if name in sys.stdlib_module_names or name == "bpy":
        return True
    module = sys.modules.get(name)
    if module is not None and module.__spec__ is None:  # built into the bpy module (mathutils, bmesh, ...)
        return True
    tops = {pathlib.PurePath(f).parts[0] for d in distribution_closure(BLENDER_DISTRIBUTIONS) for f in d.files or ()}
    spec = importlib.util.find_spec(name)
    return name in tops or spec is not None and str(spec.origin).startswith(os.path.dirname(bpy.__file__))


def test_every_runtime_import_is_bundled_torch_or_blender():
    """Removing a wheel from ``BUNDLED`` (the manifest's wheels) fails here, without building."""
    imported = imports_reachable_from_blender()
    assert {"bpy", "numpy", "torch", *build_extension.BUNDLED.values()} <= set(imported)
    missing = {name: sorted(files) for name, files in imported.items()
               if name not in build_extension.BUNDLED.values() and name != "torch" and not blender_provides(name)}
    assert missing == {}, f"imported by the extension but neither a bundled wheel, torch nor Blender's own: {missing}"


@pytest.fixture(scope="module")
def stock(tmp_path_factory):
    pytest.importorskip("torch")
    import tiny_inputs  # tests/blender (on sys.path via conftest); needs the core to import

    tmp = tmp_path_factory.mktemp("stock")
    (zip_path,) = build_extension.build(tmp / "dist", platforms=[PLATFORM], wheel_dir=tmp / "wheels")
    np.save(tmp / "scan.npy", tiny_inputs.scan_points())
    script = tmp / "child.py"
    script.write_text(_CHILD)
    # Offline: pip sees no configured index or wheel folder, only the one the operator is given.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "PYTHON"))}
    env.update(BLENDER_USER_RESOURCES=str(tmp / "user"), PIP_CONFIG_FILE=os.devnull, PIP_NO_INDEX="1")
    proc = subprocess.run([sys.executable, "-I", "-S", str(script), str(zip_path), str(blender_site(tmp / "site")),
                           str(torch_wheel_folder(tmp / "torch")), str(tmp), ",".join(build_extension.BUNDLED.values())],
                          env=env, capture_output=True, text=True, timeout=600)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-4000:] + proc.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):]), tmp, zip_path, proc.stderr


def test_the_process_sees_only_blender_the_wheels_and_torch(stock):
    out, tmp, zip_path, log = stock
    shipped = sorted(n.split("/")[1].split("-")[0] for n in zipfile.ZipFile(zip_path).namelist() if n.endswith(".whl"))
    assert shipped == sorted(build_extension.BUNDLED)
    assert out["install"] == ["FINISHED"] and set(out["operators"]) == OPERATORS, log[-3000:]
    outside = [p for p in out["sys_path"] + out["module_files"]
               if p.startswith(str(SITE)) or ("site-packages" in p and not p.startswith(str(tmp)))]
    assert outside == []
    assert out["fuse_poll_before_torch"] is False
    assert out["install_dependencies"] == ["FINISHED"]
    assert out["torch"][1].startswith(str(tmp / "user")), out["torch"]
    wheels_site = str(tmp / "user" / "extensions" / ".local")  # where Blender unpacks the manifest's wheels
    assert {m: (f or "").startswith(wheels_site) for m, f in out["bundled_from"].items()} == dict.fromkeys(
        build_extension.BUNDLED.values(), True), out["bundled_from"]


def test_every_operator_ran(stock):
    out = stock[0]
    assert set(out["operators"]) == OPERATORS
    assert {name: out[name] for name in OPERATORS} == dict.fromkeys(OPERATORS, ["FINISHED"])


def test_city_render_fuse_import_bake(stock):
    out = stock[0]
    assert out["city"]["cameras"] == 2 and out["city"]["classed"] > 3
    assert [len(out["rendered"][sub] or ()) for sub in ("depth", "classes", "images")] == [4, 4, 4]
    assert out["fused"]["count"] == 1 and out["fused"]["faces"] > 100
    assert {1, 2} <= set(out["fused"]["labels"])  # ground and building
    assert out["imported"] == {"cameras": 4, "with_photo": 4}
    assert out["baked"]["image"] == [1024, 1024] and out["baked"]["std"] > 0.01


def test_complete_and_full_pipeline(stock):
    out = stock[0]
    for completed in (out["completed"], out["pipeline"]["completed"]):
        assert completed["count"] == 1 and completed["kept"] == completed["source"] and completed["new"] > 0
        assert completed["has_hole_ids"]
    assert out["pipeline_import_views"] == ["FINISHED"]
    assert out["pipeline"]["fused"]["count"] == 1 and {1, 2} <= set(out["pipeline"]["fused"]["labels"])
    baked = out["pipeline"]["baked"]
    assert baked["image"] == [1024, 1024] and baked["std"] > 0.01 and "hifi3d_uv" in baked["uv_maps"]
