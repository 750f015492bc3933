"""fitpool: the refinement's fits on worker processes give exactly what they give in-process."""

from __future__ import annotations

import multiprocessing

import pytest

from appliance.analysis.fitpool import FitPool, shared_pool
from appliance.analysis.refine import refine_track
from tests.unit.procs import alive, kill, start_owner, wait_all_ended
from tests.unit.test_refine_track import _track, shaded_clip


def _centres(track):
    return [(p.frame, p.u, p.v, p.radius_px) for p in track.points]


def test_refine_track_on_two_worker_processes_is_the_in_process_result():
    frames, truth = shaded_clip(seed=6, shadow_at=5)
    track = _track(truth, 4.0, seed=4)
    alone = refine_track(frames, track, 2000.0)
    pool = FitPool(2)
    try:
        pool.warm_up()
        assert pool._executor is not None  # really on workers, not the fallback
        pooled = refine_track(frames, track, 2000.0, pool=pool)
    finally:
        pool.close()
    assert _centres(pooled) == _centres(alone)
    assert _centres(alone) != _centres(track)  # the fits did move the points


def test_map_keeps_the_order_of_the_jobs():
    pool = FitPool(2)
    try:
        assert list(pool.map(abs, range(-40, 0))) == list(range(40, 0, -1))
    finally:
        pool.close()


def test_the_workers_run_one_blas_thread_each(monkeypatch):
    """One worker per core already; BLAS threads on top would contend for the cores. An
    installer's own setting is kept."""
    import os

    from appliance.analysis.fitpool import WORKER_BLAS_THREADS_VAR

    monkeypatch.delenv(WORKER_BLAS_THREADS_VAR, raising=False)
    pool = FitPool(2)
    try:
        assert list(pool.map(os.getenv, [WORKER_BLAS_THREADS_VAR] * 4)) == ["1"] * 4
    finally:
        pool.close()
    monkeypatch.setenv(WORKER_BLAS_THREADS_VAR, "3")
    pool = FitPool(2)
    try:
        assert list(pool.map(os.getenv, [WORKER_BLAS_THREADS_VAR] * 4)) == ["3"] * 4
    finally:
        pool.close()


def test_one_process_maps_in_the_caller():
    pool = FitPool(1)
    assert list(pool.map(abs, [-1, -2])) == [1, 2]
    assert pool._executor is None


def _inside_daemonic(q):
    pool = FitPool(2)
    q.put(list(pool.map(abs, [-3, -4, -5])))


def test_a_pool_that_cannot_start_falls_back_to_fitting_in_process():
    # multiprocessing refuses children to a daemonic process: the fits still run, in-process
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_inside_daemonic, args=(q,), daemon=True)
    p.start()
    try:
        assert q.get(timeout=60) == [3, 4, 5]
    finally:
        p.join(10)
    assert p.exitcode == 0


def test_shared_pool_is_one_per_size():
    assert shared_pool(2) is shared_pool(2)
    assert shared_pool(1) is not shared_pool(2)


def _pool_owner(q):
    pool = FitPool(2)
    pool.warm_up()
    q.put([p.pid for p in pool._executor._processes.values()])
    import time

    time.sleep(60)  # killed by the test long before


def test_workers_end_when_the_process_that_started_them_is_killed():
    owner, workers = start_owner(_pool_owner)
    assert len(workers) == 2 and all(alive(p) for p in workers)
    kill(owner)
    assert wait_all_ended(workers, 10) == []


def test_two_cameras_measured_side_by_side_get_what_they_get_one_after_the_other():
    """The daemon measures a trigger's cameras on two threads sharing one detector and one pool."""
    from concurrent.futures import ThreadPoolExecutor

    from appliance.analysis.detector import BallDetector

    det = BallDetector()
    clips = [shaded_clip(seed=s, shadow_at=5) for s in (6, 9)]

    def measure(k: int):
        frames, truth = clips[k]
        dets = det.detect(frames)
        refined = refine_track(frames, _track(truth, 4.0, seed=k), 2000.0, pool=pool)
        return [[(d.u, d.v) for d in row] for row in dets], _centres(refined)

    pool = FitPool(2)
    try:
        alone = [measure(0), measure(1)]
        with ThreadPoolExecutor(2) as ex:
            together = list(ex.map(measure, [0, 1]))
    finally:
        pool.close()
    assert together == alone


def test_a_killed_worker_costs_one_call_its_pool_and_the_next_call_has_fresh_workers():
    import os
    import signal
    import time

    pool = FitPool(2)
    try:
        pool.warm_up()
        old = set(pool._executor._processes)
        os.kill(next(iter(old)), signal.SIGKILL)
        time.sleep(0.5)
        assert list(pool.map(abs, range(-6, 0))) == [6, 5, 4, 3, 2, 1]  # served, in-process if need be
        assert list(pool.map(abs, range(-6, 0))) == [6, 5, 4, 3, 2, 1]
        assert pool._executor is not None and not pool._broken  # on workers again
        assert not (set(pool._executor._processes) & old)
    finally:
        pool.close()


def _orphan_main(parent: int) -> None:
    import time

    from appliance.analysis.fitpool import die_with_parent

    die_with_parent(parent=parent)
    time.sleep(30)


def test_a_worker_whose_parent_died_while_it_started_ends_at_once():
    """A spawned worker imports for a while before it can watch its parent; a parent killed in
    that time has left it to init, which it must not take for its parent."""
    import os
    import time

    ctx = multiprocessing.get_context("spawn")
    p = ctx.Process(target=_orphan_main, args=(os.getpid() + 1_000_000,))  # not the pid that started it
    t0 = time.monotonic()
    p.start()
    p.join(20)
    assert p.exitcode == 0 and time.monotonic() - t0 < 20
    q = ctx.Process(target=_orphan_main, args=(os.getpid(),))  # the right parent: it stays
    q.start()
    try:
        q.join(3)
        assert q.is_alive()
    finally:
        q.terminate()
        q.join(5)
