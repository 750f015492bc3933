"""The analysis process: it may start the fit pool's workers, and none of them outlives the daemon."""

from __future__ import annotations

import os
import time

from appliance.config import Config
from tests.unit.procs import alive, kill, start_owner, wait_all_ended


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().split(") ")[1].split()[1]) == pid:
                        out.append(int(entry))
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                continue
    return out


def _is_worker(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"spawn_main" in f.read()  # not multiprocessing's resource tracker
    except FileNotFoundError:
        return False


def _daemon_main(q) -> None:
    from appliance.daemon.analysis_worker import AnalysisWorker

    cfg = Config()
    worker = AnalysisWorker(cfg, lambda msg: None)
    worker.start()
    q.put(worker.pid)
    time.sleep(120)  # killed by the test long before


def test_the_analysis_process_starts_fit_workers_and_all_end_when_the_daemon_is_killed():
    daemon, analysis = start_owner(_daemon_main)
    deadline = time.monotonic() + 60
    while len([p for p in _children(analysis) if _is_worker(p)]) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)  # warm_up starts the pool
    fit_workers = [p for p in _children(analysis) if _is_worker(p) and alive(p)]
    assert len(fit_workers) >= 2, fit_workers  # a daemonic process could not have started them
    kill(daemon)
    assert wait_all_ended([analysis, *fit_workers], 15) == []


class _NoNice:
    """os for the analysis loop run in the tests' own process: no renice of it."""

    def __init__(self, real) -> None:
        self._real = real

    def nice(self, n: int) -> int:
        return 0

    def __getattr__(self, name: str):
        return getattr(self._real, name)


class _NoRenderer:
    def __init__(self, *a, **kw) -> None:
        pass

    def start(self) -> None:
        pass

    def resume(self, out_dir) -> list[int]:
        return []

    def close(self) -> None:
        pass


def _serve(monkeypatch, tmp_path, run_job, keep_window: bool = True, outputs: bool = False, max_mb: int = 51200,
           ) -> list[dict]:
    """The analysis process's loop, in this process, over one job: its messages (`outputs`: with
    the outputs directory's measurements)."""
    import queue

    import appliance.daemon.pipeline as pipeline
    import appliance.daemon.replay_worker as replay_worker
    from appliance.config import parse_config
    from appliance.daemon.analysis_worker import AnalysisJob, _child_main

    import appliance.log
    import appliance.daemon.analysis_worker as analysis_worker

    import appliance.analysis.fitpool as fitpool

    monkeypatch.setattr(appliance.log, "setup_logging", lambda *a: None)  # this process's logging stays the tests'
    monkeypatch.setattr(fitpool, "die_with_parent", lambda **kw: None)  # and it watches no parent
    monkeypatch.setattr(analysis_worker, "os", _NoNice(analysis_worker.os))
    monkeypatch.setattr(pipeline, "warm_up", lambda cfg: None)
    monkeypatch.setattr(pipeline, "run_job", run_job)
    monkeypatch.setattr(replay_worker, "ReplayRenderer", _NoRenderer)
    monkeypatch.setattr(pipeline, "keep_window", lambda cfg, job, cams, out, stem: {"stage": "window", "cams": cams, "stem": stem})
    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}],
                        "outputs": {"dir": str(tmp_path), "keep_window": keep_window, "max_mb": max_mb}})
    jobs, results = queue.Queue(), queue.Queue()
    jobs.put(("job", AnalysisJob(4, 10**12, "button", ["a"], 1.0, 0.5, str(tmp_path))))
    jobs.put(None)
    _child_main(cfg, jobs, results, 0)
    out = []
    while not results.empty():
        out.append(results.get())
    return [m for m in out if outputs or m["stage"] not in ("outputs", "calibrations")]


def test_a_failed_call_keeps_its_window_to_be_measured_again(monkeypatch, tmp_path) -> None:
    from appliance.analysis.detector import ModelError

    def no_model(job, cfg):
        raise ModelError("the ball detector model is missing", hint="make model")
        yield  # a generator, as run_job

    msgs = _serve(monkeypatch, tmp_path, no_model)
    assert [m["stage"] for m in msgs] == ["error", "window", "done"]
    assert msgs[1] == {"id": 4, "stage": "window", "cams": ["a"], "stem": "000004"}
    assert [m["stage"] for m in _serve(monkeypatch, tmp_path, no_model, keep_window=False)] == ["error", "done"]


def test_nothing_recorded_and_a_failure_after_the_call_keep_no_second_window(monkeypatch, tmp_path) -> None:
    from appliance.daemon.pipeline import NothingRecorded

    def nothing(job, cfg):
        raise NothingRecorded("no camera had recorded the moment", hint="check the cameras")
        yield

    assert [m["stage"] for m in _serve(monkeypatch, tmp_path, nothing)] == ["error", "done"]

    def after_the_call(job, cfg):
        yield {"stage": "measured", "result": {}}
        raise RuntimeError("the report broke")

    assert [m["stage"] for m in _serve(monkeypatch, tmp_path, after_the_call)] == ["measured", "error", "done"]


def test_the_outputs_directory_is_measured_at_start_and_after_each_job_and_kept_under_its_limit(monkeypatch, tmp_path) -> None:
    mb = 1024 * 1024
    for call in (1, 2, 3):
        (tmp_path / f"{call:06d}_a.ts").write_bytes(b"\0" * mb)
    (tmp_path / "events.jsonl").write_text("{}\n")

    def a_call(job, cfg):
        (tmp_path / f"{job.id:06d}_a.ts").write_bytes(b"\0" * mb)  # the job's own footage
        yield {"stage": "measured", "result": {}}

    msgs = [m for m in _serve(monkeypatch, tmp_path, a_call, outputs=True, max_mb=3) if m["stage"] != "calibrations"]
    assert [m["stage"] for m in msgs] == ["outputs", "measured", "outputs", "done"]
    start, after = msgs[0], msgs[2]
    assert start["id"] == -1 and after["id"] == 4
    # at start three calls of 1 MB and events.jsonl against 3 MB: the oldest goes; after the job's
    # 1 MB the next oldest
    assert start["usage"]["pruned_calls"] == [1] and after["usage"]["pruned_calls"] == [2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000003_a.ts", "000004_a.ts", "events.jsonl"]
    assert after["usage"]["bytes"] <= 3 * mb and after["usage"]["calls"] == 2


def test_between_calls_the_line_is_checked_on_the_live_recording_and_a_trigger_stops_it(monkeypatch, tmp_path) -> None:
    import queue
    import threading

    import appliance.analysis.fitpool as fitpool
    import appliance.daemon.analysis_worker as analysis_worker
    import appliance.daemon.pipeline as pipeline
    import appliance.daemon.replay_worker as replay_worker
    import appliance.log
    from appliance.config import parse_config

    monkeypatch.setattr(appliance.log, "setup_logging", lambda *a: None)
    monkeypatch.setattr(fitpool, "die_with_parent", lambda **kw: None)
    monkeypatch.setattr(analysis_worker, "os", _NoNice(analysis_worker.os))
    monkeypatch.setattr(pipeline, "warm_up", lambda cfg: None)
    monkeypatch.setattr(replay_worker, "ReplayRenderer", _NoRenderer)
    monkeypatch.setattr(analysis_worker, "FIRST_LINE_CHECK_S", 0.05)
    stops = []

    def check(cfg, stop):
        stops.append(stop())
        return {"stage": "line_check", "cameras": {"a": {"offset_mm": 0.5}}, "limit_mm": 5.0, "wall_time": 1.0}

    monkeypatch.setattr(pipeline, "check_recorded_lines", check)
    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}], "outputs": {"dir": str(tmp_path)},
                        "analysis": {"line_check_every_s": 0.1}})
    jobs, results = queue.Queue(), queue.Queue()
    threading.Timer(0.45, lambda: jobs.put(None)).start()
    analysis_worker._child_main(cfg, jobs, results, 0)
    got = []
    while not results.empty():
        m = results.get()
        if m["stage"] == "line_check":
            got.append(m)
    assert 2 <= len(got) <= 6 and all(m["id"] == -1 and m["cameras"]["a"]["offset_mm"] == 0.5 for m in got)
    assert stops and not any(stops)  # nothing was waiting: each check went ahead
    # no idle checks where they are off
    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}], "outputs": {"dir": str(tmp_path)},
                        "analysis": {"line_check_every_s": 0}})
    jobs, results = queue.Queue(), queue.Queue()
    threading.Timer(0.3, lambda: jobs.put(None)).start()
    analysis_worker._child_main(cfg, jobs, results, 0)
    assert not any(results.get()["stage"] == "line_check" for _ in range(results.qsize()))
