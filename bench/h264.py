"""Grey frames into H.264 MPEG-TS exactly as the recorder writes them, for the benchmarks."""

from __future__ import annotations

import io
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:
    from appliance.config import RecordingConfig


def write_gray_ts(out: str | Path | io.BytesIO, frames: Iterable[np.ndarray], t_ns: Sequence[int], fps: float,
                  width: int, height: int, rec: "RecordingConfig | None" = None) -> None:
    """Encode `frames` (h, w) uint8, stamped with t_ns (PTS relative to the first), into the Y
    plane with the recorder's encoder from `rec` (default: the recorder's default config), as the
    recorder does."""
    import av

    from appliance.config import RecordingConfig
    from appliance.recording.writer import EncoderSettings, GrayFrame

    rec = rec or RecordingConfig()
    tb = Fraction(1, 90000)
    with av.open(out if isinstance(out, io.BytesIO) else str(out), "w", format="mpegts") as container:
        st = container.add_stream("libx264", rate=int(round(fps)))
        st.width, st.height, st.pix_fmt = width, height, "yuv420p"
        st.codec_context.options = EncoderSettings.from_config(rec).x264_options(fps)
        gray = GrayFrame(width, height)
        for img, t in zip(frames, t_ns):
            f = gray.load(img)
            f.pts, f.time_base = ((t - t_ns[0]) * 9 + 50_000) // 100_000, tb
            for p in st.encode(f):
                container.mux(p)
        for p in st.encode():
            container.mux(p)
