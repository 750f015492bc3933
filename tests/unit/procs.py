"""Process helpers for the tests that check no worker outlives the process that started it."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from typing import Any, Callable


def alive(pid: int) -> bool:
    """Running, or at least not yet ended (a zombie has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


def wait_all_ended(pids: list[int], timeout_s: float) -> list[int]:
    """The pids still alive after waiting up to timeout_s for all of them to end."""
    deadline = time.monotonic() + timeout_s
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def start_owner(target: Callable[[Any], None], timeout_s: float = 60.0) -> tuple[Any, Any]:
    """A spawned process running target(queue) (it puts what the test needs, then waits to be
    killed), and the first thing it put."""
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=target, args=(q,))
    proc.start()
    return proc, q.get(timeout=timeout_s)


def kill(proc: Any) -> None:
    """SIGKILL, as a crash would: no exit handler runs."""
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
