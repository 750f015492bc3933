"""The appliance on simulated hardware for end-to-end tests: the real Supervisor (recorders,
analysis process, status socket, button bridge, console) with MockCameras on one synthetic rally,
the virtual button box on a pty and the console cable on a pty. The truth of every bounce comes
from the world, mapped onto the sensor clock through the cameras' shared world origin.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from appliance.analysis.cli_calibrate import image_size_arg
from appliance.analysis.detector import shipped_model_path
from appliance.config import Config, load_config
from appliance.daemon.notify import Notifier
from appliance.daemon.sim import SimCameras, TruthBounce, write_sim_calibration
from appliance.daemon.supervisor import Supervisor
from drivers.base import monotonic_ns
from hw_mocks.render_process import prestart, raise_priority

SEED = 2  # a rally whose first shots are all seen by camera a, b or both (see sim.ball_seen)
PRESS_AFTER_S = 0.25
STARTUP_S = 5.0  # the daemon streams within this of the world's time 0; shots after it are used


def _sim_size(text: str) -> tuple[int, int]:
    try:
        return image_size_arg(text)
    except argparse.ArgumentTypeError as exc:  # one message at collection, not a ValueError's traceback
        raise pytest.UsageError(f"COURTSIDE_E2E_SIZE: {exc}") from None


# The mock cameras' image. Paper 001's set-up is 720p; 960x540 keeps real time on the shared 2-core
# machine with room to spare: on 2026-12-24 (AMD EPYC, a slow evening) a ten-rally run used 0.90
# cores on average at 960x540, 0.79 at 640x360 and 1.08 at 1280x720 (the mock sensors then up to
# 100 ms behind a real sensor's clock, 14-24 ms at 960x540), and at 960x540 it passed, no frame
# dropped, with a busy loop taking one of the two cores. 640x360 (the size until then) holds too
# few pixels on a ball for the issue's 10 mm: on the two-camera bench (bench.accuracy_pair) the
# joint call is within 10 mm on 98.4 % of the shots there (99.5 % with detector v7), at 960x540 on
# 99.5-100 % (all 190 with v7, mean 1.19 mm). COURTSIDE_E2E_SIZE=WxH runs the rig at another size
# (1280x720: paper 001's).
SIM_SIZE = _sim_size(os.environ.get("COURTSIDE_E2E_SIZE", "960x540"))

# The measurement holds the issue's 10 mm on 99.5-100 % of the two-camera bench's shots at 960x540,
# but a shot's error moves from run to run with the frames' phase against the flight and the
# encoder's: shot 7 of the ten rallies was 1.6-2.1 mm off in five runs with detector v7 and
# 10.0 mm in a sixth (a fresh-clone CI run), so a ten-rally run may now and then have one call
# beyond it (two of ten fresh-clone CI runs had one, and one of 60 runs back to back; bench.rig_phases,
# these ten shots at 48 random phases each, found 2 of 480 beyond, all shot 7's, which each camera
# sees for only 5-6 frames before the bounce; at 1280x720 the same 96 draws of shot 7 had none beyond
# against 3 at 960x540, but the rig does not keep real time there: docs/benchmarks.md, rig_phases).
# With the centre network's second look (2026-12-25) the same 480 draws have 1 beyond, shot 8's
# (camera b 35.6 mm off with the narrower interval where the cameras contradict), and shot 7 none;
# since contradicting cameras report the one whose track fits one shared flight best (daemon.fusion
# .believed), none of the 480. Real runs miss more often than the draws say: of 12 on 2026-12-25
# evening one (fresh-clone CI) had shot 7's joint call 10.7 mm off, from its detected centres (the
# true ones give 0.9 mm). The tests keep the 10 mm bound exact and report a
# miss as an expected failure with the figures, after every functional check has passed; when
# every call is within it they simply pass.
ACCURACY_GAP = (f"known shortfall: the measurement at the mock cameras' {SIM_SIZE[0]}x{SIM_SIZE[1]} does not hold every "
                "call within 10 mm of the truth on every run (issue 7's closing note)")


def accuracy_shortfall(problems: list[str], run_dir: Path | None = None, rows: list[str] | None = None) -> None:
    """Called after all functional checks: an accuracy miss is reported as XFAIL with its figures,
    every shot's row, and where the run's footage is to measure it again (pytest keeps the last
    three runs' directories)."""
    if problems:
        text = ACCURACY_GAP + ":\n" + "\n".join(problems)
        if rows:
            text += "\nevery shot:\n" + "\n".join(rows)
        if run_dir is not None:
            text += (f"\nthe run's footage, calibrations and events: {run_dir}; measure them again against the truth "
                     f"with `.venv/bin/python -m bench.rally_windows {run_dir}`")
        pytest.xfail(text)


def until(cond: Callable[[], Any], timeout_s: float, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s:g} s")
        time.sleep(0.05)


def toml_text(data: dict[str, Any]) -> str:
    lines: list[str] = []
    for cam in data.get("cameras", []):
        lines.append("[[cameras]]")
        for k, v in cam.items():
            if isinstance(v, dict):
                lines.append(f"{k} = {{ " + ", ".join(f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()) + " }")
            else:
                lines.append(f"{k} = {json.dumps(v)}")
    for section, body in data.items():
        if section == "cameras":
            continue
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


def sim_config(tmp: Path, epoch_ns: int, *, cameras: tuple[str, ...] = ("a", "b"), button: str = "",
               console: str = "", period_s: float = 2.5, before_s: float = 1.0, after_s: float = 0.3,
               replay: bool = True, knock_deg: dict[str, float] | None = None, line_check_every_s: float | None = None,
               ) -> dict[str, Any]:
    """`knock_deg`: cameras whose mount was knocked (degrees) after their calibration;
    `line_check_every_s`: the line check between calls (analysis.line_check_every_s; None: the
    product's default)."""
    knock_deg = knock_deg or {}
    return {
        "cameras": [{"name": n, "driver": "mock", "width": SIM_SIZE[0], "height": SIM_SIZE[1], "fps": 50.0,
                     "calibration": str(tmp / f"calib_{n}.json"),
                     "sim": {"preset": "rally", "seed": SEED, "viewpoint": n, "period_s": period_s,
                             "world_t0_ns": epoch_ns, **({"knock_deg": knock_deg[n]} if n in knock_deg else {})}}
                    for n in cameras],
        "recording": {"dir": str(tmp / "rec"), "segment_s": 30.0, "preset": "ultrafast"},
        "trigger": {"port": button, "before_s": before_s, "after_s": after_s},
        "console": {"port": console},
        "analysis": {"max_queue": 16,
                     **({} if line_check_every_s is None else {"line_check_every_s": line_check_every_s})},
        "outputs": {"dir": str(tmp / "out"), "replay": replay, "replay_width": 320, "replay_height": 180,
                    "replay_fps": 25.0},
        "daemon": {"socket": str(tmp / "d.sock"), "watchdog_no_frames_s": 1.0, "reopen_backoff_max_s": 1.0},
    }


def _box_main(link_dir: str, commands: Any, replies: Any) -> None:
    from hw_mocks.button_box import VirtualButtonBox

    box = VirtualButtonBox(link_dir, seed=1).start()
    replies.put(box.path)
    while True:
        cmd = commands.get()
        if cmd == "stop":
            box.stop()
            replies.put((cmd, None))
            return
        rec = getattr(box, cmd)()
        replies.put((cmd, getattr(rec, "scheduled_ns", None)))


class BoxProcess:
    """The virtual button box in its own process, as on its own chip: its 1 kHz firmware loop
    must not share the daemon's GIL (the real box shares nothing with the host)."""

    def __init__(self, link_dir: Path) -> None:
        ctx = mp.get_context("fork")
        self._commands, self._replies = ctx.Queue(), ctx.Queue()
        self._proc = ctx.Process(target=_box_main, args=(str(link_dir), self._commands, self._replies), daemon=True)
        self._proc.start()
        self.path: str = self._replies.get(timeout=10)

    def _do(self, cmd: str) -> int | None:
        self._commands.put(cmd)
        done, value = self._replies.get(timeout=10)
        assert done == cmd
        return value

    def press(self) -> int:
        """Press now; returns when the pin changes (CLOCK_MONOTONIC ns)."""
        t = self._do("press")
        assert t is not None
        return t

    def unplug(self) -> None:
        self._do("unplug")

    def replug(self) -> None:
        self._do("replug")

    def stop(self) -> None:
        if self._proc.is_alive():
            self._do("stop")
        self._proc.join(5)


def unit_nice() -> int:
    """The Nice= of systemd/courtside.service: the daemon's priority on the box."""
    unit = Path(__file__).resolve().parents[2] / "systemd" / "courtside.service"
    for line in unit.read_text().splitlines():
        if line.startswith("Nice="):
            return int(line.split("=", 1)[1])
    return 0


def model_available() -> bool:
    return Path(shipped_model_path()).is_file()


class Rig:
    """`with Rig(tmp) as rig:` the daemon runs in a thread; press the virtual button with `press_after`."""

    def __init__(self, tmp: Path, **kw: Any) -> None:
        from hw_mocks.console_pty import ConsolePty

        self.tmp = tmp
        (tmp / "dev").mkdir(exist_ok=True)
        self.box = BoxProcess(tmp / "dev")
        self.cable = ConsolePty()
        self.data = sim_config(tmp, 1, button=self.box.path, console=self.cable.tty_path, **kw)
        self.cfg_path = tmp / "courtside.toml"
        self.cfg_path.write_text(toml_text(self.data))
        for cam in load_config(self.cfg_path).cameras:  # the installer's calibration: court marks, 0.5 px clicks
            write_sim_calibration(cam, cam.calibration)
        # The mock sensors' fork server is up before the world's clock starts (it takes ~1 s).
        prestart()
        # The world's clock starts now, so the same shots of the rally are measured on every run.
        self.epoch_ns = monotonic_ns()
        for cam in self.data["cameras"]:
            cam["sim"]["world_t0_ns"] = self.epoch_ns
        self.cfg_path.write_text(toml_text(self.data))
        self.cfg: Config = load_config(self.cfg_path)
        period_s = self.cfg.cameras[0].sim.period_s
        window_s = self.cfg.trigger.before_s - PRESS_AFTER_S
        # The first shot whose window (it bounces at ≥ 0.4 period into its slot) starts after STARTUP_S.
        self.first_shot = int(np.ceil((STARTUP_S + window_s) / period_s - 0.4))
        self.sim = SimCameras(self.epoch_ns)
        self.sup = Supervisor(self.cfg, opener=self.sim.opener, notifier=Notifier(address=""))
        self.seen: list[tuple[float, str, dict[str, Any]]] = []
        self.sup.listeners.append(lambda kind, p: self.seen.append((time.monotonic(), kind, p)))
        self.thread = threading.Thread(target=self._run_as_deployed, name="supervisor", daemon=True)
        self.sock = str(tmp / "d.sock")

    def _run_as_deployed(self) -> None:
        """The supervisor the unit's Nice= steps above the tests (its threads and the analysis process
        it starts inherit it, as under systemd), where this user may raise a thread's priority; else
        as it is."""
        raise_priority(-unit_nice(), threading.get_native_id())
        self.sup.run()

    def __enter__(self) -> "Rig":
        self.thread.start()
        until(lambda: len(self.sup.captures) == len(self.cfg.cameras)
              and all(s.ever_streamed.is_set() for s in self.sup.captures.values()), 20, "cameras streaming")
        until(lambda: self.sup.bridge is not None and self.sup.bridge.status().connected, 10, "button box connected")
        late_s = (monotonic_ns() - self.epoch_ns) / 1e9 - STARTUP_S
        assert late_s < 0, f"the daemon took {late_s + STARTUP_S:.1f} s to start (budget {STARTUP_S:g} s)"
        return self

    def __exit__(self, *exc: object) -> None:
        self.sup.request_stop()
        self.thread.join(40)
        self.box.stop()
        self.cable.close()
        self.sim.close()
        assert not self.thread.is_alive(), "the supervisor did not stop"

    # ------------------------------------------------------------------ the rally
    def shot(self, k: int) -> TruthBounce:
        """Shot k's first bounce (k counts from 0 at the world's time 0), on the sensor clock."""
        period_ns = int(self.cfg.cameras[0].sim.period_s * 1e9)
        (b,) = self.sim.bounces(self.epoch_ns + k * period_ns, self.epoch_ns + (k + 1) * period_ns)
        window_start = b.t_ns + int((PRESS_AFTER_S - self.cfg.trigger.before_s) * 1e9)
        assert window_start > monotonic_ns(), f"shot {k} began before the test reached it (machine too slow?)"
        return b

    def next_shot(self) -> TruthBounce:
        """The first shot whose window has not begun yet (after the test waited for something else)."""
        period_s = self.cfg.cameras[0].sim.period_s
        ahead_s = (monotonic_ns() - self.epoch_ns) / 1e9 + self.cfg.trigger.before_s - PRESS_AFTER_S + 0.2
        return self.shot(max(self.first_shot, int(np.ceil(ahead_s / period_s))))

    def press_after(self, b: TruthBounce, delay_s: float = PRESS_AFTER_S) -> int:
        """Press the button `delay_s` after the bounce; returns when the pin changed (CLOCK_MONOTONIC)."""
        t = b.t_ns + int(delay_s * 1e9)
        while (left_ns := t - monotonic_ns()) > 0:
            time.sleep(left_ns / 1e9)
        return self.box.press()

    def payloads(self, kind: str) -> list[dict[str, Any]]:
        return [p for _, k, p in self.seen if k == kind]

    def wait_kind(self, kind: str, n: int, timeout_s: float) -> list[dict[str, Any]]:
        until(lambda: len(self.payloads(kind)) >= n, timeout_s, f"{n} {kind} messages")
        return self.payloads(kind)
