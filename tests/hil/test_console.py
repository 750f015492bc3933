"""The operator console over a pty, driven with pexpect as an operator would, and once with picocom."""

from __future__ import annotations

import os
import random
import shutil
import sys
import time
from pathlib import Path

import pexpect
import pytest

from appliance.console import MAX_LINE, PROMPT, Console
from hw_mocks.console_pty import ConsolePty

sys.path.insert(0, str(Path(__file__).parent))  # the fake backend lives beside this file
from fake_console_backend import FakeConsoleBackend  # noqa: E402

P = PROMPT.strip()


@pytest.fixture
def session(request: pytest.FixtureRequest):
    missing = getattr(request, "param", ())
    pty = ConsolePty()
    backend = FakeConsoleBackend(missing=missing)
    console = Console(pty.tty_path, backend)  # pyserial on the tty, as on /dev/ttyS0
    console.start()
    op = pty.operator()
    op.expect_exact(PROMPT)
    yield op, backend, console
    console.stop()
    pty.close()


_syncs = iter(range(10**6))


def sync(op) -> None:
    """Skip whatever the console said so far: type a marker command and wait for its answer."""
    token = f"sync{next(_syncs)}"
    op.send(token + "\r")
    op.expect_exact(f"'{token}'")
    op.expect_exact(PROMPT)


def run(op, line: str) -> str:
    """Type `line` + CR; return what came back up to the next prompt (echo included)."""
    op.send(line + "\r")
    op.expect_exact(PROMPT)
    return op.before


def test_help_lists_every_command(session) -> None:
    op, _, _ = session
    out = run(op, "help")
    assert out.startswith("help\r\n")  # echoed
    for cmd in ("status", "arm", "disarm", "trigger", "last", "shutter CAM", "gain CAM", "fps CAM", "replay", "calls", "log"):
        assert cmd in out


def test_status_shows_cameras_recording_box_and_verdict(session) -> None:
    op, backend, _ = session
    out = run(op, "status")
    assert "camera left: 49.9 fps, 2 dropped, shutter 1/1000 s (1000 us), gain 3.0 dB" in out
    assert "camera right:" in out and "recording: state=recording, disk_free_gb=41.5" in out
    assert "button box: state=connected" in out and "last verdict: #2 OUT by 12 mm" in out
    assert backend.status_calls == 1


def test_arm_disarm_trigger_last_replay(session) -> None:
    op, backend, _ = session
    assert "armed" in run(op, "arm") and backend.armed
    assert "disarmed" in run(op, "disarm") and not backend.armed
    assert "measuring (trigger #1)" in run(op, "trigger") and backend.triggers == 1
    assert "#2 OUT by 12 mm [interval +8..+16 mm] camera left (2.3 s after the press)" in run(op, "last")
    assert "#1 IN by 31 mm" in run(op, "replay 1")
    assert "#2 OUT" in run(op, "replay")
    assert "no verdict #7" in run(op, "replay 7")
    assert "error: 'x' is not a number" in run(op, "replay x")
    assert "usage: trigger" in run(op, "trigger now")


def test_camera_controls_parse_units_and_show_applied_value(session) -> None:
    op, backend, _ = session
    assert "left: shutter 1/500 s (2000 us)" in run(op, "shutter left 1/500")
    assert backend.controls["left"]["exposure_us"] == pytest.approx(2000.0)
    assert "right: shutter 1/4000 s (250 us)" in run(op, "SHUTTER right 250us")
    assert "left: gain 6 dB" in run(op, "gain left 6")
    assert "left: 60 fps" in run(op, "fps left 100")  # the camera clamped it: say so
    assert backend.controls["left"]["frame_rate_hz"] == 60.0
    assert "error: cannot read shutter 'fast'" in run(op, "shutter left fast")
    assert "usage: gain CAM 6" in run(op, "gain left")
    assert "error: no camera named 'middle'" in run(op, "fps middle 50")
    assert backend.controls["left"]["gain_db"] == 6.0  # errors changed nothing


def test_calls_lists_the_last_calls_oldest_first(session) -> None:
    op, backend, _ = session
    out = run(op, "calls")
    assert out.index("#1 IN by 31 mm") < out.index("#2 OUT by 12 mm  [report, replay, footage]")
    assert "#1 " not in run(op, "calls 1") and "error: '-' is not a number" in run(op, "calls -")
    backend.verdicts.clear()
    assert "no calls yet" in run(op, "calls")


def test_log_shows_recent_warnings(session) -> None:
    op, _, _ = session
    out = run(op, "log 3")
    assert "warning_27" in out and "warning_29" in out and "warning_26" not in out
    assert "warning_20" in run(op, "log") and "out of range" in run(op, "log 100000")


@pytest.mark.parametrize("session", [("recent_log", "set_control", "verdict", "last_verdict", "recent_calls")], indirect=True)
def test_missing_parts_say_not_available_yet(session) -> None:
    op, _, _ = session
    for line in ("log", "gain left 6", "replay 1", "last", "calls"):
        assert "not available yet" in run(op, line)
    assert "camera left" in run(op, "status")


def test_line_editing_backspace_ctrl_c_and_line_ends(session) -> None:
    op, backend, _ = session
    out = run(op, "hepx\x7f\x7flp")
    assert "\b \b" in out and "commands:" in out
    op.send("stat\x03")
    op.expect_exact("^C")
    op.expect_exact(PROMPT)
    assert backend.status_calls == 0  # the cleared line never ran
    op.send("arm\n")
    op.expect_exact(PROMPT)
    assert backend.armed
    op.send("disarm\r\n")
    op.expect_exact(PROMPT)
    op.send("status\r")
    op.expect_exact(PROMPT)  # CR LF counted once: no extra prompt before status ran
    assert not backend.armed and backend.status_calls == 1
    assert "commands:" in run(op, "\x1b[A\x1b[Dhelp")  # arrow keys are swallowed


def test_unknown_command_and_overlong_line(session) -> None:
    op, _, console = session
    assert "error: unknown command 'frobnicate' (type help)" in run(op, "frobnicate now")
    out = run(op, "a" * 4096)
    assert f"line too long (max {MAX_LINE} characters)" in out
    assert out.count("a") <= MAX_LINE + 10  # the refused rest was not echoed back
    assert "commands:" in run(op, "help")
    assert console.is_alive()


def test_binary_garbage_then_the_console_still_works(session) -> None:
    op, backend, console = session
    rng = random.Random(3)
    junk = bytes(rng.randrange(256) for _ in range(4096))
    os.write(op.child_fd, junk)  # raw bytes, past pexpect's text encoder
    op.send("\x03")
    op.expect_exact("^C")
    sync(op)  # whatever the garbage provoked
    assert "camera left" in run(op, "status")
    os.write(op.child_fd, b"\x80\xffhelp\xfe\r")
    op.expect_exact(PROMPT)
    assert "not text" in op.before
    assert console.is_alive()


def test_flood_of_lines_is_refused_then_calm_again(session) -> None:
    op, backend, console = session
    op.send("trigger\r" * 400)
    op.expect_exact("too much input")
    time.sleep(0.8)  # the operator stops typing
    op.send("help\r")
    op.expect(r"\((\d+) lines were ignored during the flood\)")
    assert int(op.match.group(1)) >= 300
    op.expect_exact("commands:")
    op.expect_exact(PROMPT)
    assert 20 <= backend.triggers <= 40  # the burst ran, the rest was dropped
    assert console.dropped_lines >= 300 and console.is_alive()


def test_nothing_typed_stops_the_console(session) -> None:
    op, _, console = session
    for line in ("exit", "quit", "shutdown", "\x04", "\x1a", "\x1c"):
        run(op, line)
    assert "cannot stop the appliance" in run(op, "shutdown")
    assert "commands:" in run(op, "help")
    assert console.is_alive()


@pytest.mark.skipif(shutil.which("picocom") is None, reason="Debian's picocom is not installed")
def test_a_session_in_picocom() -> None:
    pty = ConsolePty()
    backend = FakeConsoleBackend()
    console = Console(pty.master_fd, backend)  # the console on the cable end, picocom on the tty
    console.start()
    term = pty.picocom()
    try:
        term.expect("Terminal ready")
        term.send("\r")
        term.expect_exact(PROMPT)
        term.send("status\r")
        term.expect("camera left: 49.9 fps")
        term.expect_exact(PROMPT)
        term.send("shutter left 1/250\r")
        term.expect_exact("left: shutter 1/250 s (4000 us)")
        term.send("hel\x7fxx\x7f\x7flp\r")
        term.expect("commands:")
        term.expect_exact(PROMPT)
        term.send("\x01\x18")  # C-a C-x: leave picocom
        term.expect(pexpect.EOF)
        assert backend.controls["left"]["exposure_us"] == pytest.approx(4000.0)
        assert console.is_alive()
    finally:
        term.close(force=True)
        console.stop()
        pty.close()
