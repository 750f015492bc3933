"""Virtual button box: the real firmware logic (firmware_bridge/firmware/app.py) under CPython.

Two ways to use it:
- `SimBox`: the firmware with a scripted button, simulated ms clock and an in-memory UART; the
  test steps it synchronously (no threads, no real time).
- `VirtualButtonBox`: the same firmware on the master end of an `os.openpty` pair, driven by a
  thread at `speed` × real time; the host opens the slave end with pyserial exactly as it would
  open /dev/ttyACM0, through a stable symlink (like /dev/serial/by-id/…). Fault injection: noise
  bytes, dropped/flipped/inserted bytes and lost frames in both directions, unplug (the pty is
  closed and the symlink removed) and replug (a new pty, the symlink re-pointed at it).
"""

from __future__ import annotations

import bisect
import errno
import os
import random
import select
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

from firmware_bridge import protocol as P
from firmware_bridge.firmware.app import DEBOUNCE_MS, ButtonBox

TICKS_PERIOD = 1 << 30  # MicroPython's ticks_ms wraps here


def ticks_diff(a: int, b: int) -> int:
    """time.ticks_diff of MicroPython: signed difference modulo the ticks period."""
    return ((a - b + TICKS_PERIOD // 2) & (TICKS_PERIOD - 1)) - TICKS_PERIOD // 2


class SimClock:
    """Simulated ms clock; `ticks_ms` wraps like MicroPython's, starting at `start_ms`."""

    def __init__(self, start_ms: int = 0) -> None:
        self.now_ms = 0
        self.start_ms = start_ms

    def ticks_ms(self) -> int:
        return (self.start_ms + self.now_ms) % TICKS_PERIOD


class ScriptedButton:
    """The button pin: levels scheduled in sim time (pull-up, so 1 = released, 0 = pressed)."""

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self._times: list[int] = [0]
        self._levels: list[int] = [1]
        self.press_starts: list[int] = []  # sim ms of each scripted press's first edge
        self.lock = threading.Lock()

    def value(self) -> int:
        with self.lock:
            i = bisect.bisect_right(self._times, self.clock.now_ms) - 1
            return self._levels[i]

    @property
    def end_ms(self) -> int:
        return self._times[-1]

    def press(self, at_ms: int, hold_ms: int, chatter_ms: int = 0, rng: random.Random | None = None) -> int:
        """Schedule one press at `at_ms` held `hold_ms`, with `chatter_ms` of contact bounce at
        both the press and the release (pulses of 1–3 ms). Returns the first edge's time."""
        rng = rng or random.Random(0)
        edges: list[tuple[int, int]] = []

        def bounce(start: int, settle_level: int) -> None:
            t, level = start, settle_level
            while t < start + chatter_ms:
                level = 1 - level
                edges.append((t, level))
                t += rng.randint(1, 3)
            edges.append((t, settle_level))

        edges.append((at_ms, 0))
        if chatter_ms:
            bounce(at_ms + 1, 0)
        release = at_ms + max(hold_ms, chatter_ms + 2)
        edges.append((release, 1))
        if chatter_ms:
            bounce(release + 1, 1)
        with self.lock:
            if at_ms <= self._times[-1]:
                raise ValueError("presses must be scheduled after the previous one")
            for t, level in edges:
                if t <= self._times[-1]:
                    t = self._times[-1] + 1
                self._times.append(t)
                self._levels.append(level)
            self.press_starts.append(at_ms)
        return at_ms

    def glitch(self, at_ms: int, width_ms: int = 1) -> None:
        """A spike induced on the cable: the pin reads pressed for `width_ms`, then released."""
        with self.lock:
            if at_ms <= self._times[-1]:
                raise ValueError("glitches must be scheduled after the previous event")
            self._times += [at_ms, at_ms + width_ms]
            self._levels += [0, 1]


class Led:
    def __init__(self) -> None:
        self.level = 0

    def value(self, v: int | None = None) -> int:
        if v is not None:
            self.level = int(v)
        return self.level


class BufferUart:
    """In-memory UART: `rx` is what the host sent, `frames` what the box wrote (one per write)."""

    def __init__(self) -> None:
        self.rx = bytearray()
        self.frames: list[bytes] = []

    def read(self) -> bytes | None:
        if not self.rx:
            return None
        data, self.rx = bytes(self.rx), bytearray()
        return data

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))

    def take_messages(self) -> list[dict]:
        dec = P.Decoder()
        out = dec.feed(b"".join(self.frames))
        self.frames.clear()
        return out


class SimBox:
    """Firmware + simulated hardware, stepped synchronously one ms at a time."""

    def __init__(self, boot_id: int = 0x12345678, start_ms: int = 0, version: int = P.PROTOCOL_VERSION) -> None:
        self.clock = SimClock(start_ms)
        self.button = ScriptedButton(self.clock)
        self.leds = (Led(), Led(), Led())
        self.buzzer = Led()
        self.uart = BufferUart()
        self.fw = ButtonBox(self.button, self.uart, self.clock.ticks_ms, ticks_diff, leds=self.leds,
                            buzzer=self.buzzer, boot_id=boot_id, version=version)

    def run_ms(self, ms: int) -> None:
        for _ in range(ms):
            self.fw.step()
            self.clock.now_ms += 1

    def send(self, msg: dict) -> None:
        self.uart.rx.extend(P.encode(msg))

    def rgb(self) -> tuple[int, int, int]:
        return tuple(led.level for led in self.leds)  # type: ignore[return-value]


# ---------------------------------------------------------------------------- pty box
@dataclass
class Faults:
    """Per-frame probabilities of damage on the line, each direction; seeded."""

    to_host: float = 0.0
    to_box: float = 0.0
    noise: float = 0.0  # probability of a burst of random bytes before a box frame
    drop_trigger_copies: int = 0  # lose the first N copies of every TRIGGER (forces resends)
    seed: int = 0
    damaged_to_host: int = 0
    damaged_to_box: int = 0
    rng: random.Random = field(init=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def mangle(self, frame: bytes) -> bytes:
        rng = self.rng
        data = bytearray(frame)
        kind = rng.choice(("flip", "flip", "drop", "insert", "truncate", "lose"))
        i = rng.randrange(len(data))
        if kind == "flip":
            data[i] ^= 1 << rng.randrange(8)
        elif kind == "drop":
            del data[i]
        elif kind == "insert":
            data.insert(i, rng.randrange(256))
        elif kind == "truncate":
            del data[i:]
        else:
            data = bytearray()
        return bytes(data)


@dataclass
class PressRecord:
    sim_ms: int  # scripted first edge, box clock (= the firmware's t_ms)
    scheduled_ns: int  # CLOCK_MONOTONIC when the pin changed
    observed_ns: int = 0  # CLOCK_MONOTONIC when the firmware's loop first saw it


class VirtualButtonBox:
    """The firmware on a pty, at `speed` × real time; `path` is the stable symlink to open."""

    def __init__(self, link_dir: str | Path, speed: float = 1.0, faults: Faults | None = None,
                 version: int = P.PROTOCOL_VERSION, seed: int = 0) -> None:
        self.link = Path(link_dir) / "usb-courtside_button_box-if00"
        self.speed = speed
        self.faults = faults or Faults()
        self.version = version
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.master_fd = -1
        self._slave_fd = -1
        self.boots = 0
        self.presses: list[PressRecord] = []
        self._next_obs = 0
        self.dropped_writes = 0
        self._plug()

    @property
    def path(self) -> str:
        return str(self.link)

    # ------------------------------------------------------------------ plug / unplug
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo or line editing before the host configures the port
        os.set_blocking(master, False)
        self.master_fd, self._slave_fd = master, slave
        tmp = self.link.with_name(self.link.name + ".new")
        if tmp.is_symlink():
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link)  # re-point atomically, as udev does
        self.boots += 1
        self.sim = SimBox(boot_id=self._rng.getrandbits(32), version=self.version)
        self.sim.uart = _PtyUart(self)
        self.sim.fw.uart = self.sim.uart
        self._t0_ns = time.monotonic_ns()
        self._pending_rx = bytearray()
        self.presses = []  # a reboot forgets the old script
        self._next_obs = 0
        self._trigger_frames_left: dict[bytes, int] = {}
        self._paused_at: int | None = None

    def unplug(self) -> None:
        """Cable pulled: the tty vanishes (reads on the host fail) and so does the symlink."""
        with self._lock:
            if self.master_fd < 0:
                return
            try:
                self.link.unlink()
            except FileNotFoundError:
                pass
            os.close(self.master_fd)
            os.close(self._slave_fd)
            self.master_fd = self._slave_fd = -1

    def replug(self) -> None:
        """Cable back: the box reboots on a new pty; the stable symlink points at it."""
        with self._lock:
            if self.master_fd >= 0:
                raise RuntimeError("replug() without unplug()")
            self._plug()

    # ------------------------------------------------------------------ presses
    def press(self, hold_ms: int = 60, chatter_ms: int = 0, gap_ms: int = DEBOUNCE_MS + 20) -> PressRecord:
        """Schedule a press `gap_ms` after the previous one ends (or after now)."""
        with self._lock:
            sim = self.sim
            at = max(sim.clock.now_ms + 2, sim.button.end_ms + gap_ms)
            sim.button.press(at, hold_ms, chatter_ms, self._rng)
            rec = PressRecord(at, self._t0_ns + int(at * 1e6 / self.speed))
            self.presses.append(rec)
            return rec

    def idle(self) -> bool:
        """All scripted presses have played out and the firmware has nothing unacknowledged."""
        with self._lock:
            return self.sim.clock.now_ms > self.sim.button.end_ms + 2 * DEBOUNCE_MS and not self.sim.fw.pending

    def pause(self) -> None:
        """The firmware hangs (no heartbeats, no answers) but the USB port stays."""
        with self._lock:
            if self._paused_at is None:
                self._paused_at = time.monotonic_ns()

    def resume(self) -> None:
        with self._lock:
            if self._paused_at is not None:
                self._t0_ns += time.monotonic_ns() - self._paused_at  # the box clock stood still
                self._paused_at = None

    # ------------------------------------------------------------------ thread
    def start(self) -> "VirtualButtonBox":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="virtual-button-box", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        self.unplug()

    def __enter__(self) -> "VirtualButtonBox":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                fd = self.master_fd if self._paused_at is None else -1
                if fd >= 0:
                    self._read_host(fd)
                    target_ms = (time.monotonic_ns() - self._t0_ns) * self.speed / 1e6
                    self._advance(int(target_ms))
                    wait = max(0.0, (self.sim.clock.now_ms + 1 - target_ms) / self.speed / 1000)
            if fd < 0:
                time.sleep(0.005)
                continue
            try:
                select.select([fd], [], [], wait)
            except (OSError, ValueError):  # unplugged under our feet
                pass

    def _advance(self, target_ms: int) -> None:
        sim = self.sim
        presses = self.presses
        while sim.clock.now_ms <= target_ms:
            sim.fw.step()
            i = self._next_obs
            if i < len(presses) and presses[i].sim_ms <= sim.clock.now_ms:
                presses[i].observed_ns = time.monotonic_ns()
                self._next_obs += 1
            sim.clock.now_ms += 1

    def _read_host(self, fd: int) -> None:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO while the host has no open fd: nothing to read
            if exc.errno != errno.EIO:
                raise
            return
        buf = self._pending_rx
        buf.extend(data)
        while True:
            end = buf.find(b"\x00")
            if end < 0:
                break
            frame = bytes(buf[: end + 1])
            del buf[: end + 1]
            f = self.faults
            if f.to_box and f.rng.random() < f.to_box:
                f.damaged_to_box += 1
                frame = f.mangle(frame)
            self.sim.uart.rx.extend(frame)

    def _write_box(self, frame: bytes) -> None:
        f = self.faults
        if f.drop_trigger_copies and frame in self._trigger_frames_left:
            left = self._trigger_frames_left[frame]
            if left > 0:
                self._trigger_frames_left[frame] = left - 1
                return
        elif f.drop_trigger_copies:
            msgs = P.Decoder(self.version).feed(frame)
            if msgs and msgs[0]["type"] == P.TRIGGER:
                self._trigger_frames_left[frame] = f.drop_trigger_copies - 1
                return
        if f.noise and f.rng.random() < f.noise:
            frame = bytes(f.rng.randrange(256) for _ in range(f.rng.randint(1, 12))) + frame
        if f.to_host and f.rng.random() < f.to_host:
            f.damaged_to_host += 1
            frame = f.mangle(frame)
        if not frame or self.master_fd < 0:
            return
        try:
            os.write(self.master_fd, frame)
        except BlockingIOError:
            self.dropped_writes += 1  # host not reading: a USB CDC device drops too


class _PtyUart(BufferUart):
    """The firmware's UART on the pty master (writes go through the fault injector)."""

    def __init__(self, box: VirtualButtonBox) -> None:
        super().__init__()
        self._box = box

    def write(self, data: bytes) -> None:
        self._box._write_box(bytes(data))
