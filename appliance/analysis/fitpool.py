"""Worker processes for the per-point sphere fits of the track refinement.

The fits (refine.fit_patch) are small least-squares problems whose time goes to Python and numpy
call overhead, so threads would hold the GIL in turn; processes run them side by side. A job carries
only its cut-out pixels (a few tens of kB), never the frames. The workers are spawned (fresh
interpreters: the onnxruntime and decoder threads of the analysis process are not forked), import
the fit code when they start (warm_up, so a first trigger does not pay for it) and end when
their parent does (die_with_parent). Any trouble with the workers (a
sandbox without /dev/shm, a killed worker) falls back to fitting in the calling process: the result
is the same, only slower, and the log says so.
"""

from __future__ import annotations

import concurrent.futures as cf
from concurrent.futures.process import BrokenProcessPool
import logging
import multiprocessing
import os
import threading
from typing import Callable, Iterable, Iterator, TypeVar

from appliance.log import log_event

log = logging.getLogger("courtside.analysis.fitpool")

T = TypeVar("T")
R = TypeVar("R")

# What starting or using the workers can raise: OSError (no /dev/shm, fork refused), a broken pool
# (a worker killed), and AssertionError, which multiprocessing raises inside a daemonic process.
_POOL_ERRORS = (OSError, AssertionError, BrokenProcessPool)
_START_ERRORS = _POOL_ERRORS + (ValueError, RuntimeError)
WORKER_BLAS_THREADS_VAR = "OPENBLAS_NUM_THREADS"  # numpy's and scipy's wheels ship OpenBLAS


def die_with_parent(poll_s: float = 0.5, parent: int | None = None) -> None:
    """End this process soon after its parent dies (a killed daemon, a terminated analysis
    process), so that no worker outlives it outside systemd's cgroup. A thread watches the parent
    pid: PR_SET_PDEATHSIG would fire when the parent's *thread* that started us ends.

    `parent`: the pid that started us, as that process saw itself. A spawned child runs this only
    after its interpreter has started and imported; a parent killed meanwhile has already left it
    to init, whose pid it would otherwise watch for ever."""
    import time

    if parent is not None and os.getppid() != parent:
        os._exit(0)
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_start(parent: int | None = None) -> None:
    die_with_parent(parent=parent)
    import scipy.optimize  # noqa: F401  (the imports a first fit would pay for)

    import appliance.analysis.refine  # noqa: F401


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class FitPool:
    """`map` over worker processes (in order, as the builtin); `processes` ≤ 1 maps in-process."""

    def __init__(self, processes: int = 0) -> None:
        self.processes = usable_cpus() if processes <= 0 else int(processes)
        self._executor: cf.ProcessPoolExecutor | None = None
        self._broken = self.processes <= 1
        self._lock = threading.Lock()

    def _get(self) -> cf.ProcessPoolExecutor | None:
        failed: BaseException | None = None
        with self._lock:
            if self._executor is None and not self._broken:
                # One worker per core already: numpy's BLAS threads on top of them would contend
                # for the same cores (the measure bench's track: 0.74 -> 0.64 s). Set before the
                # workers are spawned, it reaches them; an installer's own setting is kept.
                os.environ.setdefault(WORKER_BLAS_THREADS_VAR, "1")
                try:
                    ctx = multiprocessing.get_context("spawn")
                    self._executor = cf.ProcessPoolExecutor(self.processes, mp_context=ctx, initializer=_worker_start,
                                                         initargs=(os.getpid(),))
                except _START_ERRORS as exc:
                    failed = exc
        if failed is not None:
            self._give_up(failed)
        return self._executor

    def _give_up(self, exc: BaseException) -> None:
        """A worker that died (killed, out of memory) costs this call its pool: the next one starts
        fresh workers. Workers that cannot be started at all are not tried again."""
        lost_worker = isinstance(exc, BrokenProcessPool)
        self._broken = not lost_worker
        log_event(log, "fit_pool_lost" if lost_worker else "fit_pool_unavailable", logging.WARNING, error=repr(exc),
                  fallback="this call's fits run in the analysis process" if lost_worker else "fits run in the analysis process")
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
                self._executor = None

    def warm_up(self) -> None:
        """Start the workers now (a first trigger would otherwise wait ~0.5 s for them)."""
        ex = self._get()
        if ex is not None:
            try:
                list(ex.map(abs, range(self.processes * 2)))
            except _POOL_ERRORS as exc:
                self._give_up(exc)

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        jobs = list(items)
        ex = self._get() if len(jobs) > 1 else None
        if ex is None:
            return map(fn, jobs)
        # About four chunks per worker: few enough messages, even enough when fits differ in cost.
        chunk = max(1, len(jobs) // (4 * self.processes))
        try:
            return iter(list(ex.map(fn, jobs, chunksize=chunk)))
        except _POOL_ERRORS as exc:
            self._give_up(exc)
            return map(fn, jobs)

    def close(self) -> None:
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=True, cancel_futures=True)
                self._executor = None


_shared: dict[int, FitPool] = {}
_shared_lock = threading.Lock()


def shared_pool(processes: int = 0) -> FitPool:
    """One pool per size for the whole process (the daemon's analysis worker, the CLI, a bench);
    safe to ask for from several threads (a trigger's cameras are measured side by side)."""
    n = usable_cpus() if processes <= 0 else int(processes)
    with _shared_lock:
        if n not in _shared:
            _shared[n] = FitPool(n)
        return _shared[n]
