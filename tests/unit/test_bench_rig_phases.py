"""bench.rig_phases: the e2e rig's shots at many frame-clock phases."""

from __future__ import annotations

import argparse
import inspect

import numpy as np
import pytest


def test_the_bench_sets_up_the_shots_as_the_rig_does():
    import bench.rig_phases as B
    from tests.e2e import rig

    params = inspect.signature(rig.sim_config).parameters
    assert (B.SEED, B.PERIOD_S) == (rig.SEED, params["period_s"].default)
    assert (B.BEFORE_S, B.AFTER_S, B.PRESS_AFTER_S) == (params["before_s"].default, params["after_s"].default,
                                                        rig.PRESS_AFTER_S)
    assert (B.WIDTH, B.HEIGHT) == (960, 540)  # the rig's default size (COURTSIDE_E2E_SIZE unset)
    first = int(np.ceil((rig.STARTUP_S + B.BEFORE_S - B.PRESS_AFTER_S) / B.PERIOD_S - 0.4))  # as Rig.__init__
    assert B.FIRST_SHOT == first
    from tests.e2e.test_daemon import RALLIES, TOLERANCE_MM

    assert (B.RALLIES, B.TOLERANCE_MM) == (RALLIES, TOLERANCE_MM)
    from appliance.config import RecordingConfig

    assert B.GOP_FRAMES == round(RecordingConfig().gop_s * 50.0)


def test_the_report_counts_misses_and_missing_calls_against_the_bound():
    from bench.rig_phases import Draw, report

    draws = [Draw(1, p, 10.0, 5000.0, {"call": e, "a": e, "b": None}) for p, e in enumerate([1.0, -2.0, 12.0, 4.0])]
    draws += [Draw(2, p, -50.0, 3000.0, {"call": e, "a": None, "b": e}) for p, e in enumerate([0.5, None, -4.0, 9.9])]
    text = report(draws)
    assert "calls beyond 10 mm (or none): 2 of 8" in text
    assert "56.2 %" in text  # (1 - 1/4) for each shot
    row = next(line for line in text.splitlines() if line.startswith("   1"))
    assert row.split()[-5:] == ["4", "4.75", "10.8", "12.0", "1"]  # n, mean |error|, P95, max, beyond
    never = report(draws + [Draw(3, 0, 5.0, 4000.0, {"call": None, "a": None, "b": None})])  # a shot never called
    assert never.endswith("rates): 0.0 %") and "3 of 9" in never


def test_shots_are_the_ten_rallies_only():
    from bench.rig_phases import _shots

    assert _shots("7") == [7] and _shots("1-10") == list(range(1, 11))
    for bad in ("0", "11", "3-12"):
        with pytest.raises(argparse.ArgumentTypeError):
            _shots(bad)


def test_size_is_width_by_height():
    from bench.rig_phases import _size

    assert _size("1280x720") == (1280, 720) and _size("960X540") == (960, 540)
    for bad in ("960", "x540", "960x", "axb", "100x50"):
        with pytest.raises(argparse.ArgumentTypeError):
            _size(bad)
