"""Process helpers for the tests that check no worker outlives the process that started it."""

from __future__ import annotations

import time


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
