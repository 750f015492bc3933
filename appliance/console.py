"""The operator's serial console: a line shell for any dumb terminal (picocom, tio, screen, PuTTY).

115200 8N1, prompt, echo, backspace, CR or LF line ends, Ctrl-C clears the line. It talks to the
appliance only through `ConsoleBackend`, which the daemon implements. Nothing typed can stop the
appliance: every error becomes a short message and a fresh prompt, the shell runs on its own
thread, and the terminal's silence or floods only cost this thread.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import threading
import time
from typing import Any, Callable, Protocol

import serial

from appliance.errors import CourtsideError, HardwareUnavailable
from appliance.log import log_event
from appliance.units import format_shutter, parse_fps, parse_gain_db, parse_shutter_us

log = logging.getLogger("courtside.console")

PROMPT = "courtside> "
MAX_LINE = 256  # characters; longer lines are refused whole
MAX_LOG_LINES = 200
LINE_RATE_PER_S = 10.0  # sustained commands per second before a flood is declared
LINE_BURST = 30
FLOOD_QUIET_S = 0.5  # a flood ends after this long without a line


class ConsoleBackend(Protocol):
    """What the console needs from the appliance. Any method may raise NotImplementedError
    (shown as "not available yet") or a CourtsideError (shown with its hint). Called from the
    console's thread.

    status() -> {"armed": bool, "summary": str?,
                 "cameras": {name: {"fps", "drops", "exposure_us", "gain_db", "state"?, "recorder": str?,
                                    "calibration": str?, "line": str?}},
                 "recording": {key: value}?, "analysis": str?, "outputs": str?, "button_box": {key: value},
                 "last_verdict": verdict | None}
    verdict  -> {"n": int, "call": "IN"|"OUT"|"TOO_CLOSE", "distance_mm": float (+ = out),
                 "interval_mm": [lo, hi], "camera": str?, "time": str?}
    recent_calls(n) -> the last n calls as lines, oldest first (outputs.calls.call_line)
    set_control(camera, name, value) with name in ("exposure_us", "gain_db", "frame_rate_hz")
    returns the value the camera applied.
    """

    def status(self) -> dict[str, Any]: ...
    def arm(self) -> None: ...
    def disarm(self) -> None: ...
    def trigger(self) -> str: ...
    def last_verdict(self) -> dict[str, Any] | None: ...
    def verdict(self, n: int) -> dict[str, Any] | None: ...
    def set_control(self, camera: str, name: str, value: float) -> float: ...
    def recent_log(self, n: int) -> list[str]: ...


class ConsoleUnavailable(HardwareUnavailable):
    pass


# ---------------------------------------------------------------------------- line editing
class LineEditor:
    """Bytes from a terminal -> echo and complete lines. `feed` returns actions in order:
    ("out", bytes) to send back, ("line", text) to run, ("error", text) to report."""

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self.max_line = max_line
        self.buf: list[str] = []
        self.garbage = 0  # non-text bytes in the current line
        self.overflow = False
        self._esc = 0  # 0 none, 1 after ESC, 2 inside CSI/SS3
        self._last_cr = False

    def feed(self, data: bytes) -> list[tuple[str, Any]]:
        acts: list[tuple[str, Any]] = []
        echo = bytearray()

        def flush() -> None:
            if echo:
                acts.append(("out", bytes(echo)))
                echo.clear()

        for b in data:
            last_cr, self._last_cr = self._last_cr, b == 0x0D
            if self._esc == 1:  # ESC [ … or ESC O x: arrow and function keys, swallowed
                self._esc = 2 if b in (0x5B, 0x4F) else 0
                continue
            if self._esc == 2:
                if 0x40 <= b <= 0x7E:
                    self._esc = 0
                continue
            if b in (0x0D, 0x0A):
                if b == 0x0A and last_cr:
                    continue  # CR LF is one line end
                echo += b"\r\n"
                flush()
                acts.append(self._finish())
            elif b == 0x03:  # Ctrl-C
                echo += b"^C\r\n"
                flush()
                self._reset()
                acts.append(("line", ""))
            elif b == 0x15:  # Ctrl-U: erase the line on screen
                echo += b"\b \b" * len(self.buf)
                self.buf.clear()
            elif b in (0x08, 0x7F):
                if self.buf and not self.overflow:
                    self.buf.pop()
                    echo += b"\b \b"
            elif b == 0x1B:
                self._esc = 1
            elif b == 0x09:
                b = 0x20
                self._printable(b, echo)
            elif 0x20 <= b <= 0x7E:
                self._printable(b, echo)
            elif b < 0x20:
                continue  # other control keys (Ctrl-D, Ctrl-Z, Ctrl-\) mean nothing here
            else:
                self.garbage += 1
        flush()
        return acts

    def _printable(self, b: int, echo: bytearray) -> None:
        if self.overflow:
            return
        if len(self.buf) >= self.max_line:
            self.overflow = True  # stop echoing: the line will be refused at its end
            return
        self.buf.append(chr(b))
        echo.append(b)

    def _finish(self) -> tuple[str, Any]:
        text, garbage, overflow = "".join(self.buf), self.garbage, self.overflow
        self._reset()
        if overflow:
            return ("error", f"line too long (max {self.max_line} characters); nothing was run")
        if garbage:
            return ("error", f"ignored a line with {garbage} byte(s) that are not text (check the baud rate: 115200 8N1)")
        return ("line", text.strip())

    def _reset(self) -> None:
        self.buf.clear()
        self.garbage = 0
        self.overflow = False
        self._esc = 0


# ---------------------------------------------------------------------------- formatting
def _num(value: Any, fmt: str = "{:.1f}") -> str:
    try:
        return fmt.format(float(value))
    except (TypeError, ValueError):
        return "?"


def format_verdict(v: dict[str, Any]) -> str:
    dist = v.get("distance_mm")
    call = str(v.get("call") or ("OUT" if isinstance(dist, (int, float)) and dist > 0 else "IN")).upper()
    parts = [f"#{v['n']}" if "n" in v else "", call.replace("_", " ")]
    if isinstance(dist, (int, float)) and call != "TOO_CLOSE":
        parts.append(f"by {abs(dist):.0f} mm")
    elif isinstance(dist, (int, float)):
        parts.append(f"({dist:+.0f} mm)")
    interval = v.get("interval_mm")
    if isinstance(interval, (list, tuple)) and len(interval) == 2:
        parts.append(f"[interval {_num(interval[0], '{:+.0f}')}..{_num(interval[1], '{:+.0f}')} mm]")
    for key in ("camera", "time"):
        if v.get(key):
            label = "cameras" if key == "camera" and "+" in str(v[key]) else key  # a call resting on several
            parts.append(f"{label} {v[key]}")
    if isinstance(v.get("after_press_s"), (int, float)):
        parts.append(f"({v['after_press_s']:.1f} s after the press)")
    return " ".join(p for p in parts if p)


def _kv(d: Any) -> str:
    if not isinstance(d, dict):
        return str(d)
    return ", ".join(f"{k}={v}" for k, v in d.items()) or "-"


def drops_text(dropped: Any, longest_gap_ms: Any) -> str:
    """"N dropped", and with drops the capture thread's longest wait between frames: beyond what
    the camera's buffers hold, capture fell behind; shorter, the camera skipped (deployment.md)."""
    if dropped and isinstance(longest_gap_ms, (int, float)):
        return f"{dropped} dropped (longest wait between frames {longest_gap_ms:.0f} ms)"
    return f"{'?' if dropped is None else dropped} dropped"


def format_status(st: dict[str, Any]) -> list[str]:
    """The console's `status`, laid out as `courtside status` (a line per part, a camera's recorder
    under it), so a terminal of 80 columns wraps each fact on its own."""
    lines = []
    if st.get("summary"):
        lines.append(str(st["summary"]))
    if "armed" in st:
        lines.append("armed: " + ("yes" if st["armed"] else "no"))
    for name, cam in (st.get("cameras") or {}).items():
        cam = cam or {}
        exposure = cam.get("exposure_us")
        shutter = format_shutter(float(exposure)) if isinstance(exposure, (int, float)) else "?"
        state = f" [{cam['state']}]" if cam.get("state") else ""
        lines.append(f"camera {name}{state}: {_num(cam.get('fps'))} fps, {drops_text(cam.get('drops'), cam.get('longest_read_gap_ms'))}, "
                     f"shutter {shutter}, gain {_num(cam.get('gain_db'))} dB")
        if cam.get("recorder"):
            lines.append(f"  recorder: {cam['recorder']}")
        if cam.get("calibration"):
            lines.append(f"  calibration: {cam['calibration']}")
        if cam.get("line"):
            lines.append(f"  line: {cam['line']}")
    if not st.get("cameras"):
        lines.append("cameras: none")
    if "recording" in st:
        lines.append(f"recording: {_kv(st['recording'])}")
    if "button_box" in st:
        lines.append(f"button box: {_kv(st['button_box'])}")
    if st.get("analysis"):
        lines.append(f"analysis: {st['analysis']}")
    if st.get("outputs"):
        lines.append(f"outputs: {st['outputs']}")
    last = st.get("last_verdict")
    lines.append("last verdict: " + (format_verdict(last) if last else "none yet"))
    return lines


# ---------------------------------------------------------------------------- the shell
HELP = [
    "help                 this list",
    "status               cameras, recording, button box, last verdict",
    "arm | disarm         start / stop calling bounces",
    "trigger              measure now (same as the button)",
    "last                 the last verdict",
    "shutter CAM 1/500    set a camera's shutter (1/500, 2000us, 2ms)",
    "gain CAM 6           set a camera's gain in dB",
    "fps CAM 50           set a camera's frame rate",
    "replay [N]           show verdict N again (default: the last)",
    "calls [N]            the last N calls (default 5), with their files",
    "log [N]              the last N warnings (default 10)",
]


class _Usage(Exception):
    pass


class Shell:
    """Commands -> backend calls -> reply lines. Never raises."""

    def __init__(self, backend: ConsoleBackend) -> None:
        self.backend = backend
        self.commands: dict[str, tuple[Callable[[list[str]], list[str]], str]] = {
            "help": (self._help, "help"),
            "status": (self._status, "status"),
            "arm": (self._arm, "arm"),
            "disarm": (self._disarm, "disarm"),
            "trigger": (self._trigger, "trigger"),
            "last": (self._last, "last"),
            "shutter": (self._control("exposure_us"), "shutter CAM 1/500"),
            "gain": (self._control("gain_db"), "gain CAM 6"),
            "fps": (self._control("frame_rate_hz"), "fps CAM 50"),
            "replay": (self._replay, "replay [N]"),
            "calls": (self._calls, "calls [N]"),
            "log": (self._log, "log [N]"),
        }

    def run(self, line: str) -> list[str]:
        words = line.split()
        if not words:
            return []
        name, args = words[0].lower(), words[1:]
        if name in ("exit", "quit", "logout", "shutdown", "reboot", "halt"):
            return ["this console stays open and cannot stop the appliance; close your terminal to leave "
                    "(picocom: C-a C-x)"]
        entry = self.commands.get(name)
        if entry is None:
            return [f"error: unknown command {name[:32]!r} (type help)"]
        handler, usage = entry
        try:
            return handler(args)
        except _Usage as exc:
            return [f"error: {exc} — usage: {usage}" if str(exc) else f"error: usage: {usage}"]
        except NotImplementedError:
            return [f"{name}: not available yet in this build"]
        except CourtsideError as exc:
            return [f"error: {exc}"]
        except KeyError as exc:
            return [f"error: no such camera or item: {exc}"]
        except Exception as exc:  # a backend bug must not take the console down
            log.exception("console_command_failed")
            log_event(log, "console_command_failed", logging.ERROR, command=name, error=repr(exc))
            return [f"error: {name} failed inside the appliance ({type(exc).__name__}); see the log"]

    # -- commands
    def _help(self, args: list[str]) -> list[str]:
        return ["commands:"] + ["  " + h for h in HELP]

    def _status(self, args: list[str]) -> list[str]:
        return format_status(self.backend.status())

    def _arm(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.backend.arm()
        return ["armed"]

    def _disarm(self, args: list[str]) -> list[str]:
        self._no_args(args)
        self.backend.disarm()
        return ["disarmed"]

    def _trigger(self, args: list[str]) -> list[str]:
        self._no_args(args)
        return [str(self.backend.trigger())]

    def _last(self, args: list[str]) -> list[str]:
        self._no_args(args)
        v = self.backend.last_verdict()
        return [format_verdict(v) if v else "no verdict yet"]

    def _control(self, name: str) -> Callable[[list[str]], list[str]]:
        parse = {"exposure_us": parse_shutter_us, "gain_db": parse_gain_db, "frame_rate_hz": parse_fps}[name]

        def handler(args: list[str]) -> list[str]:
            if len(args) != 2:
                raise _Usage("need a camera and a value")
            camera, value = args[0], parse(args[1])
            applied = float(self.backend.set_control(camera, name, value))
            if name == "exposure_us":
                shown = "shutter " + format_shutter(applied)
            elif name == "gain_db":
                shown = f"gain {applied:g} dB"
            else:
                shown = f"{applied:g} fps"
            return [f"{camera}: {shown}"]

        return handler

    def _replay(self, args: list[str]) -> list[str]:
        if len(args) > 1:
            raise _Usage("at most one verdict number")
        if not args:
            v = self.backend.last_verdict()
            return [format_verdict(v) if v else "no verdict yet"]
        n = self._int(args[0], 1, 10**9)
        v = self.backend.verdict(n)
        return [format_verdict(v) if v else f"no verdict #{n}"]

    def _calls(self, args: list[str]) -> list[str]:
        if len(args) > 1:
            raise _Usage("at most one number")
        n = self._int(args[0], 1, MAX_LOG_LINES) if args else 5
        return [str(x) for x in self.backend.recent_calls(n)][-n:] or ["no calls yet"]

    def _log(self, args: list[str]) -> list[str]:
        if len(args) > 1:
            raise _Usage("at most one number")
        n = self._int(args[0], 1, MAX_LOG_LINES) if args else 10
        lines = [str(x) for x in self.backend.recent_log(n)][-n:]
        return lines or ["(no warnings)"]

    @staticmethod
    def _no_args(args: list[str]) -> None:
        if args:
            raise _Usage("takes no arguments")

    @staticmethod
    def _int(text: str, lo: int, hi: int) -> int:
        try:
            n = int(text)
        except ValueError:
            raise _Usage(f"{text[:16]!r} is not a number") from None
        if not lo <= n <= hi:
            raise _Usage(f"{n} is out of range {lo}..{hi}")
        return n


# ---------------------------------------------------------------------------- the port
class Console:
    """The shell on a serial port path (opened with pyserial, 115200 8N1, reopened if it goes
    away) or on an already open fd (a pty; not closed by stop())."""

    def __init__(self, port_or_fd: str | int, backend: ConsoleBackend, baud: int = 115200,
                 banner: str = "courtside console - type help") -> None:
        self.port_or_fd = port_or_fd
        self.backend = backend
        self.baud = baud
        self.banner = banner
        self.shell = Shell(backend)
        self.editor = LineEditor()
        self._ser: serial.Serial | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tokens = float(LINE_BURST)
        self._last_line_t = time.monotonic()
        self._flooding = False
        self.dropped_lines = 0
        self._flood_dropped = 0
        self.dropped_output = 0

    def start(self) -> None:
        if isinstance(self.port_or_fd, str):
            self._open_serial(raise_errors=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="console", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2.0)
        self._drop_port()

    def is_alive(self) -> bool:
        return bool(self._thread and self._thread.is_alive())

    # -- I/O
    def _open_serial(self, raise_errors: bool = False) -> bool:
        try:
            self._ser = serial.Serial(str(self.port_or_fd), self.baud, bytesize=8, parity="N", stopbits=1,
                                      timeout=0.1, write_timeout=1.0)
            return True
        except (serial.SerialException, OSError, ValueError) as exc:
            if raise_errors:
                raise ConsoleUnavailable(f"cannot open console port {self.port_or_fd}: {exc}",
                                         hint="check [console] port in the config, or leave it empty") from None
            return False

    def _read(self) -> bytes:
        if isinstance(self.port_or_fd, int):
            ready, _, _ = select.select([self.port_or_fd], [], [], 0.1)
            if not ready:
                return b""
            try:
                return os.read(self.port_or_fd, 4096)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EIO):  # EIO: no terminal on the other end
                    time.sleep(0.1)
                    return b""
                raise
        if self._ser is None and not self._open_serial():
            time.sleep(1.0)
            return b""
        assert self._ser is not None
        return self._ser.read(max(1, self._ser.in_waiting))

    def write(self, data: bytes) -> None:
        """Best effort: a terminal that does not read loses output, the appliance loses nothing."""
        try:
            if isinstance(self.port_or_fd, int):
                view = memoryview(data)
                deadline = time.monotonic() + 1.0
                while view:
                    _, ready, _ = select.select([], [self.port_or_fd], [], max(0.0, deadline - time.monotonic()))
                    if not ready:
                        raise TimeoutError
                    view = view[os.write(self.port_or_fd, view):]
            elif self._ser is not None:
                self._ser.write(data)
        except (serial.SerialTimeoutException, TimeoutError, BlockingIOError):
            self.dropped_output += 1
        except (serial.SerialException, OSError):
            self._drop_port()

    def _drop_port(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
            self._ser = None

    def _say(self, lines: list[str], prompt: bool = True) -> None:
        text = "".join(line + "\r\n" for line in lines) + (PROMPT if prompt else "")
        self.write(text.replace("µ", "u").replace("—", "-").encode("ascii", "replace"))

    # -- loop
    def _run(self) -> None:
        self._say([self.banner])
        while not self._stop.is_set():
            try:
                data = self._read()
            except (serial.SerialException, OSError) as exc:
                log_event(log, "console_port_lost", logging.WARNING, port=self.port_or_fd, error=str(exc))
                self._drop_port()
                self._stop.wait(1.0)
                continue
            if not data:
                continue
            try:
                self._handle(data)
            except Exception:  # never let the console thread die
                log.exception("console_internal_error")
                self.editor = LineEditor()
                self._say(["error: internal console error; line cleared"])

    def _handle(self, data: bytes) -> None:
        for kind, value in self.editor.feed(data):
            if kind == "out":
                self.write(value)
            elif kind == "error":
                self._say([f"error: {value}"])
            elif self._allow_line():
                self._say(self.shell.run(value))

    def _allow_line(self) -> bool:
        """Token bucket per line; once flooding, every line is dropped until the input has been
        quiet for FLOOD_QUIET_S, so a stream of lines cannot keep the console busy."""
        now = time.monotonic()
        quiet = now - self._last_line_t
        self._last_line_t = now
        self._tokens = min(float(LINE_BURST), self._tokens + quiet * LINE_RATE_PER_S)
        if self._flooding and quiet >= FLOOD_QUIET_S:
            self._flooding = False
            self._say([f"({self._flood_dropped} lines were ignored during the flood)"], prompt=False)
            self._flood_dropped = 0
        if not self._flooding and self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        self.dropped_lines += 1
        self._flood_dropped += 1
        if not self._flooding:
            self._flooding = True
            self._say(["error: too much input; ignoring lines until it calms down"])
        return False
