"""Recorder benchmark: figures, not assertions.

- sustained encode+mux+index fps and CPU % for 1080p50 and 720p50, beside the `ffmpeg` CLI
  encoding the same raw frames to TS with the same x264 settings in the same run (ratio);
- two 720p50 recorders at once, paced in real time: queue growth and drops;
- trigger → first decoded frame of a window (p50/p95), and a 3 s 720p50 window extracted and
  decoded, both from the segment being written;
- RSS drift over a paced 720p50 recording (default 30 s; `--rss-seconds 600` for the 10 minutes).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from appliance.config import RecordingConfig
from appliance.recording.reader import extract, latest_record
from appliance.recording.recorder import Recorder
from appliance.recording.synthetic import SyntheticFrame, SyntheticSource, make_config
from appliance.recording.writer import EncoderSettings

FPS = 50.0


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _pool(w: int, h: int, n: int = 25) -> list[np.ndarray]:
    src = SyntheticSource(w, h, FPS, seed=1, noise=2)
    return [src.image(i) for i in range(n)]


def _frames(pool: list[np.ndarray], n: int, t0: int) -> list[SyntheticFrame]:
    return [SyntheticFrame(pool[i % len(pool)], i, t0 + round(i * 1e9 / FPS)) for i in range(n)]


def _wait_idle(rec: Recorder) -> None:
    while rec.stats().queue_depth:
        time.sleep(0.002)


def ours(rec_dir: Path, cfg: RecordingConfig, w: int, h: int, n: int) -> tuple[float, float]:
    pool = _pool(w, h)
    frames = _frames(pool, n, 10**12)
    rec = Recorder(f"b{w}", make_config(rec_dir, **_enc(cfg), segment_s=600.0, queue_frames=100), w, h, FPS)
    rec.start()
    t, c = time.perf_counter(), _cpu_s()
    for f in frames:
        while rec.stats().queue_depth >= 90:
            time.sleep(0.001)
        rec.submit(f)
    rec.close()
    wall, cpu = time.perf_counter() - t, _cpu_s() - c
    return n / wall, 100 * cpu / wall


def ffmpeg_cli(tmp: Path, cfg: RecordingConfig, w: int, h: int, n: int) -> tuple[float, float]:
    pool = _pool(w, h)
    raw = tmp / f"raw{w}.gray"
    with open(raw, "wb") as f:
        for i in range(n):
            f.write(pool[i % len(pool)].tobytes())
    enc = EncoderSettings.from_config(cfg)
    rate = ["-b:v", f"{enc.bitrate_kbps}k"] if enc.bitrate_kbps else ["-crf", str(enc.crf)]
    cmd = ["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "gray", "-s", f"{w}x{h}", "-r", str(FPS),
           "-i", str(raw), "-c:v", "libx264", "-preset", enc.preset, *rate, "-profile:v", "high",
           "-pix_fmt", "yuv420p", "-g", str(enc.keyint(FPS)), "-x264-params", enc.x264_params(FPS),
           "-flush_packets", "1", "-f", "mpegts", str(tmp / f"ff{w}.ts")]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    raw.unlink()
    return n / wall, 100 * cpu / wall


def _enc(cfg: RecordingConfig) -> dict:
    return dict(preset=cfg.preset, crf=cfg.crf, bitrate_kbps=cfg.bitrate_kbps, gop_s=cfg.gop_s)


class Paced:
    """Feeds a recorder in real time (50 fps, sensor times from CLOCK_MONOTONIC)."""

    def __init__(self, rec: Recorder, w: int, h: int) -> None:
        self.rec, self.pool = rec, _pool(w, h)
        self.stop = threading.Event()
        self.max_queue = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        seq, period = 0, 1 / FPS
        t_next = time.monotonic()
        while not self.stop.is_set():
            t_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            self.rec.submit(SyntheticFrame(self.pool[seq % len(self.pool)], seq, t_ns))
            self.max_queue = max(self.max_queue, self.rec.stats().queue_depth)
            seq += 1
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))


def two_cameras(rec_dir: Path, cfg: RecordingConfig, seconds: float) -> str:
    recs = [Recorder(f"two{i}", make_config(rec_dir, **_enc(cfg), segment_s=60.0), 1280, 720, FPS) for i in range(2)]
    feeds = [Paced(r, 1280, 720) for r in recs]
    c, t = _cpu_s(), time.perf_counter()
    for r, f in zip(recs, feeds):
        r.start()
        f.thread.start()
    time.sleep(seconds)
    for f in feeds:
        f.stop.set()
        f.thread.join()
    cpu = 100 * (_cpu_s() - c) / (time.perf_counter() - t)
    lines = []
    for r, f in zip(recs, feeds):
        st = r.stats()
        lines.append(f"  {st.camera}: submitted {st.frames_submitted}, dropped_by_queue {st.dropped_by_queue}, "
                     f"max queue {f.max_queue}/{st.queue_capacity}, lag {st.encoder_lag_ms:.0f} ms")
        r.close()
    return f"two 720p50 at once, paced {seconds:.0f} s: CPU {cpu:.0f} %\n" + "\n".join(lines)


def live_reads(rec_dir: Path, cfg: RecordingConfig, trials: int) -> str:
    rec = Recorder("live", make_config(rec_dir, **_enc(cfg), segment_s=60.0), 1280, 720, FPS)
    rec.start()
    feed = Paced(rec, 1280, 720)
    feed.thread.start()
    try:
        time.sleep(4.0)
        rng = np.random.default_rng(0)
        first_ms = []
        for _ in range(trials):
            last = latest_record(rec_dir, "live")
            t_from = last.t_ns - int(rng.uniform(0.2, 3.0) * 1e9)
            t = time.perf_counter()
            extract(rec_dir, "live", t_from, t_from + 19_000_000)  # the first frame of a window
            first_ms.append((time.perf_counter() - t) * 1e3)
            time.sleep(0.05)
        windows = []
        for _ in range(3):
            last = latest_record(rec_dir, "live")
            t = time.perf_counter()
            got = extract(rec_dir, "live", last.t_ns - 3_000_000_000 + 1, last.t_ns)
            windows.append((time.perf_counter() - t, len(got)))
    finally:
        feed.stop.set()
        feed.thread.join()
        rec.close()
    p50, p95 = np.percentile(first_ms, [50, 95])
    w = ", ".join(f"{s:.3f} s ({n} frames)" for s, n in windows)
    return (f"trigger -> first decoded frame (live 720p50 segment, {trials} trials): p50 {p50:.1f} ms, "
            f"p95 {p95:.1f} ms (target < 50 ms)\n"
            f"3 s 720p50 window extracted+decoded from the live segment: {w} (target < 0.6 s)")


def _rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def rss_drift(rec_dir: Path, cfg: RecordingConfig, seconds: float) -> str:
    rec = Recorder("rss", make_config(rec_dir, **_enc(cfg), segment_s=min(60.0, max(5.0, seconds / 4))), 1280, 720,
                   FPS)
    rec.start()
    feed = Paced(rec, 1280, 720)
    feed.thread.start()
    samples = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(1.0)
        samples.append(_rss_mb())
    feed.stop.set()
    feed.thread.join()
    rec.close()
    warm = max(1, len(samples) // 6)  # skip the start (x264 and numpy pools settle)
    base = np.mean(samples[warm : warm + 3])
    end = np.mean(samples[-3:])
    return (f"RSS over a {seconds:.0f} s paced 720p50 recording (segments rotating): start {base:.1f} MB, "
            f"end {end:.1f} MB, drift {end - base:+.1f} MB (target < 5 MB over 10 min)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-1080", type=int, default=150)
    ap.add_argument("--frames-720", type=int, default=250)
    ap.add_argument("--two-seconds", type=float, default=10.0)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--rss-seconds", type=float, default=30.0, help="600 for the full 10-minute run")
    ap.add_argument("--preset", help="x264 preset instead of the config default")
    args = ap.parse_args(argv)
    cfg = RecordingConfig()
    if args.preset:
        cfg.preset = args.preset
    print(f"settings: preset {cfg.preset}, crf {cfg.crf}, bitrate_kbps {cfg.bitrate_kbps}, gop {cfg.gop_s} s, "
          f"High profile yuv420p; {os.cpu_count()} CPUs; ffmpeg CLI is Debian's (its own libx264 build)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_rec_"))
    try:
        for (w, h), n in (((1920, 1080), args.frames_1080), ((1280, 720), args.frames_720)):
            fps, cpu = ours(tmp / "ours", cfg, w, h, n)
            ffps, fcpu = ffmpeg_cli(tmp, cfg, w, h, n)
            print(f"{h}p: recorder {fps:.1f} fps ({fps / FPS:.2f}x real time, CPU {cpu:.0f} %), "
                  f"ffmpeg CLI {ffps:.1f} fps (CPU {fcpu:.0f} %), ratio {fps / ffps:.2f} (target >= 0.9)")
        print(two_cameras(tmp / "two", cfg, args.two_seconds))
        print(live_reads(tmp / "live", cfg, args.trials))
        print(rss_drift(tmp / "rss", cfg, args.rss_seconds))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
