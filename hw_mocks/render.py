"""Render a world to a clip: H.264 in MPEG-TS (PyAV), truth.json and marks.json.

PTS are the frames' mid-exposure world times at 90 kHz; a keyframe every gop_s with SPS/PPS
repeated on each, so a cut starting at any keyframe decodes (see shared/NOTES.md).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from appliance.errors import CourtsideError
from appliance.log import log_event
from hw_mocks.scene import BounceTruth, CourtWorld, FrameTruth, frame_times_ns

log = logging.getLogger("courtside.hw_mocks.render")
TS_HZ = 90_000


@dataclass
class RenderedClip:
    clip: Path
    truth: Path
    marks: Path
    n_frames: int
    fps: float
    bounces: list[BounceTruth] = field(default_factory=list)


def render_frames(
    world: CourtWorld,
    t_ns_list: list[int],
    exposure_us: float | None = None,
    gain_db: float | None = None,
    seed: int | None = None,
) -> tuple[list[np.ndarray], list[FrameTruth]]:
    """Frames (uint8 gray) and their truth at the given mid-exposure world times; noise seeded per frame."""
    base = world.config.seed if seed is None else seed
    frames, truths = [], []
    for i, t in enumerate(t_ns_list):
        rng = np.random.default_rng([base, i, 0xF0])
        frames.append(world.render(int(t), exposure_us, gain_db, rng).copy())
        truths.append(world.frame_truth(int(t), exposure_us, gain_db))
    return frames, truths


def ts_pts(t_ns: int) -> int:
    """Nanoseconds → 90 kHz ticks (rounded)."""
    return (int(t_ns) * 9 + 50_000) // 100_000


def render_clip(
    world: CourtWorld,
    out_dir: str | Path,
    duration_s: float,
    fps: float | None = None,
    crf: int = 18,
    gop_s: float = 0.5,
    t0_ns: int = 0,
    exposure_us: float | None = None,
    gain_db: float | None = None,
    marks_noise_px: float = 0.0,
    preset: str = "ultrafast",
) -> RenderedClip:
    """Write clip.ts, truth.json and marks.json for [t0_ns, t0_ns + duration_s) into out_dir."""
    import av  # heavy; only when rendering a clip

    cfg = world.config
    fps = float(fps or cfg.fps)
    exposure_us = cfg.exposure_us if exposure_us is None else float(exposure_us)
    gain_db = cfg.gain_db if gain_db is None else float(gain_db)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CourtsideError(f"cannot create {out}: {exc.strerror}", hint="choose a writable --out directory") from exc
    n = max(1, int(round(duration_s * fps)))
    times = frame_times_ns(fps, n, t0_ns)
    clip_path, truth_path, marks_path = out / "clip.ts", out / "truth.json", out / "marks.json"
    cam = world.camera
    gop = max(1, int(round(gop_s * fps)))
    container = av.open(str(clip_path), mode="w", format="mpegts",
                        options={"mpegts_flags": "resend_headers", "flush_packets": "1"})
    try:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height = cam.width, cam.height
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, TS_HZ)
        stream.codec_context.time_base = Fraction(1, TS_HZ)
        stream.options = {
            "crf": str(crf),
            "preset": preset,
            "g": str(gop),
            "keyint_min": str(gop),
            "bf": "0",
            "x264-params": f"repeat-headers=1:scenecut=0:keyint={gop}:min-keyint={gop}",
        }
        truths: list[dict[str, Any]] = []
        for i, t in enumerate(times):
            rng = np.random.default_rng([cfg.seed, i, 0xF0])
            img = world.render(t, exposure_us, gain_db, rng)
            frame = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
            frame.pts = ts_pts(t)
            frame.time_base = Fraction(1, TS_HZ)
            for pkt in stream.encode(frame):
                container.mux(pkt)
            d = world.frame_truth(t, exposure_us, gain_db).to_dict()
            truths.append({"index": i, **d})
        for pkt in stream.encode(None):
            container.mux(pkt)
    finally:
        container.close()
    t1 = times[-1] + int(1e9 / fps)
    bounces = world.bounces(times[0], t1)
    doc = {**world.truth_header(), "fps": fps, "frames": truths, "bounces": [b.to_dict() for b in bounces]}
    truth_path.write_text(json.dumps(doc, indent=1))
    marks = world.marks(marks_noise_px, np.random.default_rng([cfg.seed, 0x3A]))
    marks_path.write_text(json.dumps(marks, indent=1))
    log_event(log, "clip_rendered", path=str(clip_path), frames=n, fps=fps, bounces=len(bounces))
    return RenderedClip(clip_path, truth_path, marks_path, n, fps, bounces)
