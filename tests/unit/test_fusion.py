"""Combining the cameras' bounces into one call."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from appliance.daemon.fusion import fuse, shown_camera

COURT = dict(line_width_mm=50.0, contact_radius_mm=12.0, line_touch="in")


def _b(d: float, half: float, t_ns: int = 10**9) -> dict:
    return {"t_ns": t_ns, "distance_to_line_mm": d, "ci95_mm": [d - half, d + half]}


def test_agreeing_cameras_are_weighted_by_their_certainty_and_narrow_the_interval() -> None:
    f = fuse({"a": _b(30.0, 10.0), "b": _b(36.0, 20.0)}, **COURT)
    assert f is not None and f.cameras == ["a", "b"] and f.reason is None
    # weights 1/σ²: 4:1 for a
    assert f.distance_to_line_mm == pytest.approx((4 * 30.0 + 36.0) / 5)
    assert f.ci95_mm[1] - f.ci95_mm[0] == pytest.approx(2 * 10.0 / np.sqrt(1.25), rel=1e-6)
    assert f.verdict == "OUT"


def test_the_fused_interval_covers_the_truth_as_often_as_promised() -> None:
    rng = np.random.default_rng(5)
    truth, covered = 20.0, 0
    for _ in range(2000):
        s_a, s_b = rng.uniform(2, 10), rng.uniform(2, 10)
        f = fuse({"a": _b(truth + rng.normal(0, s_a), 1.96 * s_a), "b": _b(truth + rng.normal(0, s_b), 1.96 * s_b)},
                 **COURT)
        covered += f.ci95_mm[0] <= truth <= f.ci95_mm[1]
    assert 0.93 < covered / 2000 < 0.97  # disagreements (disjoint intervals) widen, not narrow


def test_contradicting_cameras_are_called_on_the_hull_of_their_intervals() -> None:
    # both far inside: whichever camera is right the ball is IN; the disagreement is said
    f = fuse({"a": _b(-1430.0, 80.0), "b": _b(-330.0, 90.0)}, **COURT)
    assert f.verdict == "IN" and f.distance_to_line_mm == pytest.approx(-1430.0)  # the more certain camera's
    assert f.ci95_mm == (-1510.0, -240.0)
    assert "disagree" in f.reason and "a -1430" in f.reason and "b -330" in f.reason
    # a camera each side of the boundary (12 mm, line_touch "in"): no confident call
    split = fuse({"a": _b(-20.0, 6.0), "b": _b(40.0, 8.0)}, **COURT)
    assert split.verdict == "TOO_CLOSE_TO_CALL" and split.ci95_mm == (-26.0, 48.0) and "disagree" in split.reason
    # both OUT but the hull reaches over the boundary: no confident call either
    near = fuse({"a": _b(15.0, 4.0), "b": _b(60.0, 10.0)}, **COURT)
    assert near.verdict == "TOO_CLOSE_TO_CALL" and near.ci95_mm == (11.0, 70.0)


def test_one_camera_alone_keeps_its_call_and_other_bounces_are_not_mixed_in() -> None:
    only = fuse({"a": _b(-60.0, 10.0)}, **COURT)
    assert only.verdict == "IN" and only.distance_to_line_mm == pytest.approx(-60.0) and only.cameras == ["a"]
    apart = fuse({"a": _b(-60.0, 10.0), "b": _b(300.0, 20.0, t_ns=10**9 + 400_000_000)}, **COURT)
    assert apart.cameras == ["a"] and apart.verdict == "IN"
    assert fuse({}, **COURT) is None


def test_the_shown_camera_is_the_most_certain_one_with_a_bounce() -> None:
    def m(sigma_mm: float | None) -> SimpleNamespace:
        return SimpleNamespace(bounce=None if sigma_mm is None else SimpleNamespace(sigma_mm=sigma_mm))

    assert shown_camera([m(9.0), m(4.0), m(6.0)]) == 1
    assert shown_camera([None, m(None), m(7.0)]) == 2  # not measured, no bounce, a bounce
    assert shown_camera([m(None), None]) is None
    assert shown_camera([]) is None
