"""Cycles renders of a textured mesh with an emission shader (no lighting), for texture SR data.

Shared by bench/texture.py (evaluation views) and tools/render_texture_scenes.py (Route B training
views). Replaces the open file with an empty scene: for scripts, not inside a user's Blender.
"""
from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

from hifi3d.addon import convert
from hifi3d.core.types import TriMesh


def blender_render(mesh: TriMesh, texture: np.ndarray, cameras, samples: int = 32):
    """Cycles renders of the textured mesh (emission, no lighting) as linear (H, W, 3) arrays."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    obj = convert.trimesh_to_object("Model", mesh, scene.collection)
    img = convert.linear_to_image("ground_truth", texture)
    mat = bpy.data.materials.new("emission")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    emit = nodes.new("ShaderNodeEmission")
    tex = nodes.new("ShaderNodeTexImage")
    tex.image, tex.interpolation, tex.extension = img, 'Linear', 'EXTEND'
    uvn = nodes.new("ShaderNodeUVMap")
    uvn.uv_map = "UVMap"
    links.new(uvn.outputs["UV"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], emit.inputs["Color"])
    links.new(emit.outputs["Emission"], out.inputs["Surface"])
    obj.data.materials.append(mat)
    world = bpy.data.worlds.new("black")
    world.color = (0, 0, 0)
    scene.world = world
    if world.node_tree is not None:
        for n in world.node_tree.nodes:
            if n.type == 'BACKGROUND':
                n.inputs["Strength"].default_value = 0.0
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.cycles.pixel_filter_type = 'BOX'
    scene.render.filter_size = 1.0
    scene.cycles.seed = 0
    scene.view_settings.view_transform = 'Standard'
    scene.view_settings.look = 'None'
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.render.image_settings.color_depth = '32'
    tmp = tempfile.mkdtemp(prefix="hifi3d-bench-")
    images = []
    for i, cam in enumerate(cameras):
        convert.match_scene_to_camera(scene, cam)
        cam_obj = convert.camera_from_core(cam, f"cam{i}", scene.collection, scene)
        scene.camera = cam_obj
        scene.render.filepath = os.path.join(tmp, f"{i}.exr")
        bpy.ops.render.render(write_still=True)
        im = bpy.data.images.load(scene.render.filepath)
        images.append(convert.image_to_linear(im))
        bpy.data.images.remove(im)
        os.remove(scene.render.filepath)
    os.rmdir(tmp)
    return images
