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


def _serve(monkeypatch, tmp_path, run_job, keep_window: bool = True) -> list[dict]:
    """The analysis process's loop, in this process, over one job: its messages."""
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
    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}], "outputs": {"dir": str(tmp_path), "keep_window": keep_window}})
    jobs, results = queue.Queue(), queue.Queue()
    jobs.put(("job", AnalysisJob(4, 10**12, "button", ["a"], 1.0, 0.5, str(tmp_path))))
    jobs.put(None)
    _child_main(cfg, jobs, results, 0)
    out = []
    while not results.empty():
        out.append(results.get())
    return out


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
