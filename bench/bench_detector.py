"""Ball detector: quality on held-out renders (by blur and by distance) and speed per 720p frame.

Quality: WASB F1 at 4 px and centre RMSE on seeds never used in training (training/evaluate.py).
Speed: the staged detector (motion proposals → CNN on crops → refinement) against the baseline of
running the same network densely over the whole frame in tiles, measured in the same run.
"""

from __future__ import annotations

import os
import time

from typing import Callable

import cv2
import numpy as np

from appliance.analysis.centre import look_again
from appliance.analysis.detector import CROP, BallDetector, _gather_crops, crop_stack, propose
from appliance.analysis.refine import bounce_frame, refine_track
from appliance.analysis.tracker import track_ball
from training.dataset import render_clip
from training.evaluate import EVAL_SEED0, evaluate, evaluate_refinement, format_refine_report, format_report

# BENCH_DETECTOR_MODEL=path.onnx (BENCH_CENTRE_MODEL=path.onnx) scores another detector (centre)
# network, a candidate from `make model`, the same way.
N_EVAL = int(os.environ.get("BENCH_DETECTOR_CLIPS", "40"))
N_REFINE = int(os.environ.get("BENCH_REFINE_CLIPS", "12"))
N_SPLIT = int(os.environ.get("BENCH_SPLIT_FRAMES", "30"))  # render_clip spans at most 0.6 s (30 frames at 50 fps)
REFINE_HALF_WINDOW = 6  # frames each side of the bounce (the window measure may pass to refine_track)
# The goal's "unblurred frames": at the begira preset's 1/500 s the ball moves 1-4 px and more in
# the exposure, so hardly a held-out frame is unblurred (6 of 394). Paper 001's set-up at 1/4000 s
# in light 8x as bright (sunlight; the court about as grey as at 1/500 s, the same 6 dB) gives ~380 such
# frames: the figure the goal names, on enough frames to mean something.
SHORT_SHUTTER = {"exposure_us": 250.0, "gain_db": 6.0, "lighting": 8 * 52.5}  # the preset's light: 45..60
# The same shutter in the preset's own light, the court kept as grey by 18 dB more gain: a dim indoor
# court (a fronton under old lamps) with a fast shutter, where the noise is ~8x the preset's.
HIGH_GAIN = {"exposure_us": 250.0, "gain_db": 24.0}


def _speed(det: BallDetector) -> tuple[float, float]:
    clip = render_clip(EVAL_SEED0 + 999, n_frames=30, h264_share=1.0, preset="begira")
    frames = clip.frames
    det.detect(frames[:5])  # warm-up
    t0 = time.perf_counter()
    det.detect(frames)
    ours_ms = (time.perf_counter() - t0) * 1e3 / len(frames)
    h, w = frames[0].shape
    tiles = np.stack([crop_stack(frames, 1, x, y) for y in range(0, h, CROP) for x in range(0, w, CROP)])
    sess = det._session  # the same network, dense over every tile of one frame
    sess.run(None, {det._input: tiles[:8]})
    t0 = time.perf_counter()
    for s in range(0, len(tiles), 256):
        sess.run(None, {det._input: tiles[s : s + 256]})
    dense_ms = (time.perf_counter() - t0) * 1e3
    return ours_ms, dense_ms


def _median_ms(fn: Callable[[], object], repeats: int = 3) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(runs))


def _diff_twice(gray: list[np.ndarray], blur_px: int) -> None:
    """The previous proposal differencing: both differences of every frame computed afresh."""
    n = len(gray)
    for i in range(n):
        a = gray[i - 1] if i > 0 else gray[min(i + 1, n - 1)]
        b = gray[i + 1] if i + 1 < n else gray[max(i - 2, 0)]
        cv2.blur(cv2.min(cv2.absdiff(gray[i], a), cv2.absdiff(gray[i], b)), (blur_px, blur_px))


def _diff_once(gray: list[np.ndarray], blur_px: int) -> None:
    """The current proposal differencing (detector.propose): |i − (i+1)| computed once, used twice."""
    n = len(gray)
    prev = None
    for i in range(n):
        nxt = cv2.absdiff(gray[i], gray[i + 1]) if i + 1 < n else cv2.absdiff(gray[i], gray[max(i - 2, 0)])
        cv2.blur(cv2.min(prev if prev is not None else nxt, nxt), (blur_px, blur_px))
        prev = nxt


def _split(det: BallDetector) -> None:
    """ms per 720p frame of each detector stage, and refine_track ms per point: full vs windowed."""
    clip = render_clip(EVAL_SEED0 + 998, n_frames=N_SPLIT, h264_share=1.0, preset="begira")
    g = list(clip.frames)
    h, w = g[0].shape
    n = len(g)
    props = propose(g, (0, 0, w, h), det.params)
    crops, owners = _gather_crops(g, props)
    stages = {
        "differencing (previous: 2 diffs/frame)": _median_ms(lambda: _diff_twice(g, det.params.blur_px)),
        "differencing (now: 1 diff/frame)": _median_ms(lambda: _diff_once(g, det.params.blur_px)),
        "proposals (all steps, now)": _median_ms(lambda: propose(g, (0, 0, w, h), det.params)),
        "crop cutting": _median_ms(lambda: _gather_crops(g, props)),
        f"network ({len(owners) / n:.1f} crops/frame, batched)": _median_ms(lambda: det._run_model(crops, owners)),
        "whole detect()": _median_ms(lambda: det.detect(g)),
    }
    print(f"detector split on a {n}-frame 720p begira clip, ms per frame (median of 3):")
    for k, v in stages.items():
        print(f"  {k:<44} {v / n:6.2f}")
    print(f"  ratio differencing previous / now: {stages['differencing (previous: 2 diffs/frame)'] / stages['differencing (now: 1 diff/frame)']:.2f}")
    track = track_ball(det.detect(g), [int(round(k * 1e9 / 50.0)) for k in range(n)])
    if track is None:
        print("refine_track: no track in the split clip")
        return
    if det.centre_net is not None:
        net = det.centre_net
        second = _median_ms(lambda: look_again(g, track.points, net))
        print(f"centre network's second look at a {len(track.points)}-point track: {second:.1f} ms "
              f"({second / len(track.points):.2f} ms/point, batched)")
    K = clip.K
    args = (g, track, clip.exposure_us, float(K[0, 0]), (float(K[0, 2]), float(K[1, 2])))
    full = _median_ms(lambda: refine_track(*args), repeats=1)
    win = _median_ms(lambda: refine_track(*args, half_window=REFINE_HALF_WINDOW), repeats=1)
    m = len(track.points)
    print(f"refine_track on a {m}-point track: full {full / m:.1f} ms/point ({full:.0f} ms), "
          f"window ±{REFINE_HALF_WINDOW} frames around bounce_frame={bounce_frame(track)}: {win:.0f} ms; "
          f"ratio full / windowed {full / max(win, 1e-6):.1f}x")


def main() -> None:
    det = BallDetector(os.environ.get("BENCH_DETECTOR_MODEL") or None, threads=1,  # default: the shipped models
                       centre_model_path=os.environ.get("BENCH_CENTRE_MODEL") or None)
    _split(det)
    rep = evaluate_refinement(det, range(EVAL_SEED0, EVAL_SEED0 + N_REFINE))
    print(f"tracked-point refinement (refine_track) on {N_REFINE} held-out begira clips of 30 frames, H.264 at the"
          " recorder's settings; before = the centre network's second look at the tracked points, after = the sphere fit, blended = what the measurement uses; goal <= 0.3 px")
    print(format_refine_report(rep) + "\n")
    rep = evaluate_refinement(det, range(EVAL_SEED0, EVAL_SEED0 + N_REFINE), world_options=SHORT_SHUTTER)
    print(f"the same at 1/4000 s in bright light (begira, {SHORT_SHUTTER}): nearly every frame unblurred; goal <= 0.3 px")
    print(format_refine_report(rep) + "\n")
    ours_ms, dense_ms = _speed(det)
    print(f"detector: {ours_ms:.2f} ms per 720p frame (1 thread); dense CNN over the frame {dense_ms:.1f} ms; ratio {dense_ms / ours_ms:.1f}x")
    for preset, options, label in (
        ("begira", None, "paper 001's set-up (begira preset, H.264 half the time)"),
        ("rally", {"camera": "b", "width": 640, "height": 360},
         "mock camera b at 640x360, the demo's and e2e rig's size until 2026-12-24 (rally preset: 1.5-3 px balls)"),
        ("begira", SHORT_SHUTTER, "paper 001's set-up at 1/4000 s in bright light (the goal's unblurred frames)"),
        ("begira", HIGH_GAIN, "paper 001's set-up at 1/4000 s in its own light, 24 dB (a dim court, a fast shutter)"),
        (None, None, "wide random scenes (training distribution, harder: small far balls, high gain)"),
    ):
        rep = evaluate(det, range(EVAL_SEED0, EVAL_SEED0 + N_EVAL), preset=preset, world_options=options)
        print(f"\nheld-out quality, {label}: {N_EVAL} scenes (seeds {EVAL_SEED0}..), 4 px tolerance;"
              " goals F1 >= 0.98, unblurred RMSE <= 0.3 px")
        print(format_report(rep))


if __name__ == "__main__":
    main()
