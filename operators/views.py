"""Render Views (scene cameras -> views folder) and Import Views (views folder / COLMAP -> cameras).

Render Views cannot use the JobOperator worker thread: Cycles renders through ``bpy.ops`` on the
main thread. So ``execute()`` renders every camera synchronously (scripts, tests, background) and
``invoke()`` runs a modal operator that renders one camera per timer tick, so the UI shows progress
and Esc cancels between cameras. Views are kept in memory and the folder is written only once every
camera has rendered, so a cancelled or failed run leaves no partial output behind.
"""
from pathlib import Path

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

from ..addon import convert
from ..addon.jobs import JobOperator
from ..addon.render import ViewRenderer
from ..core.errors import InputError
from ..core.types import ViewSet


def _folder(directory: str, what: str) -> Path:
    if not directory:
        raise InputError(f"{what}: no directory given; set Directory to a views folder")
    return Path(bpy.path.abspath(directory))


def scene_cameras(context, selected_only: bool):
    """The scene's cameras (or the selected ones), by name; InputError if there are none."""
    scene = context.scene
    cameras = [o for o in scene.objects if o.type == 'CAMERA']
    if selected_only:
        cameras = [o for o in cameras if o.select_get(view_layer=context.view_layer)]
    if not cameras:
        which = "selected cameras" if selected_only else "cameras"
        raise InputError(f"scene '{scene.name}' has no {which}; add a camera (Add > Camera)"
                         + (" or turn off Selected Cameras Only" if selected_only else ""))
    return sorted(cameras, key=lambda o: o.name)


class _RenderRun:
    """One Render Views run: the cameras, the renderer and the views rendered so far."""

    def __init__(self, context, directory: str, selected_only: bool, photo_samples: int, photos: bool):
        self.folder = _folder(directory, "Render Views")
        if self.folder.exists() and not self.folder.is_dir():
            raise InputError(f"Render Views: '{self.folder}' is a file; choose a folder")
        self.cameras = scene_cameras(context, selected_only)
        for cam in self.cameras:
            convert.camera_to_core(cam, context.scene)  # reject unsupported cameras before rendering
        self.renderer = ViewRenderer(context.scene, context.view_layer, photo_samples, photos)
        self.renderer.check_memory_for(len(self.cameras))
        self.views = []

    @property
    def done(self) -> bool:
        return len(self.views) == len(self.cameras)

    def step(self) -> None:
        self.views.append(self.renderer.render(self.cameras[len(self.views)]))

    def write(self) -> str:
        from ..core.io import write_views_folder  # lazy: core.io pulls in scipy

        write_views_folder(self.folder, ViewSet(self.views, self.renderer.class_names))
        classes = f", classes {self.renderer.class_names[1:]}" if self.renderer.class_names else ""
        return f"Rendered {len(self.views)} views into '{self.folder}'{classes}"


class HIFI3D_OT_render_views(bpy.types.Operator):
    """Render z-depth, class maps and photos from the scene's cameras with Cycles into a views folder"""
    bl_idname = "hifi3d.render_views"
    bl_label = "Render Views"
    bl_options = {'REGISTER'}

    directory: StringProperty(name="Directory", subtype='DIR_PATH',
                              description="Views folder to write (views.json, depth/, classes/, images/)")
    selected_only: BoolProperty(name="Selected Cameras Only", default=False,
                                description="Render only the selected cameras instead of every camera")
    photos: BoolProperty(name="Render Photos", default=True, description="Also render an 8-bit sRGB photo per view")
    photo_samples: IntProperty(name="Photo Samples", default=32, min=1, max=65536,
                               description="Cycles samples for the photos (depth and classes need only one)")

    @classmethod
    def poll(cls, context):
        if context.scene is None:
            cls.poll_message_set("Render Views needs a scene")
            return False
        return True

    def _start(self, context):
        try:
            run = _RenderRun(context, self.directory, self.selected_only, self.photo_samples, self.photos)
        except InputError as err:
            self.report({'ERROR'}, str(err))
            return None
        try:
            run.renderer.start()
        except BaseException:
            run.renderer.close()
            raise
        return run

    def _finish(self, run, error=None):
        """Restore the scene, then write the folder (or report why not); the operator's result."""
        run.renderer.close()
        if error is None:
            try:
                self.report({'INFO'}, run.write())
                return {'FINISHED'}
            except InputError as err:
                error = err
        self.report({'ERROR'}, str(error) if isinstance(error, InputError)
                    else f"Render Views failed: {type(error).__name__}: {error}")
        return {'CANCELLED'}

    def execute(self, context):
        run = self._start(context)
        if run is None:
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0, len(run.cameras))
        try:
            while not run.done:
                wm.progress_update(len(run.views))
                run.step()
        except Exception as err:  # reported; the scene is restored either way
            return self._finish(run, err)
        finally:
            wm.progress_end()
        return self._finish(run)

    def invoke(self, context, event):
        settings = context.scene.hifi3d.views
        if not self.properties.is_property_set("directory"):
            self.directory = settings.folder
        if not self.properties.is_property_set("selected_only"):
            self.selected_only = settings.selected_only
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._run = self._start(context)
        if self._run is None:
            return {'CANCELLED'}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, len(self._run.cameras))
        return {'RUNNING_MODAL'}

    def _end_modal(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        run = self._run
        if event.type in {'ESC', 'RIGHTMOUSE'} and event.value == 'PRESS':
            self._end_modal(context)
            run.renderer.close()
            self.report({'WARNING'}, "Render Views cancelled; nothing was written")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}  # no edits (or undo) while the renderer holds the scene's objects
        try:
            run.step()
        except Exception as err:  # reported; the scene is restored either way
            self._end_modal(context)
            return self._finish(run, err)
        context.window_manager.progress_update(len(run.views))
        if context.workspace is not None:
            context.workspace.status_text_set(
                f"Render Views: {len(run.views)}/{len(run.cameras)} cameras - Esc to cancel")
        if not run.done:
            return {'RUNNING_MODAL'}
        self._end_modal(context)
        return self._finish(run)


class HIFI3D_OT_import_views(JobOperator, bpy.types.Operator):
    """Add cameras (with their photos as background images) from a views folder or a COLMAP workspace"""
    bl_idname = "hifi3d.import_views"
    bl_label = "Import Views"
    bl_options = {'REGISTER', 'UNDO'}
    job_label = "Import Views"

    directory: StringProperty(name="Directory", subtype='DIR_PATH',
                              description="A views folder (views.json) or a COLMAP workspace")

    def invoke(self, context, event):
        if not self.properties.is_property_set("directory"):
            self.directory = context.scene.hifi3d.views.folder
        return super().invoke(context, event)

    def gather(self, context):
        folder = _folder(self.directory, "Import Views")
        if not folder.is_dir():
            raise InputError(f"Import Views: folder '{folder}' does not exist")
        return folder

    @staticmethod
    def compute(folder, progress):
        from ..core.io import read_scene  # lazy: core.io pulls in scipy

        progress(0.0, "reading views")
        viewset = read_scene(folder)
        progress(1.0, f"read {len(viewset)} views")
        return folder, viewset

    def apply(self, context, result):
        folder, viewset = result
        scene = context.scene
        sizes = {(v.camera.width, v.camera.height) for v in viewset}
        first = viewset[0].camera
        collection = bpy.data.collections.new(folder.name or "Views")
        # The scene must render at the views' size before the cameras are built for it.
        render = scene.render
        saved = (render.resolution_x, render.resolution_y, render.resolution_percentage,
                 render.pixel_aspect_x, render.pixel_aspect_y)
        convert.match_scene_to_camera(scene, first)
        approximated = []
        try:
            for view in viewset:
                obj = convert.camera_from_core(view.camera, view.name, collection, scene)
                if view.camera.width == first.width and view.camera.height == first.height:
                    fy = convert.camera_to_core(obj, scene).K[1, 1]
                    if abs(fy - view.camera.K[1, 1]) > 1e-3 * view.camera.K[1, 1]:
                        approximated.append(view.name)
                if view.image is not None:
                    background = obj.data.background_images.new()
                    background.image = convert.linear_to_image(view.name, view.image, float_buffer=False)
                    obj.data.show_background_images = True
        except BaseException:
            (render.resolution_x, render.resolution_y, render.resolution_percentage,
             render.pixel_aspect_x, render.pixel_aspect_y) = saved
            raise
        scene.collection.children.link(collection)
        if scene.camera is None:
            scene.camera = collection.objects[0]
        if len(sizes) > 1:
            self.report({'WARNING'}, f"views have {len(sizes)} different sizes; the scene renders at "
                                     f"{first.width}x{first.height} and the other cameras keep their field of view")
        if approximated:
            self.report({'WARNING'}, f"{len(approximated)} cameras (e.g. '{approximated[0]}') have another fy/fx ratio "
                                     "than the first; Blender shares one pixel aspect per scene, so their fy is off")
        return f"Imported {len(viewset)} cameras into '{collection.name}' ({first.width}x{first.height})"


classes = (HIFI3D_OT_render_views, HIFI3D_OT_import_views)
