"""RP2040 entry point (MicroPython): wires the real pins, USB serial and clock into app.ButtonBox.

Copy main.py, app.py and ../protocol.py to the board (see README.md). Not imported on the host.
"""

import sys
import time

import machine
import micropython
import select

import app

BUTTON_PIN = 15  # GP15 — switch to GND, internal pull-up
LED_PINS = (16, 17, 18)  # GP16 red, GP17 green, GP18 blue (common-cathode RGB LED via 220 Ω)
BUZZER_PIN = 19  # GP19 — active buzzer via NPN transistor; optional
HW_UART = None  # e.g. (0, 0, 1): UART0 on GP0 TX / GP1 RX instead of USB serial


class UsbSerial:
    """Non-blocking byte I/O on the USB CDC port (the REPL's stdin/stdout)."""

    def __init__(self):
        # Frames may contain 0x03: without this the REPL would take it as Ctrl-C and stop us.
        micropython.kbd_intr(-1)
        self._poll = select.poll()
        self._poll.register(sys.stdin, select.POLLIN)
        self._in = sys.stdin.buffer
        self._out = sys.stdout.buffer

    def read(self):
        data = bytearray()
        while len(data) < 64 and self._poll.poll(0):
            data.extend(self._in.read(1))
        return bytes(data) if data else None

    def write(self, data):
        self._out.write(data)


class HwUart:
    def __init__(self, index, tx, rx):
        self._uart = machine.UART(index, baudrate=115200, bits=8, parity=None, stop=1,
                                  tx=machine.Pin(tx), rx=machine.Pin(rx), timeout=0)

    def read(self):
        return self._uart.read() if self._uart.any() else None

    def write(self, data):
        self._uart.write(data)


def boot_id():
    try:
        import os
        raw = os.urandom(4)
    except (ImportError, AttributeError):
        raw = machine.unique_id()[-4:]
    return int.from_bytes(raw, "big")


def main():
    button = machine.Pin(BUTTON_PIN, machine.Pin.IN, machine.Pin.PULL_UP)
    leds = tuple(machine.Pin(n, machine.Pin.OUT, value=0) for n in LED_PINS)
    buzzer = machine.Pin(BUZZER_PIN, machine.Pin.OUT, value=0) if BUZZER_PIN is not None else None
    uart = HwUart(*HW_UART) if HW_UART else UsbSerial()
    box = app.ButtonBox(button, uart, time.ticks_ms, time.ticks_diff, leds=leds, buzzer=buzzer,
                        boot_id=boot_id())
    wdt = machine.WDT(timeout=2000)  # a hung loop reboots the box; the host handshakes again
    while True:
        box.step()
        wdt.feed()
        time.sleep_ms(1)


if machine.Pin(BUTTON_PIN, machine.Pin.IN, machine.Pin.PULL_UP).value() == 0:
    print("button held at boot: staying in the REPL for maintenance")
else:
    main()
