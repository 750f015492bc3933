"""One TS segment: gray frames → libx264 (PyAV) → MPEG-TS file + its index.

Why it is built this way:
- The muxer writes through `_CountingFile` (our file object over a raw fd) with
  `flush_packets=1`, so after each `mux()` every byte of that frame is in the file (a reader
  never lags a 256 KiB buffer) and the byte count before the call is the offset of the frame's
  first TS packet (PAT/PMT included, which FFmpeg emits before every keyframe).
- x264 runs with `repeat-headers` (SPS/PPS at every IDR), no B-frames (decode order = display
  order, so an index record per packet is an index record per frame), fixed keyint, no scenecut.
- PTS come from the sensor timestamps (90 kHz, relative to the segment's first frame), so a
  dropped frame leaves a gap instead of shifting every later frame.
- Frames are encoded as yuv420p with flat chroma: gray 4:0:0 H.264 does not play everywhere.
  One VideoFrame is reused: its chroma is set once and only the luma is copied in per frame
  (x264 copies the picture into its own buffers inside encode(), so the next frame may overwrite it).
- Default tune zerolatency (no lookahead): a frame is muxed and indexed by the call that encodes
  it, so readers see it at once and kill -9 loses only what waits in the recorder's queue.
"""

from __future__ import annotations

import errno
import fractions
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from appliance.log import log_event
from appliance.recording.errors import DiskFull
from appliance.recording.index import IndexHeader, IndexRecord, IndexWriter, current_boot_id, pts_from_t_ns
from appliance.recording.segments import SegmentFiles, hold

log = logging.getLogger("appliance.recording.writer")

TIME_BASE = fractions.Fraction(1, 90_000)


@dataclass(frozen=True)
class EncoderSettings:
    preset: str = "ultrafast"
    crf: int = 20  # RecordingConfig.crf says why
    bitrate_kbps: int = 0  # 0: constant quality (crf)
    gop_s: float = 0.5
    tune: str = "zerolatency"  # "" for none
    entropy: str = "cavlc"  # or "cabac"
    threads: int = 0  # x264 threads; 0: x264's choice from the CPU count

    @classmethod
    def from_config(cls, rec_cfg: object) -> "EncoderSettings":
        return cls(
            preset=str(getattr(rec_cfg, "preset", cls.preset)),
            crf=int(getattr(rec_cfg, "crf", cls.crf)),
            bitrate_kbps=int(getattr(rec_cfg, "bitrate_kbps", cls.bitrate_kbps)),
            gop_s=float(getattr(rec_cfg, "gop_s", cls.gop_s)),
            tune=str(getattr(rec_cfg, "tune", cls.tune)),
            entropy=str(getattr(rec_cfg, "entropy", cls.entropy)),
            threads=int(getattr(rec_cfg, "threads", cls.threads)),
        )

    def keyint(self, fps: float) -> int:
        return max(1, round(self.gop_s * fps))

    def x264_params(self, fps: float) -> str:
        k = self.keyint(fps)
        # 8x8dct keeps the stream High profile even with ultrafast (which drops it). The entropy
        # coder is set either way, so a slower preset does not switch it behind the config's back:
        # CAVLC by default (RecordingConfig.entropy says why).
        cabac = 1 if self.entropy == "cabac" else 0
        params = f"keyint={k}:min-keyint={k}:scenecut=0:bframes=0:repeat-headers=1:cabac={cabac}:8x8dct=1"
        return params + (f":threads={self.threads}" if self.threads > 0 else "")

    def x264_options(self, fps: float) -> dict[str, str]:
        """The libx264 AVOptions (the ffmpeg CLI takes the same as -preset/-tune/-crf/-x264-params)."""
        opts = {"preset": self.preset, "profile": "high", "x264-params": self.x264_params(fps)}
        if self.tune:
            opts["tune"] = self.tune
        if self.bitrate_kbps <= 0:
            opts["crf"] = str(self.crf)
        return opts


@dataclass(frozen=True, slots=True)
class FrameMeta:
    seq: int
    t_ns: int
    wall_ns: int
    exposure_us: float
    gain_db: float
    submit_ns: int = 0  # CLOCK_MONOTONIC when the recorder got it (for the lag figure)


class _CountingFile:
    """Write-only file object over a raw fd; counts bytes; turns ENOSPC into DiskFull."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.bytes_written = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except OSError as exc:
                if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                    raise DiskFull(f"disk full writing fd {self.fd}", hint="the ring prunes old segments") from exc
                raise
            self.bytes_written += n
            view = view[n:]
        return len(data)


class GrayFrame:
    """One reusable yuv420p VideoFrame with flat chroma; `load(gray)` copies only the luma in."""

    def __init__(self, width: int, height: int) -> None:
        self.frame = av.VideoFrame(width, height, "yuv420p")
        for plane in self.frame.planes[1:]:
            np.frombuffer(plane, np.uint8)[:] = 128
        y = self.frame.planes[0]
        self._y = np.frombuffer(y, np.uint8).reshape(height, y.line_size)[:, :width]

    def load(self, gray: np.ndarray) -> av.VideoFrame:
        self._y[:] = gray
        return self.frame


class SegmentWriter:
    """Encodes frames into one segment. Not thread-safe: one worker thread drives it."""

    def __init__(
        self, files: SegmentFiles, width: int, height: int, fps: float, enc: EncoderSettings, base_t_ns: int
    ) -> None:
        if width % 2 or height % 2:
            raise ValueError(f"frame size {width}x{height}: H.264 4:2:0 needs even sizes")
        self.files = files
        self.width, self.height, self.fps = width, height, fps
        self.base_t_ns = base_t_ns
        self.frames_written = 0
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None
        self.last_record: IndexRecord | None = None
        self.last_submit_ns = 0
        self._last_pts = -1
        self._pending: dict[int, FrameMeta] = {}
        self._closed = False
        self._fd = os.open(files.ts, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        hold(self._fd)  # held open: the ring must not delete it under us
        self._out = _CountingFile(self._fd)
        try:
            self._index = IndexWriter(files.idx, IndexHeader(width, height, fps, current_boot_id(), base_t_ns))
        except BaseException:
            os.close(self._fd)
            raise
        self._container = av.open(self._out, mode="w", format="mpegts", options={"flush_packets": "1"})
        stream = self._container.add_stream("libx264", rate=fractions.Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.time_base = TIME_BASE
        cc = stream.codec_context
        cc.time_base = TIME_BASE
        cc.gop_size = enc.keyint(fps)
        if enc.bitrate_kbps > 0:
            cc.bit_rate = enc.bitrate_kbps * 1000
        cc.options = enc.x264_options(fps)
        self._stream = stream
        self._frame = GrayFrame(width, height)

    @property
    def bytes_written(self) -> int:
        return self._out.bytes_written

    @property
    def pending(self) -> int:
        """Frames inside the encoder (lookahead) that have no index record yet."""
        return len(self._pending)

    def write(self, gray: np.ndarray, meta: FrameMeta) -> list[IndexRecord]:
        """Encode one frame; returns the index records of the frames muxed by this call."""
        pts = pts_from_t_ns(meta.t_ns, self.base_t_ns)
        if pts <= self._last_pts:  # two timestamps within 11 µs: keep PTS strictly increasing
            pts = self._last_pts + 1
        self._last_pts = pts
        frame = self._frame.load(gray)
        frame.pts = pts
        frame.time_base = TIME_BASE
        self._pending[pts] = meta
        if self.first_t_ns is None:
            self.first_t_ns = meta.t_ns
        self.last_t_ns = meta.t_ns
        return self._mux(self._stream.encode(frame))

    def close(self) -> list[IndexRecord]:
        """Flush the encoder, finish the file. Idempotent."""
        if self._closed:
            return []
        records = self._mux(self._stream.encode(None))
        self._container.close()
        self._finish()
        return records

    def abandon(self) -> None:
        """After a failed write (disk full): cut the file back to the last indexed frame."""
        if self._closed:
            return
        try:
            self._container.close()
        except Exception:  # the muxer already failed; its trailer cannot be written anyway
            pass
        end = self.last_record.offset + self.last_record.nbytes if self.last_record else 0
        try:
            os.ftruncate(self._fd, end)
        except OSError:
            pass
        log_event(log, "segment_abandoned", logging.WARNING, path=str(self.files.ts), kept_bytes=end,
                  lost_in_encoder=len(self._pending))
        self._finish()
        if self.last_record is None:  # nothing usable in it: do not leave empty segments behind
            for p in (self.files.idx, self.files.ts):
                p.unlink(missing_ok=True)

    def _finish(self) -> None:
        self._closed = True
        self._pending.clear()
        self._index.close()
        os.close(self._fd)  # releases the hold

    def _mux(self, packets: list[av.Packet]) -> list[IndexRecord]:
        out = []
        for packet in packets:
            offset = self._out.bytes_written
            self._container.mux(packet)
            meta = self._pending.pop(int(packet.pts))
            rec = IndexRecord(
                seq=meta.seq, pts=int(packet.pts), t_ns=meta.t_ns, wall_ns=meta.wall_ns, offset=offset,
                nbytes=self._out.bytes_written - offset, keyframe=bool(packet.is_keyframe),
                exposure_us=meta.exposure_us, gain_db=meta.gain_db,
            )
            self._index.append(rec)
            self.last_record = rec
            self.last_submit_ns = meta.submit_ns
            self.frames_written += 1
            out.append(rec)
        return out


def wall_ns_for(t_ns: int) -> int:
    """CLOCK_REALTIME of a CLOCK_MONOTONIC instant (the sensor time of a frame)."""
    return time.time_ns() - (time.clock_gettime_ns(time.CLOCK_MONOTONIC) - t_ns)
