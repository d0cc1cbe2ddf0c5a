"""A digest of bpy.data for "nothing changed" assertions (hard-edge and cancellation tests).

It covers what a HiFi 3D job could create or touch: every tracked data-block by name and type, the
geometry of existing meshes and point clouds (hashed), their UV maps, attributes and materials,
objects' transforms and material slots, what the scene links, and its render settings.
"""
import hashlib

import bpy
import numpy as np

BLOCKS = ("objects", "meshes", "materials", "images", "pointclouds", "collections", "cameras", "lights", "worlds",
          "node_groups", "scenes", "textures")
RENDER = ("resolution_x", "resolution_y", "resolution_percentage", "pixel_aspect_x", "pixel_aspect_y", "engine",
          "filepath", "film_transparent", "use_compositing")


def _hash(array) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()[:16]


def _mesh(me) -> dict:
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    loops = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", loops)
    uvs = {}
    for layer in me.uv_layers:
        uv = np.empty(len(me.loops) * 2, np.float32)
        layer.uv.foreach_get("vector", uv)
        uvs[layer.name] = _hash(uv)
    material_index = np.empty(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", material_index)
    return dict(co=_hash(co), loops=_hash(loops), uv=uvs, attributes=sorted(a.name for a in me.attributes),
                materials=[m.name if m else None for m in me.materials], material_index=_hash(material_index))


def _pointcloud(pc) -> dict:
    position = np.empty(len(pc.points) * 3, np.float32)
    if len(pc.points):
        pc.attributes["position"].data.foreach_get("vector", position)
    return dict(position=_hash(position), attributes=sorted(a.name for a in pc.attributes),
                materials=[m.name if m else None for m in pc.materials])


def _object(obj) -> dict:
    return dict(type=obj.type, data=obj.data.name if obj.data else None,
                matrix=tuple(round(x, 7) for row in obj.matrix_world for x in row),
                parent=obj.parent.name if obj.parent else None,
                slots=[(s.link, s.material.name if s.material else None) for s in obj.material_slots],
                collections=sorted(c.name for c in obj.users_collection), pass_index=obj.pass_index,
                properties=sorted(obj.keys()))


def digest() -> dict:
    """Everything the tests compare before and after a refused or cancelled job."""
    out = {name: sorted((b.name, getattr(b, "type", "")) for b in getattr(bpy.data, name)) for name in BLOCKS}
    out["mesh_data"] = {me.name: _mesh(me) for me in bpy.data.meshes}
    out["pointcloud_data"] = {pc.name: _pointcloud(pc) for pc in bpy.data.pointclouds}
    out["object_data"] = {o.name: _object(o) for o in bpy.data.objects}
    out["images_data"] = {i.name: (tuple(i.size), i.is_float, i.packed_file is not None, i.source)
                          for i in bpy.data.images}
    out["camera_data"] = {c.name: (c.type, round(c.lens, 6), round(c.shift_x, 6), round(c.shift_y, 6),
                                   len(c.background_images)) for c in bpy.data.cameras}
    out["collection_children"] = {c.name: sorted(ch.name for ch in c.children) for c in bpy.data.collections}
    scene = bpy.context.scene
    out["scene"] = dict(objects=sorted(o.name for o in scene.collection.objects),
                        children=sorted(c.name for c in scene.collection.children),
                        camera=scene.camera.name if scene.camera else None,
                        world=scene.world.name if scene.world else None,
                        active=bpy.context.view_layer.objects.active.name
                        if bpy.context.view_layer.objects.active else None,
                        render={k: getattr(scene.render, k) for k in RENDER},
                        frame=scene.frame_current)
    return out


def file_hashes(root) -> dict:
    """SHA-256 of every file below ``root`` by relative path (inputs must stay byte-identical)."""
    from pathlib import Path

    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}
