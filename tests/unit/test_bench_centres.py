"""The accuracy bench's figure for the centres the fit used: errors against the world's truth."""

from __future__ import annotations

import numpy as np

from appliance.analysis.bounce import Observations


def test_centre_errors_measure_each_point_against_the_true_centre_within_the_fits_window():
    from bench.accuracy import CENTRE_WINDOW_FRAMES, SEEN_S, centre_errors, frame_times
    from hw_mocks.presets import make_world

    world = make_world("begira", 1000, players=0, seen_s=SEEN_S)
    truth = world.bounces()[0]
    t_ns = frame_times(truth.t_ns, world.config.fps, np.random.default_rng(1))
    seen = [i for i, t in enumerate(t_ns) if world.frame_truth(t).center_px is not None]
    uv = np.array([world.frame_truth(t_ns[i]).center_px for i in seen], float)
    k = seen[len(seen) // 2]
    uv[len(seen) // 2] += [0.3, -0.4]  # one centre 0.5 px off
    obs = Observations(np.array(seen), np.array([t_ns[i] for i in seen], np.int64), uv, np.full(len(seen), 5.0))
    rows = np.array(centre_errors(world, t_ns, obs, truth.t_ns, world.config.fps))
    period_ns = 1e9 / world.config.fps
    inside = [i for i in seen if abs(t_ns[i] - truth.t_ns) <= CENTRE_WINDOW_FRAMES * period_ns]
    assert len(rows) == len(inside)  # the points outside the fit's window are not counted
    err = dict(zip(inside, rows[:, 0]))
    assert abs(err.pop(k) - 0.5) < 1e-3
    assert max(err.values()) < 1e-3
    assert np.all(rows[:, 1] > 1.0)  # a 1/500 s shutter blurs a 20-30 m/s ball over several px
    assert np.all(np.diff(rows[:, 2]) > 0)  # frames from the contact, in order
    cam = np.asarray(world.camera.center_mm, float)
    dist_m = [np.linalg.norm(np.subtract(world.frame_truth(t_ns[i]).center_mm, cam)) / 1000.0 for i in inside]
    assert np.allclose(rows[:, 3], dist_m, atol=1e-3) and np.all((rows[:, 3] > 0.5) & (rows[:, 3] < 15.0))


def test_the_centre_summary_splits_by_blur_and_by_distance():
    from bench.accuracy import CaseResult, centre_summary

    rows = [[0.1, 0.5, 0.0, 3.0], [0.2, 2.0, 1.0, 6.0], [0.3, 5.0, 2.0, 9.0], [9.0, 2.0, 3.0, 6.0]]
    case = CaseResult(seed=0, distance_from_camera_mm=6000.0, truth_mm=0.0, players=0,
                      results={"ballistic": {"centres": rows}}, seconds=0.0)
    text = centre_summary([case])
    assert "under 1 px 0.100 px (1)" in text and "1-4 px 0.200 px (1)" in text and "4 px and more 0.300 px (1)" in text
    assert "under 5 m 0.100 px (1)" in text and "5-8 m 0.200 px (1)" in text and "8 m and more 0.300 px (1)" in text
    assert "1 more than" in text  # the 9 px point (another object) is left out of every group
