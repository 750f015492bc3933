"""Ball detector: quality on held-out renders (by blur and by distance) and speed per 720p frame.

Quality: WASB F1 at 4 px and centre RMSE on seeds never used in training (training/evaluate.py).
Speed: the staged detector (motion proposals → CNN on crops → refinement) against the baseline of
running the same network densely over the whole frame in tiles, measured in the same run.
"""

from __future__ import annotations

import os
import time

import numpy as np

from appliance.analysis.detector import CROP, BallDetector, crop_stack
from training.dataset import render_clip
from training.evaluate import EVAL_SEED0, evaluate, evaluate_refinement, format_refine_report, format_report

N_EVAL = int(os.environ.get("BENCH_DETECTOR_CLIPS", "40"))
N_REFINE = int(os.environ.get("BENCH_REFINE_CLIPS", "12"))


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


def main() -> None:
    det = BallDetector(threads=1)
    rep = evaluate_refinement(det, range(EVAL_SEED0, EVAL_SEED0 + N_REFINE))
    print(f"tracked-point refinement (refine_track) on {N_REFINE} held-out begira clips of 30 frames, H.264 at the"
          " recorder's settings; before = detector centres, goal <= 0.3 px")
    print(format_refine_report(rep) + "\n")
    ours_ms, dense_ms = _speed(det)
    print(f"detector: {ours_ms:.2f} ms per 720p frame (1 thread); dense CNN over the frame {dense_ms:.1f} ms; ratio {dense_ms / ours_ms:.1f}x")
    for preset, label in (("begira", "paper 001's set-up (begira preset, H.264 half the time)"),
                          (None, "wide random scenes (training distribution, harder: small far balls, high gain)")):
        rep = evaluate(det, range(EVAL_SEED0, EVAL_SEED0 + N_EVAL), preset=preset)
        print(f"\nheld-out quality, {label}: {N_EVAL} scenes (seeds {EVAL_SEED0}..), 4 px tolerance;"
              " goals F1 >= 0.98, unblurred RMSE <= 0.3 px")
        print(format_report(rep))


if __name__ == "__main__":
    main()
