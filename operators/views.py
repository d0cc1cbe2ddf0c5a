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

from ..addon import convert, render
from ..addon.jobs import JobOperator, modal_available
from ..core.errors import InputError


def _folder(directory: str, what: str) -> Path:
    if not directory:
        raise InputError(f"{what}: no directory given; set Directory to a views folder")
    return Path(bpy.path.abspath(directory))


def _write(folder: Path, viewset) -> str:
    from ..core.io import write_views_folder  # lazy: core.io pulls in scipy

    write_views_folder(folder, viewset)
    classes = f", classes {viewset.class_names[1:]}" if viewset.class_names else ""
    return f"Rendered {len(viewset)} views into '{folder}'{classes}"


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

    def _prepare(self, context):
        """(output folder, cameras); InputError for anything the user must fix first."""
        folder = _folder(self.directory, "Render Views")
        if folder.exists() and not folder.is_dir():
            raise InputError(f"Render Views: '{folder}' is a file; choose a folder")
        return folder, render.scene_cameras(context.scene, context.view_layer, self.selected_only)

    def _cancelled(self):
        self.report({'WARNING'}, "Render Views cancelled; nothing was written")
        return {'CANCELLED'}

    def _failed(self, err):
        self.report({'ERROR'}, str(err) if isinstance(err, InputError)
                    else f"Render Views failed: {type(err).__name__}: {err}")
        return {'CANCELLED'}

    def execute(self, context):
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            folder, cameras = self._prepare(context)
            viewset = render.render_viewset(context.scene, context.view_layer, cameras, self.photo_samples,
                                            self.photos, lambda f, m: wm.progress_update(100 * f))
            self.report({'INFO'}, _write(folder, viewset))
        except KeyboardInterrupt:  # Ctrl-C: a cancel; the renderer has restored the scene
            return self._cancelled()
        except Exception as err:  # reported; the renderer has restored the scene
            return self._failed(err)
        finally:
            wm.progress_end()
        return {'FINISHED'}

    def invoke(self, context, event):
        settings = context.scene.hifi3d.views
        if not self.properties.is_property_set("directory"):
            self.directory = settings.folder
        if not self.properties.is_property_set("selected_only"):
            self.selected_only = settings.selected_only
        if not modal_available(context):
            return self.execute(context)
        try:
            self._folder, cameras = self._prepare(context)
            self._renderer = render.ViewRenderer(context.scene, context.view_layer, cameras, self.photo_samples,
                                                 self.photos)
            self._renderer.start()
        except Exception as err:
            if hasattr(self, "_renderer"):
                self._renderer.close()
            return self._failed(err)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, len(cameras))
        return {'RUNNING_MODAL'}

    def _end_modal(self, context):
        self._renderer.close()
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def modal(self, context, event):
        renderer = self._renderer
        if event.type in {'ESC', 'RIGHTMOUSE'} and event.value == 'PRESS':
            self._end_modal(context)
            return self._cancelled()
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'}  # no edits (or undo) while the renderer holds the scene's objects
        try:
            renderer.render_next()
        except KeyboardInterrupt:  # Ctrl-C during a render: as Esc
            self._end_modal(context)
            return self._cancelled()
        except Exception as err:  # reported; the scene is restored either way
            self._end_modal(context)
            return self._failed(err)
        if not renderer.done:
            context.window_manager.progress_update(len(renderer.views))
            if context.workspace is not None:
                context.workspace.status_text_set(
                    f"Render Views: {len(renderer.views)}/{len(renderer.cameras)} cameras - Esc to cancel")
            return {'RUNNING_MODAL'}
        self._end_modal(context)
        try:
            self.report({'INFO'}, _write(self._folder, renderer.viewset()))
        except InputError as err:
            return self._failed(err)
        return {'FINISHED'}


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
        viewset = read_scene(folder, with_maps=False)  # cameras and photos only: depth is for fusion
        progress(1.0, f"read {len(viewset)} views")
        return folder, viewset

    def apply(self, context, result):
        folder, viewset = result
        scene = context.scene
        sizes = {(v.camera.width, v.camera.height) for v in viewset}
        first = viewset[0].camera
        collection = bpy.data.collections.new(folder.name or "Views")
        objects = []
        for view in viewset:  # built for the first view's size; the scene is changed last, once all exist
            obj = convert.camera_from_core(view.camera, view.name, collection, scene, frame=first)
            if view.image is not None:
                background = obj.data.background_images.new()
                background.image = convert.linear_to_image(view.name, view.image, float_buffer=False)
                obj.data.show_background_images = True
            objects.append(obj)
        convert.match_scene_to_camera(scene, first)
        # Blender has one pixel aspect per scene: views with another fy / fx than the first get an approximate fy.
        approximated = [view.name for view, obj in zip(viewset, objects)
                        if (view.camera.width, view.camera.height) == (first.width, first.height)
                        and abs(convert.camera_to_core(obj, scene).K[1, 1] - view.camera.K[1, 1])
                        > 1e-3 * view.camera.K[1, 1]]
        scene.collection.children.link(collection)
        if scene.camera is None:
            scene.camera = collection.objects[0]
        if len(sizes) > 1:
            self.report({'WARNING'}, f"views have {len(sizes)} different sizes; the scene renders at "
                                     f"{first.width}x{first.height} and the other cameras keep their field of view")
        if approximated:
            self.report({'WARNING'}, f"{len(approximated)} cameras (e.g. '{approximated[0]}') have another fy/fx ratio "
                                     "than the first; their fy is approximate")
        return f"Imported {len(viewset)} cameras into '{collection.name}' ({first.width}x{first.height})"


classes = (HIFI3D_OT_render_views, HIFI3D_OT_import_views)
