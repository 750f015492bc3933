"""Ball detector: sub-pixel refinement on exact renders, motion proposals, the shipped model on held-out scenes."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.analysis.detector import BallDetector, DetectorParams, ModelError, propose, shipped_model_path
from appliance.analysis.refine import background_indices, refine_center
from appliance.errors import UsageError


def disc_clip(cx: float, cy: float, r: float, vx: float, n: int = 9, ball: float = 200.0, noise: float = 2.0,
              blur_px: float = 0.0, seed: int = 0, size: tuple[int, int] = (80, 128)) -> tuple[list[np.ndarray], list[tuple[float, float]]]:
    """A disc crossing a textured background, 8× supersampled, optionally smeared along x over the exposure."""
    rng = np.random.default_rng(seed)
    h, w = size
    base = 90 + 10 * np.sin(np.arange(w) / 7.0)[None, :] + 8 * np.cos(np.arange(h) / 5.0)[:, None]
    ss = 6
    sub = (np.arange(w * ss) + 0.5) / ss - 0.5
    dy2 = ((np.arange(h * ss) + 0.5) / ss - 0.5 - cy)[:, None] ** 2
    frames, truth = [], []
    for k in range(n):
        x = cx + vx * (k - n // 2)
        steps = max(1, int(blur_px) + 1)
        acc = np.zeros((h * ss, w * ss))
        for s in range(steps):
            f = s / (steps - 1) - 0.5 if steps > 1 else 0.0
            acc += (sub[None, :] - (x + f * blur_px)) ** 2 + dy2 <= r * r
        cov = (acc / steps).reshape(h, ss, w, ss).mean(axis=(1, 3))
        img = base * (1 - cov) + ball * cov + rng.normal(0, noise, (h, w))
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        truth.append((x, cy))
    return frames, truth


@pytest.mark.parametrize("blur_px", [0.0, 6.0])
def test_refine_subpixel_centre_and_radius(blur_px: float) -> None:
    rng = np.random.default_rng(3)
    errs, rerr = [], []
    for t in range(10):
        r = rng.uniform(2.5, 10.0)
        frames, truth = disc_clip(rng.uniform(56, 72), rng.uniform(34, 46), r, vx=3 * r + blur_px, blur_px=blur_px, seed=t)
        u0, v0 = truth[4][0] + rng.normal(0, 1.5), truth[4][1] + rng.normal(0, 1.5)
        res = refine_center(frames, 4, u0, v0)
        assert res is not None
        errs.append(np.hypot(res.u - truth[4][0], res.v - truth[4][1]))
        rerr.append(res.radius_px - r)
    assert np.sqrt(np.mean(np.square(errs))) < 0.1  # the blurred centroid is the mid-exposure centre
    assert np.max(np.abs(rerr)) < 0.35  # radius across the motion survives the blur


def test_refine_dark_ball_and_empty_patch() -> None:
    frames, truth = disc_clip(64, 40, 5.0, vx=15, ball=20.0, seed=1)
    res = refine_center(frames, 4, truth[4][0] + 1, truth[4][1] - 1)
    assert res is not None and np.hypot(res.u - truth[4][0], res.v - truth[4][1]) < 0.15
    assert refine_center(frames, 4, 20.0, 20.0) is None  # nothing there but court


def test_background_indices_mirror_at_the_ends() -> None:
    assert background_indices(5, 20) == [1, 3, 7, 9]
    assert background_indices(0, 20) == [4, 2]
    assert background_indices(19, 20) == [15, 17]
    assert background_indices(0, 1) == []


def test_proposals_find_the_moving_disc_not_the_static_one() -> None:
    frames, truth = disc_clip(64, 40, 4.0, vx=12, seed=2)
    for f in frames:  # a bright static ball-sized patch
        f[10:18, 110:118] = 230
    props = propose(frames, (0, 0, 128, 80), DetectorParams())
    for i in range(1, len(frames) - 1):
        d = [np.hypot(u - truth[i][0], v - truth[i][1]) for u, v in props[i]]
        assert d and min(d) < 8.0
        assert all(np.hypot(u - 114, v - 14) > 12 for u, v in props[i])


def test_missing_model_and_bad_frames_are_typed_errors(tmp_path) -> None:
    with pytest.raises(ModelError) as exc:
        BallDetector(str(tmp_path / "nope.onnx"))
    assert exc.value.hint
    det = BallDetector()
    with pytest.raises(UsageError):
        det.detect([])
    with pytest.raises(UsageError):
        det.detect([np.zeros((10, 10), np.uint8), np.zeros((12, 10), np.uint8)])
    with pytest.raises(UsageError):
        det.detect([np.zeros((10, 10), np.uint8)] * 3, roi=(50, 50, 5, 5))


def test_shipped_model_is_in_the_package_and_small() -> None:
    import os

    path = shipped_model_path()
    assert os.path.isfile(path) and os.path.getsize(path) < 5 * 1024 * 1024


def test_shipped_model_on_held_out_preset_scenes() -> None:
    """The product's own world (paper 001's set-up, H.264 as recorded), seeds never used in training."""
    from training.evaluate import EVAL_SEED0, evaluate

    det = BallDetector()
    rep = evaluate(det, range(EVAL_SEED0 + 500, EVAL_SEED0 + 503), n_frames=12, h264_share=1.0, preset="begira")
    t = rep.overall
    assert t.tp + t.fn >= 20
    assert t.f1 >= 0.9, (t.precision, t.recall)
    assert t.rmse_px <= 1.5


def test_roi_limits_the_detections() -> None:
    from training.dataset import render_clip
    from training.evaluate import EVAL_SEED0

    clip = render_clip(EVAL_SEED0 + 501, n_frames=8, h264_share=0.0, preset="begira")
    det = BallDetector()
    full = det.detect(clip.frames)
    ball = [d for i, row in enumerate(full) for d in row if clip.centers[i] is not None
            and np.hypot(d.u - clip.centers[i][0], d.v - clip.centers[i][1]) < 4]
    assert ball, "the ball is found without a roi"
    u, v = ball[0].u, ball[0].v
    away = (0, 0, 64, 64) if u > 200 or v > 200 else (1000, 600, 200, 100)
    assert all(not row for row in det.detect(clip.frames, roi=away))
    for row in det.detect(clip.frames, roi=(int(u) - 150, int(v) - 150, 300, 300)):
        assert all(int(u) - 150 <= d.u < int(u) + 150 and int(v) - 150 <= d.v < int(v) + 150 for d in row)


def test_a_stream_of_frames_gives_the_whole_window_detection() -> None:
    """Frames pushed one at a time while they decode: the proposals, the network's hits (in
    batches cut where a whole-window run cuts them) and the detections of the finished list."""
    from training.dataset import render_clip
    from training.evaluate import EVAL_SEED0

    from appliance.analysis.detector import _gather_crops

    clip = render_clip(EVAL_SEED0 + 502, n_frames=12, h264_share=1.0, preset="begira")
    det = BallDetector(params=DetectorParams(batch=7))  # several batches, one of them partial
    gray = clip.frames
    h, w = gray[0].shape
    whole_props = propose(gray, (0, 0, w, h), det.params)
    crops, owners = _gather_crops(gray, whole_props)
    assert len(owners) > 2 * det.params.batch
    whole_hits = det._run_model(crops, owners)
    stream = det.stream()
    for g in gray:
        stream.push(g)
    got = stream.finish()
    assert stream._hits == whole_hits and stream._proposals == len(owners)
    assert [[(d.u, d.v, d.radius_px, d.score) for d in row] for row in got] == \
        [[(d.u, d.v, d.radius_px, d.score) for d in row] for row in det.detect(gray)]
    assert sum(len(row) for row in got) > 0


def test_detection_while_decoding_raises_the_decoders_error_and_stops_it() -> None:
    from appliance.analysis.streaming import detect_while_decoding

    frames, _ = disc_clip(64, 40, 4.0, vx=12, seed=2)
    det = BallDetector()
    closed = []

    def decoder(fail_at: int | None):
        try:
            for i, f in enumerate(frames):
                if i == fail_at:
                    raise UsageError("the clip breaks off", hint="cut it again")
                yield f
        finally:
            closed.append(True)

    timings: dict[str, float] = {}
    got, dets = detect_while_decoding(decoder(None), det, lambda f: f, timings)
    assert len(got) == len(frames) and len(dets) == len(frames) and {"decode", "detect"} <= set(timings)
    with pytest.raises(UsageError, match="breaks off"):
        detect_while_decoding(decoder(3), det, lambda f: f, {})

    def refuse(g: np.ndarray) -> None:
        raise UsageError(f"calibrated for another size than {g.shape[1]}x{g.shape[0]}", hint="recalibrate")

    closed.clear()
    with pytest.raises(UsageError, match="128x80"):
        detect_while_decoding(decoder(None), det, lambda f: f, {}, check_first=refuse)
    assert closed == [True]  # the decoder was stopped, its cleanup ran


def test_the_histogram_median_is_numpys_median() -> None:
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays

    from appliance.analysis.detector import _median_u8

    @settings(max_examples=300, deadline=None)
    @given(arrays(np.uint8, st.tuples(st.integers(1, 60), st.integers(1, 60))))
    def same(a: np.ndarray) -> None:
        assert _median_u8(a) == float(np.median(a.astype(np.float32)))

    same()
