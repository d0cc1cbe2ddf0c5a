"""Cycles photos of a generated textured object on a textured floor, under the conditions users have.

    python bench/texture_conditions.py OUT [--seeds 1701 1702] [--views 12] [--photo 256]

Writes OUT/<seed>/: ``mesh.obj`` (the object alone, xatlas UVs), ``texture.png`` (its true texture,
8-bit sRGB, the very texels the photos were rendered from), ``scene.json``, and one views folder per
condition, all from the same exact cameras:

- ``box/``              (a) Cycles with the 1 px box pixel filter;
- ``blackman_harris/``  (b) Cycles' default Blackman-Harris filter, 1.5 px wide;
- ``blur_jpeg/``        (c) (b), then a Gaussian lens blur of 1 px (in linear light) and JPEG quality 85
                        (``photos/*.jpg``; the views folder holds the same pixels, decoded).

One camera (the same K for every photo) on a ring around the object, placed so that a photo pixel
covers ``--scale`` texels on the object. The floor carries a mosaic of generated textures so
that Structure-from-Motion finds features around the object; it is not part of ``mesh.obj``, and the
views' depth maps hold the object only (0 = no measurement elsewhere). Generated content only:
core/synth shapes and textures, an emission shader, a black world (nothing shipped in a package).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import List

import bpy  # noqa: F401  (must precede anything that loads pymeshlab)
import numpy as np

from hifi3d.addon import convert
from hifi3d.core.colour import linear_to_srgb, srgb_to_linear
from hifi3d.core.io import read_image, write_json, write_obj, write_texture_png, write_views_folder
from hifi3d.core.synth.shapes import deformed_primitive
from hifi3d.core.synth.textures import EXTRA_FAMILIES, FAMILIES as TEXTURE_FAMILIES, procedural_texture
from hifi3d.core.texture.formation import rasterize_view
from hifi3d.core.texture.layout import xatlas_unwrap
from hifi3d.core.texture.scale import native_scale
from hifi3d.core.types import Camera, TriMesh, View, ViewSet, look_at

# (folder, Cycles pixel filter, filter width in px, post-processing)
CONDITIONS = (("box", "BOX", 1.0, False), ("blackman_harris", "BLACKMAN_HARRIS", 1.5, False),
              ("blur_jpeg", "BLACKMAN_HARRIS", 1.5, True))
LENS_BLUR_PX = 1.0
JPEG_QUALITY = 85
KINDS = ("cube", "torus", "cylinder", "cone", "uv_sphere", "ico_sphere")
FACES = 4000
FAMILIES = TEXTURE_FAMILIES + EXTRA_FAMILIES
FLOOR_SIDE = 8.0        # metres; the object's bounding-box diagonal is 1
FLOOR_TILES, FLOOR_TILE_TEXELS = 8, 256   # a mosaic of 1 m tiles, each its own generated texture
FOV_DEG = 50.0
ELEVATIONS_DEG = (35.0, 55.0)


@dataclass
class Scene:
    seed: int
    kind: str
    mesh: TriMesh            # the object, with UVs
    texture: np.ndarray      # (N, N, 3) linear, 8-bit sRGB exact
    floor: TriMesh
    floor_texture: np.ndarray
    cameras: List[Camera]
    scale: float             # photo pixel / texel on the object (the product's native scale at N)


def _quantised(texture: np.ndarray) -> np.ndarray:
    """The texture as its 8-bit sRGB PNG holds it, so the file is the exact truth of the photos."""
    return srgb_to_linear(np.round(linear_to_srgb(texture, clip=True) * 255) / 255)


def _object(rng, kind: str) -> TriMesh:
    """A deformed primitive with ``FACES`` faces (quadric decimation), standing on z = 0 at the origin."""
    import pymeshlab

    mesh = deformed_primitive(rng, kind)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(mesh.vertices.astype(np.float64), mesh.faces.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=FACES, preservenormal=True, preservetopology=True)
    v, f = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
    lo, hi = v.min(0), v.max(0)
    v = v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    return TriMesh(v.astype(np.float32), f.astype(np.int64))


def mosaic_floor_texture(seed: int) -> np.ndarray:
    """A mosaic of generated textures (every family): features at the photos' scale everywhere, none repeated."""
    n, t = FLOOR_TILES, FLOOR_TILE_TEXELS
    tiles = [procedural_texture(t, seed + k, FAMILIES[k % len(FAMILIES)]) for k in range(n * n)]
    return np.stack(tiles).reshape(n, n, t, t, 3).transpose(0, 2, 1, 3, 4).reshape(n * t, n * t, 3)


def _floor() -> TriMesh:
    h = FLOOR_SIDE / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = (v[:, :2] / FLOOR_SIDE + 0.5)[f]
    return TriMesh(v, f, uv)


def ring_cameras(mesh: TriMesh, n: int, photo: int, distance: float, rng) -> List[Camera]:
    """``n`` photos from one camera (shared K) around the object, alternating two elevations."""
    lo, hi = mesh.bounds()
    target = (lo + hi) / 2
    f = 0.5 * photo / np.tan(np.radians(FOV_DEG) / 2)
    K = np.array([[f, 0, (photo - 1) / 2], [0, f, (photo - 1) / 2], [0, 0, 1]])
    cams = []
    for k in range(n):
        az = 2 * np.pi * k / n + rng.uniform(-0.1, 0.1)
        el = np.radians(ELEVATIONS_DEG[k % 2] + rng.uniform(-3, 3))
        eye = target + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(Camera(K, look_at(eye, target, roll=rng.uniform(-0.15, 0.15)), photo, photo))
    return cams


def make_scene(seed: int, n_views: int = 12, photo: int = 256, texels: int = 512, scale: float = 4.0) -> Scene:
    """The object, its texture, the floor and cameras whose pixel covers ``scale`` texels."""
    rng = np.random.default_rng(seed)
    kind = KINDS[seed % len(KINDS)]
    mesh = xatlas_unwrap(_object(rng, kind), texels, padding=8)
    texture = _quantised(procedural_texture(texels, seed))
    probe = native_scale(mesh, ring_cameras(mesh, n_views, photo, 2.0, np.random.default_rng(seed + 1)), texels)
    cameras = ring_cameras(mesh, n_views, photo, 2.0 * scale / probe, np.random.default_rng(seed + 1))
    eff = native_scale(mesh, cameras, texels)
    return Scene(seed, kind, mesh, texture, _floor(), mosaic_floor_texture(seed + 50_000), cameras, eff)


# -- Cycles ---------------------------------------------------------------------------------------

def _emission_object(name: str, mesh: TriMesh, texture: np.ndarray, collection):
    """``mesh`` in ``collection`` with an emission shader reading ``texture`` through its UVs (no lighting)."""
    obj = convert.trimesh_to_object(name, mesh, collection)
    mat = bpy.data.materials.new(name)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    tex = nodes.new("ShaderNodeTexImage")
    tex.image, tex.interpolation, tex.extension = convert.linear_to_image(name, texture), 'Linear', 'EXTEND'
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"
    emit = nodes.new("ShaderNodeEmission")
    links.new(uv.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    obj.data.materials.append(mat)
    return obj


def cycles_render(scene: Scene, pixel_filter: str, filter_width: float, samples: int = 32) -> List[np.ndarray]:
    """Linear (H, W, 3) Cycles renders (CPU, no denoising, black world) of the object on the floor.

    Cycles reads the width from ``scene.cycles.filter_width`` (``render.filter_size`` is EEVEE's)
    and uses 1 px for the box whatever that width says."""
    bpy.ops.wm.read_homefile(use_empty=True)
    bl = bpy.context.scene
    _emission_object("object", scene.mesh, scene.texture, bl.collection)
    _emission_object("floor", scene.floor, scene.floor_texture, bl.collection)
    world = bpy.data.worlds.new("black")
    world.color = (0, 0, 0)
    bl.world = world
    bl.render.engine = 'CYCLES'
    c = bl.cycles
    c.device, c.samples, c.use_denoising, c.max_bounces, c.seed = 'CPU', samples, False, 0, 0
    c.use_adaptive_sampling = False
    c.pixel_filter_type, c.filter_width = pixel_filter, filter_width
    bl.view_settings.view_transform, bl.view_settings.look = 'Standard', 'None'
    bl.render.image_settings.file_format = 'OPEN_EXR'
    bl.render.image_settings.color_depth = '32'
    out = []
    with tempfile.TemporaryDirectory(prefix="hifi3d-conditions-") as tmp:
        for i, cam in enumerate(scene.cameras):
            convert.match_scene_to_camera(bl, cam)
            bl.camera = convert.camera_from_core(cam, f"cam{i}", bl.collection, bl)
            bl.render.filepath = os.path.join(tmp, f"{i}.exr")
            bpy.ops.render.render(write_still=True)
            im = bpy.data.images.load(bl.render.filepath)
            out.append(convert.image_to_linear(im)[..., :3].copy())
            bpy.data.images.remove(im)
    return out


def lens_blur_jpeg(image: np.ndarray, path: Path) -> np.ndarray:
    """Condition (c): a Gaussian lens blur in linear light, then a JPEG at ``JPEG_QUALITY``; the decoded photo."""
    from PIL import Image
    from scipy.ndimage import gaussian_filter

    blurred = gaussian_filter(image, (LENS_BLUR_PX, LENS_BLUR_PX, 0))
    srgb = np.round(linear_to_srgb(blurred, clip=True) * 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(srgb).save(path, quality=JPEG_QUALITY)
    return read_image(path, "photo")


def object_depth(mesh: TriMesh, camera: Camera) -> np.ndarray:
    """z-depth of the object at the pixel centres (0 where the ray misses it, floor included)."""
    ras, _ = rasterize_view(mesh, camera)
    return np.where(ras.hit, ras.depth, 0.0).astype(np.float32)


def write_scene(folder, seed: int, n_views: int = 12, photo: int = 256, texels: int = 512, scale: float = 4.0,
                samples: int = 32) -> Scene:
    """Render scene ``seed`` under every condition into ``folder`` (see the module docstring)."""
    folder = Path(folder)
    scene = make_scene(seed, n_views, photo, texels, scale)
    write_obj(folder / "mesh.obj", scene.mesh)
    write_texture_png(folder / "texture.png", scene.texture)
    depths = [object_depth(scene.mesh, c) for c in scene.cameras]
    renders = {}
    for name, pixel_filter, width, degrade in CONDITIONS:
        key = (pixel_filter, width)
        if key not in renders:
            renders[key] = cycles_render(scene, pixel_filter, width, samples)
        images = renders[key]
        if degrade:
            images = [lens_blur_jpeg(im, folder / name / "photos" / f"{i:04d}.jpg") for i, im in enumerate(images)]
        views = [View(f"{i:04d}", c, depth=d, image=im) for i, (c, d, im) in enumerate(zip(scene.cameras, depths,
                                                                                             images))]
        write_views_folder(folder / name, ViewSet(views))
    centre = (scene.mesh.bounds()[0] + scene.mesh.bounds()[1]) / 2
    write_json(folder / "scene.json", {
        "seed": seed, "object": scene.kind, "faces": len(scene.mesh.faces), "texels": texels, "views": n_views,
        "photo": photo, "samples": samples, "scale": round(scene.scale, 3),
        "distance": round(float(np.linalg.norm(scene.cameras[0].center - centre)), 3),
        "conditions": {n: {"pixel_filter": p, "filter_width": w,
                           **({"lens_blur_px": LENS_BLUR_PX, "jpeg_quality": JPEG_QUALITY} if d else {})}
                       for n, p, w, d in CONDITIONS}})
    return scene


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder (one sub-folder per seed)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1701, 1702])
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--photo", type=int, default=256, help="photo width and height in pixels")
    p.add_argument("--texels", type=int, default=512, help="true texture size")
    p.add_argument("--scale", type=float, default=4.0, help="texels per photo pixel on the object")
    p.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    args = p.parse_args()
    for seed in args.seeds:
        scene = write_scene(Path(args.out) / str(seed), seed, args.views, args.photo, args.texels, args.scale,
                            args.samples)
        print(json.dumps({"seed": seed, "object": scene.kind, "scale": round(scene.scale, 2)}), flush=True)


if __name__ == "__main__":
    main()
