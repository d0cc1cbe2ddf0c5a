"""The interactive path of every job operator and of Render Views, driven by synthetic timer and Esc events.

The bpy module has no event loop: Blender never calls ``invoke()`` there (INVOKE_DEFAULT runs
``execute()``) and timers never fire. So for one call the operator's ``execute()`` is swapped for an
event loop, which Blender then runs on the operator instance it made: the loop calls the operator's
own ``invoke()`` and ``modal()`` with synthetic click, TIMER and ESC events. Only the window manager
and the workspace in the context are recorders, since ``event_timer_add``, ``modal_handler_add``,
``progress_*`` and ``status_text_set`` do nothing headless, and ``modal_available`` is made true (it
is false in the background). Everything else is real: the worker thread runs the pipeline (Render
Views renders with Cycles on the main thread), reports go through Blender, and the call is made with
undo on, so Blender pushes the undo step that a FINISHED operator earns, as when a modal handler
finishes.

A gate on the job's Progress holds the worker at each progress call until the loop lets it go on,
so every step gets a timer event and Esc lands at an exact progress call.
"""
import json
import re
import signal
import sys
import threading
import time
from collections import namedtuple
from dataclasses import dataclass, field

import bpy
import pytest

from job_cases import (ADDON, IDS, JOBS, box_scene, folders, fresh, quick_fusion,  # noqa: F401 (fixtures)
                       skip_unless_ready)
from scene_digest import digest, file_hashes

TIMEOUT = 120  # seconds a worker may take for one step before the test gives up

Event = namedtuple("Event", "type value")
CLICK, TIMER, ESC, MOVE = (Event('LEFTMOUSE', 'PRESS'), Event('TIMER', 'NOTHING'), Event('ESC', 'PRESS'),
                           Event('MOUSEMOVE', 'NOTHING'))


def _jobs():
    return sys.modules[f"{ADDON}.addon.jobs"]


def _operator_class(name):
    return getattr(bpy.types, f"HIFI3D_OT_{name}")


def _job_operators():
    """The registered JobOperator classes by operator name."""
    return {cls.bl_idname.split(".")[1]: cls for cls in _jobs().JobOperator.__subclasses__()
            if cls.bl_idname.startswith("hifi3d.") and cls.is_registered}


class Gate:
    """Holds the worker at every progress call until the loop releases it; may fail the k-th call."""

    def __init__(self, fail_at=None, failure=None):
        self._cond = threading.Condition()
        self.arrived = self.released = 0
        self.fail_at, self.failure = fail_at, failure

    def wait_here(self):
        """Worker thread, at each progress call (before its cancel check)."""
        with self._cond:
            self.arrived += 1
            k = self.arrived
            self._cond.notify_all()
            if not self._cond.wait_for(lambda: self.released >= k, timeout=TIMEOUT):
                raise TimeoutError(f"the test never released progress call {k}")
        if k == self.fail_at:
            raise self.failure

    def release(self, count=1):
        with self._cond:
            self.released += count
            self._cond.notify_all()

    def wait_blocked(self, worker) -> bool:
        """Main thread: True once the worker waits at its next progress call, False once it has ended."""
        deadline = time.monotonic() + TIMEOUT
        with self._cond:
            while self.arrived <= self.released and worker.is_alive():
                assert time.monotonic() < deadline, "the worker neither reached a progress call nor ended"
                self._cond.wait(0.005)  # a worker that ends does not notify
            return self.arrived > self.released


class WindowManager:
    """Records what a job asks of the window manager; anything else is the real one."""

    def __init__(self, interrupt_at=None):
        self.calls, self.progress, self.interrupt_at = [], [], interrupt_at

    def __getattr__(self, name):
        return getattr(bpy.context.window_manager, name)

    def event_timer_add(self, time_step, window=None):
        timer = object()
        self.calls.append(("event_timer_add", timer))
        return timer

    def event_timer_remove(self, timer):
        self.calls.append(("event_timer_remove", timer))

    def modal_handler_add(self, operator):
        self.calls.append(("modal_handler_add", operator))
        return True

    def progress_begin(self, low, high):
        self.calls.append(("progress_begin", low, high))

    def progress_update(self, value):
        self.progress.append(value)
        if len(self.progress) == self.interrupt_at:
            signal.raise_signal(signal.SIGINT)  # Ctrl-C while modal() runs: Python raises KeyboardInterrupt here

    def progress_end(self):
        self.calls.append(("progress_end",))


class Workspace:
    def __init__(self):
        self.status = []

    def status_text_set(self, text):
        self.status.append(text)


class UIContext:
    """bpy.context with the recording window manager and workspace."""

    def __init__(self, window_manager, workspace):
        self.window_manager, self.workspace = window_manager, workspace

    def __getattr__(self, name):
        return getattr(bpy.context, name)


@dataclass
class Run:
    """One interactive run: where Esc comes, and what the event loop saw."""
    esc_at: object = None  # a progress call number, 'done' (after the worker ended), or None
    gate: Gate = field(default_factory=Gate)
    wm: WindowManager = field(default_factory=WindowManager)
    workspace: Workspace = field(default_factory=Workspace)
    operator: object = None  # the instance Blender made (invalid once the call returns: compare by identity)
    returns: list = field(default_factory=list)  # (event type, what invoke()/modal() returned, bpy.data changed)
    panel: list = field(default_factory=list)    # the panel's (fraction, message) of the job after each timer event
    worker_error: object = None


_run = None  # the Run that the next call of the operator under test plays


def _send(op, context, event, run):
    before = digest()
    result = op.invoke(context, event) if event is CLICK else op.modal(context, event)
    run.returns.append((event.type, result, digest() != before))
    if event is TIMER:
        state = _jobs().active_job(op.bl_idname)
        run.panel.append(None if state is None else (state.fraction, state.message))
    return result


def _click(op):
    """The click that invokes ``op`` in a faked window: (the run, its context, invoke's result)."""
    run = _run
    run.operator = op
    ui = UIContext(run.wm, run.workspace)
    return run, ui, _send(op, ui, CLICK, run)


def _play(op, context):
    """Stands in for execute(): a click, then a timer event per progress step (Esc where the run says)."""
    run, ui, result = _click(op)
    if result != {'RUNNING_MODAL'}:
        return result
    worker = op._worker
    try:
        assert _send(op, ui, MOVE, run) == {'PASS_THROUGH'}
        while True:
            blocked = run.gate.wait_blocked(worker)
            if run.esc_at == (run.gate.arrived if blocked else 'done'):
                return _send(op, ui, ESC, run)
            result = _send(op, ui, TIMER, run)
            if result != {'RUNNING_MODAL'}:
                return result
            if blocked:
                run.gate.release()
    finally:
        run.gate.release(10 ** 9)
        worker.join(TIMEOUT)
        assert not worker.is_alive(), "the worker did not stop"
        run.worker_error = worker.error


def _play_render(op, context):
    """Stands in for Render Views' execute(): a click, then a timer event per camera (Esc where the run says,
    counted in cameras rendered)."""
    run, ui, result = _click(op)
    if result != {'RUNNING_MODAL'}:
        return result
    assert _send(op, ui, MOVE, run) == {'RUNNING_MODAL'}  # the renderer holds the scene: nothing else meanwhile
    while True:
        if run.esc_at == len(op._renderer.views):
            return _send(op, ui, ESC, run)
        result = _send(op, ui, TIMER, run)
        if result != {'RUNNING_MODAL'}:
            return result


@pytest.fixture
def ui(hifi3d_addon, monkeypatch):
    """``ui(name, run)``: ``bpy.ops.hifi3d.<name>``, whose calls play ``run`` (see the module doc) with
    ``play`` in place of its execute().

    A registered subclass cannot stand in: registering it detaches the operator's own class."""
    jobs = _jobs()
    for module in (jobs, sys.modules[f"{ADDON}.operators.views"]):  # Render Views has its own invoke()
        monkeypatch.setattr(module, "modal_available", lambda context: True)
    progress = jobs.Progress

    def start(name, run, play=_play):
        global _run
        _run = run

        class GatedProgress(progress):
            def __init__(self, callback=None, cancelled=None, start=0.0, end=1.0):
                def gated():
                    run.gate.wait_here()
                    return cancelled is not None and cancelled()
                super().__init__(callback, gated, start, end)

        monkeypatch.setattr(jobs, "Progress", GatedProgress)
        monkeypatch.setattr(_operator_class(name), "execute", play)
        return getattr(bpy.ops.hifi3d, name)

    yield start
    global _run
    _run = None


def _label(name):
    return _operator_class(name).job_label


def _window_manager_was_left_clean(run, name):
    """The timer removed, the progress bar ended, the status text cleared, the panel's job gone."""
    calls = run.wm.calls
    timers = [c[1] for c in calls if c[0] == "event_timer_add"]
    assert len(timers) == 1 and ("event_timer_remove", timers[0]) in calls
    handlers = [c[1] for c in calls if c[0] == "modal_handler_add"]
    assert len(handlers) == 1 and handlers[0] is run.operator
    assert [c[0] for c in calls if c[0].startswith("progress")] == ["progress_begin", "progress_end"]
    assert run.workspace.status[-1] is None
    assert _jobs().active_job(f"hifi3d.{name}") is None


def test_every_job_operator_has_a_case(hifi3d_addon):
    assert set(_job_operators()) == {name for _, name, _, _ in JOBS}


@pytest.mark.parametrize("job_id, name, setup, arguments", JOBS, ids=IDS)
def test_success_shows_progress_and_applies_in_one_undo_step(ui, quick_fusion, private_tmp, folders, capfd,
                                                             job_id, name, setup, arguments):
    skip_unless_ready(name)
    fresh(setup, folders)
    bpy.ops.ed.undo_push(message="before the job")
    before = digest()
    run = Run()
    assert ui(name, run)('EXEC_DEFAULT', True, **arguments(folders)) == {'FINISHED'}
    after = digest()
    assert after != before

    # A timer event per progress call, then the one that applies; the fraction never goes back.
    events = [(event, result) for event, result, _ in run.returns]
    total = run.gate.arrived
    assert events == ([('LEFTMOUSE', {'RUNNING_MODAL'}), ('MOUSEMOVE', {'PASS_THROUGH'})]
                      + [('TIMER', {'RUNNING_MODAL'})] * total + [('TIMER', {'FINISHED'})])
    fractions = run.wm.progress
    assert len(fractions) == total + 1 and fractions == sorted(fractions) and fractions[-1] > fractions[0], fractions
    shown = run.panel[:-1]
    assert run.panel[-1] is None and [100 * f for f, _ in shown] == pytest.approx(fractions[:-1])
    texts = run.workspace.status[:-1]
    assert len(texts) == total + 1 and all(t.startswith(f"{_label(name)}: ") and t.endswith(" - Esc to cancel")
                                           for t in texts)
    assert {m for _, m in shown} - {"starting"}, "the pipeline's own messages never reached the status bar"
    assert all(m in t for (_, m), t in zip(shown, texts))

    # One undo step: only the modal call that returns FINISHED changes bpy.data, and one undo reverts it all.
    assert [changed for _, _, changed in run.returns] == [False] * (len(run.returns) - 1) + [True]
    _window_manager_was_left_clean(run, name)
    assert run.worker_error is None
    assert "Traceback" not in capfd.readouterr().err
    bpy.ops.ed.undo()
    assert digest() == before, "one undo did not restore the scene before the job"
    bpy.ops.ed.redo()
    assert digest() == after
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"


@pytest.mark.parametrize("job_id, name, setup, arguments", JOBS, ids=IDS)
def test_esc_at_first_middle_and_last_step_changes_nothing(ui, quick_fusion, private_tmp, folders, capfd,
                                                           job_id, name, setup, arguments):
    """Esc while the worker is at the first, a middle and the last progress call, and once it has ended
    but before a timer event applied its result."""
    skip_unless_ready(name)
    files = file_hashes(folders)
    fresh(setup, folders)
    before = digest()
    runs = [Run(esc_at='done')]  # first: it also counts the progress calls
    total = None
    while runs:
        run = runs.pop(0)
        capfd.readouterr()
        assert ui(name, run)(**arguments(folders)) == {'CANCELLED'}
        assert f"{_label(name)} cancelled; nothing was changed" in capfd.readouterr().out
        if total is None:
            total = run.gate.arrived
            assert total >= 2, f"{job_id} reports progress only {total} times"
            runs = [Run(esc_at=k) for k in sorted({1, (total + 1) // 2, total})]
            assert run.worker_error is None
        else:
            assert run.gate.arrived == run.esc_at, f"the job went on after Esc at progress call {run.esc_at}"
            assert isinstance(run.worker_error, sys.modules[f"{ADDON}.core.errors"].Cancelled)
        assert run.returns[-1][:2] == ('ESC', {'CANCELLED'})
        assert not any(changed for _, _, changed in run.returns), f"Esc at {run.esc_at} of {total} changed bpy.data"
        _window_manager_was_left_clean(run, name)
        assert digest() == before
    assert file_hashes(folders) == files, "an input file changed"
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"


@pytest.mark.parametrize("failure, report", [
    (lambda: ZeroDivisionError("division by zero in the solver"),
     r"Error: {label} failed: ZeroDivisionError: division by zero in the solver \(details in the console\)"),
    (KeyboardInterrupt, None),
], ids=["exception", "KeyboardInterrupt"])
@pytest.mark.parametrize("job_id, name, setup, arguments", JOBS, ids=IDS)
def test_worker_failure_is_a_report(ui, quick_fusion, private_tmp, folders, capfd, job_id, name, setup, arguments,
                                    failure, report):
    """An exception in the worker becomes an error report, a KeyboardInterrupt there a cancel; nothing
    escapes modal() (Blender would print a traceback and leave the timer and the status text behind)."""
    skip_unless_ready(name)
    fresh(setup, folders)
    before = digest()
    run = Run(gate=Gate(fail_at=2, failure=failure()))
    call = ui(name, run)
    if report is None:
        assert call(**arguments(folders)) == {'CANCELLED'}
        assert f"{_label(name)} cancelled; nothing was changed" in capfd.readouterr().out
    else:
        with pytest.raises(RuntimeError) as raised:
            call(**arguments(folders))
        assert re.match(report.format(label=_label(name)), str(raised.value)), str(raised.value)
    assert run.worker_error is run.gate.failure and run.gate.arrived == 2
    assert run.returns[-1][:2] == ('TIMER', {'CANCELLED'})
    _window_manager_was_left_clean(run, name)
    assert digest() == before
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"


def test_ctrl_c_while_modal_runs_is_a_cancel(ui, quick_fusion, private_tmp, folders, capfd):
    """Ctrl-C in the console raises KeyboardInterrupt in whatever Python the main thread runs: here, modal()."""
    fresh(lambda f: None, folders)
    before = digest()
    run = Run(wm=WindowManager(interrupt_at=2))
    assert ui("fuse_depth", run)(source='FOLDER', folder=str(folders / "box"), discretisation='grid',
                                 resolution=1000, iterations=10) == {'CANCELLED'}
    assert "Fuse Depth Maps cancelled; nothing was changed" in capfd.readouterr().out
    assert run.returns[-1][:2] == ('TIMER', {'CANCELLED'}) and len(run.wm.progress) == 2
    assert isinstance(run.worker_error, sys.modules[f"{ADDON}.core.errors"].Cancelled)
    _window_manager_was_left_clean(run, "fuse_depth")
    assert digest() == before


RENDER = dict(photos=True, photo_samples=1)


def _three_cameras(folders):
    box_scene(folders)
    cam = bpy.data.objects.new("C", bpy.data.cameras.new("C"))
    cam.location, cam.rotation_euler = (0.0, -3.2, 2.6), (0.95, 0.0, 0.0)
    bpy.context.scene.collection.objects.link(cam)


def test_render_views_shows_progress_and_esc_at_first_middle_and_last_camera_writes_nothing(ui, private_tmp, tmp_path,
                                                                                            folders, capfd):
    """Render Views has its own modal(): one camera per timer event on the main thread (Cycles), the folder
    written only at the end; Esc before the first, the middle and the last camera writes nothing."""
    fresh(_three_cameras, folders)
    before = digest()
    out = tmp_path / "views"
    for esc_at in (0, 1, 2):
        run = Run(esc_at=esc_at)
        capfd.readouterr()
        assert ui("render_views", run, _play_render)(directory=str(out), **RENDER) == {'CANCELLED'}
        assert "Render Views cancelled; nothing was written" in capfd.readouterr().out
        assert run.wm.progress == list(range(1, esc_at + 1))
        assert not out.exists() and digest() == before
        _window_manager_was_left_clean(run, "render_views")

    run = Run()
    assert ui("render_views", run, _play_render)(directory=str(out), **RENDER) == {'FINISHED'}
    assert [(event, result) for event, result, _ in run.returns] == (
        [('LEFTMOUSE', {'RUNNING_MODAL'}), ('MOUSEMOVE', {'RUNNING_MODAL'})] + [('TIMER', {'RUNNING_MODAL'})] * 2
        + [('TIMER', {'FINISHED'})])
    assert run.wm.progress == [1, 2]
    assert run.workspace.status == [f"Render Views: {k}/3 cameras - Esc to cancel" for k in (1, 2)] + [None]
    assert [v["name"] for v in json.loads((out / "views.json").read_text())["views"]] == ["A", "B", "C"]
    assert digest() == before, "the scene was not restored after rendering"
    _window_manager_was_left_clean(run, "render_views")
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"


@pytest.mark.parametrize("path", ["execute", "modal"])
@pytest.mark.parametrize("interrupt", [False, True], ids=["exception", "ctrl-c"])
def test_render_views_failure_or_ctrl_c_mid_render_writes_nothing(ui, private_tmp, tmp_path, folders, capfd,
                                                                  monkeypatch, path, interrupt):
    """The third render (the second camera's depth) fails, or Ctrl-C arrives while Cycles renders it (Python
    raises KeyboardInterrupt as soon as the render returns): a report or a cancel, the scene restored."""
    exr = sys.modules[f"{ADDON}.core.io.exr"]
    read, reads = exr.read_exr_channels, []

    def failing_read(path_):
        reads.append(path_)
        if len(reads) == 3:
            if interrupt:
                signal.raise_signal(signal.SIGINT)
            raise ZeroDivisionError("division by zero in the EXR reader")
        return read(path_)

    monkeypatch.setattr(exr, "read_exr_channels", failing_read)
    fresh(_three_cameras, folders)
    before = digest()
    out = tmp_path / "views"
    run = Run()
    call = ui("render_views", run, _play_render) if path == "modal" else bpy.ops.hifi3d.render_views
    capfd.readouterr()
    if interrupt:
        assert call(directory=str(out), **RENDER) == {'CANCELLED'}
        assert "Render Views cancelled; nothing was written" in capfd.readouterr().out
    else:
        with pytest.raises(RuntimeError, match=r"^Error: Render Views failed: ZeroDivisionError: division by zero"):
            call(directory=str(out), **RENDER)
    assert len(reads) == 3 and not out.exists() and digest() == before
    if path == "modal":
        assert run.returns[-1][:2] == ('TIMER', {'CANCELLED'})
        _window_manager_was_left_clean(run, "render_views")
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"
