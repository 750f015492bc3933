"""The end-to-end rig's ten shots, each seen at many random phases of the cameras' frame clocks.

    python -m bench.rig_phases [--phases 24] [--workers 2] [--shots 1-10] [--size 960x540]

The ten-rally test (tests/e2e/test_daemon.py) presses the button on the same ten shots of one rally
on every run, and asks that every call lie within 10 mm of the truth. What moves from run to run is
when the mock cameras' frames fall against each flight (each camera starts its clock on its own).
One run is one draw, so a pass or an XFAIL says little about how often the bound holds. This bench
draws many: for every shot and phase, each camera's window (the rig's: 1.0 s before the press, 0.3
s after it, the press 0.25 s after the bounce, or --press-after-s) is rendered at 960x540 (or --size),
H.264-encoded at the recorder's defaults with the keyframe at a random place before the window
(as in a continuous recording), measured as the daemon measures it (detector, tracker, track refinement, ballistic
fit) with the rig's own calibrations (appliance.daemon.sim.write_sim_calibration, the same clicks
on every run), and the two cameras are called as the daemon calls them (the joint fit, or the
average where it refuses). It prints each shot's errors and, from each shot's rate of calls beyond
10 mm, the chance that a ten-rally run has every call within it.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# The rig's set-up (tests/e2e/rig.py and test_daemon.py; the bench does not import the tests).
SEED, WIDTH, HEIGHT, PERIOD_S = 2, 960, 540, 2.5
BEFORE_S, AFTER_S, PRESS_AFTER_S = 1.0, 0.3, 0.25
FIRST_SHOT, RALLIES = 2, 10  # Rig.first_shot with STARTUP_S = 5 s; the test's ten presses
LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH = 50.0, 12.0, "in"
TOLERANCE_MM = 10.0
GOP_FRAMES = 25  # the recorder's keyframe interval at 50 fps (gop_s 0.5)


@dataclass
class Draw:
    shot: int  # the test's numbering: 1..10
    phase: int
    truth_mm: float
    x_mm: float
    errors: dict[str, float | None] = field(default_factory=dict)  # a, b, call -> measured - truth


def _camera(name: str, size: tuple[int, int] = (WIDTH, HEIGHT)):  # -> CameraConfig
    from appliance.config import CameraConfig, SimConfig

    return CameraConfig(name=name, driver="mock", width=size[0], height=size[1], fps=50.0,
                        sim=SimConfig(preset="rally", seed=SEED, viewpoint=name, period_s=PERIOD_S))


def calibrations(out_dir: Path, size: tuple[int, int] = (WIDTH, HEIGHT)) -> dict[str, Path]:
    """The rig's calibrations (deterministic: the same clicks on every run), written once."""
    from appliance.daemon.sim import write_sim_calibration

    paths = {}
    for n in "ab":
        paths[n] = out_dir / f"calib_{n}.json"
        write_sim_calibration(_camera(n, size), paths[n])
    return paths


def run_draw(job: tuple[int, int, dict[str, str], float, tuple[int, int]]) -> Draw:
    shot, phase, cal_paths, press_after_s, size = job
    from appliance.analysis.calibration import load_calibration
    from appliance.analysis.detector import BallDetector
    from appliance.analysis.joint import SYNC_S
    from appliance.analysis.measure import CourtGeometry
    from appliance.daemon.fusion import call_cameras
    from appliance.daemon.sim import sim_world, truth_bounces
    from bench.accuracy_pair import measure_camera

    k = FIRST_SHOT + shot - 1
    worlds = {n: sim_world(_camera(n, size)) for n in "ab"}
    (truth,) = truth_bounces(worlds, 0, int(k * PERIOD_S * 1e9), int((k + 1) * PERIOD_S * 1e9))  # as Rig.shot
    cfg = worlds["a"].config
    court = CourtGeometry(line_width_mm=LINE_WIDTH_MM, ball_diameter_mm=cfg.ball.diameter_mm,
                          contact_radius_mm=CONTACT_RADIUS_MM, line_touch=LINE_TOUCH)
    period_ns = int(round(1e9 / cfg.fps))
    rng = np.random.default_rng([SEED, shot, phase, 0x716])
    detector = BallDetector()
    out = Draw(shot, phase, truth.distance_to_line_mm, truth.x_mm)
    cams = []
    n_frames = int(round((BEFORE_S + AFTER_S) * cfg.fps))
    for n, world in worlds.items():
        cal = load_calibration(cal_paths[n])
        t0 = truth.t_ns - int((BEFORE_S - press_after_s) * 1e9) + int(rng.integers(0, period_ns))
        pre = int(rng.integers(0, GOP_FRAMES))  # frames of the keyframe's group before the window
        t_ns = [t0 + (i - pre) * period_ns for i in range(pre + n_frames)]
        cam = measure_camera(n, world, cal, court, t_ns, truth.t_ns, detector, lead_frames=pre)
        out.errors[n] = None if cam is None else cam.measurement.bounce.distance_to_line_mm - truth.distance_to_line_mm
        if cam is not None:
            cams.append(cam)
    out.errors["call"] = None
    if cams:
        called, _, _ = call_cameras(cams, LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH, cfg.ball.radius_mm, SYNC_S)
        out.errors["call"] = called.distance_to_line_mm - truth.distance_to_line_mm
    return out


def report(draws: list[Draw]) -> str:
    lines = [f"{'shot':>4} {'truth mm':>8} {'x mm':>6}  {'way':4} {'n':>3} {'mean':>6} {'P95':>6} {'max':>6} {'>10mm':>5}"]
    p_all = 1.0
    beyond_total, n_total = 0, 0
    for shot in sorted({d.shot for d in draws}):
        ds = [d for d in draws if d.shot == shot]
        for way in ("call", "a", "b"):
            e = np.array([abs(d.errors[way]) for d in ds if d.errors.get(way) is not None])
            head = f"{shot:>4} {ds[0].truth_mm:>+8.1f} {ds[0].x_mm:>6.0f}" if way == "call" else " " * 20
            beyond = int(np.sum(e > TOLERANCE_MM))
            if len(e) == 0:
                lines.append(f"{head}  {way:4} {0:>3}      -      -      -     -")
            else:
                lines.append(f"{head}  {way:4} {len(e):>3} {e.mean():>6.2f} {np.percentile(e, 95):>6.1f} {e.max():>6.1f} "
                             f"{beyond:>5}")
            if way == "call":
                missing = len(ds) - len(e)  # no call at all counts as a miss of the bound
                p_all *= 1.0 - (beyond + missing) / len(ds)
                beyond_total += beyond + missing
                n_total += len(ds)
    lines.append(f"calls beyond {TOLERANCE_MM:g} mm (or none): {beyond_total} of {n_total}; "
                 f"chance that a ten-rally run has every call within {TOLERANCE_MM:g} mm (product of the shots' rates): "
                 f"{100 * p_all:.1f} %")
    return "\n".join(lines)


def _shots(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    shots = list(range(int(lo), int(hi or lo) + 1))
    if not shots or shots[0] < 1 or shots[-1] > RALLIES:
        raise argparse.ArgumentTypeError(f"{text}: shots are 1-{RALLIES}, e.g. 7 or 1-10")
    return shots


def _size(text: str) -> tuple[int, int]:
    from appliance.analysis.cli_calibrate import image_size_arg

    size = image_size_arg(text)
    if size[0] < 160 or size[1] < 90:
        raise argparse.ArgumentTypeError(f"{text}: the image must be at least 160x90, e.g. 960x540 or 1280x720")
    return size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phases", type=int, default=24, help="random frame-clock phases per shot")
    ap.add_argument("--shots", type=_shots, default=list(range(1, RALLIES + 1)), help="which of the ten shots, e.g. 7 or 1-10")
    ap.add_argument("--press-after-s", type=float, default=PRESS_AFTER_S,
                    help="the press this long after the bounce (the rig's: 0.25; later on a loaded host)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--size", type=_size, default=(WIDTH, HEIGHT),
                    help=f"the mock cameras' image, WxH (the rig's: {WIDTH}x{HEIGHT}; COURTSIDE_E2E_SIZE runs the rig at another)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    a = ap.parse_args(argv)
    import logging

    logging.disable(logging.WARNING)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rig_phases_") as tmp:
        cal_paths = {n: str(p) for n, p in calibrations(Path(tmp), a.size).items()}
        jobs = [(s, p, cal_paths, a.press_after_s, a.size) for p in range(a.phases) for s in a.shots]
        with mp.get_context("fork").Pool(a.workers) as pool:
            draws = pool.map(run_draw, jobs, chunksize=1)
    text = report(draws) + (f"\nthe e2e rig's shots (rally seed {SEED}, two cameras {a.size[0]}x{a.size[1]} at 50 fps, recorder's "
                            f"H.264), {a.phases} phases each, pressed {a.press_after_s:g} s after the bounce; "
                            f"{time.perf_counter() - t0:.0f} s wall")
    print(text)
    full = a.phases >= 24 and len(a.shots) == RALLIES and a.press_after_s == PRESS_AFTER_S and a.size == (WIDTH, HEIGHT)
    if not a.no_doc and full:  # only full runs of the rig's set-up are kept in the docs
        from bench.run_all import update_doc

        update_doc("rig_phases", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
