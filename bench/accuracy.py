"""Accuracy benchmark (`make bench-accuracy`): paper 001's test, both methods side by side.

Each case is one `begira` world (720p50, 1/500 s, camera 3 m high at the near end of a 9 m
stretch; one shot at 20–30 m/s bouncing 0.5–9 m along the line within ±20 cm of it), players in
half of them. The preset redraws a shot whose bounce the camera does not see (the ball's centre in
the image for SEEN_S before and after the contact); nothing else is filtered, and every bounce a
method fails to measure counts as a failure (an error above 10 mm) in the figures.

Calibration as an installer does it: the court's line corners plus a chessboard laid on the court
at a few places along the line (paper 001, Fig. 4), every point clicked with 0.5 px noise;
intrinsics as a board calibration leaves them (focal length within ~0.3 %, k1 within 0.003), then
refined on the marks. Frames are rendered for a window around the bounce, H.264-encoded at the
recorder's defaults (appliance.recording.writer.EncoderSettings) into MPEG-TS, decoded, and measured by the
product's pipeline (detector → tracker → bounce fit → verdict).

    python -m bench.accuracy [--bounces 200] [--workers 2] [--centres detector|oracle:0.3]

`--centres oracle:S` skips detector and tracker: the true silhouette centres (and radii) of the
frames where the ball is in view and not hidden, plus S px noise per axis, go straight to the fit
(to separate the fit from the detector). Figures go to stdout, to --out, and to docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.analysis.bounce import BallisticParams

# Paper 001, Table 2 (Ogueta): absolute errors in mm per distance band (tests 1 and 2).
PAPER_BANDS = [
    ("d<1.5m", 0.0, 1500.0, [2.5, 0.1, 3.7, 1.4, 5.0, 2.3]),
    ("1.5-3m", 1500.0, 3000.0, [7.9, 2.0, 2.4, 4.0, 6.0, 2.4]),
    ("3-4.5m", 3000.0, 4500.0, [1.5, 8.5, 0.5, 4.2, 3.7, 6.5]),
    ("4.5-6m", 4500.0, 6000.0, [12.5, 8.6, 6.0, 8.0, 9.0, 4.0]),
    ("6-7.5m", 6000.0, 7500.0, [2.7, 0.5, 0.5, 7.0, 6.5, 4.0]),
    ("7.5-9m", 7500.0, 9000.0, [2.0, 3.0, 1.0, 4.0, 6.0, 3.0]),
    (">9m", 9000.0, 1e9, []),
]
PAPER_MEAN_MM, PAPER_UNDER5 = 4.3, 69.4
METHODS = ("ballistic", "begira2d")
HALF_WINDOW_S = 0.5  # frames measured around the bounce (the trigger window is 3 s; the ball
# crosses the 9 m view in well under a second, so the rest holds no ball)
SEEN_S = 0.08  # the preset's "the camera sees the bounce": 4 frames on each side at 50 fps
CLICK_NOISE_PX = 0.5
BOARD_PLACEMENTS_X_MM = (1000.0, 3500.0, 6000.0, 8500.0)  # where the installer lays the board
LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH = 50.0, 12.0, "in"
MISS_MM = 1e9  # the error a bounce not measured counts as


@dataclass
class CaseResult:
    seed: int
    distance_from_camera_mm: float
    truth_mm: float
    players: int
    results: dict[str, dict[str, Any]]  # method -> {estimate, lo, hi, verdict, reason}
    seconds: float


def _encode_decode(frames: list[np.ndarray], t_ns: list[int], fps: float,
                   crf: int | None = None) -> tuple[list[np.ndarray], list[int]]:
    """H.264 at the recorder's defaults (or another CRF) into an in-memory MPEG-TS, then decoded
    back (PTS times)."""
    import av

    from appliance.config import RecordingConfig
    from appliance.recording.reader import luma
    from bench.h264 import write_gray_ts

    buf = io.BytesIO()
    h, w = frames[0].shape
    base = t_ns[0]
    write_gray_ts(buf, frames, t_ns, fps, w, h, RecordingConfig() if crf is None else RecordingConfig(crf=crf))
    buf.seek(0)
    dec, times = [], []
    with av.open(buf, "r", format="mpegts") as inp:
        s = inp.streams.video[0]
        first = None
        for fr in inp.decode(s):
            # relative to the first frame's PTS (with B-frames libx264 would start the PTS frames in)
            first = fr.pts if first is None else first
            dec.append(luma(fr))  # and the reader takes it out
            times.append(base + int(round(float((fr.pts - first) * s.time_base) * 1e9)))
    return dec, times


def board_marks(world: Any, rng: np.random.Generator, placements_x_mm: tuple[float, ...], noise_px: float) -> list[dict[str, Any]]:
    """Inner corners of a 9×7-square, 100 mm chessboard laid across the line at each x, as the
    installer clicks them (only corners inside the image)."""
    from hw_mocks.scene import Board

    cam = world.camera
    out: list[dict[str, Any]] = []
    for x in placements_x_mm:
        corners = Board((x - 450.0, -350.0), square_mm=100.0, cols=9, rows=7).inner_corners()
        xyz = np.column_stack([corners, np.zeros(len(corners))])
        in_front = cam.in_field(xyz)  # in front, and where the lens model holds
        uv = cam.project(xyz)
        ok = in_front & (uv[:, 0] >= 2) & (uv[:, 0] <= cam.width - 3) & (uv[:, 1] >= 2) & (uv[:, 1] <= cam.height - 3)
        for c, p in zip(corners[ok], uv[ok]):
            out.append({"court_mm": [float(c[0]), float(c[1])], "image_px": (p + rng.normal(0.0, noise_px, 2)).tolist(), "kind": "board_corner"})
    return out


def calibrate_case(world: Any, rng: np.random.Generator, boards: bool = True) -> Any:
    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json

    cam = world.camera
    doc = world.marks(CLICK_NOISE_PX, rng, include_intrinsics=True)
    if boards:
        doc["marks"] += board_marks(world, rng, BOARD_PLACEMENTS_X_MM, CLICK_NOISE_PX)
    K = np.array(doc["intrinsics"]["K"])
    K[0, 0] *= 1 + rng.normal(0, 0.003)
    K[1, 1] = K[0, 0] * cam.K[1, 1] / cam.K[0, 0]
    dist = np.array(doc["intrinsics"]["dist"]) + [rng.normal(0, 0.003), 0, 0, 0, 0]
    doc["intrinsics"] = {"K": K.tolist(), "dist": dist.tolist()}
    return calibrate_from_marks(marks_from_json(doc))


def _in_field_of_view(cam: Any, center_mm: Any) -> bool:
    """Inside the lens's field of view: far off axis the distortion polynomial folds points back
    into the image (a ball passing beside the camera), which no real lens does."""
    pc = cam.to_camera(np.array([center_mm]))[0]
    if pc[2] <= 0:
        return False
    u = cam.K[0, 0] * pc[0] / pc[2] + cam.K[0, 2]
    v = cam.K[1, 1] * pc[1] / pc[2] + cam.K[1, 2]
    return bool(-0.2 * cam.width <= u <= 1.2 * cam.width and -0.2 * cam.height <= v <= 1.2 * cam.height)


def oracle_points(world: Any, t_ns: list[int], noise_px: float, rng: np.random.Generator) -> list[Any]:
    """TrackPoints of the true silhouette centres where the ball is in view and not hidden."""
    from appliance.analysis.tracker import TrackPoint

    cam, r_mm = world.camera, world.config.ball.radius_mm
    pts = []
    for i, t in enumerate(t_ns):
        ft = world.frame_truth(t)
        if ft.center_mm is None or not ft.visible or ft.occluded or not _in_field_of_view(cam, ft.center_mm):
            continue
        uv = cam.silhouette_center_px(np.array([ft.center_mm]), r_mm)[0] + rng.normal(0.0, noise_px, 2)
        if not (0 <= uv[0] <= cam.width - 1 and 0 <= uv[1] <= cam.height - 1):
            continue
        pts.append(TrackPoint(i, int(t), float(uv[0]), float(uv[1]), float(ft.radius_px or 0.0), 0.95))
    return pts


class _Detected:
    """A detector that hands back detections already made (the two methods share them), with the
    real detector's centre network (None: the track keeps the detections' centres)."""

    def __init__(self, detections: list[Any], centre_net: Any = None) -> None:
        self.detections = detections
        self.centre_net = centre_net

    def detect(self, frames: Any) -> list[Any]:
        return self.detections


@dataclass(frozen=True)
class CaseJob:
    """One bounce to measure: the world seed and how its centres are found."""

    seed: int
    centres: str = "detector"  # or "oracle:NOISE_PX"
    encode: bool = True  # the H.264 round trip
    refine: bool = True  # refine_track on the ballistic method's track
    half_window: int | None = None  # refine only this many frames around the bounce
    crf: int | None = None  # the recorder's CRF instead of its default
    exposure_us: float | None = None  # another shutter than the preset's 1/500 s ...
    light: str = "gain"  # ... with the court kept as grey: "gain" raises the gain, "bright" the light
    fps: float | None = None  # another frame rate than the preset's 50 (the same shots)


def shutter_overrides(world: Any, exposure_us: float, light: str) -> dict[str, float]:
    """SceneConfig fields (make_world keywords) for another shutter, the court's grey level kept as at the
    preset's: by the gain (the same floodlights, more sensor noise) or by the light (brighter
    sun, the same gain)."""
    if exposure_us <= 0:
        raise ValueError(f"exposure_us={exposure_us}: give a positive shutter time")
    cfg = world.config
    ratio = float(cfg.exposure_us) / float(exposure_us)
    if light == "gain":
        return {"exposure_us": float(exposure_us), "gain_db": float(cfg.gain_db) + 20.0 * float(np.log10(ratio))}
    if light == "bright":
        return {"exposure_us": float(exposure_us), "lighting": float(cfg.lighting) * ratio}
    raise ValueError(f"light={light!r}: use gain or bright")


def frame_times(t_contact_ns: int, fps: float, rng: np.random.Generator) -> list[int]:
    """The frames measured around a bounce (HALF_WINDOW_S each side), at a random phase of the frame clock."""
    period_ns = int(round(1e9 / fps))
    t0 = t_contact_ns - int(HALF_WINDOW_S * 1e9) + int(rng.integers(0, period_ns))
    return [t0 + i * period_ns for i in range(int(2 * HALF_WINDOW_S * fps))]


def bench_court(cfg: Any) -> Any:
    """The CourtGeometry the bench calls a world's bounces with."""
    from appliance.analysis.measure import CourtGeometry

    return CourtGeometry(line_width_mm=cfg.line_width_mm, ball_diameter_mm=cfg.ball.diameter_mm,
                         contact_radius_mm=CONTACT_RADIUS_MM, line_touch=LINE_TOUCH)


def triggered_bounce(m: Any, t_contact_ns: int) -> Any:
    """The bounce the operator triggered on: of a Measurement's bounces, the one nearest the true
    contact time (within 0.1 s); None when it has none there."""
    near = [q for q in m.bounces if abs(q.t_ns - t_contact_ns) < 0.1e9]
    if m.bounce is None or not near:
        return None
    return min(near, key=lambda q: abs(q.t_ns - t_contact_ns))


CENTRE_WINDOW_FRAMES = BallisticParams().window_frames  # the bounce fit's window each side of the contact
OTHER_OBJECT_PX = 4.0  # a tracked point this far from the ball is something else, not a centre error


def centre_errors(world: Any, t_ns: list[int], obs: Any, t_contact_ns: int, fps: float) -> list[list[float]]:
    """[error px, blur px, frames from the contact, distance from the camera m] of each centre the
    ballistic fit saw within its window, against the true silhouette centre at mid-exposure; blur:
    the true centre's travel over the exposure; distance: the ball's centre from the camera's."""
    period_ns = 1e9 / fps
    camera_mm = np.asarray(world.camera.center_mm, float)
    out = []
    for f, uv in zip(obs.frame, obs.uv):
        t = int(t_ns[int(f)])
        dt_frames = (t - t_contact_ns) / period_ns
        if abs(dt_frames) > CENTRE_WINDOW_FRAMES:
            continue
        ft = world.frame_truth(t)
        if ft.center_px is None:
            continue
        half_ns = int(0.5e3 * ft.exposure_us)
        ends = [world.frame_truth(t + d).center_px for d in (-half_ns, half_ns)]
        blur = float(np.hypot(*np.subtract(ends[1], ends[0]))) if all(e is not None for e in ends) else float("nan")
        err = float(np.hypot(uv[0] - ft.center_px[0], uv[1] - ft.center_px[1]))
        dist_m = float(np.linalg.norm(np.subtract(ft.center_mm, camera_mm))) / 1000.0
        out.append([round(err, 4), round(blur, 3), round(dt_frames, 3), round(dist_m, 3)])
    return out


def centre_summary(cases: list[CaseResult]) -> str | None:
    """Two lines: how far the centres the ballistic fit used lie from the truth, then the same by
    blur and by the ball's distance from the camera (the detector bench's groups)."""
    rows = [r for c in cases for r in c.results["ballistic"].get("centres", [])]
    if not rows:
        return None
    a = np.array(rows, float)
    far = a[:, 0] > OTHER_OBJECT_PX
    a = a[~far]

    def rmse(sel: np.ndarray) -> str:
        return f"{np.sqrt(np.mean(a[sel, 0] ** 2)):.3f} px ({int(sel.sum())})" if sel.any() else "- (0)"

    sharp = a[:, 1] < 1.0
    near = np.abs(a[:, 2]) < 1.5
    blur, dist = a[:, 1], a[:, 3]
    return (f"centres the ballistic fit used (within {CENTRE_WINDOW_FRAMES} frames of the contact) against the true ones: "
            f"RMSE {rmse(np.ones(len(a), bool))}, within 1.5 frames of the contact "
            f"{rmse(near)}; {int(far.sum())} more than {OTHER_OBJECT_PX:g} px off (another object) left out\n"
            f"  by blur: under 1 px {rmse(sharp)}, 1-4 px {rmse((blur >= 1.0) & (blur < 4.0))}, 4 px and more "
            f"{rmse(blur >= 4.0)}; by distance from the camera: under 5 m {rmse(dist < 5.0)}, 5-8 m "
            f"{rmse((dist >= 5.0) & (dist < 8.0))}, 8 m and more {rmse(dist >= 8.0)}")


def run_case(job: CaseJob) -> CaseResult:
    seed, centres, encode, refine, half_window = job.seed, job.centres, job.encode, job.refine, job.half_window
    from appliance.analysis.measure import STAGES_AFTER_DETECTION, measure_frames, measure_track
    from appliance.analysis.verdict import decide
    from hw_mocks.presets import make_world
    from hw_mocks.scene import CourtWorld

    t_start = time.perf_counter()
    rng = np.random.default_rng([seed, 0xACC])
    players = int(seed % 2)
    world = make_world("begira", seed, players=players, seen_s=SEEN_S, **({} if job.fps is None else {"fps": job.fps}))
    if job.exposure_us is not None:  # the same shot and scene, another shutter
        world = CourtWorld(dataclasses.replace(world.config, **shutter_overrides(world, job.exposure_us, job.light)))
    cfg = world.config
    truth = world.bounces()[0]
    cam = world.camera
    cal = calibrate_case(world, rng)
    t_ns = frame_times(truth.t_ns, cfg.fps, rng)
    court = bench_court(cfg)
    detections = points = None
    if centres == "detector":
        from appliance.analysis.detector import BallDetector
        from hw_mocks.render import render_frames

        frames, _ = render_frames(world, t_ns)
        t_render = list(t_ns)  # the truth's times (the decoded PTS are rounded to 1/90000 s)
        if encode:
            frames, t_ns = _encode_decode(frames, t_ns, cfg.fps, job.crf)
        detector = BallDetector()
        detections = detector.detect(frames)  # once: both methods measure the same detections
    else:
        points = oracle_points(world, t_ns, float(centres.split(":")[1]), rng)
    results: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        if detections is not None:  # the daemon's path: measure_frames with the frames' exposure;
            # paper 001's method keeps the detector network's centres (its own, not our centre
            # network's second look nor our sphere fit)
            ours = method == "ballistic"
            exp = cfg.exposure_us if refine and ours else None
            m = measure_frames(frames, t_ns, cal, court, method,
                               detector=_Detected(detections, detector.centre_net if ours else None),
                               exposure_us=exp, refine_half_window=half_window)
        else:
            m = measure_track(points, cal, court, method)
        b = triggered_bounce(m, truth.t_ns)
        if b is None:
            results[method] = {"estimate": None, "verdict": m.verdict, "reason": m.reason or "wrong_bounce"}
            continue
        v = decide(b.distance_to_line_mm, b.ci95_mm, court.line_width_mm, court.contact_radius_mm, court.line_touch)
        results[method] = {"estimate": b.distance_to_line_mm, "lo": b.ci95_mm[0], "hi": b.ci95_mm[1], "verdict": v.call, "reason": None,
                           "analysis_ms": sum(m.timings_ms.get(k, 0.0) for k in STAGES_AFTER_DETECTION)}
        if method == "ballistic" and detections is not None and m.observations is not None:
            results[method]["centres"] = centre_errors(world, t_render, m.observations, b.t_ns, cfg.fps)
    d = float(np.hypot(truth.x_mm - cam.center_mm[0], truth.y_mm - cam.center_mm[1]))
    return CaseResult(seed, d, truth.distance_to_line_mm, players, results, time.perf_counter() - t_start)


def stats(cases: list[CaseResult], method: str) -> dict[str, float]:
    """Figures for one method; a bounce not measured counts as an error above 10 mm."""
    from appliance.analysis.verdict import TOO_CLOSE, true_call

    err, covered, right, close, wrong = [], [], 0, 0, 0
    for c in cases:
        r = c.results[method]
        if r["estimate"] is None:
            continue
        err.append(abs(r["estimate"] - c.truth_mm))
        covered.append(r["lo"] <= c.truth_mm <= r["hi"])
        if r["verdict"] == TOO_CLOSE:
            close += 1
        elif r["verdict"] == true_call(c.truth_mm, LINE_WIDTH_MM, CONTACT_RADIUS_MM, LINE_TOUCH):
            right += 1
        else:
            wrong += 1
    n = len(cases)
    if not err:
        return {"n": n, "measured": 0}
    a = np.array(err)
    with_misses = np.concatenate([a, np.full(n - len(a), MISS_MM)])
    return {
        "n": n, "measured": len(a), "missed": n - len(a), "mean": float(a.mean()), "median": float(np.median(a)),
        "p80": float(np.percentile(with_misses, 80, method="higher")), "p95": float(np.percentile(with_misses, 95, method="higher")), "max": float(with_misses.max()),
        "under5": 100.0 * float(np.mean(with_misses < 5)), "under10": 100.0 * float(np.mean(with_misses < 10)),
        "coverage": 100.0 * float(np.mean(covered)), "right": 100.0 * right / n, "too_close": close, "wrong": wrong,
    }


def _fmt(v: float, w: int = 7, d: int = 2) -> str:
    return f"{'miss':>{w}s}" if v >= MISS_MM else f"{v:{w}.{d}f}"


def report(cases: list[CaseResult], shutter: str = "1/500 s") -> str:
    lines: list[str] = []
    p = lines.append
    p(f"{len(cases)} bounces (begira preset, 720p50, {shutter}; marks and board corners clicked with {CLICK_NOISE_PX} px noise); errors in mm")
    p("mean/median over the bounces measured; P80/P95/max and <5/<10 mm over all, a miss counting as > 10 mm")
    p(f"{'band':10s}{'method':>10s}{'n':>5s}{'miss':>5s}{'mean':>7s}{'median':>7s}{'P80':>7s}{'P95':>7s}{'max':>7s}"
      f"{'<5mm':>7s}{'<10mm':>7s}{'CI95cov':>8s}{'right':>7s}{'close':>6s}{'WRONG':>6s}")
    for name, lo, hi, paper in [("all", 0.0, 1e9, [])] + PAPER_BANDS:
        sub = [c for c in cases if lo <= c.distance_from_camera_mm < hi]
        if sub:
            for method in METHODS:
                s = stats(sub, method)
                if not s.get("measured"):
                    p(f"{name:10s}{method:>10s}{len(sub):5d}{len(sub):5d}   (nothing measured)")
                    continue
                p(f"{name:10s}{method:>10s}{s['n']:5d}{s['missed']:5d}{_fmt(s['mean'])}{_fmt(s['median'])}{_fmt(s['p80'])}{_fmt(s['p95'])}"
                  f"{_fmt(s['max'], 7, 1)}{s['under5']:6.1f}%{s['under10']:6.1f}%{s['coverage']:7.1f}%{s['right']:6.1f}%{s['too_close']:6d}{s['wrong']:6d}")
        if paper:
            pa = np.array(paper)
            p(f"{name:10s}{'paper001':>10s}{len(pa):5d}{'':5s}{pa.mean():7.2f}{np.median(pa):7.2f}{np.percentile(pa, 80):7.2f}{'':7s}{pa.max():7.1f}"
              f"{100 * np.mean(pa < 5):6.1f}%{100 * np.mean(pa < 10):6.1f}%")
    p(f"{'all':10s}{'paper001':>10s}{36:5d}{'':5s}{PAPER_MEAN_MM:7.2f}{'':28s}{PAPER_UNDER5:6.1f}%   (published: 80 % under 7 mm)")
    reasons: dict[str, int] = {}
    for c in cases:
        for m in METHODS:
            r = c.results[m]["reason"]
            if r:
                reasons[f"{m}:{r}"] = reasons.get(f"{m}:{r}", 0) + 1
    if reasons:
        p("not measured: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())))
    ms = [c.results["ballistic"].get("analysis_ms") for c in cases]
    ms = [x for x in ms if x is not None]
    if ms:
        from appliance.analysis.measure import STAGES_AFTER_DETECTION

        p(f"ballistic after the detector ({' + '.join(STAGES_AFTER_DETECTION)}): median {np.median(ms):.0f} ms, max {np.max(ms):.0f} ms")
    line = centre_summary(cases)
    if line:
        p(line)
    p("goals: mean <= 2 mm, >= 95 % under 5 mm, 100 % under 10 mm, CI95 coverage 90-98 %, "
      "WRONG (a wrong call not flagged TOO_CLOSE_TO_CALL) = 0")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bounces", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="20 bounces for a quick look")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000, help="first world seed")
    ap.add_argument("--centres", default="detector", help="detector (default) or oracle:NOISE_PX")
    ap.add_argument("--no-encode", action="store_true", help="skip the H.264 round trip")
    ap.add_argument("--no-refine-track", action="store_true", help="detector: leave the detector's centres (the daemon refines them, refine.refine_track)")
    ap.add_argument("--refine-half-window", type=int, default=None, help="refine only the points within N frames of the bounce (default: all, as the daemon)")
    ap.add_argument("--crf", type=int, default=None, help="encode at this x264 CRF instead of the recorder's default")
    ap.add_argument("--seeds", help="comma-separated world seeds to run instead of --seed/--bounces")
    ap.add_argument("--out", help="also write the figures to this file")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--cases", help="write one JSON line per bounce (truth, estimates, intervals) here")
    ap.add_argument("--shutter-us", type=float, default=None,
                    help="another shutter than the preset's 2000 us (1/500 s), the court kept as grey (see --light)")
    ap.add_argument("--light", choices=("gain", "bright"), default="gain",
                    help="with --shutter-us: raise the gain (the same floodlights; default) or the light (sunlight)")
    ap.add_argument("--fps", type=float, default=None, help="another frame rate than the preset's 50 fps (the same shots)")
    a = ap.parse_args(argv)
    n = 20 if a.quick else a.bounces
    seeds = [int(x) for x in a.seeds.split(",")] if a.seeds else [a.seed + i for i in range(n)]
    jobs = [CaseJob(s, a.centres, not a.no_encode, not a.no_refine_track, a.refine_half_window, a.crf, a.shutter_us, a.light,
                    a.fps) for s in seeds]
    t0 = time.perf_counter()
    import logging

    logging.disable(logging.INFO)
    if a.workers > 1:
        with mp.get_context("fork").Pool(a.workers) as pool:
            cases = pool.map(run_case, jobs, chunksize=1)
    else:
        cases = [run_case(j) for j in jobs]
    if a.cases:
        import json

        with open(a.cases, "w") as f:
            for c in cases:
                f.write(json.dumps({"seed": c.seed, "distance_from_camera_mm": round(c.distance_from_camera_mm), "truth_mm": c.truth_mm,
                                    "players": c.players, "results": c.results}) + "\n")
    shutter = "1/500 s" if a.shutter_us is None else (
        f"1/{1e6 / a.shutter_us:.0f} s, the court as grey as at 1/500 s by " + ("the gain" if a.light == "gain" else "brighter light"))
    text = report(cases, shutter)
    refined = "" if a.no_refine_track or a.centres != "detector" else (
        " + refine_track" + (f" ±{a.refine_half_window} frames" if a.refine_half_window is not None else "") + " (ballistic)")
    text += (f"\ncentres: {a.centres}{refined}; H.264: {'no' if a.no_encode or a.centres != 'detector' else ('the recorder defaults' if a.crf is None else f'the recorder defaults at CRF {a.crf}')}; "
             f"seeds {seeds[0]}..{seeds[-1]}; {time.perf_counter() - t0:.0f} s wall, "
             f"{np.mean([c.seconds for c in cases]):.2f} s per bounce")
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    if not a.no_doc and len(seeds) >= 200:  # only full runs are kept in the docs
        from bench.run_all import update_doc

        name = "accuracy" if a.centres == "detector" else "accuracy_oracle"
        if a.shutter_us is not None:  # beside the preset's figures, not over them
            name += f"_shutter_{a.shutter_us:.0f}us_{a.light}"
        update_doc(name, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
