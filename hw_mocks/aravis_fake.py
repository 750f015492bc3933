"""Debian's `arv-fake-gv-camera-0.8` as a hardware-in-the-loop GigE Vision camera.

Aravis discovery broadcasts on every interface, so the fake camera and everything that talks to
it must live in a private network namespace that has only loopback. `run_in_private_netns`
starts a command in a fresh one (`unshare -n`, `ip link set lo up`); `FakeGvCamera` refuses to
start anywhere else.
"""

from __future__ import annotations

import logging
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Sequence

from appliance.errors import HardwareUnavailable
from appliance.log import log_event
from drivers.gvcp import gvcp_alive

FAKE_CAMERA_BIN = "arv-fake-gv-camera-0.8"
log = logging.getLogger("courtside.hw_mocks.aravis_fake")


class NetnsUnavailable(HardwareUnavailable):
    """A private network namespace cannot be made here (no unshare, no permission)."""


def only_loopback_here() -> bool:
    """True when this process's network namespace has no interface but `lo`."""
    # if_nameindex asks the kernel (netlink) about this namespace; /sys/class/net may still
    # show the host's interfaces because sysfs is not remounted by `unshare -n`.
    try:
        return [name for _index, name in socket.if_nameindex()] == ["lo"]
    except OSError:
        return False


def netns_unavailable_reason() -> str | None:
    """None when a private network namespace with the fake camera can be used, else why not."""
    if shutil.which(FAKE_CAMERA_BIN) is None:
        return f"{FAKE_CAMERA_BIN} is not installed (apt-get install aravis-tools)"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip is missing (util-linux, iproute2)"
    try:
        probe = subprocess.run(
            ["unshare", "-n", "--", "sh", "-c", "ip link set lo up && ip -o link show | cut -d: -f2"],
            capture_output=True, text=True, timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare -n failed: {exc}"
    if probe.returncode != 0:
        return f"unshare -n is not permitted here: {probe.stderr.strip() or probe.returncode}"
    if probe.stdout.split() != ["lo"]:
        return f"the new namespace is not private: {probe.stdout.split()}"
    return None


def run_in_private_netns(argv: Sequence[str], timeout_s: float, cwd: str | None = None) -> subprocess.CompletedProcess:
    """Run `argv` in a fresh network namespace that has only loopback (up)."""
    reason = netns_unavailable_reason()
    if reason:
        raise NetnsUnavailable("cannot make a private network namespace", hint=reason)
    cmd = ["unshare", "-n", "--", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *argv]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=cwd)


class FakeGvCamera:
    """One `arv-fake-gv-camera-0.8` process on loopback; start, kill and restart it at will."""

    def __init__(self, address: str = "127.0.0.1", serial: str = "GV01", lost_per_thousand: int = 0,
                 genicam: str | Path | None = None) -> None:
        self.address = address
        self.serial = serial
        self.lost_per_thousand = lost_per_thousand
        self.genicam = str(genicam) if genicam else None
        self._proc: subprocess.Popen | None = None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, ready_timeout_s: float = 5.0) -> None:
        if not only_loopback_here():
            # Never put a GigE Vision device on a real network from a test.
            raise NetnsUnavailable(
                "refusing to start the fake GigE camera outside a private network namespace",
                hint="run inside hw_mocks.aravis_fake.run_in_private_netns (unshare -n)",
            )
        if self.running:
            return
        argv = [FAKE_CAMERA_BIN, "-i", self.address, "-s", self.serial]
        if self.lost_per_thousand:
            argv += ["-r", str(int(self.lost_per_thousand))]
        if self.genicam:
            argv += ["-g", self.genicam]
        self._proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + ready_timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise HardwareUnavailable(f"{FAKE_CAMERA_BIN} exited with {self._proc.returncode}",
                                          hint=f"run `{' '.join(argv)}` by hand to see why")
            if gvcp_alive(self.address, timeout_s=0.1, tries=1):
                log_event(log, "fake_gv_camera_started", pid=self._proc.pid, address=self.address,
                          lost_per_thousand=self.lost_per_thousand)
                return
            time.sleep(0.05)
        self.kill()
        raise HardwareUnavailable(f"{FAKE_CAMERA_BIN} did not answer within {ready_timeout_s:g} s")

    def kill(self) -> None:
        """SIGKILL: the camera vanishes as if its cable were pulled."""
        self._signal(signal.SIGKILL)

    def stop(self) -> None:
        self._signal(signal.SIGTERM)

    def _signal(self, sig: int) -> None:
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(sig)
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=3)
        log_event(log, "fake_gv_camera_stopped", pid=proc.pid, signal=int(sig))

    def __enter__(self) -> "FakeGvCamera":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
