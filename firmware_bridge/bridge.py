"""Host side of the button box: pyserial link, handshake, press times on the host clock, reconnect.

One thread owns the port. Callbacks (`on_trigger`, `on_cancel`) run on that thread: keep them
short (queue the work). A long press arrives twice: first as a trigger at its edge (nobody can
know yet that it will be long), then 1.5 s later as a cancel whose `press_seq` names that
trigger — the daemon drops that measurement and cancels the verdict before it.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import serial

from appliance.errors import HardwareUnavailable, UsageError
from appliance.log import log_event
from firmware_bridge import protocol as P

if TYPE_CHECKING:
    from appliance.config import TriggerConfig

log = logging.getLogger("courtside.button")

STATE_CONNECTING = "connecting"
STATE_CONNECTED = "connected"
STATE_LOST = "button box lost"
STATE_MISMATCH = "protocol version mismatch"
STATE_STOPPED = "stopped"

HELLO_RETRY_S = 0.1  # re-ask for HELLO this often until it comes
MISMATCH_RETRY_S = 2.0
HOST_HEARTBEAT_S = 1.0
OFFSET_WINDOW = 20  # heartbeats (≈ 20 s) whose minimum delay gives the clock offset
SEEN_SEQS = 512  # recent trigger seqs remembered to drop resends


class ButtonBoxLost(HardwareUnavailable):
    """The button box is not there (unplugged, no heartbeat, port missing)."""


class ProtocolVersionMismatch(HardwareUnavailable):
    """The box speaks another protocol version than this host."""


class UnknownLedPattern(UsageError):
    pass


@dataclass(frozen=True)
class TriggerEvent:
    seq: int
    t_host_ns: int  # CLOCK_MONOTONIC of the press itself, not of the bytes' arrival
    t_box_ms: int  # the box's clock at the press edge
    long_press: bool = False
    source: str = "button"  # "button" | "console" | "cli"
    press_seq: int | None = None  # long press: the seq of the trigger sent when this hold began


@dataclass(frozen=True)
class BridgeStatus:
    state: str
    connected: bool
    port: str
    firmware: str | None = None
    protocol_version: int | None = None
    boot_id: int | None = None
    clock_offset_ns: int | None = None  # host_ns ≈ box_ms·1e6 + offset
    triggers: int = 0
    cancels: int = 0
    resends: int = 0  # duplicate TRIGGERs dropped (our ACK was lost or late)
    corrupt_frames: int = 0  # frames from the box dropped by the host's decoder
    box_rx_corrupt: int = 0  # frames from the host the box reported dropping
    reconnects: int = 0
    last_error: str | None = None
    heartbeat_age_s: float | None = None


def monotonic_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def _wire_ns(n_bytes: int, baud: int) -> int:
    """Time `n_bytes` take on a UART at 8N1: the floor of any transit delay."""
    return n_bytes * 10 * 1_000_000_000 // baud


class ButtonBridge:
    def __init__(
        self,
        port: str,
        on_trigger: Callable[[TriggerEvent], None],
        on_cancel: Callable[[TriggerEvent], None] | None = None,
        baud: int = P.BAUD,
        heartbeat_timeout_s: float = 3.0,
        retry_interval_s: float = 0.1,
    ) -> None:
        self.port = port
        self.on_trigger = on_trigger
        self.on_cancel = on_cancel
        self.baud = baud
        self.heartbeat_timeout_ns = int(heartbeat_timeout_s * 1e9)
        self.retry_interval_s = retry_interval_s
        self._ser: serial.Serial | None = None
        self._write_lock = threading.Lock()
        self._lock = threading.Lock()  # guards the status fields
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._changed = threading.Condition(self._lock)
        self._led = "idle"
        self._state = STATE_STOPPED
        self._firmware: str | None = None
        self._proto: int | None = None
        self._boot_id: int | None = None
        self._error: str | None = None
        self._triggers = self._cancels = self._resends = self._reconnects = 0
        self._corrupt_before = 0
        self._box_rx_corrupt = 0
        self._ever_connected = False
        self._reset_link()

    @classmethod
    def from_config(cls, cfg: "TriggerConfig", on_trigger: Callable[[TriggerEvent], None],
                    on_cancel: Callable[[TriggerEvent], None] | None = None) -> "ButtonBridge":
        """From the [trigger] section (a real port; `port = "sim"` is the daemon's to wire up)."""
        return cls(cfg.port, on_trigger, on_cancel, baud=cfg.baud, heartbeat_timeout_s=cfg.heartbeat_timeout_s)

    # ------------------------------------------------------------------ public
    def start(self) -> None:
        if self._thread and self._thread.is_alive():
            return
        self._stop.clear()
        self._set_state(STATE_CONNECTING)
        self._thread = threading.Thread(target=self._run, name="button-bridge", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2.0)
        self._close()
        self._set_state(STATE_STOPPED)

    def set_led(self, pattern: str) -> None:
        """Show `pattern` on the box now, and again after every reconnect."""
        if pattern not in P.LED_PATTERNS:
            raise UnknownLedPattern(f"unknown LED pattern {pattern!r}", hint="one of " + ", ".join(P.LED_PATTERNS))
        self._led = pattern
        if self._state == STATE_CONNECTED:
            self._send({"type": P.LED, "pattern": P.LED_PATTERNS.index(pattern)})

    def status(self) -> BridgeStatus:
        with self._lock:
            age = None
            if self._last_rx_ns is not None and self._state == STATE_CONNECTED:
                age = (monotonic_ns() - self._last_rx_ns) / 1e9
            return BridgeStatus(
                state=self._state,
                connected=self._state == STATE_CONNECTED,
                port=self.port,
                firmware=self._firmware,
                protocol_version=self._proto,
                boot_id=self._boot_id,
                clock_offset_ns=min(self._offsets) if self._offsets else None,
                triggers=self._triggers,
                cancels=self._cancels,
                resends=self._resends,
                corrupt_frames=self._corrupt_before + self._decoder.corrupt,
                box_rx_corrupt=self._box_rx_corrupt,
                reconnects=self._reconnects,
                last_error=self._error,
                heartbeat_age_s=age,
            )

    def wait_connected(self, timeout_s: float) -> BridgeStatus:
        """Block until the handshake succeeded; raises ProtocolVersionMismatch or ButtonBoxLost."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while self._state not in (STATE_CONNECTED, STATE_MISMATCH):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
        st = self.status()
        if st.state == STATE_MISMATCH:
            raise ProtocolVersionMismatch(st.last_error or "protocol version mismatch",
                                          hint="flash the firmware that matches this courtside version (firmware_bridge/firmware/README.md)")
        if not st.connected:
            raise ButtonBoxLost(f"button box not answering on {self.port}: {st.last_error or st.state}",
                                hint="check the USB cable and [trigger] port in the config")
        return st

    # ------------------------------------------------------------------ link
    def _reset_link(self) -> None:
        self._decoder = P.Decoder()
        self._offsets: deque[int] = deque(maxlen=OFFSET_WINDOW)
        self._last_box_ms: int | None = None
        self._last_rx_ns: int | None = None
        self._opened_ns = 0
        self._next_hello_ns = 0
        self._next_beat_ns = 0

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._ser is None and not self._open():
                self._stop.wait(self.retry_interval_s)
                continue
            ser = self._ser
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:  # TypeError: fd closed under pyserial
                self._lost(f"read failed: {exc}")
                continue
            now = monotonic_ns()
            if data:
                for msg in self._decoder.feed(data):
                    self._handle(msg, now)
            self._tick(now)

    def _open(self) -> bool:
        try:
            ser = serial.Serial(self.port, self.baud, bytesize=8, parity="N", stopbits=1, timeout=0.02,
                                write_timeout=0.5, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._note_error(f"cannot open {self.port}: {exc}")
            return False
        with self._lock:
            self._corrupt_before += self._decoder.corrupt
        self._reset_link()
        self._ser = ser
        self._opened_ns = monotonic_ns()
        log_event(log, "button_port_opened", port=self.port)
        return True

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _lost(self, why: str) -> None:
        was = self._state
        self._close()
        self._note_error(why)
        self._set_state(STATE_LOST)
        if was == STATE_CONNECTED:
            log_event(log, "button_box_lost", logging.WARNING, port=self.port, why=why)

    def _tick(self, now: int) -> None:
        state = self._state
        if state == STATE_CONNECTED:
            if now - (self._last_rx_ns or now) > self.heartbeat_timeout_ns:
                self._lost(f"no heartbeat for {self.heartbeat_timeout_ns / 1e9:.0f} s")
                return
            if now >= self._next_beat_ns:
                self._next_beat_ns = now + int(HOST_HEARTBEAT_S * 1e9)
                self._send({"type": P.HEARTBEAT, "t_ms": now // 1_000_000})
                if not os.path.exists(self.port):  # the by-id link went away with the device
                    self._lost(f"{self.port} vanished")
        elif now >= self._next_hello_ns:
            retry = MISMATCH_RETRY_S if state == STATE_MISMATCH else HELLO_RETRY_S
            self._next_hello_ns = now + int(retry * 1e9)
            if state != STATE_MISMATCH and now - self._opened_ns > self.heartbeat_timeout_ns:
                self._lost(f"no HELLO from {self.port} within {self.heartbeat_timeout_ns / 1e9:.0f} s")
                return
            self._send({"type": P.HELLO, "proto": P.PROTOCOL_VERSION, "boot_id": 0, "fw": "courtside host"})

    def _send(self, msg: dict) -> None:
        ser = self._ser
        if ser is None:
            return
        try:
            with self._write_lock:
                ser.write(P.encode(msg))
        except (serial.SerialException, OSError, TypeError) as exc:
            self._note_error(f"write failed: {exc}")  # the reader thread notices the loss

    # ------------------------------------------------------------------ messages
    def _handle(self, msg: dict, rx_ns: int) -> None:
        kind = msg["type"]
        if kind == P.HELLO:
            self._on_hello(msg)
            return
        if self._state != STATE_CONNECTED:
            return  # before the handshake: the box resends what matters
        self._last_rx_ns = rx_ns
        if kind == P.HEARTBEAT:
            box_ms = self._unwrap(msg["t_ms"])
            frame_len = len(P.encode(msg))
            with self._lock:
                self._offsets.append(rx_ns - _wire_ns(frame_len, self.baud) - box_ms * 1_000_000)
                self._box_rx_corrupt = msg["rx_corrupt"]
            if msg["led"] != P.LED_PATTERNS.index(self._led):  # our LED command was lost on the line
                self._send({"type": P.LED, "pattern": P.LED_PATTERNS.index(self._led)})
        elif kind == P.TRIGGER:
            self._on_trigger(msg, rx_ns)
        elif kind == P.ERROR:
            log_event(log, "button_box_error", logging.WARNING, code=msg["code"])

    def _on_hello(self, msg: dict) -> None:
        if msg["proto"] != P.PROTOCOL_VERSION:
            text = (f"button box on {self.port} speaks protocol v{msg['proto']} ({msg['fw']}), "
                    f"this host speaks v{P.PROTOCOL_VERSION}")
            if self._state != STATE_MISMATCH:
                log_event(log, "button_protocol_mismatch", logging.ERROR, port=self.port,
                          box_proto=msg["proto"], host_proto=P.PROTOCOL_VERSION, firmware=msg["fw"])
            with self._lock:
                self._firmware, self._proto = msg["fw"], msg["proto"]
            self._note_error(text)
            self._set_state(STATE_MISMATCH)
            return
        rebooted = msg["boot_id"] != self._boot_id
        with self._lock:
            self._firmware, self._proto, self._boot_id = msg["fw"], msg["proto"], msg["boot_id"]
            self._last_rx_ns = monotonic_ns()
            if rebooted:
                self._seen: deque[int] = deque(maxlen=SEEN_SEQS)
                self._seen_set: set[int] = set()
                self._offsets.clear()
                self._last_box_ms = None
        if self._state != STATE_CONNECTED:
            if self._ever_connected:
                with self._lock:
                    self._reconnects += 1
            self._ever_connected = True
            self._set_state(STATE_CONNECTED)
            log_event(log, "button_box_connected", port=self.port, firmware=msg["fw"], boot_id=f"{msg['boot_id']:08x}")
            self._next_beat_ns = 0
            self.set_led(self._led)

    def _on_trigger(self, msg: dict, rx_ns: int) -> None:
        seq = msg["seq"]
        self._send({"type": P.ACK, "seq": seq})  # every copy: the earlier ACK may have been lost
        if seq in self._seen_set:
            with self._lock:
                self._resends += 1
            return
        if len(self._seen) == self._seen.maxlen:
            self._seen_set.discard(self._seen[0])
        self._seen.append(seq)
        self._seen_set.add(seq)
        box_ms = self._unwrap(msg["t_ms"])
        arrival = rx_ns - _wire_ns(len(P.encode(msg)), self.baud)
        with self._lock:
            offset = min(self._offsets) if self._offsets else None
        # A press cannot be later than its bytes' departure; clamp in case the offset is stale.
        t_host = arrival if offset is None else min(arrival, box_ms * 1_000_000 + offset)
        long_press = bool(msg["flags"] & P.FLAG_LONG_PRESS)
        event = TriggerEvent(seq=seq, t_host_ns=t_host, t_box_ms=box_ms, long_press=long_press,
                             source="button", press_seq=msg["press_seq"] if long_press else None)
        with self._lock:
            if long_press:
                self._cancels += 1
            else:
                self._triggers += 1
        log_event(log, "button_cancel" if long_press else "button_trigger", seq=seq, t_box_ms=box_ms,
                  delay_ms=f"{(rx_ns - t_host) / 1e6:.1f}")
        callback = self.on_cancel if long_press else self.on_trigger
        if callback is None:
            return
        try:
            callback(event)
        except Exception:  # a broken callback must not kill the button
            log.exception("button_callback_failed")

    def _unwrap(self, t_ms: int) -> int:
        """The box sends its ms clock as u32: extend it across the 49-day wrap."""
        last = self._last_box_ms
        if last is None:
            value = t_ms
        else:
            delta = (t_ms - last) & 0xFFFFFFFF
            if delta >= 1 << 31:
                delta -= 1 << 32
            value = last + delta
        if last is None or value > last:
            self._last_box_ms = value
        return value

    # ------------------------------------------------------------------ state
    def _set_state(self, state: str) -> None:
        with self._changed:
            self._state = state
            self._changed.notify_all()

    def _note_error(self, text: str) -> None:
        with self._lock:
            self._error = text
