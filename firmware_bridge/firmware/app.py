"""Button box firmware logic, written against an injected hardware layer.

The same code runs on the RP2040 under MicroPython (main.py wires real pins, USB serial and
time.ticks_ms) and under CPython in tests (hw_mocks/button_box.py wires simulated pins, a pty
and a simulated clock). MicroPython-compatible: no dataclasses, no typing, builtin annotations only.

Hardware layer:
  button.value()  -> 0 while pressed (pull-up to 3V3, switch to GND), 1 released
  leds            (red, green, blue) objects with .value(0|1); any may be None
  buzzer          object with .value(0|1) or None
  uart.read()     -> bytes or None, never blocks;  uart.write(bytes)
  ticks_ms()      -> int ms clock;  ticks_diff(a, b) -> a - b honouring wrap (time.ticks_diff)
"""

try:
    from firmware_bridge import protocol as P
except ImportError:  # on the board protocol.py sits beside this file
    import protocol as P

FW_VERSION = "courtside-box 1.0.0"

DEBOUNCE_MS = 20  # a state must be stable this long before the next change counts
CONFIRM_MS = 3  # pressed this long (in all) within DEBOUNCE_MS of the first edge, or it was a glitch
LONG_PRESS_MS = 1500  # held this long = "cancel last"
HEARTBEAT_MS = 1000
RESEND_MS = 100  # unacknowledged TRIGGER resent (same seq) this often while the host talks
RESEND_IDLE_MS = 1000  # ... and this often while the host is silent
HOST_SILENT_MS = 3000  # no frame from the host this long: show "no host"
MAX_PENDING = 32  # unacknowledged triggers kept (≈ 20 bytes each); the oldest is dropped beyond this
FLASH_MS = 80  # white flash acknowledging a press locally, before the host answers
CHIRP_MS = 30
CANCEL_BEEP_MS = 250

# pattern -> (red, green, blue, on_ms, period_ms); period 0 = steady
LED_TABLE = {
    "idle": (0, 0, 1, 100, 2000),  # short blue blink: alive, nothing to do
    "armed": (0, 1, 0, 0, 0),  # steady green
    "measuring": (1, 1, 0, 250, 500),  # yellow blinking
    "in": (0, 1, 0, 100, 200),  # fast green blinking
    "out": (1, 0, 0, 0, 0),  # steady red
    "too_close": (1, 0, 1, 0, 0),  # steady magenta
    "fault": (1, 0, 0, 500, 1000),  # slow red blinking
}
NO_HOST = (1, 0, 0, 100, 1000)  # short red blink: the appliance is not talking to us


def _plain_diff(a, b):
    return a - b


class ButtonBox:
    def __init__(self, button, uart, ticks_ms, ticks_diff=None, leds=(None, None, None), buzzer=None,
                 boot_id: int = 0, fw: str = FW_VERSION, version: int = P.PROTOCOL_VERSION):
        self.button = button
        self.uart = uart
        self.ticks_ms = ticks_ms
        self.ticks_diff = ticks_diff or _plain_diff
        self.leds = leds
        self.buzzer = buzzer
        self.boot_id = boot_id
        self.fw = fw
        self.version = version  # only tests speak another version, to see the host refuse it
        self.decoder = P.Decoder(version)
        self._last_tick = ticks_ms()
        self.now_ms = 0  # monotonic ms since boot, immune to ticks wrap-around
        # debouncer
        self.pressed = False
        self._raw = button.value() == 0
        self._raw_since = 0
        self.press_start_ms = 0
        self._long_sent = False
        self._candidate_ms = None  # first edge of a press not yet confirmed
        self._held_ms = 0  # time pressed since that edge
        self._last_poll_ms = 0
        self.glitches = 0  # first edges that were never held: interference on the cable, not a press
        # protocol state
        self.seq = 0
        self.pending = []  # [seq, frame bytes, last sent ms]
        self._next_heartbeat = 0
        self._host_seen_ms = None
        self.led_pattern = "idle"
        self._flash_until = -1
        self._buzz_until = -1
        self._booted = False
        self.presses = 0
        self.long_presses = 0

    # ------------------------------------------------------------------ main loop
    def step(self) -> None:
        """One pass of the main loop; call it every millisecond or so."""
        t = self.ticks_ms()
        self.now_ms += self.ticks_diff(t, self._last_tick)
        self._last_tick = t
        now = self.now_ms
        if not self._booted:
            self._booted = True
            self._send({"type": P.HELLO, "proto": self.version, "boot_id": self.boot_id, "fw": self.fw})
        self._poll_button(now)
        self._poll_uart(now)
        self._resend(now)
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_MS
            self._send({"type": P.HEARTBEAT, "t_ms": now, "rx_corrupt": self.decoder.corrupt,
                        "pending": len(self.pending), "led": P.LED_PATTERNS.index(self.led_pattern)})
        self._render(now)

    # ------------------------------------------------------------------ button
    def _poll_button(self, now):
        raw = self.button.value() == 0
        if raw != self._raw:
            stable_before = now - self._raw_since >= DEBOUNCE_MS
            self._raw = raw
            self._raw_since = now
            # A first edge after a stable release starts a candidate press, dated at that edge (the
            # true press time); chatter after it is absorbed below.
            if raw and not self.pressed and self._candidate_ms is None and stable_before:
                self._candidate_ms = now
                self._held_ms = 0
        if self._candidate_ms is not None:
            # Confirmed once the pin has been pressed CONFIRM_MS in all (contact chatter included):
            # a spike induced on a long button cable is one sample and never counts.
            if raw:
                self._held_ms += max(1, now - self._last_poll_ms)
            if self._held_ms >= CONFIRM_MS:
                self.pressed = True
                self.press_start_ms = self._candidate_ms
                self._candidate_ms = None
                self._long_sent = False
                self._on_press(now)
            elif now - self._candidate_ms >= DEBOUNCE_MS:
                self._candidate_ms = None
                self.glitches += 1
        elif self.pressed and not raw and now - self._raw_since >= DEBOUNCE_MS:
            self.pressed = False  # released and stable: the next edge is a new press
        self._last_poll_ms = now
        if self.pressed and raw and not self._long_sent and now - self.press_start_ms >= LONG_PRESS_MS:
            self._long_sent = True
            self._on_long_press()

    def _on_press(self, now):
        self.presses += 1
        self._queue_trigger(self.press_start_ms, 0, 0)
        self._flash_until = now + FLASH_MS
        self._buzz_until = now + CHIRP_MS

    def _on_long_press(self):
        self.long_presses += 1
        self._queue_trigger(self.press_start_ms, P.FLAG_LONG_PRESS, self.seq)
        self._buzz_until = self.now_ms + CANCEL_BEEP_MS

    def _queue_trigger(self, t_ms, flags, press_seq):
        self.seq += 1
        frame = P.encode({"type": P.TRIGGER, "seq": self.seq, "t_ms": t_ms, "flags": flags,
                          "press_seq": press_seq}, self.version)
        if len(self.pending) >= MAX_PENDING:
            self.pending.pop(0)
            self._send({"type": P.ERROR, "code": P.E_QUEUE_FULL})
        self.pending.append([self.seq, frame, self.now_ms])
        self.uart.write(frame)

    def _resend(self, now):
        silent = self._host_seen_ms is None or now - self._host_seen_ms > HOST_SILENT_MS
        interval = RESEND_IDLE_MS if silent else RESEND_MS
        for item in self.pending:
            if now - item[2] >= interval:
                item[2] = now
                self.uart.write(item[1])

    # ------------------------------------------------------------------ host
    def _poll_uart(self, now):
        data = self.uart.read()
        if not data:
            return
        for msg in self.decoder.feed(data):
            self._host_seen_ms = now
            self._handle(msg)

    def _handle(self, msg):
        kind = msg["type"]
        if kind == P.ACK:
            seq = msg["seq"]
            self.pending = [item for item in self.pending if item[0] != seq]
        elif kind == P.LED:
            index = msg["pattern"]
            if index < len(P.LED_PATTERNS):
                self.led_pattern = P.LED_PATTERNS[index]
            else:
                self._send({"type": P.ERROR, "code": P.E_UNKNOWN_LED})
        elif kind == P.HELLO:
            self._send({"type": P.HELLO, "proto": self.version, "boot_id": self.boot_id, "fw": self.fw})
            if msg["proto"] != self.version:
                self._send({"type": P.ERROR, "code": P.E_BAD_VERSION})
        # HEARTBEAT from the host only proves it is alive (noted above); ERROR needs no action.

    def _send(self, msg):
        self.uart.write(P.encode(msg, self.version))

    # ------------------------------------------------------------------ outputs
    def led_state(self, now=None):
        """(red, green, blue) the LEDs show at `now` (default: the current time)."""
        now = self.now_ms if now is None else now
        if now < self._flash_until:
            return (1, 1, 1)
        if self._host_seen_ms is None or now - self._host_seen_ms > HOST_SILENT_MS:
            spec = NO_HOST
        else:
            spec = LED_TABLE[self.led_pattern]
        red, green, blue, on_ms, period = spec
        if period and (now % period) >= on_ms:
            return (0, 0, 0)
        return (red, green, blue)

    def _render(self, now):
        state = self.led_state(now)
        for pin, value in zip(self.leds, state):
            if pin is not None:
                pin.value(value)
        if self.buzzer is not None:
            self.buzzer.value(1 if now < self._buzz_until else 0)
