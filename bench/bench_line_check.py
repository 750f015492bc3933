"""The line check (appliance/analysis/line_check.py): what it reads on a camera as calibrated, and
on one knocked by a few hundredths of a degree, against the same check with the true camera (the
method's own bias, the baseline of the same run).

Begira scenes (720p, paper 001's set-up, a player in every other one), calibrated from court marks
with 0.5 px clicks as the accuracy bench does; 5 frames over 3.5 s around the bounce, rendered as
calibrated and after the mount tipped about the camera's x axis. Then the rally's two mock cameras
at 640x360, as the e2e rig and the demo calibrated them until 2026-12-24 (960x540 since).
"""

from __future__ import annotations

import copy
import dataclasses
import resource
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


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _idle_check() -> None:
    """The check between calls (pipeline.check_recorded_lines) on a 720p recording at the recorder's
    defaults: the window's keyframes only, against every frame of it decoded (the baseline: what
    the check decoded before) and the check on the same frames before encoding."""
    import tempfile

    from appliance.analysis.line_check import check_line
    from appliance.config import RecordingConfig
    from appliance.daemon.pipeline import IDLE_CHECK_WINDOW_S
    from appliance.recording.reader import iter_extract
    from appliance.recording.recorder import Recorder
    from appliance.recording.synthetic import SyntheticFrame, make_config
    from bench.accuracy import SEEN_S, calibrate_case
    from hw_mocks.presets import make_world
    from hw_mocks.render import render_frames

    fps, n = 50.0, 175  # 3.5 s recorded; the check looks at its last IDLE_CHECK_WINDOW_S
    cost: dict[bool, list[tuple[float, float, int]]] = {False: [], True: []}
    print(f"the check between calls on a 720p50 recording (recorder's defaults), its last {IDLE_CHECK_WINDOW_S:g} s:")
    for seed in SEEDS[:3]:
        world = make_world("begira", seed, players=int(seed % 2), seen_s=SEEN_S)
        cal = calibrate_case(world, np.random.default_rng(seed))
        t0 = world.bounces()[0].t_ns - 2_000_000_000
        ts = [t0 + int(i * 1e9 / fps) for i in range(n)]
        frames = render_frames(world, ts)[0]
        w, h = world.config.camera.width, world.config.camera.height
        with tempfile.TemporaryDirectory() as d:
            defaults = RecordingConfig()
            rec = Recorder("a", make_config(d, crf=defaults.crf, preset=defaults.preset, tune=defaults.tune,
                                            gop_s=defaults.gop_s, segment_s=60.0), w, h, fps)
            rec.start()
            for i, (t, f) in enumerate(zip(ts, frames)):
                while rec.stats().queue_depth >= rec.stats().queue_capacity - 4:
                    time.sleep(0.002)
                rec.submit(SyntheticFrame(f, i, t))
            rec.close()
            t_to = ts[-1]
            t_from = t_to - int(IDLE_CHECK_WINDOW_S * 1e9)
            row = f"  seed {seed}:"
            for keys in (False, True):
                c0, w0 = _cpu_s(), time.perf_counter()
                got = [x.gray for x in iter_extract(d, "a", t_from, t_to, keyframes_only=keys)]
                lc = check_line(cal, got, world.config.line_width_mm)
                cost[keys].append(((time.perf_counter() - w0) * 1e3, (_cpu_s() - c0) * 1e3, len(got)))
                row += f" {'keyframes' if keys else 'all frames'} {lc.offset_mm:+.2f} mm ({len(got)} decoded),"
            raw = check_line(cal, [f for t, f in zip(ts, frames) if t >= t_from], world.config.line_width_mm)
            print(row + f" before encoding {raw.offset_mm:+.2f} mm")
    for keys, name in ((False, "every frame decoded (baseline)"), (True, "keyframes only (the daemon)")):
        wall, cpu, k = (np.median([c[i] for c in cost[keys]]) for i in range(3))
        print(f"  {name}: {k:.0f} frames, {wall:.0f} ms wall, {cpu:.0f} ms CPU (median)")
    ratio = np.median([c[1] for c in cost[False]]) / max(np.median([c[1] for c in cost[True]]), 1e-9)
    print(f"  ratio of CPU, baseline / keyframes: {ratio:.1f}")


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

    _idle_check()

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
