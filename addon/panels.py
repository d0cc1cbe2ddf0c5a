"""The 3D Viewport sidebar tab "HiFi 3D": a main panel plus one sub-panel per pipeline.

A sub-panel appears only when one of its operators is registered, draws the pipeline's settings
(``scene.hifi3d.<group>``) generically, and shows a progress bar while its job runs. ``draw()`` only
reads: no data changes, no file I/O, no heavy imports.
"""
import bpy

from . import jobs, preferences

_CATEGORY = "HiFi 3D"
_SKIPPED_PROPERTIES = {"rna_type", "name"}
# A setting that only matters for one choice of another is shown only then.
_SHOWN_WHEN = {"custom_size": ("size", 'CUSTOM'), "blur_sigma": ("blur", 'GAUSSIAN'),
               "tiles_x": ("tiles", 'GRID'), "tiles_y": ("tiles", 'GRID')}


def _registered(idname: str) -> bool:
    """Whether the operator ``prefix.name`` is registered (its RNA type is ``PREFIX_OT_name``)."""
    prefix, name = idname.split(".")
    return hasattr(bpy.types, f"{prefix.upper()}_OT_{name}")


def _draw_dependency_status(layout) -> None:
    if preferences.torch_available():
        layout.label(text=f"PyTorch {preferences.torch_version()}", icon='CHECKMARK')
    else:
        layout.label(text="PyTorch is not installed", icon='ERROR')
        layout.label(text="Preferences > Add-ons > HiFi 3D > Install Dependencies")


def _draw_operator(layout, idname: str, needs_torch: bool) -> None:
    """The operator's button, its job's progress bar while it runs, or a disabled button with the reason."""
    state = jobs.active_job(idname)
    if state is not None:
        layout.progress(factor=state.fraction, type='BAR', text=f"{state.label}: {state.message}")
        return
    row = layout.row()
    if needs_torch and not preferences.torch_available():
        row.enabled = False
        row.operator(idname)
        layout.label(text="Needs PyTorch (see the HiFi 3D panel)", icon='INFO')
        return
    row.operator(idname)


def _draw_settings(layout, group) -> None:
    """Every property of a PropertyGroup, in declaration order."""
    layout.use_property_split = True
    layout.use_property_decorate = False
    for prop in group.bl_rna.properties:
        name = prop.identifier
        owner, value = _SHOWN_WHEN.get(name, (None, None))
        if name not in _SKIPPED_PROPERTIES and (owner is None or getattr(group, owner, value) == value):
            layout.prop(group, name)


class HIFI3D_PT_main(bpy.types.Panel):
    bl_idname = "HIFI3D_PT_main"
    bl_label = "HiFi 3D"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = _CATEGORY

    def draw(self, context):
        layout = self.layout
        _draw_dependency_status(layout.column(align=True))
        if _registered("hifi3d.add_procedural_city"):
            _draw_operator(layout, "hifi3d.add_procedural_city", needs_torch=False)


class _PipelinePanel:
    """A sub-panel of the main panel for one pipeline (settings group + operators)."""
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = _CATEGORY
    bl_parent_id = "HIFI3D_PT_main"
    settings_group = ""
    operators = ()
    needs_torch = True

    @classmethod
    def poll(cls, context):
        return any(_registered(idname) for idname in cls.operators)

    def draw(self, context):
        layout = self.layout
        settings = getattr(context.scene, "hifi3d", None)
        group = getattr(settings, self.settings_group, None) if settings is not None else None
        if group is not None:
            _draw_settings(layout.column(), group)
        for idname in self.operators:
            if _registered(idname):
                _draw_operator(layout, idname, self.needs_torch)


def _pipeline_panel(key: str, label: str, operators, needs_torch: bool = True, closed: bool = False):
    return type(f"HIFI3D_PT_{key}", (_PipelinePanel, bpy.types.Panel), {
        "bl_idname": f"HIFI3D_PT_{key}", "bl_label": label, "settings_group": key, "operators": tuple(operators),
        "needs_torch": needs_torch, "bl_options": {'DEFAULT_CLOSED'} if closed else set()})


_classes = (
    HIFI3D_PT_main,
    _pipeline_panel("views", "Views", ("hifi3d.render_views", "hifi3d.import_views"), needs_torch=False),
    _pipeline_panel("fusion", "Fusion", ("hifi3d.fuse_depth",)),
    _pipeline_panel("completion", "Completion", ("hifi3d.complete_point_cloud",)),
    _pipeline_panel("texture", "Texture", ("hifi3d.bake_texture",)),
    _pipeline_panel("pipeline", "Pipeline", ("hifi3d.run_pipeline",)),
)
register, unregister = bpy.utils.register_classes_factory(_classes)
