"""Accuracy benchmark (`make bench-accuracy`): paper 001's test, both methods side by side.

Each case is one `begira` world (720p50, 1/500 s, camera 3 m high at the near end of a 9 m
stretch; one shot bouncing 0.5–9 m along the line within ±20 cm of it), players in half of
them. The camera is calibrated from the world's court marks with 0.5 px click noise (intrinsics
as a board calibration leaves them: focal length within ~0.3 %, then refined on the marks).
Only the frames around the bounce are rendered; they are H.264-encoded at the recorder's
defaults (veryfast, CRF 18, GOP 0.5 s) into MPEG-TS, decoded, and measured by the product's
pipeline (detector → tracker → bounce fit → verdict).

    python -m bench.accuracy [--bounces 200] [--workers 2] [--centres detector|oracle:0.3]

`--centres oracle:S` skips the detector and uses the true silhouette centres plus S px noise
(to separate the fit from the detector). Figures go to stdout; nothing is asserted.
"""

from __future__ import annotations

import argparse
import io
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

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
HALF_WINDOW_S = 0.3


@dataclass
class CaseResult:
    seed: int
    distance_from_camera_mm: float
    truth_mm: float
    players: int
    results: dict[str, dict[str, Any]]  # method -> {estimate, lo, hi, verdict, reason}
    seconds: float


def _encode_decode(frames: list[np.ndarray], t_ns: list[int], fps: float) -> tuple[list[np.ndarray], list[int]]:
    """H.264 at the recorder's defaults into an in-memory MPEG-TS, then decoded back (PTS times)."""
    import av

    buf = io.BytesIO()
    h, w = frames[0].shape
    tb = Fraction(1, 90000)
    with av.open(buf, "w", format="mpegts") as out:
        st = out.add_stream("libx264", rate=int(round(fps)))
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        st.codec_context.gop_size = max(1, int(round(0.5 * fps)))
        st.codec_context.options = {"preset": "veryfast", "crf": "18", "profile": "high"}
        base = t_ns[0]
        for img, t in zip(frames, t_ns):
            f = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
            f.pts = ((t - base) * 9 + 50_000) // 100_000
            f.time_base = tb
            for p in st.encode(f):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    buf.seek(0)
    dec, times = [], []
    with av.open(buf, "r", format="mpegts") as inp:
        s = inp.streams.video[0]
        for fr in inp.decode(s):
            dec.append(fr.to_ndarray(format="gray"))
            times.append(base + int(round(float(fr.pts * s.time_base) * 1e9)))
    return dec, times


def run_case(args: tuple[int, str, bool]) -> CaseResult:
    seed, centres, encode = args
    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json
    from appliance.analysis.detector import Detection
    from appliance.analysis.measure import CourtGeometry, measure_detections
    from hw_mocks.presets import make_world

    t_start = time.perf_counter()
    rng = np.random.default_rng([seed, 0xACC])
    players = int(seed % 2)
    world = make_world("begira", seed, players=players)
    cfg = world.config
    truth = world.bounces()[0]
    cam = world.camera
    # calibration: 0.5 px clicks; intrinsics as from a board, refined on the marks
    doc = world.marks(0.5, rng, include_intrinsics=True)
    K = np.array(doc["intrinsics"]["K"])
    K[0, 0] *= 1 + rng.normal(0, 0.003)
    K[1, 1] = K[0, 0] * cam.K[1, 1] / cam.K[0, 0]
    doc["intrinsics"] = {"K": K.tolist(), "dist": (np.array(doc["intrinsics"]["dist"]) + [rng.normal(0, 0.003), 0, 0, 0, 0]).tolist()}
    cal = calibrate_from_marks(marks_from_json(doc), refine=("f", "k1"))
    # frames around the bounce, at a random phase of the frame clock
    period_ns = int(round(1e9 / cfg.fps))
    t0 = truth.t_ns - int(HALF_WINDOW_S * 1e9) + int(rng.integers(0, period_ns))
    t_ns = [t0 + i * period_ns for i in range(int(2 * HALF_WINDOW_S * cfg.fps))]
    court = CourtGeometry(line_width_mm=cfg.line_width_mm, ball_diameter_mm=cfg.ball.diameter_mm, contact_radius_mm=12.0, line_touch="in")
    if centres == "detector":
        from appliance.analysis.detector import BallDetector

        frames = [world.render(t) for t in t_ns]
        if encode:
            frames, t_ns = _encode_decode(frames, t_ns, cfg.fps)
        detections = BallDetector().detect(frames)
    else:
        noise = float(centres.split(":")[1])
        detections = []
        for i, t in enumerate(t_ns):
            ft = world.frame_truth(t)
            if ft.center_mm is None or not ft.visible or ft.occluded:
                detections.append([])
                continue
            uv = cam.silhouette_center_px(np.array([ft.center_mm]), cfg.ball.radius_mm)[0] + rng.normal(0, noise, 2)
            detections.append([Detection(i, float(uv[0]), float(uv[1]), float(ft.radius_px or 0.0), 0.95)])
    results: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        m = measure_detections(detections, t_ns, cal, court, method)
        if m.bounce is None:
            results[method] = {"estimate": None, "verdict": m.verdict, "reason": m.reason}
        else:
            # the bounce the operator triggered on: the one nearest the true contact time
            b = min(m.bounces, key=lambda q: abs(q.t_ns - truth.t_ns))
            from appliance.analysis.verdict import decide

            v = decide(b.distance_to_line_mm, b.ci95_mm, court.line_width_mm, court.contact_radius_mm, court.line_touch)
            results[method] = {"estimate": b.distance_to_line_mm, "lo": b.ci95_mm[0], "hi": b.ci95_mm[1], "verdict": v.call, "reason": None}
    d = float(np.hypot(truth.x_mm - cam.center_mm[0], truth.y_mm - cam.center_mm[1]))
    return CaseResult(seed, d, truth.distance_to_line_mm, players, results, time.perf_counter() - t_start)


def _stats(cases: list[CaseResult], method: str) -> dict[str, float]:
    from appliance.analysis.verdict import TOO_CLOSE, true_call

    err, covered, verdict_ok, wrong_not_flagged, close = [], [], [], 0, 0
    measured = 0
    for c in cases:
        r = c.results[method]
        if r["estimate"] is None:
            continue
        measured += 1
        e = abs(r["estimate"] - c.truth_mm)
        err.append(e)
        covered.append(r["lo"] <= c.truth_mm <= r["hi"])
        tc = true_call(c.truth_mm, 50.0, 12.0, "in")
        if r["verdict"] == TOO_CLOSE:
            close += 1
        elif r["verdict"] == tc:
            verdict_ok.append(True)
        else:
            verdict_ok.append(False)
            wrong_not_flagged += 1
    if not err:
        return {"n": 0, "measured": 0}
    a = np.array(err)
    return {
        "n": len(cases), "measured": measured, "mean": a.mean(), "median": float(np.median(a)),
        "p80": float(np.percentile(a, 80)), "p95": float(np.percentile(a, 95)), "max": a.max(),
        "under5": 100 * np.mean(a < 5), "under10": 100 * np.mean(a < 10), "coverage": 100 * np.mean(covered),
        "called": len(verdict_ok), "called_right": 100 * np.mean(verdict_ok) if verdict_ok else float("nan"),
        "too_close": close, "wrong": wrong_not_flagged,
    }


def report(cases: list[CaseResult], out: Any = sys.stdout) -> None:
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"\n{len(cases)} bounces (begira preset, 720p50, marks 0.5 px noise); errors in mm")
    hdr = f"{'':10s}{'method':>10s}{'n':>5s}{'mean':>7s}{'median':>7s}{'P80':>7s}{'P95':>7s}{'max':>7s}{'<5mm':>7s}{'<10mm':>7s}{'CI95 cov':>9s}{'right':>7s}{'close':>6s}{'WRONG':>6s}{'noBnc':>6s}"
    p(hdr)
    for name, lo, hi, paper in [("all", 0.0, 1e9, [])] + PAPER_BANDS:
        sub = [c for c in cases if lo <= c.distance_from_camera_mm < hi]
        if not sub:
            continue
        for method in METHODS:
            s = _stats(sub, method)
            if not s.get("measured"):
                p(f"{name:10s}{method:>10s}{len(sub):5d}   (nothing measured)")
                continue
            p(f"{name:10s}{method:>10s}{s['measured']:5d}{s['mean']:7.2f}{s['median']:7.2f}{s['p80']:7.2f}{s['p95']:7.2f}{s['max']:7.1f}"
              f"{s['under5']:6.1f}%{s['under10']:6.1f}%{s['coverage']:8.1f}%{s['called_right']:6.1f}%{s['too_close']:6d}{s['wrong']:6d}{len(sub) - s['measured']:6d}")
        if paper:
            pa = np.array(paper)
            p(f"{name:10s}{'paper001':>10s}{len(pa):5d}{pa.mean():7.2f}{np.median(pa):7.2f}{np.percentile(pa, 80):7.2f}{'':7s}{pa.max():7.1f}{100 * np.mean(pa < 5):6.1f}%{100 * np.mean(pa < 10):6.1f}%")
    p(f"{'all':10s}{'paper001':>10s}{36:5d}{PAPER_MEAN_MM:7.2f}{'':28s}{PAPER_UNDER5:6.1f}%   (published: 80 % under 7 mm)")
    reasons: dict[str, int] = {}
    for c in cases:
        for m in METHODS:
            r = c.results[m]["reason"]
            if r:
                reasons[f"{m}:{r}"] = reasons.get(f"{m}:{r}", 0) + 1
    if reasons:
        p("NO_BOUNCE reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())))
    p("goals: mean <= 2 mm, >= 95 % under 5 mm, 100 % under 10 mm, CI95 coverage 90-98 %, WRONG (a call that is wrong and not TOO_CLOSE) = 0")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bounces", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="20 bounces for a quick look")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000, help="first world seed")
    ap.add_argument("--centres", default="detector", help="detector (default) or oracle:NOISE_PX")
    ap.add_argument("--no-encode", action="store_true", help="skip the H.264 round trip")
    a = ap.parse_args(argv)
    n = 20 if a.quick else a.bounces
    jobs = [(a.seed + i, a.centres, not a.no_encode) for i in range(n)]
    t0 = time.perf_counter()
    import logging

    logging.disable(logging.INFO)
    if a.workers > 1:
        with mp.get_context("fork").Pool(a.workers) as pool:
            cases = pool.map(run_case, jobs, chunksize=1)
    else:
        cases = [run_case(j) for j in jobs]
    report(cases)
    print(f"centres: {a.centres}; H.264: {'no' if a.no_encode else 'veryfast CRF 18 GOP 0.5 s'}; "
          f"{time.perf_counter() - t0:.0f} s wall, {np.mean([c.seconds for c in cases]):.2f} s per bounce")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
