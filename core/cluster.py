"""Where tiled work runs: one tile after another in this process, or on a Dask ``distributed`` cluster.

Dask brings what a home-made scheduler would not: a LocalCluster on one machine, the same code on
an existing cluster given its scheduler address, and a task lost with its worker is run again
elsewhere. ``distributed`` is optional: it is imported only when a cluster is asked for, and this
module imports neither it nor torch, so an address that does not answer fails at once.
Both runners call ``run(tiles, solve, surface, needs, progress)``: ``solve(tile, k)`` and
``surface(tile)`` give (function, *arguments), and a surface task also takes the solutions of the
tiles ``needs(tile)`` names (their indices; None for one beyond the split). Progress reports tiles
solved / total and the time left at the rate so far. ``map(fn, shared, each)`` runs
``fn(*shared, *arguments)`` for each arguments tuple of ``each`` and yields the results in order,
one at a time, so that a caller summing them never holds them all (a cluster receives ``shared``
once, not once a task).
"""
from __future__ import annotations

import importlib
import logging
import pathlib
import socket
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import Optional
from urllib.parse import urlsplit

from .errors import InputError

# How long a scheduler may take to answer before it counts as unreachable.
CONNECT_SECONDS = 3


def _eta(done: int, total: int, elapsed: float) -> str:
    if not done:
        return f"tiles 0/{total} solved"
    left = elapsed / done * (total - done)
    return f"tiles {done}/{total} solved, {int(left // 60)}m{int(left % 60):02d}s left"


class InProcess:
    """Runs the tasks here, one after another; each solution is kept until the surfaces that need it are done."""

    def memory_per_worker(self) -> Optional[float]:
        return None

    def run(self, tiles, solve, surface, needs, progress):
        index = {t.index: k for k, t in enumerate(tiles)}
        users = {t.index: 0 for t in tiles}           # surfaces that still need each solution
        for t in tiles:
            for n in filter(None, needs(t)):
                users[n] += 1
        solutions, results, solved = {}, {}, 0
        start = time.perf_counter()
        progress(0.0, _eta(0, len(tiles), 0.0))
        for k in range(len(tiles)):
            for n in filter(None, needs(tiles[k])):   # solved on first need, dropped after the last
                if n not in solutions:
                    fn, *args = solve(tiles[index[n]], index[n])
                    solutions[n] = fn(*args)
                    solved += 1
                    progress(solved / len(tiles), _eta(solved, len(tiles), time.perf_counter() - start))
            fn, *args = surface(tiles[k])
            results[k] = fn(*args, *[None if n is None else solutions[n] for n in needs(tiles[k])])
            for n in filter(None, needs(tiles[k])):
                users[n] -= 1
                if users[n] == 0:
                    del solutions[n]
        return [results[k] for k in range(len(tiles))]

    def map(self, fn, shared, each):
        return (fn(*shared, *args) for args in each)


class OnCluster:
    """Runs the tasks on a Dask cluster through ``client`` (or the Future of a local cluster still starting, and
    its client); a failed task fails the run with its error and cancels the rest."""

    def __init__(self, client, distributed):
        self._client, self.distributed = client, distributed

    @property
    def client(self):
        if isinstance(self._client, Future):
            self._client = self._client.result()[1]
        return self._client

    def memory_per_worker(self) -> Optional[float]:
        limits = [w.get("memory_limit") or 0 for w in self.client.scheduler_info()["workers"].values()]
        return 0.8 * min(limits) if limits and min(limits) > 0 else None

    def check_readable(self, path: str) -> None:
        """InputError unless every worker can read the scene folder ``path`` (the tasks read it by path)."""
        answers = self.client.run(_readable, str(path))
        for worker, ok in sorted(answers.items()):
            if not ok:
                raise InputError(f"{path}: the scene folder is not readable from worker {worker}; the workers read "
                                 "it by path, so it must be on a filesystem they share (scheduler)")

    def run(self, tiles, solve, surface, needs, progress):
        run_id = uuid.uuid4().hex[:8]
        solved = {}
        for k, t in enumerate(tiles):
            fn, *args = solve(t, k)
            solved[t.index] = self.client.submit(fn, *args, key=f"hifi3d-solve-{t.index[0]}-{t.index[1]}-{run_id}",
                                                 pure=False)
        surfaces = {}
        for k, t in enumerate(tiles):
            fn, *args = surface(t)
            neighbours = [None if n is None else solved[n] for n in needs(t)]
            surfaces[self.client.submit(fn, *args, *neighbours, pure=False,
                                        key=f"hifi3d-surface-{t.index[0]}-{t.index[1]}-{run_id}")] = k
        everything = list(solved.values()) + list(surfaces)
        del solved
        results, done, start = {}, 0, time.perf_counter()
        try:
            progress(0.0, _eta(0, len(tiles), 0.0))
            for future in self.distributed.as_completed(everything, loop=self.client.loop):
                if future.status == "error":
                    raise future.exception()
                if future in surfaces:
                    results[surfaces[future]] = future.result()
                else:           # a tile solved: the progress counts those
                    done += 1
                    progress(done / len(tiles), _eta(done, len(tiles), time.perf_counter() - start))
        except BaseException:
            self.client.cancel(everything, force=True)
            raise
        return [results[k] for k in range(len(tiles))]

    def map(self, fn, shared, each):
        run_id = uuid.uuid4().hex[:8]
        common = self.client.scatter(list(shared), broadcast=True)
        futures = [self.client.submit(fn, *common, *args, key=f"hifi3d-{fn.__name__}-{k}-{run_id}", pure=False)
                   for k, args in enumerate(each)]
        try:
            for k in range(len(futures)):
                yield futures[k].result()
                futures[k] = None               # its result may leave the worker
        except BaseException:
            self.client.cancel([f for f in futures if f is not None], force=True)
            raise
        finally:
            self.client.cancel(common, force=True)


def _readable(path: str) -> bool:
    import os

    return os.path.isdir(path) and os.access(path, os.R_OK | os.X_OK)


def _check_answers(address: str) -> None:
    """InputError unless something listens at a tcp:// or tls:// ``address`` (a plain socket, before
    distributed is even imported; other protocols are left to distributed's own connect)."""
    url = urlsplit(address if "://" in address else f"tcp://{address}")
    if url.scheme not in ("tcp", "tls"):
        return
    try:
        host, port = url.hostname, url.port
    except ValueError:
        host = port = None
    if not host or not port:
        raise InputError(f"scheduler {address}: not an address of the form tcp://host:port")
    try:
        socket.create_connection((host, port), timeout=CONNECT_SECONDS).close()
    except OSError as err:
        raise InputError(f"scheduler {address} does not answer ({err.strerror or err}); start it, or check the "
                         "address (tcp://host:port)") from None


def _importable_on_workers(client, distributed) -> None:
    """Make this package importable on the cluster's workers (and on those started later) under the name
    it has here. Inside Blender that name is ``bl_ext.<repo>.hifi3d``, a package Blender makes at run
    time: a plain worker process cannot import the tasks' functions by it without this. The plugin is
    made here so that it travels by value: nothing of it needs the package."""
    package = __name__.rsplit(".", 2)[0]              # <package>.core.cluster
    if "." not in package:
        return
    folder = str(pathlib.Path(__file__).parents[1])    # the package's own folder (a link kept as it is)

    class PackageAlias(distributed.WorkerPlugin):
        def setup(self, worker):
            import pathlib as paths
            import sys
            import types

            parts = package.split(".")
            for k in range(1, len(parts)):
                name = ".".join(parts[:k])
                if name not in sys.modules:
                    module = types.ModuleType(name)
                    module.__path__ = [str(paths.Path(folder).parents[len(parts) - 1 - k])]
                    sys.modules[name] = module

    client.register_plugin(PackageAlias(), name=f"hifi3d-package-{package}")


def _import_tasks_on_workers(client, distributed) -> None:
    """Each worker imports the tile tasks' module (torch, scipy) as the cluster starts, while the coordinator
    reads the views, instead of before its first tile. The task is a function of that module, so the import
    happens where every task's own does."""
    # Already imported by the caller's thread (tile_runner): one module imported by two threads at once is not safe.
    from .fusion.tile_job import imported

    for worker in client.scheduler_info()["workers"]:
        distributed.fire_and_forget(client.submit(imported, workers=[worker], pure=False))


def _start_local(workers: int, distributed):
    """(cluster, client) of a new LocalCluster of ``workers`` single-threaded processes, their tile tasks imported."""
    config = importlib.import_module("dask.config")     # distributed's own dependency, looked up by name as it is

    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_, which fixes glibc's mmap threshold: every large temporary of the
    # solver is then mapped, faulted in and unmapped again (1.3-1.6x a run's time here).
    with config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           dashboard_address=":0", silence_logs=logging.CRITICAL)
    try:
        client = distributed.Client(cluster, set_as_default=False)
        _importable_on_workers(client, distributed)
        _import_tasks_on_workers(client, distributed)
    except BaseException:
        cluster.close()
        raise
    return cluster, client


def _distributed():
    """The optional ``distributed`` module, or None. Looked up by name: the extension does not ship it, and
    nothing imports it unless a cluster is asked for."""
    try:
        return importlib.import_module("distributed")
    except ImportError:
        return None


@contextmanager
def tile_runner(workers: int = 0, scheduler: Optional[str] = None, source=None):
    """The runner for ``workers`` (a LocalCluster of that many single-threaded worker processes) or
    ``scheduler`` (an existing cluster's address; the scene folder ``source`` is checked readable from
    its workers); neither: in this process. Without ``distributed``, workers run in this process too."""
    if scheduler and workers:
        raise InputError("give either scheduler (an existing cluster) or workers (a local one), not both")
    if not isinstance(workers, int) or workers < 0:
        raise InputError(f"workers must be a whole number of worker processes (0 = this process), got {workers!r}")
    if not scheduler and not workers:
        yield InProcess()
        return
    if scheduler:
        _check_answers(scheduler)
    distributed = _distributed()
    if distributed is None:
        if scheduler:
            raise InputError(f"scheduler {scheduler}: a cluster needs the 'distributed' package (pip install "
                             "dask distributed); without it, leave scheduler unset to run the tiles here")
        yield InProcess()
        return
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        if scheduler:
            try:
                client = distributed.Client(scheduler, timeout=CONNECT_SECONDS, set_as_default=False)
            except Exception as err:      # a timeout, or something else listening there
                reason = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
                raise InputError(f"scheduler {scheduler} does not answer as a Dask scheduler ({reason}); start "
                                 "it, or check the address (tcp://host:port)") from None
            try:
                runner = OnCluster(client, distributed)
                if source is not None:
                    runner.check_readable(source)
                _import_tasks_on_workers(client, distributed)
                yield runner
            finally:
                client.close()
        else:
            # The local cluster starts beside the caller, which meanwhile reads the views and fixes the lattice.
            from .fusion import tile_job  # noqa: F401  (here, not in the starting thread)

            with ThreadPoolExecutor(1) as starter:
                started = starter.submit(_start_local, workers, distributed)
                try:
                    yield OnCluster(started, distributed)
                finally:
                    cluster, client = started.result()
                    client.close()
                    cluster.close()
    finally:
        quiet.setLevel(level)

