"""Render exact z-depth, per-pixel classes and photos of the scene's cameras with Cycles on the CPU.

Rendering happens on a temporary copy of the user's scene (``Scene.copy()`` links the same objects
and copies every render setting), so the user's render settings, passes and output format are never
touched. The only changes to shared data are each object's ``pass_index`` (it carries the class
label into the Object Index pass), restored in :meth:`ViewRenderer.close` (which also runs on error
and cancel), and the camera's depth of field, off during its depth render only.

Depth and classes come from a 1-sample render with a 0.01 px pixel filter: Cycles writes the Depth
and Object Index passes from the first sample, and a wide filter would jitter that sample away from
the pixel centre. Cycles' Depth pass is z-depth along the camera axis (a plane facing the camera
reads the same depth in every pixel), so no conversion is needed. The photo is a separate render with the
user's pixel filter and its own sample count, read back as linear Combined.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from typing import Dict, List, Optional

import bpy
import numpy as np

from ..core.classes import URBAN_CLASS_NAMES
from ..core.errors import InputError
from ..core.memory import check_memory
from ..core.progress import as_progress
from ..core.types import View, ViewSet
from .convert import camera_to_core, render_size

CLASS_PROPERTY = "hifi3d_class"
UNKNOWN_LABEL = 255  # an object without a class
BACKGROUND_DEPTH = 1e9  # Cycles writes 1e10 where a ray hits nothing
_DEPTH_FILTER_WIDTH = 0.01


# -- classes -----------------------------------------------------------------------------------

def _class_of(owner) -> Optional[str]:
    value = owner.get(CLASS_PROPERTY)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        kind = "object" if isinstance(owner, bpy.types.Object) else "collection"
        raise InputError(f"{kind} '{owner.name}': custom property '{CLASS_PROPERTY}' must be a class name "
                         f"(a non-empty string), got {value!r}")
    return value


def _rendered_objects(scene):
    """Objects of the scene and of the collections its objects instance (those render too)."""
    objects, seen = list(scene.objects), set()
    for obj in objects:
        coll = obj.instance_collection if obj.instance_type == 'COLLECTION' else None
        if coll is not None and coll.name not in seen:
            seen.add(coll.name)
            objects.extend(o for o in coll.all_objects if o not in objects)
    return objects


def object_classes(scene) -> Dict["bpy.types.Object", Optional[str]]:
    """Class of every object ``scene`` renders: its own ``hifi3d_class``, else the nearest collection's."""
    parents = {}
    for coll in [scene.collection, *scene.collection.children_recursive]:
        for child in coll.children:
            parents.setdefault(child.name, coll)

    def from_collections(obj):
        for coll in sorted(obj.users_collection, key=lambda c: c.name):
            while coll is not None:
                found = _class_of(coll)
                if found is not None:
                    return found
                coll = parents.get(coll.name)
        return None

    return {obj: _class_of(obj) or from_collections(obj) for obj in _rendered_objects(scene)}


def class_names_for(classes) -> Optional[List[str]]:
    """``["free"]`` + the classes found (the urban list when they all belong to it); None without classes."""
    found = sorted({c for c in classes if c is not None})
    if not found:
        return None
    if set(found) <= set(URBAN_CLASS_NAMES[1:]):
        return list(URBAN_CLASS_NAMES)
    if "free" in found:
        found.remove("free")
    names = ["free", *found]
    if len(names) >= UNKNOWN_LABEL:
        raise InputError(f"the scene uses {len(names) - 1} classes in '{CLASS_PROPERTY}'; at most "
                         f"{UNKNOWN_LABEL - 1} are supported")
    return names


# -- rendering ---------------------------------------------------------------------------------

def scene_cameras(scene, view_layer, selected_only: bool = False) -> list:
    """The scene's cameras (or those selected in ``view_layer``), by name; InputError if there are none."""
    cameras = [o for o in scene.objects if o.type == 'CAMERA']
    if selected_only:
        cameras = [o for o in cameras if o.select_get(view_layer=view_layer)]
    if not cameras:
        which = "selected cameras" if selected_only else "cameras"
        raise InputError(f"scene '{scene.name}' has no {which}; add a camera (Add > Camera)"
                         + (" or turn off Selected Cameras Only" if selected_only else ""))
    return sorted(cameras, key=lambda o: o.name)


class ViewRenderer:
    """Renders ``cameras`` one at a time into views, between :meth:`start` and :meth:`close`.

    One camera per :meth:`render_next` call lets a modal operator keep the UI alive between cameras.
    """

    def __init__(self, scene, view_layer, cameras, photo_samples: int = 32, photos: bool = True):
        self.scene, self.view_layer_name = scene, view_layer.name
        self.cameras = list(cameras)
        self.photo_samples, self.photos = photo_samples, photos
        self._cores = [camera_to_core(cam, scene) for cam in self.cameras]  # rejects unsupported cameras now
        width, height = render_size(scene)
        per_view = width * height * (4 + 1 + (12 if photos else 0))  # depth, labels, photo (kept until written)
        exr = width * height * 4 * 16  # the largest pass file read back at a time
        check_memory(len(self.cameras) * per_view + exr, f"rendering {len(self.cameras)} views at {width}x{height}",
                     "render fewer cameras or lower the resolution percentage")
        classes = object_classes(scene)
        self.class_names = class_names_for(classes.values())
        index = {name: i for i, name in enumerate(self.class_names or [])}
        self._labels = {obj: index[c] if c is not None else UNKNOWN_LABEL for obj, c in classes.items()}
        self._saved_pass_index = {}
        self._copy = self._folder = None
        self._had_render_result = "Render Result" in bpy.data.images
        self.views: List[View] = []

    @property
    def done(self) -> bool:
        return len(self.views) == len(self.cameras)

    def viewset(self) -> ViewSet:
        return ViewSet(self.views, self.class_names)

    def start(self) -> None:
        for obj, label in self._labels.items():
            if obj.library is None:  # linked objects cannot be edited
                self._saved_pass_index[obj] = obj.pass_index
                obj.pass_index = label
        self._folder = tempfile.mkdtemp(prefix="hifi3d-render-")
        copy = self._copy = self.scene.copy()
        copy.name = f"{self.scene.name} (HiFi 3D render)"
        r = copy.render
        r.engine = 'CYCLES'
        r.use_compositing = r.use_sequencer = False
        r.use_border = r.use_motion_blur = r.use_multiview = False
        r.use_single_layer = False
        for layer in copy.view_layers:
            layer.use = layer.name == self.view_layer_name
        layer = copy.view_layers[self.view_layer_name]
        layer.use_pass_z = layer.use_pass_object_index = True
        layer.samples = 0  # no per-layer sample override
        c = copy.cycles
        c.device = 'CPU'
        c.use_denoising = c.use_adaptive_sampling = False
        c.time_limit = 0.0
        settings = r.image_settings
        settings.media_type = 'MULTI_LAYER_IMAGE'
        settings.color_depth = '32'
        settings.exr_codec = 'NONE'
        settings.use_exr_interleave = True  # multi-part EXRs fail to write with pixel aspect != 1 (bpy 5.0.1)
        settings.color_management = 'FOLLOW_SCENE'
        r.use_file_extension = False

    def close(self) -> None:
        """Restore the objects' pass indices and remove the scene copy and the temporary files."""
        for obj, pass_index in self._saved_pass_index.items():
            obj.pass_index = pass_index
        self._saved_pass_index.clear()
        if self._copy is not None:
            bpy.data.scenes.remove(self._copy)
            self._copy = None
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None
        result = bpy.data.images.get("Render Result")
        if result is not None and not self._had_render_result:
            bpy.data.images.remove(result)

    def _render(self, cam_obj, samples: int, filter_width: float) -> Dict[str, np.ndarray]:
        from ..core.io.exr import read_exr_channels  # lazy: core.io pulls in scipy

        copy = self._copy
        copy.camera = cam_obj
        copy.cycles.samples = samples
        copy.cycles.filter_width = filter_width
        path = os.path.join(self._folder, "pass.exr")
        copy.render.filepath = path
        result = bpy.ops.render.render(write_still=True, scene=copy.name)
        if 'FINISHED' not in result or not os.path.isfile(path):
            raise RuntimeError(f"camera '{cam_obj.name}': Cycles did not render (result {sorted(result)})")
        prefix = f"{self.view_layer_name}."
        channels = {name[len(prefix):]: a for name, a in read_exr_channels(path).items() if name.startswith(prefix)}
        os.remove(path)
        return channels

    def render_next(self) -> View:
        """Depth (0 = nothing hit), uint8 labels (with class names) and linear photo of the next camera."""
        cam_obj, camera = self.cameras[len(self.views)], self._cores[len(self.views)]
        dof = cam_obj.data.dof
        use_dof, dof.use_dof = dof.use_dof, False  # depth must come from the pixel's central ray
        try:
            passes = self._render(cam_obj, 1, _DEPTH_FILTER_WIDTH)
        finally:
            dof.use_dof = use_dof
        depth, index = passes["Depth.Z"], np.rint(passes["Object Index.X"])
        hit = depth < BACKGROUND_DEPTH
        depth = np.where(hit, depth, 0.0).astype(np.float32)
        classes = None
        if self.class_names is not None:
            classes = np.where(hit, index, 0).astype(np.uint8)
        image = None
        if self.photos:
            passes = self._render(cam_obj, self.photo_samples, self.scene.cycles.filter_width)
            image = np.stack([passes[f"Combined.{c}"] for c in "RGB"], axis=2).astype(np.float32)
            image = np.clip(np.nan_to_num(image), 0.0, None)
        self.views.append(View(name=cam_obj.name, camera=camera, depth=depth, classes=classes, image=image))
        return self.views[-1]


def render_viewset(scene, view_layer, cameras, photo_samples: int = 32, photos: bool = True,
                   progress=None) -> ViewSet:
    """Render every camera synchronously (scripts, background, other operators); ``progress`` may cancel."""
    progress = as_progress(progress)
    renderer = ViewRenderer(scene, view_layer, cameras, photo_samples, photos)
    try:
        renderer.start()
        while not renderer.done:
            progress(len(renderer.views) / len(renderer.cameras),
                     f"rendering '{renderer.cameras[len(renderer.views)].name}'")
            renderer.render_next()
    finally:
        renderer.close()
    progress(1.0, f"rendered {len(renderer.views)} views")
    return renderer.viewset()
