"""Cancelling every JobOperator at several points of its compute leaves the scene exactly as before.

The job's Progress (addon.jobs.Progress, used by both the synchronous and the threaded path) is
replaced by one whose ``cancelled()`` turns true at the k-th progress call of the whole pipeline
(sub-ranges share it). Each operator first runs once uncancelled to count its progress calls; then
it is cancelled at the first, the third and the last of them, and interrupted by Ctrl-C (a real
SIGINT, so a KeyboardInterrupt on the main thread) at the middle one; each time bpy.data, the input
files and the temporary folders must be exactly as before.
"""
import signal
import sys

import bpy
import pytest

from job_cases import ADDON, IDS, JOBS, folders, fresh, quick_fusion, skip_unless_ready  # noqa: F401 (fixtures)
from scene_digest import digest, file_hashes


class Counter:
    """Counts progress calls; from call ``k`` on, reports that the user cancelled (or presses Ctrl-C)."""

    def __init__(self):
        self.reset()

    def reset(self, k=None, interrupt=False):
        self.k, self.interrupt, self.calls, self.messages = k, interrupt, 0, []

    def cancelled(self) -> bool:
        self.calls += 1
        stop = self.k is not None and self.calls >= self.k
        if stop and self.interrupt:
            signal.raise_signal(signal.SIGINT)  # Python raises KeyboardInterrupt right here, as on Ctrl-C
        return stop


@pytest.fixture
def counter(hifi3d_addon, monkeypatch):
    jobs = sys.modules[f"{ADDON}.addon.jobs"]
    count = Counter()

    class CancellingProgress(jobs.Progress):
        def __init__(self, callback=None, cancelled=None, start=0.0, end=1.0):
            def record(fraction, message):
                count.messages.append(message)
                if callback is not None:
                    callback(fraction, message)
            super().__init__(record, count.cancelled, start, end)

    monkeypatch.setattr(jobs, "Progress", CancellingProgress)
    return count


@pytest.mark.parametrize("job_id, name, setup, arguments", JOBS, ids=IDS)
def test_cancel_at_first_third_and_last_progress_call_changes_nothing(counter, quick_fusion, private_tmp, folders,
                                                                      capfd, job_id, name, setup, arguments):
    skip_unless_ready(name)
    call = getattr(bpy.ops.hifi3d, name)
    files = file_hashes(folders)

    fresh(setup, folders)
    counter.reset()
    assert call(**arguments(folders)) == {'FINISHED'}, "the uncancelled run must succeed"
    total = counter.calls
    assert total >= 2, f"{job_id} reports progress only {total} times"

    fresh(setup, folders)
    before = digest()
    stops = [(k, False) for k in sorted({1, min(3, total), total})] + [((total + 1) // 2, True)]
    for k, interrupt in stops:
        how = f"{'Ctrl-C' if interrupt else 'cancelled'} at progress call {k} of {total}"
        counter.reset(k, interrupt)
        capfd.readouterr()
        assert call(**arguments(folders)) == {'CANCELLED'}, f"not {how}"
        out = capfd.readouterr().out
        assert "cancelled; nothing was changed" in out, f"{how}: {out}"
        assert counter.calls == k, f"the job went on after it was {how} ({counter.calls} calls)"
        assert digest() == before, f"{how} ({counter.messages[-1:]}) changed bpy.data"
    assert file_hashes(folders) == files, "an input file changed"
    assert not list(private_tmp.iterdir()), "a temporary file or folder was left behind"
