"""Photo-like training textures: random procedural 3D scenes rendered by Blender (Cycles).

    .venv/bin/python tools/render_photo_textures.py OUT_DIR --images 120 --size 256 --seed 300000

The procedural textures (core.synth.textures) are flat 2D patterns; photographs of the world have
shading, soft shadows, perspective, occlusion edges and textured materials at many scales. These
renders supply that content for texture-SR training: a few random primitives (cubes, spheres,
cylinders, cones, tori; never the meshes that ship in Blender) with random procedural materials
(noise, Voronoi, wave, brick, checker, magic shader nodes through random colour ramps), lit by a
sun and a procedural sky (never Blender's bundled HDRIs or matcaps, which are evaluation data),
seen by a random camera. One ``photo_<seed>.npz`` per image: ``image`` (size x size x 3, linear
float32, auto-exposed); renders of one flat colour (the camera inside an object) are skipped.
"""
import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import blender_dev  # noqa: E402

blender_dev.isolate_user_resources()
import bpy  # noqa: E402
import numpy as np  # noqa: E402

PRIMITIVES = ("cube", "uv_sphere", "cylinder", "cone", "torus", "ico_sphere")
PATTERNS = ("ShaderNodeTexNoise", "ShaderNodeTexVoronoi", "ShaderNodeTexWave", "ShaderNodeTexBrick",
            "ShaderNodeTexChecker", "ShaderNodeTexMagic")


def _material(rng):
    """Principled BSDF whose colour is a random pattern node through a random 3-stop colour ramp."""
    mat = bpy.data.materials.new("m")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes.get("Principled BSDF")
    coord = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = rng.uniform(0.5, 6.0, 3)
    mapping.inputs["Rotation"].default_value = rng.uniform(0, np.pi, 3)
    links.new(coord.outputs["Object" if rng.random() < 0.7 else "Generated"], mapping.inputs["Vector"])
    tex = nodes.new(PATTERNS[rng.integers(len(PATTERNS))])
    links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    if "Scale" in tex.inputs:
        tex.inputs["Scale"].default_value = float(rng.uniform(1.0, 25.0))
    if "Detail" in tex.inputs:
        tex.inputs["Detail"].default_value = float(rng.uniform(0.0, 12.0))
    if "Distortion" in tex.inputs:
        tex.inputs["Distortion"].default_value = float(rng.uniform(0.0, 3.0))
    ramp = nodes.new("ShaderNodeValToRGB")
    elements = ramp.color_ramp.elements
    elements.new(float(rng.uniform(0.2, 0.8)))
    for e in elements:
        grey = rng.uniform(0, 1)
        e.color = (*(0.5 * (grey + rng.uniform(0, 1, 3))) ** 2.2, 1.0)
    ramp.color_ramp.interpolation = 'CONSTANT' if rng.random() < 0.3 else 'LINEAR'
    out = tex.outputs["Fac"] if "Fac" in tex.outputs else tex.outputs[0]
    links.new(out, ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = float(rng.uniform(0.2, 1.0))
    if rng.random() < 0.4:   # relief from the same pattern
        bump = nodes.new("ShaderNodeBump")
        bump.inputs["Strength"].default_value = float(rng.uniform(0.1, 0.8))
        links.new(out, bump.inputs["Height"])
        links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    return mat


def _scene(rng, size: int, samples: int):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.mesh.primitive_plane_add(size=40)
    bpy.context.active_object.data.materials.append(_material(rng))
    for _ in range(rng.integers(3, 9)):
        kind = PRIMITIVES[rng.integers(len(PRIMITIVES))]
        getattr(bpy.ops.mesh, f"primitive_{kind}_add")(location=(*rng.uniform(-3, 3, 2), rng.uniform(0.3, 2.0)),
                                                      rotation=rng.uniform(0, np.pi, 3))
        obj = bpy.context.active_object
        obj.scale = rng.uniform(0.4, 1.8, 3)
        obj.data.materials.append(_material(rng))
    world = bpy.data.worlds.new("sky")
    scene.world = world
    sky = world.node_tree.nodes.new("ShaderNodeTexSky")
    background = world.node_tree.nodes["Background"]
    background.inputs["Strength"].default_value = float(rng.uniform(0.03, 0.2))
    world.node_tree.links.new(sky.outputs["Color"], background.inputs["Color"])
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", 'SUN'))
    sun.data.energy = float(rng.uniform(1.0, 3.5))
    sun.data.angle = float(rng.uniform(0.01, 0.3))
    sun.rotation_euler = (rng.uniform(0.1, 1.2), 0.0, rng.uniform(0, 2 * np.pi))
    scene.collection.objects.link(sun)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.lens = float(rng.uniform(25, 85))
    scene.collection.objects.link(cam)
    az, el, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.15, 1.2), rng.uniform(4, 10)
    cam.location = (dist * np.cos(el) * np.cos(az), dist * np.cos(el) * np.sin(az), 0.5 + dist * np.sin(el))
    target = bpy.data.objects.new("target", None)
    target.location = (*rng.uniform(-1.5, 1.5, 2), rng.uniform(0.0, 1.0))
    scene.collection.objects.link(target)
    track = cam.constraints.new('TRACK_TO')
    track.target = target
    scene.camera = cam
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.use_denoising = True       # OpenImageDenoise: sampling noise is not texture
    scene.cycles.seed = int(rng.integers(1 << 30))
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.view_settings.view_transform = 'Standard'
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.render.image_settings.color_depth = '32'
    return scene


def render_photo(seed: int, size: int, samples: int, path: pathlib.Path) -> np.ndarray:
    """One linear (size, size, 3) float32 render of random scene ``seed``."""
    rng = np.random.default_rng(seed)
    scene = _scene(rng, size, samples)
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path))
    pixels = np.array(img.pixels[:], np.float32).reshape(size, size, 4)[::-1, :, :3]
    bpy.data.images.remove(img)
    # auto exposure, as a camera's: the 90th percentile of luminance at 0.55 (sRGB ~0.77)
    luminance = pixels @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return np.clip(pixels * (0.55 / max(float(np.percentile(luminance, 90)), 1e-6)), 0.0, 1.0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out_dir", type=pathlib.Path)
    p.add_argument("--images", type=int, default=120)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--samples", type=int, default=24, help="Cycles samples per image")
    p.add_argument("--seed", type=int, default=300000, help="first scene seed")
    args = p.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    tmp = args.out_dir / "render.exr"
    for i in range(args.images):
        seed = args.seed + i
        image = render_photo(seed, args.size, args.samples, tmp)
        if np.abs(np.diff(image, axis=1)).mean() < 2e-3:     # the camera inside an object: one flat colour
            print(f"image {i + 1}/{args.images} (seed {seed}) skipped: flat", flush=True)
            continue
        np.savez_compressed(args.out_dir / f"photo_{seed}.npz", image=image)
        print(f"image {i + 1}/{args.images} (seed {seed})", flush=True)
    tmp.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
