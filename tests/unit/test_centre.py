"""The centre network: its patches, its loading errors, and its centres on held-out renders."""

from __future__ import annotations

import os

import numpy as np
import pytest

from appliance.analysis.centre import CentreNet, patch_stack, shipped_centre_model_path
from appliance.analysis.detector import BallDetector, DetectorParams, ModelError
from appliance.errors import UsageError


def test_a_patch_is_the_three_frames_and_replicates_edges_and_ends() -> None:
    frames = [np.arange(40 * 50, dtype=np.int64).reshape(40, 50).astype(np.uint8) + k for k in range(3)]
    inside = patch_stack(frames, 1, 5, 4, size=8)
    assert inside.shape == (3, 8, 8) and inside.dtype == np.uint8
    assert np.array_equal(inside[1], frames[1][4:12, 5:13]) and np.array_equal(inside[2], frames[2][4:12, 5:13])
    first = patch_stack(frames, 0, -3, 36, size=8)  # past the left and the bottom edge; frame 0 has no previous one
    assert np.array_equal(first[0], first[1])
    assert np.array_equal(first[1][:, 0], first[1][:, 3])  # the columns left of the frame copy its column 0
    assert np.array_equal(first[1][-1], frames[0][39, np.clip(np.arange(-3, 5), 0, 49)])


def test_a_missing_or_misshapen_centre_model_is_a_typed_error(tmp_path) -> None:
    with pytest.raises(ModelError) as exc:
        CentreNet(str(tmp_path / "nope.onnx"))
    assert "centre_model" in exc.value.hint
    with pytest.raises(ModelError, match="expected"):
        CentreNet(shipped_model_path_of_the_detector())  # the detector's network takes 48x48 crops
    with pytest.raises(ModelError) as exc:
        BallDetector(centre_model_path=str(tmp_path / "nope.onnx"))
    assert "centre" in exc.value.message and exc.value.hint
    with pytest.raises(UsageError, match="net or refined"):
        BallDetector(params=DetectorParams(centre="middle"))


def shipped_model_path_of_the_detector() -> str:
    from appliance.analysis.detector import shipped_model_path

    return shipped_model_path()


def test_the_shipped_centre_model_is_in_the_package_and_small() -> None:
    path = shipped_centre_model_path()
    assert os.path.isfile(path) and os.path.getsize(path) < 5 * 1024 * 1024


def test_the_centre_network_follows_where_the_patch_was_cut() -> None:
    """The same frozen ball seen through patches cut a few pixels apart: the same centre in the
    frame, near the truth (held-out scenes at 1/4000 s, raw frames)."""
    from training.dataset import render_clip
    from training.evaluate import EVAL_SEED0

    net = CentreNet()
    errors = []
    for seed in range(EVAL_SEED0 + 503, EVAL_SEED0 + 508):
        clip = render_clip(seed, n_frames=8, h264_share=0.0, preset="begira",
                           world_options={"exposure_us": 250.0, "lighting": 420.0})
        i = next(k for k in range(1, 7) if clip.centers[k] is not None)
        u, v = clip.centers[i]
        got = net.centres(clip.frames, [(i, u + du, v + dv) for du in (-1.6, 0.0, 1.6) for dv in (-1.6, 0.0, 1.6)])
        assert got.shape == (9, 2)
        assert np.max(np.hypot(got[:, 0] - got[4, 0], got[:, 1] - got[4, 1])) < 0.35
        errors.append(np.hypot(got[4, 0] - u, got[4, 1] - v))
    assert np.sqrt(np.mean(np.square(errors))) < 0.4, errors
    assert net.centres(clip.frames, []).shape == (0, 2)


def test_look_again_takes_the_centre_network_s_centres_near_the_detector_s() -> None:
    from appliance.analysis.centre import look_again
    from appliance.analysis.tracker import TrackPoint

    class Shifted:
        def __init__(self) -> None:
            self.asked: list[tuple[int, float, float]] = []

        def centres(self, gray, hits):
            self.asked += list(hits)
            return np.array([(u + 0.4, v - 0.3) if i != 2 else (u + 3.0, v) for i, u, v in hits])

    pts = [TrackPoint(frame=i, t_ns=i * 20_000_000, u=10.0 * i, v=5.0, radius_px=3.0, score=0.9) for i in range(4)]
    net = Shifted()
    got = look_again([np.zeros((8, 8), np.uint8)] * 4, pts, net)
    assert net.asked == [(p.frame, p.u, p.v) for p in pts]
    assert [(q.u, q.v) for q in got] == [(0.4, 4.7), (10.4, 4.7), (20.0, 5.0), (30.4, 4.7)]  # frame 2: 3 px off, kept
    assert all(q.radius_px == 3.0 and q.score == 0.9 and q.t_ns == p.t_ns for p, q in zip(pts, got))
    assert look_again([], pts, None) == pts and look_again([], [], net) == []


def test_a_detector_without_the_second_look_has_no_centre_network() -> None:
    assert BallDetector(second_look=False).centre_net is None
    assert isinstance(BallDetector().centre_net, CentreNet)
