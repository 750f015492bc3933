"""`courtside button`: talk to the button box alone — handshake, status, LED, watch presses.

With `--sim` it runs against the virtual button box (hw_mocks) instead of a real one.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from contextlib import ExitStack

from firmware_bridge import protocol as P
from firmware_bridge.bridge import ButtonBridge, TriggerEvent


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", help="serial port (default: [trigger] port of the config)")
    parser.add_argument("--led", choices=P.LED_PATTERNS, help="show this LED pattern")
    parser.add_argument("--watch", type=float, default=0.0, metavar="S",
                        help="print presses for S seconds (0: just the status; -1: until Ctrl-C)")
    parser.add_argument("--sim", action="store_true", help="use the virtual button box (simulation)")
    parser.add_argument("--press", type=int, default=0, metavar="N", help="with --sim: press the button N times")


def _port(args: argparse.Namespace) -> str:
    if args.port:
        return args.port
    from appliance.config import load_config

    return load_config(args.config).trigger.port


def run(args: argparse.Namespace) -> int:
    def show(ev: TriggerEvent) -> None:
        kind = f"CANCEL (long press, cancels #{ev.press_seq})" if ev.long_press else "TRIGGER"
        print(f"{kind} seq={ev.seq} t_box_ms={ev.t_box_ms} t_host_ns={ev.t_host_ns}", flush=True)

    with ExitStack() as stack:
        box = None
        if args.sim:
            from hw_mocks.button_box import VirtualButtonBox

            box = stack.enter_context(VirtualButtonBox(stack.enter_context(tempfile.TemporaryDirectory())))
            port = box.path
        else:
            port = _port(args)
        bridge = ButtonBridge(port, show, show)
        bridge.start()
        stack.callback(bridge.stop)
        st = bridge.wait_connected(3.0)
        print(f"button box on {st.port}: {st.firmware}, protocol v{st.protocol_version}, boot {st.boot_id:08x}")
        if args.led:
            bridge.set_led(args.led)
            print(f"LED: {args.led}")
        if box is not None:
            for _ in range(args.press):
                box.press(hold_ms=80)
        watch = args.watch if args.watch >= 0 else float("inf")
        if box is not None and args.press and watch == 0:
            watch = 1.0 + args.press * 0.15
        t_end = time.monotonic() + watch
        try:
            while time.monotonic() < t_end:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        st = bridge.status()
        print(f"state: {st.state}; triggers {st.triggers}, cancels {st.cancels}, resends {st.resends}, "
              f"corrupt frames {st.corrupt_frames} (box saw {st.box_rx_corrupt}), reconnects {st.reconnects}")
        if st.clock_offset_ns is not None:
            print(f"clock offset host-box: {st.clock_offset_ns / 1e6:.3f} ms")
    return 0
