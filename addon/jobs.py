"""Run a core pipeline from an operator: synchronously in ``execute()``, threaded from ``invoke()``.

An operator mixes in :class:`JobOperator` and supplies three steps:

- ``gather(context) -> inputs``: main thread, reads bpy into plain numpy/dataclasses, raises
  ``InputError`` for bad input;
- ``compute(inputs, progress) -> result``: a *staticmethod* that only calls ``core`` (it may run in a
  worker thread, so it must never touch bpy);
- ``apply(context, result) -> str | None``: main thread, writes the result into ``bpy.data`` and may
  return a short summary for the info report.

Scripts, tests and ``--background`` go through ``execute()`` (timers never fire there). In the
interactive UI ``invoke()`` runs ``compute`` in a thread, shows progress in the status bar and the
panel, cancels on Esc, and applies the result on the main thread in one undoable step. Ctrl-C in the
console (``KeyboardInterrupt``) is a cancel too, on either path. If anything fails, or the user
cancels, every data-block that ``apply`` created is removed again, so the scene is left exactly as it
was; ``apply`` must make any change to *existing* data (a new UV layer, a material slot) only after
everything that can fail has succeeded.
"""
from __future__ import annotations

import logging
import threading
import traceback
from dataclasses import dataclass

import bpy

from ..core.errors import Cancelled, InputError
from ..core.progress import Progress

log = logging.getLogger(__name__)

# What the user stopped: Esc / the cancel flag inside a pipeline, or Ctrl-C in the console.
_CANCELS = (Cancelled, KeyboardInterrupt)

# bpy.data collections whose new members a failed apply() must remove again.
_TRACKED = ("objects", "meshes", "pointclouds", "materials", "images", "collections", "cameras", "node_groups",
            "lights", "worlds")


@dataclass
class JobState:
    """What the panel shows while a job runs."""
    label: str
    fraction: float = 0.0
    message: str = "starting"


_active: dict = {}


def active_job(idname: str):
    """The running JobState of operator ``idname`` (for panels), or None."""
    return _active.get(idname)


def modal_available(context) -> bool:
    """Whether ``invoke()`` may go modal: timer events fire only in a UI with a window."""
    return not bpy.app.background and context.window is not None


class _DataSnapshot:
    """Pointers of the tracked data-blocks, to undo a partial ``apply``."""

    def __init__(self):
        self.before = {name: {id_.as_pointer() for id_ in getattr(bpy.data, name)} for name in _TRACKED}

    def remove_new(self) -> None:
        for name in reversed(_TRACKED):
            coll = getattr(bpy.data, name)
            for id_ in [i for i in coll if i.as_pointer() not in self.before[name]]:
                coll.remove(id_)


class _Worker(threading.Thread):
    def __init__(self, compute, inputs, state: JobState):
        super().__init__(daemon=True)
        self.compute, self.inputs, self.state = compute, inputs, state
        self.cancel_event = threading.Event()
        self.result = self.error = None

    def _progress(self, fraction, message):
        self.state.fraction, self.state.message = fraction, message

    def run(self):
        try:
            self.result = self.compute(self.inputs, Progress(self._progress, self.cancel_event.is_set))
        except BaseException as err:  # handed to the main thread, which reports it
            self.error = err
            self.trace = traceback.format_exc()


class JobOperator:
    """Mixin for ``bpy.types.Operator`` subclasses that run one core pipeline (see module doc)."""

    job_label = "HiFi 3D job"

    # Subclasses provide gather(context), compute(inputs, progress) (a staticmethod) and
    # apply(context, result); see the module docstring.

    # -- synchronous path (scripts, tests, background) ----------------------------------------
    def execute(self, context):
        inputs = self._gather_or_report(context)
        if inputs is None:
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            result = self.compute(inputs, Progress(lambda f, m: wm.progress_update(100 * f)))
        except BaseException as err:
            return self._report_failure(err, traceback.format_exc())
        finally:
            wm.progress_end()
        return self._apply_or_rollback(context, result)

    # -- interactive path ----------------------------------------------------------------------
    def invoke(self, context, event):
        if not modal_available(context):
            return self.execute(context)
        inputs = self._gather_or_report(context)
        if inputs is None:
            return {'CANCELLED'}
        self._state = JobState(self.job_label)
        _active[self.bl_idname] = self._state
        self._worker = _Worker(type(self).compute, inputs, self._state)
        self._worker.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        try:
            return self._modal_event(context, event)
        except KeyboardInterrupt:  # Ctrl-C while this ran on the main thread
            return self._cancel_modal(context)

    def _modal_event(self, context, event):
        if event.type in {'ESC', 'RIGHTMOUSE'} and event.value == 'PRESS':
            return self._cancel_modal(context)
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        state = self._state
        context.window_manager.progress_update(100 * state.fraction)
        if context.workspace is not None:
            context.workspace.status_text_set(f"{state.label}: {state.message} ({state.fraction:.0%}) - Esc to cancel")
        _redraw_sidebars(context)
        if self._worker.is_alive():
            return {'RUNNING_MODAL'}
        self._finish_modal(context)
        if self._worker.error is not None:
            return self._report_failure(self._worker.error, self._worker.trace)
        return self._apply_or_rollback(context, self._worker.result)

    def _cancel_modal(self, context):
        """Stop the worker at its next progress call and drop whatever it computes."""
        self._worker.cancel_event.set()
        self._finish_modal(context)
        return self._report_failure(Cancelled("stopped by the user"), None)

    def _finish_modal(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        _active.pop(self.bl_idname, None)
        _redraw_sidebars(context)

    # -- shared helpers ------------------------------------------------------------------------
    def _gather_or_report(self, context):
        try:
            return self.gather(context)
        except BaseException as err:  # gather only reads bpy: nothing to roll back
            self._report_failure(err, traceback.format_exc())
            return None

    def _report_failure(self, err, trace):
        if isinstance(err, _CANCELS):
            self.report({'WARNING'}, f"{self.job_label} cancelled; nothing was changed")
        elif isinstance(err, InputError):
            self.report({'ERROR'}, str(err))
        elif isinstance(err, ModuleNotFoundError):
            log.error("%s failed:\n%s", self.job_label, trace)
            fix = ("install it with Install Dependencies in the HiFi 3D preferences" if (err.name or "").startswith("torch")
                   else "reinstall the HiFi 3D zip built for your platform, which bundles it")
            self.report({'ERROR'}, f"{self.job_label} needs the Python module '{err.name}', which this Blender "
                                   f"lacks; {fix}")
        else:
            log.error("%s failed:\n%s", self.job_label, trace)
            self.report({'ERROR'}, f"{self.job_label} failed: {type(err).__name__}: {err} (details in the console)")
        return {'CANCELLED'}

    def _apply_or_rollback(self, context, result):
        snapshot = _DataSnapshot()
        try:
            summary = self.apply(context, result)
        except BaseException as err:
            snapshot.remove_new()
            return self._report_failure(err, traceback.format_exc())
        if summary:
            self.report({'INFO'}, summary)
        return {'FINISHED'}


def _redraw_sidebars(context):
    screen = context.screen
    if screen is None:
        return
    for area in screen.areas:
        if area.type == 'VIEW_3D':
            area.tag_redraw()
