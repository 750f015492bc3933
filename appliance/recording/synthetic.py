"""Deterministic synthetic gray frames for the recorder's tests and benchmark (no hw_mocks needed).

Each frame shows a smooth seeded texture shifted by the frame number plus a bright moving disk,
so a decoded frame can be matched to the seq it was recorded as.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SyntheticFrame:
    """What Recorder.submit reads from a driver Frame."""

    gray: np.ndarray
    seq: int
    t_ns: int
    exposure_us: float = 2000.0
    gain_db: float = 0.0
    meta: dict = field(default_factory=dict)


class SyntheticSource:
    def __init__(
        self, width: int = 320, height: int = 180, fps: float = 50.0, seed: int = 0, t0_ns: int = 0, noise: int = 0
    ) -> None:
        self.noise, self.seed = noise, seed  # noise: ± grey levels of per-frame sensor noise (big frames)
        rng = np.random.default_rng(seed)
        coarse = rng.integers(0, 256, (height // 8 + 2, width // 8 + 2)).astype(np.float32)
        big = np.kron(coarse, np.ones((8, 8), np.float32))[:height, :width]
        # A cheap blur keeps x264 honest (pure noise is unrepresentative and slow to encode).
        k = np.ones(5, np.float32) / 5
        big = np.apply_along_axis(lambda r: np.convolve(r, k, "same"), 1, big)
        big = np.apply_along_axis(lambda c: np.convolve(c, k, "same"), 0, big)
        self.background = big.astype(np.uint8)
        self.width, self.height, self.fps, self.t0_ns = width, height, fps, t0_ns
        yy, xx = np.mgrid[0:height, 0:width]
        self._yy, self._xx = yy, xx

    def image(self, seq: int) -> np.ndarray:
        img = np.roll(self.background, 3 * seq, axis=1).copy()
        cx = (7 * seq) % self.width
        cy = self.height // 2 + int(self.height / 4 * np.sin(seq / 9.0))
        r = max(3, self.height // 20)
        img[(self._xx - cx) ** 2 + (self._yy - cy) ** 2 <= r * r] = 250
        if self.noise:
            n = np.random.default_rng((self.seed, seq)).integers(-self.noise, self.noise + 1, img.shape)
            img = np.clip(img.astype(np.int16) + n, 0, 255).astype(np.uint8)
        return img

    def t_ns(self, seq: int) -> int:
        return self.t0_ns + round(seq * 1e9 / self.fps)

    def frame(self, seq: int) -> SyntheticFrame:
        return SyntheticFrame(self.image(seq), seq, self.t_ns(seq), exposure_us=1000.0 + seq, gain_db=seq % 7)


def make_config(rec_dir: str, **overrides: object) -> object:
    """A RecordingConfig for tests: small segments, the default encoder, no free-space floor."""
    from appliance.config import RecordingConfig

    values = dict(dir=str(rec_dir), segment_s=2.0, gop_s=0.5, preset="ultrafast", tune="zerolatency", crf=23, bitrate_kbps=0,
                  max_bytes=10 * 1024**3, max_age_h=24.0, min_free_mb=0, queue_frames=64)
    values.update(overrides)
    return RecordingConfig(**values)


def record_frames(recorder: object, source: SyntheticSource, seqs: "list[int] | range", *, queue_room: int = 8) -> None:
    """Submit frames, waiting for queue room so nothing is dropped (tests want exact counts)."""
    import time

    for s in seqs:
        while recorder.stats().queue_depth >= recorder.stats().queue_capacity - queue_room:
            time.sleep(0.002)
        recorder.submit(source.frame(s))


def record_synthetic(rec_dir: str, seed: int, n_frames: int = 300, *, camera: str = "cam0", width: int = 320,
                     height: int = 180, fps: float = 50.0, t0_ns: int = 0) -> SyntheticSource:
    """Record frames 0..n_frames-1 of a SyntheticSource with make_config's test settings (2 s
    segments: 100 frames at 50 fps) and close the recorder; returns the source, which knows every
    frame."""
    from appliance.recording.recorder import Recorder

    src = SyntheticSource(width, height, fps, seed=seed, t0_ns=t0_ns)
    rec = Recorder(camera, make_config(rec_dir), width, height, fps)
    rec.start()
    record_frames(rec, src, range(n_frames))
    rec.close()
    return src
