"""The HiFi 3D demo: the thesis' whole pipeline on data generated here, through the extension's operators.

    bash tools/demo.sh [--out out/demo] [--quick]

1. Semantic fusion: a procedural city block is rendered from aerial cameras (Render Views) and
   fused into a semantic mesh (Fuse Depth Maps on the voxel grid, which Auto picks for a scene this small).
2. Completion: a statue-like real scan (the Stanford bunny that ships with pymeshlab, evaluation
   data the network never saw) with holes from occlusion is completed (Complete Point Cloud).
3. Texture: a sphere with a generated texture, photographed by low-resolution cameras, gets a x4
   super-resolved texture (Bake Super-Resolved Texture), compared with the plain blend.

Writes ``hifi3d_demo.blend`` with all results, PNG renders of each, and prints a summary table with
the quality figures and times.
"""
import argparse
import importlib
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import blender_dev  # noqa: E402

blender_dev.isolate_user_resources()
import bpy  # noqa: E402  (before pymeshlab)
import numpy as np  # noqa: E402

_T0 = time.perf_counter()


def say(message: str) -> None:
    print(f"[{time.perf_counter() - _T0:6.1f} s] {message}", flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=pathlib.Path, default=blender_dev.REPO_ROOT / "out" / "demo")
    p.add_argument("--quick", action="store_true", help="smaller inputs (a smoke run of the demo itself)")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--stages", default="fusion,completion,texture", help="comma-separated subset to run")
    return p.parse_args(argv)


class Demo:
    def __init__(self, args):
        self.args, self.out = args, args.out.resolve()
        self.out.mkdir(parents=True, exist_ok=True)
        _, self.module, self.disable = blender_dev.enable_extension("hifi3d_demo")
        self.core = lambda name: importlib.import_module(f"{self.module}.core{name}")
        self.convert = importlib.import_module(f"{self.module}.addon.convert")
        self.rows = []

    # -- helpers -------------------------------------------------------------------------------
    def new_objects(self, run):
        """Run ``run()`` and return the objects it created."""
        before = set(bpy.data.objects)
        start = time.perf_counter()
        run()
        return [o for o in bpy.data.objects if o not in before], time.perf_counter() - start

    def select_only(self, objects, active=None):
        layer = bpy.context.view_layer
        layer.update()  # objects linked since the last update are not in view_layer.objects yet
        for o in layer.objects:
            o.select_set(o in objects)
        layer.objects.active = active or objects[0]

    def collection(self, name):
        coll = bpy.data.collections.new(name)
        bpy.context.scene.collection.children.link(coll)
        return coll

    def render_png(self, shown, camera, path, size=(640, 480), samples=24):
        """A Cycles render of only ``shown`` objects (and lights) from ``camera``."""
        scene = bpy.context.scene
        if not any(o.type == 'LIGHT' for o in scene.objects):
            sun = bpy.data.objects.new("Demo Sun", bpy.data.lights.new("Demo Sun", 'SUN'))
            sun.data.energy, sun.rotation_euler = 3.0, (0.6, 0.2, 0.8)
            scene.collection.objects.link(sun)
        if scene.world is None:
            scene.world = bpy.data.worlds.new("Demo Sky")
            scene.world.color = (0.35, 0.4, 0.45)
        hidden = {o: o.hide_render for o in scene.objects}
        for o in scene.objects:
            o.hide_render = o.type not in {'LIGHT'} and o not in shown
        scene.camera = camera
        r = scene.render
        saved = (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y,
                 r.filepath, r.engine)
        r.engine = 'CYCLES'
        scene.cycles.device, scene.cycles.samples = 'CPU', samples
        r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.image_settings.file_format = 'PNG'
        r.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y,
         r.filepath, r.engine) = saved
        for o, h in hidden.items():
            o.hide_render = h
        return path

    def look_camera(self, name, eye, target, lens=40.0):
        from mathutils import Vector

        data = bpy.data.cameras.new(name)
        data.lens = lens
        cam = bpy.data.objects.new(name, data)
        bpy.context.scene.collection.objects.link(cam)
        cam.location = eye
        cam.rotation_euler = (Vector(target) - Vector(eye)).to_track_quat('-Z', 'Y').to_euler()
        return cam

    # -- 1. semantic fusion ----------------------------------------------------------------------
    def fusion(self):
        metrics = self.core(".metrics")
        city_mod = self.core(".synth.city")
        n_views = 8 if self.args.quick else 16
        say(f"fusion: building a procedural city block with {n_views} aerial cameras")
        city_objs, _ = self.new_objects(lambda: bpy.ops.hifi3d.add_procedural_city(
            seed=self.args.seed, size='SMALL', n_views=n_views, width=240, height=180))
        say("fusion: rendering depth + classes and fusing them (voxel grid)")
        fused, seconds = self.new_objects(lambda: bpy.ops.hifi3d.fuse_depth(source='SCENE', discretisation='grid'))
        mesh_obj = next(o for o in fused if o.type == 'MESH')
        depsgraph = bpy.context.evaluated_depsgraph_get()
        mesh = self.convert.mesh_to_trimesh(mesh_obj, depsgraph, uv=False)
        labels = self.convert.read_attribute(mesh_obj.data.attributes, "hifi3d_class")
        city = city_mod.generate_city(seed=self.args.seed, size='SMALL')
        truth = city.as_semantic_mesh()
        lo, hi = city.focus_bounds
        diag = float(np.linalg.norm(hi - lo))
        rng = np.random.default_rng(0)
        gt_pts, gt_faces = metrics.sample_mesh(truth, 100_000, rng)
        inside = np.all((gt_pts >= lo) & (gt_pts <= hi), axis=1)
        gt_pts, gt_labels = gt_pts[inside], truth.face_labels[gt_faces[inside]]
        pred_pts, _ = metrics.sample_mesh(mesh, 100_000, rng)
        pred_pts = pred_pts[np.all((pred_pts >= lo) & (pred_pts <= hi), axis=1)]
        f1 = metrics.fscore(pred_pts, gt_pts, 0.01 * diag)["fscore"]
        acc = metrics.semantic_accuracy(gt_pts, gt_labels, mesh, labels, 0.01 * diag)
        self.rows.append(("Semantic fusion (grid)", f"{n_views} views 240x180",
                          f"F@1% {f1:.3f}, semantic acc. {acc:.3f}, watertight {mesh.is_watertight()}", seconds))
        centre = (lo + hi) / 2
        cam = self.look_camera("Demo Fusion Camera", centre + np.array([0.9, -1.1, 0.8]) * diag * 0.75, centre)
        for o in city_objs:
            o.hide_viewport = o.type == 'MESH'
        self.render_png([mesh_obj], cam, self.out / "fusion_semantic_mesh.png")
        self.render_png([o for o in city_objs if o.type == 'MESH'], cam, self.out / "fusion_ground_truth.png")
        say(f"fusion: done ({seconds:.1f} s): F@1% {f1:.3f}, semantic accuracy {acc:.3f}")
        return mesh_obj

    # -- 2. completion -------------------------------------------------------------------------
    def completion(self):
        import os

        import pymeshlab

        io = self.core(".io")
        shapes = self.core(".synth.shapes")
        holes = self.core(".synth.holes")
        evaluation = self.core(".training.completion_eval")
        bunny = io.read_mesh(os.path.join(os.path.dirname(pymeshlab.__file__), "tests", "sample_meshes", "bunny.obj"))
        bunny = shapes.normalise_mesh(bunny)
        bunny.vertices = bunny.vertices[:, [0, 2, 1]] * np.array([1, -1, 1], np.float32)  # y-up scan -> Blender's z-up
        rng = np.random.default_rng(self.args.seed)
        count = 10_000 if self.args.quick else 20_000
        scan, _ = shapes.sample_surface(bunny, count, rng)
        removed = holes.occlusion_hole(scan, rng)
        removed |= holes.ball_holes(scan, rng, 2, (0.04, 0.07))
        observed = scan[~removed]
        gt, _ = shapes.sample_surface(bunny, evaluation.GT_POINTS, rng)
        dense, _ = shapes.sample_surface(bunny, evaluation.DENSE_POINTS, rng)
        say(f"completion: bunny scan with {removed.sum()} of {count} points removed by occlusion and holes")
        coll = self.collection("Completion")
        source = self.convert.pointcloud_object("Bunny Scan", observed, coll)
        source.location = (3.0, 0.0, 0.0)  # beside the city block
        bpy.context.view_layer.update()
        self.select_only([source])
        created, seconds = self.new_objects(lambda: bpy.ops.hifi3d.complete_point_cloud(also_mesh=True))
        cloud = next(o for o in created if o.type == 'POINTCLOUD' or "hifi3d_is_new" in o.data.attributes)
        offset = np.asarray(source.location, np.float32)
        points = self.convert.points_from_object(cloud, bpy.context.evaluated_depsgraph_get(), world=True) - offset
        is_new = self.convert.read_attribute(cloud.data.attributes, "hifi3d_is_new").astype(bool)
        m = evaluation.hole_metrics(points, is_new, scan[removed], gt, dense)
        self.rows.append(("KAPLAN completion", f"bunny, {count} pts, {removed.mean():.0%} missing",
                          f"hole recall {m['hole_recall@1%']:.3f}, new-pt precision {m['new_precision@1%']:.3f}, "
                          f"stray {m['stray']:.1%}, +{m['new_points']} pts", seconds))
        for obj in (source, cloud):
            self.convert.write_attribute(obj.data.attributes, "radius", 'POINT',
                                         np.full(len(obj.data.points), 0.0035, np.float32))
        cam = self.look_camera("Demo Completion Camera", (3.9, -1.3, 0.45), (3.0, 0.0, 0.0), lens=50)
        self.render_png([source], cam, self.out / "completion_input.png", size=(480, 480))
        self.render_png([cloud], cam, self.out / "completion_result.png", size=(480, 480))
        say(f"completion: done ({seconds:.1f} s): hole recall {m['hole_recall@1%']:.3f}, "
            f"precision {m['new_precision@1%']:.3f}")

    # -- 3. texture super-resolution -----------------------------------------------------------
    def texture(self):
        io = self.core(".io")
        textures = self.core(".synth.textures")
        metrics = self.core(".metrics")
        size = 1024
        truth = textures.procedural_texture(size, seed=self.args.seed + 10_000, family="text")
        coll = self.collection("Texture")
        bpy.ops.mesh.primitive_uv_sphere_add(segments=64, ring_count=32, radius=1.0, location=(0, 6, 1))
        sphere = bpy.context.active_object
        sphere.name = "Textured Sphere"
        for c in sphere.users_collection:
            c.objects.unlink(sphere)
        coll.objects.link(sphere)
        gt_image = self.convert.linear_to_image("Ground Truth Texture", truth)
        mat = bpy.data.materials.new("Ground Truth Emission")
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        nodes.clear()
        tex, emit, out = nodes.new("ShaderNodeTexImage"), nodes.new("ShaderNodeEmission"), nodes.new("ShaderNodeOutputMaterial")
        tex.image = gt_image
        links.new(tex.outputs["Color"], emit.inputs["Color"])
        links.new(emit.outputs["Emission"], out.inputs["Surface"])
        sphere.data.materials.append(mat)
        n_views, lr = (4, 96) if self.args.quick else (8, 128)
        cams = []
        for i in range(n_views):
            a = 2 * np.pi * i / n_views
            eye = np.array([0, 6, 1]) + 3.2 * np.array([np.cos(a), np.sin(a), 0.35 * (-1) ** i])
            cams.append(self.look_camera(f"LR Camera {i}", eye, (0, 6, 1), lens=50))
        scene = bpy.context.scene
        saved = scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = lr, lr, 100
        self.select_only(cams)
        views_dir = self.out / "texture_views"
        hidden = {o: o.hide_render for o in scene.objects}
        for o in scene.objects:
            o.hide_render = o != sphere and o.type != 'CAMERA'
        say(f"texture: photographing the sphere with {n_views} cameras at {lr}x{lr}")
        bpy.ops.hifi3d.render_views(directory=str(views_dir), selected_only=True, photos=True, photo_samples=16)
        for o, h in hidden.items():
            o.hide_render = h
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = saved
        self.select_only([sphere])
        results = {}
        for method in ("blend", "learned"):
            say(f"texture: baking a {size}x{size} texture ({method})")
            before = set(bpy.data.images)
            start = time.perf_counter()
            bpy.ops.hifi3d.bake_texture(source='FOLDER', folder=str(views_dir), size=str(size), method=method)
            results[method] = (next(i for i in bpy.data.images if i not in before), time.perf_counter() - start)
        to8 = lambda lin: np.round(np.clip(io.linear_to_srgb(lin), 0, 1) * 255).astype(np.uint8)  # noqa: E731
        gt8 = to8(truth)
        mask = np.zeros((size, size), bool)
        mask[size // 8: -size // 8] = True  # the poles are seen at grazing angles only
        for method, (image, seconds) in results.items():
            est = self.convert.image_to_linear(image)
            value = metrics.psnr(to8(est), gt8, mask & (est.sum(-1) > 0))
            self.rows.append((f"Texture ({method})", f"{n_views} views {lr}^2 -> {size}^2",
                              f"PSNR {value:.2f} dB", seconds))
            results[method] = (image, seconds, est)
        crop = (slice(size // 2 - 128, size // 2 + 128), slice(size // 3, size // 3 + 256))
        panel = np.concatenate([results["blend"][2][crop], results["learned"][2][crop], truth[crop]], axis=1)
        io.write_texture_png(self.out / "texture_blend_learned_truth.png", panel)
        say("texture: done")

    def run(self):
        bpy.ops.wm.read_homefile(use_empty=True)
        for stage in self.args.stages.split(","):
            getattr(self, stage.strip())()
        blend = self.out / "hifi3d_demo.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(blend))
        say(f"wrote {blend} and the PNGs in {self.out}")
        self.print_summary()

    def print_summary(self):
        rows = [("stage", "input", "quality", "seconds")] + [(a, b, c, f"{d:.1f}") for a, b, c, d in self.rows]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
        print("\n" + line(rows[0]))
        print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
        for r in rows[1:]:
            print(line(r))
        print(f"\ntotal {time.perf_counter() - _T0:.1f} s")


def main(argv=None) -> int:
    Demo(parse_args(argv)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
