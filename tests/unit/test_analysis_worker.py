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
