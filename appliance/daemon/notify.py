"""sd_notify by hand: a datagram to `$NOTIFY_SOCKET` (systemd's notify protocol), no library.

Outside systemd (no NOTIFY_SOCKET) every call is a cheap no-op, so the daemon runs the same from a
shell, in tests and under the unit.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time

from appliance.log import log_event

log = logging.getLogger("courtside.daemon.notify")


class Notifier:
    """Sends READY=1 / STATUS= / WATCHDOG=1 / STOPPING=1 / RELOADING=1 to the service manager."""

    def __init__(self, address: str | None = None, watchdog_usec: str | None = None,
                 watchdog_pid: str | None = None) -> None:
        env = os.environ
        self.address = env.get("NOTIFY_SOCKET") if address is None else address
        wd = env.get("WATCHDOG_USEC") if watchdog_usec is None else watchdog_usec
        pid = env.get("WATCHDOG_PID") if watchdog_pid is None else watchdog_pid
        usec = int(wd) if wd and wd.isdigit() else 0
        # WATCHDOG_PID names the process systemd expects pings from; another one must stay silent.
        if pid and pid.isdigit() and int(pid) != os.getpid():
            usec = 0
        self.watchdog_interval_s: float | None = usec / 2e6 if usec > 0 else None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._last_watchdog = 0.0
        self._last_status = ""

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def _target(self) -> str | bytes:
        assert self.address
        if self.address.startswith("@"):
            return b"\0" + self.address[1:].encode()  # abstract namespace
        return self.address

    def send(self, *assignments: str) -> bool:
        """Send one datagram of newline-separated KEY=value lines; False when it could not."""
        if not self.address:
            return False
        payload = "\n".join(assignments).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(payload, self._target())
                return True
            except OSError as exc:
                # The service manager going away must never take the appliance down.
                log_event(log, "sd_notify_failed", logging.WARNING, error=str(exc))
                return False

    def ready(self, status: str = "") -> bool:
        lines = ["READY=1"] + ([f"STATUS={status}"] if status else [])
        self._last_status = status or self._last_status
        return self.send(*lines)

    def status(self, text: str) -> bool:
        if text == self._last_status:
            return True
        self._last_status = text
        return self.send(f"STATUS={text}")

    def reloading(self) -> bool:
        mono_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.send("RELOADING=1", f"MONOTONIC_USEC={mono_us}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def watchdog_due(self, now: float | None = None) -> bool:
        if self.watchdog_interval_s is None:
            return False
        now = time.monotonic() if now is None else now
        return now - self._last_watchdog >= self.watchdog_interval_s

    def watchdog_wait_s(self, now: float | None = None) -> float | None:
        """Seconds until the next ping is due (0 when it is), None without a watchdog: the loop
        wakes for it, so a ping's lateness is the loop's latency, not the phase of its tick."""
        if self.watchdog_interval_s is None:
            return None
        now = time.monotonic() if now is None else now
        return max(0.0, self._last_watchdog + self.watchdog_interval_s - now)

    def watchdog(self, now: float | None = None) -> bool:
        self._last_watchdog = time.monotonic() if now is None else now
        return self.send("WATCHDOG=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
