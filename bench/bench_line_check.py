"""The line check (appliance/analysis/line_check.py): what it reads on a camera as calibrated, and
on one knocked by a few hundredths of a degree, against the same check with the true camera (the
method's own bias, the baseline of the same run).

Begira scenes (720p, paper 001's set-up, a player in every other one), calibrated from court marks
with 0.5 px clicks as the accuracy bench does; 5 frames over 3.5 s around the bounce, rendered as
calibrated and after the mount tipped about the camera's x axis. Then the rally's two mock cameras
at 640x360, as the e2e rig and the demo calibrate them.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np

SEEDS = range(1000, 1008)
TILTS_DEG = (0.02, 0.05, 0.1)
LIMIT_MM = 5.0  # analysis.line_moved_mm's default


def _exact(cal, cam):
    """The calibration with the world's true camera in it: what the method alone reads."""
    out = copy.copy(cal)
    out.K, out.dist, out.rvec, out.tvec = cam.K.copy(), cam.dist.copy(), cam.rvec.copy(), cam.tvec.copy()
    return out


def main() -> int:
    from appliance.analysis.line_check import check_line
    from bench.accuracy import SEEN_S, calibrate_case
    from hw_mocks.presets import make_world
    from hw_mocks.render import render_frames
    from hw_mocks.scene import CourtWorld

    rows, exact, calibrated, ms = [], [], [], []
    knocked: dict[float, list[float]] = {d: [] for d in TILTS_DEG}  # what the knock added to the reading
    flagged: dict[float, list[bool]] = {d: [] for d in TILTS_DEG}  # ... and whether the reading passed the limit
    for seed in SEEDS:
        world = make_world("begira", seed, players=int(seed % 2), seen_s=SEEN_S)
        cal = calibrate_case(world, np.random.default_rng(seed))
        t0 = world.bounces()[0].t_ns
        ts = [t0 + i * 20_000_000 for i in range(-75, 100, 35)]
        frames = render_frames(world, ts)[0]
        t1 = time.perf_counter()
        lc = check_line(cal, frames, world.config.line_width_mm)
        ms.append((time.perf_counter() - t1) * 1e3)
        ex = check_line(_exact(cal, world.camera), frames, world.config.line_width_mm)
        exact.append(ex.offset_mm)
        calibrated.append(lc.offset_mm)
        row = f"  seed {seed}: true camera {ex.offset_mm:+5.2f}, as calibrated {lc.offset_mm:+5.2f} mm ({lc.edges} edges)"
        for deg in TILTS_DEG:
            for sign in (1, -1):
                w2 = CourtWorld(dataclasses.replace(world.config, camera=world.camera.tilted(sign * deg)))
                k = check_line(cal, render_frames(w2, ts)[0], world.config.line_width_mm)
                knocked[deg].append(k.offset_mm - lc.offset_mm)
                flagged[deg].append(abs(k.offset_mm) > LIMIT_MM)
                if sign == 1:
                    row += f", {deg:g}° {k.offset_mm:+6.1f}"
        rows.append(row)
    print("begira 720p (mm across the line, + towards OUT):")
    print("\n".join(rows))
    ex, ca = np.abs(exact), np.abs(calibrated)
    print(f"  the method alone (true camera): mean |offset| {ex.mean():.2f} mm, max {ex.max():.2f}")
    print(f"  as calibrated (the calibration's error at the line): mean |offset| {ca.mean():.2f} mm, max {ca.max():.2f}"
          f"  ({ca.mean() / max(ex.mean(), 1e-9):.1f}x the method's)")
    for deg, d in knocked.items():
        d = np.abs(d)
        print(f"  tilt ±{deg:g}°: moves the line by {d.mean():.1f} mm (min {d.min():.1f}); "
              f"said as moved (beyond {LIMIT_MM:g} mm) in {sum(flagged[deg])}/{len(d)}")
    print(f"  one check (5 frames, 720p): median {np.median(ms):.1f} ms")

    from appliance.config import parse_config
    from appliance.daemon.sim import sim_world, write_sim_calibration
    import tempfile

    print("rally 640x360, the mock cameras as calibrated for the rig and the demo:")
    with tempfile.TemporaryDirectory() as d:
        for view in ("a", "b"):
            out = []
            for knock in (0.0, 0.1):
                cfg = parse_config({"cameras": [{"name": view, "driver": "mock", "width": 640, "height": 360,
                                                 "sim": {"preset": "rally", "seed": 2, "viewpoint": view,
                                                         "knock_deg": knock}}]})
                cam = cfg.cameras[0]
                cal = write_sim_calibration(cam, f"{d}/{view}.json")
                world = sim_world(cam)
                lc = check_line(cal, render_frames(world, [int(5e9 + i * 0.7e9) for i in range(5)])[0],
                                world.config.line_width_mm)
                out.append(f"{'as calibrated' if not knock else f'tilted {knock:g}°'} {lc.offset_mm:+.1f} mm ({lc.edges} edges)")
            print(f"  camera {view}: " + ", ".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
