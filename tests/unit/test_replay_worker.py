"""The replay renderer: clips on their own process below the caller's priority, each reported once."""

from __future__ import annotations

import os
import queue
import time
from pathlib import Path

import numpy as np

from appliance.daemon.replay_worker import ReplayRenderer, save_job
from appliance.outputs.replay import ReplayInput, ReplaySettings
from tests.unit.test_replay import _rally

SMALL = ReplaySettings(width=160, height=90, fps=25.0)
LONG = ReplaySettings(width=640, height=360, fps=50.0, slow_factor=0.05)  # seconds of work: killed while it renders


def _collect(box: "queue.Queue[dict]", n: int, timeout_s: float = 60.0) -> list[dict]:
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        try:
            out.append(box.get(timeout=0.2))
        except queue.Empty:
            pass
    return out


def test_clips_render_on_a_process_below_the_callers_priority(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put, extra_nice=5)
    try:
        r.start()
        assert r.pid is not None and r.pid != os.getpid()
        t0 = time.monotonic()
        for k in (1, 2):
            r.submit(k, _rally(30.0 * k, "OUT"), str(tmp_path / f"{k}.mp4"), SMALL)
        assert time.monotonic() - t0 < 1.0  # submit does not wait for the clip
        got = _collect(box, 2)
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, r.pid) == min(mine + 5, 19)  # it renders below us
    finally:
        r.close()
    assert [m["id"] for m in got] == [1, 2] and all(m["stage"] == "replay" for m in got)
    for m in got:
        assert Path(m["path"]).stat().st_size > 0 and m["frames"] > 0


def test_a_clip_that_cannot_be_rendered_is_reported_and_the_next_one_is_not_held_up(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    bad = ReplayInput(np.array([1]), np.zeros((1, 3)), 1, 0.0, 0.0, 0.0, (-1.0, 1.0), "IN")  # one sample
    r = ReplayRenderer(box.put)
    try:
        r.submit(7, bad, str(tmp_path / "7.mp4"), SMALL)
        r.submit(8, _rally(-40.0, "IN"), str(tmp_path / "8.mp4"), SMALL)
        got = _collect(box, 2)
    finally:
        r.close()
    assert [(m["id"], m["stage"]) for m in got] == [(7, "replay_failed"), (8, "replay")]
    assert "two" in got[0]["error"] and got[0]["hint"]
    assert not (tmp_path / "7.mp4").exists()


def test_a_renderer_that_dies_reports_its_clip_and_the_next_clip_gets_a_fresh_one(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put)
    try:
        r.start()
        first = r.pid
        r.submit(1, _rally(10.0, "OUT"), str(tmp_path / "1.mp4"), LONG)
        time.sleep(1.0)
        os.kill(first, 9)
        got = _collect(box, 1)
        assert [(m["id"], m["stage"]) for m in got] == [(1, "replay_failed")]
        assert "died" in got[0]["error"]
        assert not list(tmp_path.glob("*.job.json"))  # not tried again at a later start: it may be what killed it
        r.submit(2, _rally(10.0, "OUT"), str(tmp_path / "2.mp4"), SMALL)
        got = _collect(box, 1)
        assert [(m["id"], m["stage"]) for m in got] == [(2, "replay")]
        assert r.pid not in (None, first)
    finally:
        r.close()


def test_without_a_renderer_process_the_clip_is_rendered_in_the_caller(tmp_path: Path) -> None:
    class NoProcesses:
        Queue = staticmethod(queue.Queue)

        @staticmethod
        def Process(*a, **kw):
            raise OSError("no /dev/shm here")

    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put)
    r._ctx = NoProcesses()
    r.submit(3, _rally(5.0, "OUT"), str(tmp_path / "3.mp4"), SMALL)
    m = box.get_nowait()  # delivered before submit returned
    assert (m["id"], m["stage"], m["path"]) == (3, "replay", str(tmp_path / "3.mp4"))
    assert (tmp_path / "3.mp4").stat().st_size > 0 and r.pid is None
    save_job(4, _rally(5.0, "IN"), str(tmp_path / "000004_replay.mp4"), SMALL)  # an earlier run's, resumed here
    assert r.resume(tmp_path) == [4] and box.get_nowait()["stage"] == "replay"
    assert not list(tmp_path.glob("*.job.json"))  # rendered in place, and not again at the next start


def test_clips_a_stop_abandoned_are_rendered_by_the_next_start(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put)
    r.start()
    r.submit(1, _rally(10.0, "OUT"), str(tmp_path / "000001_replay.mp4"), SMALL)
    r.submit(2, _rally(-20.0, "IN"), str(tmp_path / "000002_replay.mp4"), SMALL)
    r.close(timeout_s=0.0)  # the stop comes before the renderer is through (it has barely started)
    assert sorted(p.name for p in tmp_path.glob("*.job.json")) == ["000001_replay.job.json", "000002_replay.job.json"]
    (tmp_path / "000009_replay.job.json").write_text("{torn")  # a job file a power cut cut short
    box2: "queue.Queue[dict]" = queue.Queue()
    r2 = ReplayRenderer(box2.put)
    try:
        assert r2.resume(tmp_path) == [1, 2]
        got = _collect(box2, 2)
    finally:
        r2.close()
    assert [(m["id"], m["stage"]) for m in got] == [(1, "replay"), (2, "replay")]
    assert all(Path(m["path"]).stat().st_size > 0 for m in got)
    assert not list(tmp_path.glob("*.job.json"))  # each written clip's job is gone, the torn one too


def test_the_newest_calls_clip_goes_next_and_the_backlog_follows(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put)
    try:
        r.start()
        slow = ReplaySettings(width=640, height=360, fps=50.0, slow_factor=0.2)  # a clip that takes a while
        r.submit(1, _rally(10.0, "OUT"), str(tmp_path / "1.mp4"), slow)
        for k in (2, 3, 4):  # calls made while clip 1 renders
            r.submit(k, _rally(10.0 * k, "OUT"), str(tmp_path / f"{k}.mp4"), SMALL)
        assert len(list(tmp_path.glob("*.job.json"))) == 4  # every waiting clip is on disk for a stop
        got = _collect(box, 4)
    finally:
        r.close()
    assert [(m["id"], m["stage"]) for m in got] == [(1, "replay"), (4, "replay"), (3, "replay"), (2, "replay")]
    assert not list(tmp_path.glob("*.job.json"))


def test_clips_waiting_when_the_renderer_dies_are_rendered_by_a_fresh_one(tmp_path: Path) -> None:
    box: "queue.Queue[dict]" = queue.Queue()
    r = ReplayRenderer(box.put)
    try:
        r.start()
        first = r.pid
        r.submit(1, _rally(10.0, "OUT"), str(tmp_path / "1.mp4"), LONG)
        r.submit(2, _rally(20.0, "OUT"), str(tmp_path / "2.mp4"), SMALL)
        time.sleep(1.0)
        os.kill(first, 9)
        got = _collect(box, 2)
        assert r.pid not in (None, first)
    finally:
        r.close()
    assert [(m["id"], m["stage"]) for m in got] == [(1, "replay_failed"), (2, "replay")]
