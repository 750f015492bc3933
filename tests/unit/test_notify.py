"""sd_notify by hand, checked against a fake service manager socket (path and abstract)."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from appliance.daemon.notify import Notifier


def _listener(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
    s.settimeout(2.0)
    return s


@pytest.mark.parametrize("abstract", [False, True])
def test_ready_status_watchdog_stopping_arrive(tmp_path: Path, abstract: bool) -> None:
    addr = f"@courtside-test-{os.getpid()}" if abstract else str(tmp_path / "notify.sock")
    srv = _listener(addr)
    n = Notifier(address=addr, watchdog_usec="4000000", watchdog_pid=str(os.getpid()))
    assert n.enabled and n.watchdog_interval_s == pytest.approx(2.0)
    assert n.ready("2 cameras streaming")
    assert srv.recv(4096) == b"READY=1\nSTATUS=2 cameras streaming"
    assert n.status("recording")
    assert srv.recv(4096) == b"STATUS=recording"
    n.status("recording")  # unchanged status is not re-sent
    assert n.watchdog(now=100.0)
    assert srv.recv(4096) == b"WATCHDOG=1"
    assert not n.watchdog_due(now=101.0) and n.watchdog_due(now=102.0)
    # the loop wakes when the next ping falls due, never later
    assert n.watchdog_wait_s(now=101.25) == pytest.approx(0.75) and n.watchdog_wait_s(now=103.0) == 0.0
    assert n.reloading()
    msg = srv.recv(4096).decode()
    assert msg.startswith("RELOADING=1\nMONOTONIC_USEC=") and int(msg.rsplit("=", 1)[1]) > 0
    assert n.stopping()
    assert srv.recv(4096) == b"STOPPING=1"
    n.close()
    srv.close()


def test_without_notify_socket_everything_is_a_no_op() -> None:
    n = Notifier(address="", watchdog_usec="", watchdog_pid="")
    assert not n.enabled and not n.ready() and not n.watchdog() and n.watchdog_interval_s is None
    assert not n.watchdog_due() and n.watchdog_wait_s() is None


def test_watchdog_for_another_pid_is_ignored() -> None:
    n = Notifier(address="/nonexistent", watchdog_usec="1000000", watchdog_pid=str(os.getpid() + 1))
    assert n.watchdog_interval_s is None


def test_a_vanished_manager_does_not_raise(tmp_path: Path) -> None:
    n = Notifier(address=str(tmp_path / "gone.sock"), watchdog_usec="0", watchdog_pid="")
    assert n.send("STATUS=x") is False


def test_the_supervisor_loop_wakes_for_a_due_ping_only_while_healthy() -> None:
    from types import SimpleNamespace

    from appliance.daemon.supervisor import TICK_S, Supervisor

    n = Notifier(address="", watchdog_usec="1000000", watchdog_pid="")  # a ping every 0.5 s
    n.watchdog(now=time.monotonic() - 0.4)  # the next one due in ~0.1 s: sooner than a tick
    assert Supervisor._sleep_s(SimpleNamespace(notifier=n, _healthy=True)) < 0.11
    assert Supervisor._sleep_s(SimpleNamespace(notifier=n, _healthy=False)) == TICK_S  # no ping to send
    n.watchdog()
    assert Supervisor._sleep_s(SimpleNamespace(notifier=n, _healthy=True)) == TICK_S  # due after the next tick
    quiet = Notifier(address="", watchdog_usec="", watchdog_pid="")
    assert Supervisor._sleep_s(SimpleNamespace(notifier=quiet, _healthy=True)) == TICK_S
