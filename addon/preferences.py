"""Machine-level settings: the compute device, and PyTorch (status, install button, install log).

torch is too big to bundle as a manifest wheel (hundreds of MB per platform, CPU vs CUDA builds), so
*Install Dependencies* pip-installs it into the extension's user folder
(``extension_path_user(.../site-packages)``), which survives upgrades and is removed on uninstall.
That folder is appended to ``sys.path`` (after Blender's own packages, so Blender's numpy wins) at
register time and right after a successful install, so operators' poll turns true without restart.

Helpers for operators: :func:`get_preferences`, :func:`compute_device`, :func:`torch_available`,
:func:`poll_requires_torch`.
"""
from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import logging
import os
import subprocess
import sys
import threading
from collections import deque

import bpy
from bpy.props import EnumProperty, StringProperty

from .. import __package__ as base_package

log = logging.getLogger(__name__)

TORCH_REQUIREMENT = "torch>=2.4"
TORCH_INDEX_URLS = {
    'CPU': "https://download.pytorch.org/whl/cpu",
    'CUDA': "https://download.pytorch.org/whl/cu126",
}
INSTALL_HINT = "open Preferences > Add-ons > HiFi 3D and click Install Dependencies"
_LOG_LINES_KEPT = 400
_LOG_LINES_SHOWN = 12


# -- torch detection -------------------------------------------------------------------------------
_torch_status: dict = {}


def refresh_torch_status() -> None:
    """Look torch up again (after an install or a sys.path change); cheap: no import of torch."""
    importlib.invalidate_caches()
    spec = importlib.util.find_spec("torch")
    version = None
    if spec is not None:
        # The version of the torch that `import torch` picks, not of another one further down sys.path.
        folder = os.path.dirname(next(iter(spec.submodule_search_locations or [spec.origin])))
        dists = list(importlib.metadata.distributions(name="torch", path=[folder]))
        version = dists[0].version if dists else "unknown version"
    _torch_status.clear()
    _torch_status.update(found=spec is not None, version=version)


def torch_available() -> bool:
    """Whether ``import torch`` can find a torch package (cached; see :func:`refresh_torch_status`)."""
    if not _torch_status:
        refresh_torch_status()
    return _torch_status["found"]


def torch_version():
    """The installed torch version string, or None."""
    return _torch_status.get("version") if torch_available() else None


def poll_requires_torch(cls) -> bool:
    """For ``poll()``: True when torch is there, else False with a message pointing at the install button."""
    if torch_available():
        return True
    cls.poll_message_set(f"PyTorch is not installed: {INSTALL_HINT}")
    return False


# -- preferences -----------------------------------------------------------------------------------
def get_preferences(context=None):
    """This extension's AddonPreferences, or None when it is not enabled as an extension."""
    context = context or bpy.context
    addon = context.preferences.addons.get(base_package)
    return addon.preferences if addon is not None else None


def compute_device(context=None) -> str:
    """The torch device name pipelines should use: 'cpu' or 'cuda'."""
    prefs = get_preferences(context)
    return prefs.device.lower() if prefs is not None else "cpu"


def user_site_packages(create: bool = False) -> str | None:
    """The extension's private site-packages folder, or None outside an extension install."""
    try:
        return bpy.utils.extension_path_user(base_package, path="site-packages", create=create)
    except ValueError:  # enabled as a legacy add-on: there is no extension user folder
        return None


def add_site_packages_to_path() -> bool:
    """Append the user site-packages folder to sys.path if it exists; returns whether it is on it."""
    folder = user_site_packages()
    if folder is None or not os.path.isdir(folder):
        return False
    if folder not in sys.path:
        sys.path.append(folder)
    refresh_torch_status()
    return True


# -- installer -------------------------------------------------------------------------------------
class _Installer:
    """One pip run in a worker thread; the log and the outcome are read by the UI on the main thread."""

    def __init__(self):
        self.lines = deque(maxlen=_LOG_LINES_KEPT)
        self.thread = None
        self.returncode = None
        self.summary = ""
        self.source = ""

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def start(self, command, env, source: str = "", remove_after: str | None = None) -> None:
        """Run ``command``; ``source`` names where the wheels come from (for the messages) and the
        file ``remove_after`` is deleted once the command has ended, however it ended."""
        self.lines.clear()
        self.returncode = None
        self.summary = ""
        self.source = source
        self.lines.append("$ " + " ".join(command))
        self.thread = threading.Thread(target=self._run, args=(command, env, remove_after), daemon=True)
        self.thread.start()

    def _run(self, command, env, remove_after) -> None:
        try:
            proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                    text=True, bufsize=1)
            for line in proc.stdout:
                self.lines.append(line.rstrip())
            self.returncode = proc.wait()
        except OSError as err:
            self.lines.append(f"could not start pip: {err}")
            self.returncode = -1
        finally:
            if remove_after is not None and os.path.exists(remove_after):
                os.remove(remove_after)


_installer = _Installer()


def _numpy_constraints_file(folder: str) -> str:
    """pip constraints pinning numpy to the running version (Blender's numpy must not change); in the
    extension's user folder, not the temp folder, so that a quit during an install leaves no stray file."""
    import numpy

    path = os.path.join(folder, "pip-constraints.txt")
    with open(path, "w") as f:
        f.write(f"numpy=={numpy.__version__}\n")
    return path


def _is_url(wheel_source: str) -> bool:
    return "://" in wheel_source


def pip_command(target: str, build: str, wheel_source: str, constraints: str) -> list:
    """The pip command line; ``wheel_source`` may be a local wheel folder or an index URL (else the
    PyTorch index for ``build``)."""
    cmd = [sys.executable, "-m", "pip", "install", "--upgrade", "--no-input", "--disable-pip-version-check",
           "--target", target, "--constraint", constraints]
    if wheel_source and not _is_url(wheel_source):
        cmd += ["--no-index", "--find-links", wheel_source]
    else:
        cmd += ["--index-url", wheel_source or TORCH_INDEX_URLS[build], "--extra-index-url", "https://pypi.org/simple"]
    return cmd + [TORCH_REQUIREMENT]


def _install_problem(wheel_source: str) -> str | None:
    """Why an install cannot start, phrased as what to do; None when it can."""
    if _installer.running:
        return "An install is already running; wait for it to finish (see its log in the preferences)"
    if user_site_packages() is None:
        return "HiFi 3D is enabled as a legacy add-on, which has no extension user folder; install it as an extension"
    if importlib.util.find_spec("pip") is None:
        return f"pip is not available for {sys.executable}; run '{sys.executable} -m ensurepip' and try again"
    if wheel_source and not _is_url(wheel_source):
        if not os.path.isdir(wheel_source):
            return (f"Wheel Source folder '{wheel_source}' does not exist; set Wheel Source to a folder holding "
                    "the torch wheel and the wheels it requires, or clear it to download PyTorch")
    elif not bpy.app.online_access:
        return ("Online access is disabled: allow it in Preferences > System > Network, or set Wheel Source "
                "to a local folder holding the torch wheel and the wheels it requires")
    return None


def _failure_summary() -> str:
    """What went wrong, from pip's last line, and what to check for this kind of wheel source."""
    last = next((line.strip() for line in reversed(_installer.lines) if line.strip()), "no output")
    reason = last.removeprefix("ERROR: ").rstrip(".")
    source = _installer.source
    if source and not _is_url(source):
        where, check = f"folder '{source}'", "the folder must hold the torch wheel and the wheels it requires"
    else:
        where, check = source, "check the network connection, or set Wheel Source to a local folder of wheels"
    return (f"Installing PyTorch from {where} failed (pip exit code {_installer.returncode}): {reason}; "
            f"{check} (the log is in the preferences)")


def _finish_install(operator=None) -> bool:
    """Main thread, after pip exited: make the new packages importable and report the outcome."""
    ok = _installer.returncode == 0
    if ok:
        add_site_packages_to_path()
        if torch_available():
            _installer.summary = f"PyTorch {torch_version()} installed into {user_site_packages()}"
            if "torch" in sys.modules:  # an older torch is already loaded in this Blender process
                _installer.summary += "; restart Blender to use it"
        else:
            ok = False
            _installer.summary = "pip finished but torch still cannot be found; see the log in the preferences"
    else:
        _installer.summary = _failure_summary()
    _installer.lines.append(_installer.summary)
    (log.info if ok else log.error)(_installer.summary)
    if operator is not None:
        operator.report({'INFO'} if ok else {'ERROR'}, _installer.summary)
    return ok


def _redraw_preferences() -> None:
    wm = bpy.context.window_manager
    for window in wm.windows if wm else ():
        for area in window.screen.areas:
            if area.type == 'PREFERENCES':
                area.tag_redraw()


def _poll_installer():
    """bpy.app.timers callback (UI only): redraw the log while pip runs, finish on the main thread."""
    _redraw_preferences()
    if _installer.running:
        return 0.5
    _finish_install()
    _redraw_preferences()
    return None


class HIFI3D_OT_install_dependencies(bpy.types.Operator):
    """Download and install PyTorch into HiFi 3D's user folder (needs online access or a local wheel folder)"""
    bl_idname = "hifi3d.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {'INTERNAL'}

    wheel_source: StringProperty(
        name="Wheel Source", default="",
        description="Local folder with wheels or an index URL; empty uses the preference (else the PyTorch index)")

    def _start(self, context) -> bool:
        prefs = get_preferences(context)
        build = prefs.torch_build if prefs is not None else 'CPU'
        source = bpy.path.abspath(self.wheel_source or (prefs.wheel_source if prefs is not None else ""))
        problem = _install_problem(source)
        if problem:
            self.report({'ERROR'}, problem)
            return False
        env = dict(os.environ, PYTHONNOUSERSITE="1", PIP_NO_INPUT="1")
        target = user_site_packages(create=True)
        constraints = _numpy_constraints_file(os.path.dirname(target))
        command = pip_command(target, build, source, constraints)
        _installer.start(command, env, source or TORCH_INDEX_URLS[build], remove_after=constraints)
        return True

    def execute(self, context):
        # Scripts and --background: wait for pip here (timers never fire in the bpy module).
        if not self._start(context):
            return {'CANCELLED'}
        _installer.thread.join()
        return {'FINISHED'} if _finish_install(self) else {'CANCELLED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {'CANCELLED'}
        bpy.app.timers.register(_poll_installer, first_interval=0.5)
        self.report({'INFO'}, "Installing PyTorch in the background; the log is in the HiFi 3D preferences")
        return {'FINISHED'}


class HIFI3D_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = base_package

    device: EnumProperty(name="Compute Device", default='CPU', items=(
        ('CPU', "CPU", "Run the pipelines on the CPU"),
        ('CUDA', "CUDA", "Run the pipelines on an NVIDIA GPU (needs a CUDA build of PyTorch)")),
        description="Where fusion, completion and texture networks run")
    torch_build: EnumProperty(name="PyTorch Build", default='CPU', items=(
        ('CPU', "CPU", "The CPU-only build (smaller download, works everywhere)"),
        ('CUDA', "CUDA", "The CUDA build (large download; needs an NVIDIA GPU and driver)")),
        description="Which PyTorch build Install Dependencies downloads")
    wheel_source: StringProperty(
        name="Wheel Source", default="", subtype='NONE',
        description="Optional: a local folder of wheels (installs offline) or a package index URL (https://...)")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "device")
        box = layout.box()
        box.label(text="Dependencies")
        if torch_available():
            box.label(text=f"PyTorch {torch_version()} is installed", icon='CHECKMARK')
        else:
            box.label(text="PyTorch is not installed: the pipelines stay disabled until it is", icon='ERROR')
        folder = user_site_packages()
        box.label(text=f"Install folder: {folder or 'none (legacy add-on)'}")
        box.prop(self, "torch_build")
        box.prop(self, "wheel_source")
        if not bpy.app.online_access:
            box.label(text="Online access is disabled; only a local wheel folder can be used", icon='INFO')
        row = box.row()
        row.enabled = not _installer.running
        row.operator(HIFI3D_OT_install_dependencies.bl_idname,
                     text="Installing..." if _installer.running else "Install Dependencies", icon='IMPORT')
        if _installer.lines:
            log_box = box.box()
            for line in list(_installer.lines)[-_LOG_LINES_SHOWN:]:
                log_box.label(text=line[:160])


_classes = (HIFI3D_OT_install_dependencies, HIFI3D_AP_preferences)
_register, _unregister = bpy.utils.register_classes_factory(_classes)


def register():
    _register()
    add_site_packages_to_path()
    refresh_torch_status()


def unregister():
    _unregister()
    if bpy.app.timers.is_registered(_poll_installer):
        bpy.app.timers.unregister(_poll_installer)
