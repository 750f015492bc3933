"""The daemon's measurement of one camera hands the measurement each frame's own exposure from the
recording's index (the track refinement models blur as velocity × exposure)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import appliance.analysis.measure as measure
import appliance.recording.reader as reader
from appliance.config import CameraConfig, Config
from appliance.daemon import pipeline
from appliance.daemon.analysis_worker import AnalysisJob
from appliance.recording.index import IndexRecord
from appliance.recording.reader import DecodedFrame


def _decoded(exposures: list[float]) -> list[DecodedFrame]:
    gray = np.zeros((36, 64), np.uint8)
    return [DecodedFrame(gray, IndexRecord(k, k * 1800, 10**9 + k * 20_000_000, 0, 0, 0, k == 0, e, 6.0))
            for k, e in enumerate(exposures)]


@pytest.mark.parametrize("exposures, want", [
    ([2000.0, 2000.0, 1000.0, 1000.0], [2000.0, 2000.0, 1000.0, 1000.0]),  # `shutter` applied mid-window
    ([2000.0, 0.0, 1000.0, 1000.0], [2000.0, 1000.0, 1000.0, 1000.0]),  # a repaired record: the median
    ([0.0, 0.0, 0.0, 0.0], None),  # nothing known: the refinement is skipped
])
def test_each_frame_is_measured_with_its_own_exposure(monkeypatch, tmp_path: Path, exposures, want) -> None:
    seen: dict[str, Any] = {}

    def fake_measure_frames(frames, t_ns, cal, court, method, **kw):
        seen.update(kw, t_ns=list(t_ns), n=len(frames))
        return measure.Measurement(verdict="NO_BOUNCE", bounce=None, reason="no_ball", timings_ms=kw["timings"])

    monkeypatch.setattr(reader, "wait_until_recorded", lambda *a, **k: True)
    monkeypatch.setattr(reader, "extract", lambda *a, **k: _decoded(exposures))
    monkeypatch.setattr(measure, "measure_frames", fake_measure_frames)
    monkeypatch.setattr(pipeline, "_calibration", lambda cam: object())
    cam = CameraConfig(name="a", driver="mock", calibration=str(tmp_path / "calib.json"))
    cfg = Config(cameras=[cam])
    cfg.recording.dir = str(tmp_path / "rec")
    job = AnalysisJob(1, 2 * 10**9, "cli", ["a"], 1.0, 0.2, str(tmp_path))
    out = pipeline._measure_camera(cfg, cam, job, lambda: None)
    assert seen["n"] == 4 and seen["t_ns"] == [10**9 + k * 20_000_000 for k in range(4)]
    assert seen["exposure_us"] == want
    assert out["refined"] is False  # the fake measurement ran no refinement, and the record says so
