"""Two cameras on one line: each camera's own call, their average, and one flight fitted to both.

The daemon's set-up of the demo and the end-to-end tests: the `rally` preset's two cameras, one at
each end of the stretch (viewpoints a and b), 640x360 at 50 fps by default (the demo's and the
end-to-end rig's size until 2026-12-24; both run 960x540 since: --size 960x540), each calibrated as an
installer does it (court marks and board corners clicked with 0.5 px noise, intrinsics from a lab
board; bench.accuracy.calibrate_case) and independently of the other. For every shot of a rally
that bounces within 40 cm of the line, each camera's frames around the bounce (at its own random
phase of the frame clock) are rendered, H.264-encoded at the recorder's defaults, and measured as
the daemon does (detector, tracker, track refinement, ballistic fit). The shots that both cameras
measured are then called three ways:

- `a`, `b`: each camera alone;
- `average`: the inverse-variance average of the two calls (daemon.fusion.fuse: analysis.joint_fit = false);
- `joint`: one flight fitted to both cameras' centres (analysis.joint; the daemon's default), or
  the average where the joint fit refuses.

    python -m bench.accuracy_pair [--rallies 20] [--size 640x360] [--workers 2]

Errors in mm against the synthetic truth; the paired bootstrap of average − joint says whether the
joint fit's gain is more than the shots' noise. Figures go to stdout and to docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PERIOD_S = 2.5  # the e2e rig's rally period
SHOTS = 12  # shots per rally (30 s)
NEAR_LINE_MM = 400.0  # shots whose bounce matters for the line
HALF_WINDOW_S = 0.5
LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH = 50.0, 12.0, "in"
WAYS = ("a", "b", "average", "joint")


@dataclass
class Shot:
    seed: int
    shot: int
    truth_mm: float
    x_mm: float
    calls: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # way -> (distance, lo, hi)
    joint_refused: str | None = None


def measure_camera(name: str, world: Any, cal: Any, court: Any, t_ns: list[int], truth_t_ns: int, detector: Any,
                   crf: int | None = None, lead_frames: int = 0) -> Any:
    """One camera's frames at `t_ns` rendered, H.264-encoded at the recorder's defaults (or `crf`)
    and measured as the daemon measures them; its bounce nearest the truth's time (within 60 ms)
    as the daemon's CameraBounce, or None where it found none. `lead_frames`: the first frames
    are only encoded, not measured (the keyframe's group before a window cut from a recording)."""
    import bench.accuracy as A
    from appliance.analysis.measure import measure_frames
    from appliance.daemon.fusion import CameraBounce
    from hw_mocks.render import render_frames

    frames, _ = render_frames(world, t_ns)
    frames, times = A._encode_decode(frames, t_ns, world.config.fps, crf)
    frames, times = frames[lead_frames:], times[lead_frames:]
    m = measure_frames(frames, times, cal, court, "ballistic", detector=detector, exposure_us=world.config.exposure_us)
    near = [b for b in m.bounces if abs(b.t_ns - truth_t_ns) < 0.06e9]
    if not near or m.observations is None:
        return None
    b = min(near, key=lambda q: abs(q.t_ns - truth_t_ns))
    return CameraBounce(name, dataclasses.replace(m, bounce=b), cal)


def run_shot(job: tuple[int, int, int, int, int | None]) -> Shot | None:
    seed, k, width, height, crf = job
    import bench.accuracy as A
    from appliance.analysis.detector import BallDetector
    from appliance.analysis.joint import SYNC_S
    from appliance.analysis.measure import CourtGeometry
    from appliance.daemon.fusion import call_cameras
    from hw_mocks.presets import make_world

    worlds = {n: make_world("rally", seed, camera=n, period_s=PERIOD_S, width=width, height=height) for n in "ab"}
    bounces = [b for b in worlds["a"].bounces(int(k * PERIOD_S * 1e9), int((k + 1) * PERIOD_S * 1e9)) if abs(b.y_mm) < NEAR_LINE_MM]
    if not bounces:
        return None
    truth = bounces[0]
    cfg = worlds["a"].config
    court = CourtGeometry(line_width_mm=LINE_WIDTH_MM, ball_diameter_mm=cfg.ball.diameter_mm,
                          contact_radius_mm=CONTACT_RADIUS_MM, line_touch=LINE_TOUCH)
    period_ns = int(round(1e9 / cfg.fps))
    phase = np.random.default_rng([seed, k, 5])
    detector = BallDetector()
    cams = []
    out = Shot(seed, k, truth.distance_to_line_mm, truth.x_mm)
    for n, world in worlds.items():
        cal = A.calibrate_case(world, np.random.default_rng([seed, k, ord(n)]))
        t0 = truth.t_ns - int(HALF_WINDOW_S * 1e9) + int(phase.integers(0, period_ns))
        t_ns = [t0 + i * period_ns for i in range(int(2 * HALF_WINDOW_S * cfg.fps))]
        cam = measure_camera(n, world, cal, court, t_ns, truth.t_ns, detector, crf)
        if cam is None:
            continue
        b = cam.measurement.bounce
        out.calls[n] = (b.distance_to_line_mm, b.ci95_mm[0], b.ci95_mm[1])
        cams.append(cam)
    if len(cams) == 2:  # the daemon's two ways: analysis.joint_fit false (the average), and true
        court_args = (LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH, cfg.ball.radius_mm)
        avg, _, _ = call_cameras(cams, *court_args, None)
        joint, _, refused = call_cameras(cams, *court_args, SYNC_S)
        out.calls["average"] = (avg.distance_to_line_mm, avg.ci95_mm[0], avg.ci95_mm[1])
        out.calls["joint"] = (joint.distance_to_line_mm, joint.ci95_mm[0], joint.ci95_mm[1])
        out.joint_refused = refused.split(":")[0] if refused else None
    return out


def report(shots: list[Shot]) -> str:
    from appliance.analysis.verdict import TOO_CLOSE, decide, true_call

    both = [s for s in shots if "joint" in s.calls]
    lines = [f"{len(shots)} shots near the line, {len(both)} measured by both cameras; errors in mm (both-camera shots for every row)"]
    if not both:  # nothing to set side by side (a short run, or cameras too small to track the ball)
        for way in ("a", "b"):
            e = np.array([abs(s.calls[way][0] - s.truth_mm) for s in shots if way in s.calls])
            lines.append(f"{way}: measured {len(e)} of {len(shots)} shots" + (f", mean {e.mean():.2f} mm, max {e.max():.1f} mm" if len(e) else ""))
        lines.append("no shot was measured by both cameras: no joint or average row (run more rallies or a larger --size)")
        return "\n".join(lines)
    lines.append("way          n   mean median    P95    max   <5mm  <10mm CI95cov  width  right close WRONG")
    for way in WAYS:
        rows = [(s.calls[way], s.truth_mm) for s in both]
        e = np.array([abs(c[0] - t) for c, t in rows])
        cov = np.mean([c[1] <= t <= c[2] for c, t in rows])
        width = np.median([c[2] - c[1] for c, _ in rows])
        right = close = wrong = 0
        for (d, lo, hi), t in rows:
            call = decide(d, (lo, hi), LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH).call
            want = true_call(t, LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH)
            right += call == want
            close += call == TOO_CLOSE and call != want
            wrong += call not in (want, TOO_CLOSE)
        lines.append(f"{way:<10} {len(e):3d} {e.mean():6.2f} {np.median(e):6.2f} {np.percentile(e, 95):6.1f} {e.max():6.1f} "
                     f"{100 * np.mean(e < 5):5.1f}% {100 * np.mean(e < 10):5.1f}% {100 * cov:6.1f}% {width:6.1f} "
                     f"{100 * right / len(e):5.1f}% {close:5d} {wrong:5d}")
    ea = np.array([abs(s.calls["average"][0] - s.truth_mm) for s in both])
    ej = np.array([abs(s.calls["joint"][0] - s.truth_mm) for s in both])
    d = ea - ej
    boot = np.random.default_rng(0).choice(d, (5000, len(d))).mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    refused: dict[str, int] = {}
    for s in both:
        if s.joint_refused:
            refused[s.joint_refused] = refused.get(s.joint_refused, 0) + 1
    lines.append(f"gain of the joint fit over the average (mean |error|): {d.mean():+.2f} mm, 95 % bootstrap {lo:+.2f}..{hi:+.2f}; "
                 f"better on {int(np.sum(d > 0.01))} shots, worse on {int(np.sum(d < -0.01))}; ratio joint / average (mean) {ej.mean() / ea.mean():.2f}")
    lines.append("joint fit refused (the average called): " + (", ".join(f"{k} {v}" for k, v in sorted(refused.items())) or "none"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from appliance.analysis.cli_calibrate import image_size_arg

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rallies", type=int, default=20, help="rally seeds (12 shots each)")
    ap.add_argument("--seed", type=int, default=100, help="first rally seed (3-22 served while the joint fit was built)")
    ap.add_argument("--size", type=image_size_arg, default="640x360", help="camera size WxH (the demo's and the e2e rig's is 960x540)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--crf", type=int, default=None, help="encode at this x264 CRF instead of the recorder's default")
    ap.add_argument("--cases", help="write one JSON line per shot (truth, each way's call) here")
    a = ap.parse_args(argv)
    width, height = a.size
    jobs = [(s, k, width, height, a.crf) for s in range(a.seed, a.seed + a.rallies) for k in range(SHOTS)]
    import logging

    logging.disable(logging.WARNING)
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(a.workers) as pool:
        shots = [s for s in pool.map(run_shot, jobs, chunksize=1) if s is not None]
    h264 = "recorder's H.264" + ("" if a.crf is None else f" at CRF {a.crf}")
    text = report(shots) + (f"\nrally preset, two cameras {width}x{height} at 50 fps, {h264}; rally seeds "
                            f"{a.seed}..{a.seed + a.rallies - 1}; {time.perf_counter() - t0:.0f} s wall")
    print(text)
    if a.cases:
        import json

        with open(a.cases, "w") as f:
            for sh in shots:
                f.write(json.dumps({"seed": sh.seed, "shot": sh.shot, "truth_mm": sh.truth_mm, "calls": sh.calls}) + "\n")
    if not a.no_doc and a.rallies >= 20 and a.crf is None:  # only full runs at the defaults are kept in the docs
        from bench.run_all import update_doc

        update_doc(f"accuracy_pair_{width}x{height}", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
