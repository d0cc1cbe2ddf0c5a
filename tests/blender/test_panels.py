"""The HiFi 3D sidebar: sub-panels only for registered operators, settings, progress, torch status.

The bpy module cannot draw, so draw() runs against a layout that records what it was asked to show.
"""
import sys

import bpy
import pytest

ADDON = "bl_ext.hifi3d_test.hifi3d"


class RecordingLayout:
    """The part of ``bpy.types.UILayout`` the panels use; every element lands in ``log``."""

    def __init__(self, log=None, enabled=True):
        self.log = [] if log is None else log
        self.enabled = enabled
        self.use_property_split = self.use_property_decorate = False

    def _child(self):
        return RecordingLayout(self.log, self.enabled)

    row = column = box = lambda self, **kw: self._child()

    def label(self, text="", icon='NONE'):
        self.log.append(("label", text))

    def prop(self, data, identifier, **kw):
        self.log.append(("prop", identifier))

    def operator(self, idname, **kw):
        self.log.append(("operator", idname, self.enabled))

    def progress(self, factor=0.0, type='BAR', text=""):
        self.log.append(("progress", round(factor, 3), text))


def draw(panel_name):
    """Run a registered panel's draw() with a recording layout; returns what it laid out."""
    panel = getattr(bpy.types, panel_name)

    class Drawn:  # stands in for the panel instance Blender would create
        layout = RecordingLayout()

        def __getattr__(self, name):
            return getattr(panel, name)

    drawn = Drawn()
    panel.draw(drawn, bpy.context)
    return drawn.layout.log


@pytest.fixture
def modules(scene):
    return sys.modules[f"{ADDON}.addon.preferences"], sys.modules[f"{ADDON}.addon.jobs"]


def test_sub_panels_exist_only_for_registered_operators(scene):
    panels = {"HIFI3D_PT_views": ("render_views", "import_views"), "HIFI3D_PT_fusion": ("fuse_depth",),
              "HIFI3D_PT_completion": ("complete_point_cloud",), "HIFI3D_PT_texture": ("bake_texture",),
              "HIFI3D_PT_pipeline": ("run_pipeline",)}
    for panel, operators in panels.items():
        expected = any(hasattr(bpy.types, f"HIFI3D_OT_{op}") for op in operators)
        assert getattr(bpy.types, panel).poll(bpy.context) == expected, panel
    assert bpy.types.HIFI3D_PT_views.poll(bpy.context)  # Render/Import Views are registered


def test_views_panel_draws_its_settings_and_buttons(scene):
    log = draw("HIFI3D_PT_views")
    assert [e[1] for e in log if e[0] == "prop"] == ["folder", "selected_only"]
    assert ("operator", "hifi3d.render_views", True) in log and ("operator", "hifi3d.import_views", True) in log


def test_main_panel_shows_dependency_status_and_city_button(scene, modules):
    prefs, _ = modules
    log = draw("HIFI3D_PT_main")
    assert ("label", f"PyTorch {prefs.torch_version()}") in log
    assert ("operator", "hifi3d.add_procedural_city", True) in log


def test_missing_torch_disables_buttons_with_the_reason(scene, modules, monkeypatch):
    prefs, _ = modules
    panels = sys.modules[f"{ADDON}.addon.panels"]
    monkeypatch.setitem(prefs._torch_status, "found", False)
    main = draw("HIFI3D_PT_main")
    assert ("label", "PyTorch is not installed") in main
    assert ("label", "Preferences > Add-ons > HiFi 3D > Install Dependencies") in main
    assert ("operator", "hifi3d.add_procedural_city", True) in main  # needs no torch
    layout = RecordingLayout()
    panels._draw_operator(layout, "hifi3d.import_views", needs_torch=True)
    assert layout.log == [("operator", "hifi3d.import_views", False),
                          ("label", "Needs PyTorch (see the HiFi 3D panel)")]
    torch_panels = [p for p in ("HIFI3D_PT_fusion", "HIFI3D_PT_completion", "HIFI3D_PT_texture", "HIFI3D_PT_pipeline")
                    if getattr(bpy.types, p).poll(bpy.context)]
    for panel in torch_panels:  # the pipelines registered so far
        buttons = [e for e in draw(panel) if e[0] == "operator"]
        assert buttons and all(enabled is False for _, _, enabled in buttons), panel


def test_running_job_shows_a_progress_bar_instead_of_its_button(scene, modules, monkeypatch):
    _, jobs = modules
    monkeypatch.setitem(jobs._active, "hifi3d.import_views", jobs.JobState("Import Views", 0.4, "reading views"))
    log = draw("HIFI3D_PT_views")
    assert ("progress", 0.4, "Import Views: reading views") in log
    assert not any(e[:2] == ("operator", "hifi3d.import_views") for e in log)
    assert ("operator", "hifi3d.render_views", True) in log


def _missing_descriptions(owner, properties):
    missing = []
    for prop in properties:
        if prop.identifier in _UNDESCRIBED or prop.type == 'POINTER':
            continue
        if not prop.description:
            missing.append(f"{owner}.{prop.identifier}")
        if prop.type == 'ENUM':
            missing += [f"{owner}.{prop.identifier}['{item.identifier}']" for item in prop.enum_items
                        if not item.description]
    return missing


_UNDESCRIBED = {"rna_type", "name", "bl_idname"}


def test_every_operator_property_and_setting_has_a_tooltip(scene):
    missing = []
    for name in dir(bpy.ops.hifi3d):
        missing += _missing_descriptions(f"hifi3d.{name}", getattr(bpy.ops.hifi3d, name).get_rna_type().properties)
    settings = scene.hifi3d
    for group in (p.identifier for p in settings.bl_rna.properties if p.type == 'POINTER'):
        missing += _missing_descriptions(f"scene.hifi3d.{group}", getattr(settings, group).bl_rna.properties)
    preferences = bpy.context.preferences.addons[ADDON].preferences
    missing += _missing_descriptions("preferences", preferences.bl_rna.properties)
    assert not missing, f"no description (tooltip): {missing}"
