"""Recorder benchmark: figures, not assertions.

- sustained encode+mux+index fps and CPU % for 1080p50 and 720p50, beside the `ffmpeg` CLI
  encoding the same raw frames to TS with the same x264 settings in the same run (ratio);
- quality of the default against the first version's default (veryfast, CRF 18): PSNR of the
  luma read back through extract, bitrate, encode CPU per frame;
- two 720p50 recorders at once, paced in real time: queue growth and drops;
- trigger → first decoded frame of a window (p50/p95), and a 3 s 720p50 window extracted and
  decoded, both from the segment being written, beside the first reader's way (av.open with its
  stream-info probe, frame threads, a copy of the luma) on the same windows in the same run;
- RSS drift over a paced 720p50 recording (default 30 s; `--rss-seconds 600` for the 10 minutes).

The machine is shared and loaded: absolute figures move with the load, the ratios against the
baselines measured in the same run are what to compare between runs.
"""

from __future__ import annotations

import argparse
import os
import traceback
import resource
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from appliance.config import RecordingConfig
import av

from appliance.recording import reader as reader_mod
from appliance.recording.reader import (
    BoundedReader, clip_to_file, extract, iter_extract, latest_record, plan_window,
)
from appliance.recording.index import read_index
from appliance.recording.recorder import Recorder
from appliance.recording.segments import list_segments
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
    tune = ["-tune", enc.tune] if enc.tune else []
    cmd = ["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "gray", "-s", f"{w}x{h}", "-r", str(FPS),
           "-i", str(raw), "-c:v", "libx264", "-preset", enc.preset, *tune, *rate, "-profile:v", "high",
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
    return dict(preset=cfg.preset, tune=cfg.tune, crf=cfg.crf, bitrate_kbps=cfg.bitrate_kbps, gop_s=cfg.gop_s)


def quality(tmp: Path, cfg: RecordingConfig, n: int = 75) -> str:
    """PSNR of the recorded luma (through Recorder and extract) and its bitrate and encode CPU,
    for the default and for the first version's default (veryfast, CRF 18, no tune), same frames."""
    w, h = 1280, 720
    pool = _pool(w, h)
    rows = []
    for label, enc in (("default", _enc(cfg)), ("veryfast/crf18", dict(preset="veryfast", tune="", crf=18,
                                                                         bitrate_kbps=0, gop_s=cfg.gop_s))):
        d = tmp / f"q-{label.replace('/', '-')}"
        rec = Recorder("q", make_config(d, **enc, segment_s=600.0, queue_frames=n + 10), w, h, FPS)
        rec.start()
        c = _cpu_s()
        for f in _frames(pool, n, 10**12):
            rec.submit(f)
        rec.close()
        cpu_ms = (_cpu_s() - c) / n * 1e3
        got = extract(d, "q", 10**12, 10**12 + n * 20_000_000)
        mse = [np.mean((g.gray.astype(np.float32) - pool[g.record.seq % len(pool)]) ** 2) for g in got]
        psnr = float(np.mean([10 * np.log10(255**2 / max(m, 1e-6)) for m in mse]))
        mbit = rec.stats().bytes_written * 8 / (n / FPS) / 1e6
        rows.append(f"{label} PSNR {psnr:.2f} dB, {mbit:.1f} Mbit/s, {cpu_ms:.1f} ms CPU a frame")
        shutil.rmtree(d, ignore_errors=True)
    return f"720p quality ({n} noisy synthetic frames, decoded by extract): " + "; ".join(rows)


def throughput(tmp: Path, cfg: RecordingConfig, w: int, h: int, n: int) -> str:
    """Ours and the ffmpeg CLI alternately, twice each: the load moves, the ratio of sums less."""
    rows = []
    for _ in range(2):
        rows.append((ours(tmp / "ours", cfg, w, h, n), ffmpeg_cli(tmp, cfg, w, h, n)))
        shutil.rmtree(tmp / "ours", ignore_errors=True)
    fps = 2 / sum(1 / r[0][0] for r in rows)  # frames over total time
    ffps = 2 / sum(1 / r[1][0] for r in rows)
    cpu = np.mean([r[0][1] for r in rows])
    fcpu = np.mean([r[1][1] for r in rows])
    each = "; ".join(f"{a[0]:.0f} vs {b[0]:.0f}" for a, b in rows)
    # Frames per CPU-second moves less with the load than frames per second: what 2 free cores
    # would give is about twice it (x264 keeps both busy).
    per_cpu = fps / (cpu / 100)
    fper_cpu = ffps / (fcpu / 100)
    return (f"{h}p: recorder {fps:.1f} fps ({fps / FPS:.2f}x real time, CPU {cpu:.0f} %, {per_cpu:.0f} frames per "
            f"CPU-second), ffmpeg CLI {ffps:.1f} fps (CPU {fcpu:.0f} %, {fper_cpu:.0f} per CPU-second), "
            f"ratio {fps / ffps:.2f} (target >= 0.9) [runs: {each}]")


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


def first_reader(rec_dir: Path, camera: str, t_from_ns: int, t_to_ns: int) -> int:
    """Baseline: the first reader's way (av.open and its probe, frame threads, luma copied and
    kept, as it returned them)."""
    kept = []
    for part in plan_window(rec_dir, camera, t_from_ns, t_to_ns):
        fd = os.open(part.seg.ts, os.O_RDONLY)
        try:
            part = clip_to_file(part, fd)
            if part is None:
                continue
            by_pts = {int(p): i for i, p in enumerate(part.index.records["pts"][part.first : part.stop], part.first)}
            src = BoundedReader(fd, part.start_offset, part.end_offset)
            with av.open(src, format="mpegts", options=reader_mod._OPEN_OPTIONS) as c:
                stream = c.streams.video[0]
                stream.thread_type = "AUTO"
                for frame in c.decode(stream):
                    i = by_pts.get(frame.pts)
                    if i is None or i < part.wanted:
                        continue
                    plane = frame.planes[0]
                    kept.append(np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[:, : frame.width].copy())
                    if i >= part.stop - 1:
                        break
        finally:
            os.close(fd)
    return len(kept)


def _first_of_window(rec_dir: Path, camera: str, t_from_ns: int, t_to_ns: int) -> int:
    frames = iter_extract(rec_dir, camera, t_from_ns, t_to_ns)
    try:
        next(frames)
    finally:
        frames.close()
    return 1


def _timed(fn, *args) -> tuple[float, int]:
    t = time.perf_counter()
    got = fn(*args)
    return time.perf_counter() - t, got if isinstance(got, int) else len(got)


def live_reads(rec_dir: Path, cfg: RecordingConfig, trials: int) -> str:
    rec = Recorder("live", make_config(rec_dir, **_enc(cfg), segment_s=60.0), 1280, 720, FPS)
    rec.start()
    feed = Paced(rec, 1280, 720)
    feed.thread.start()
    try:
        time.sleep(4.0)
        rng = np.random.default_rng(0)
        first_ms, base_ms = [], []
        for k in range(trials):
            # A window starting at a recorded frame 0.2..3 s old (picked from the live index: the
            # paced feed has jitter). Ours: the first frame out of iter_extract for the whole
            # window; the baseline reads a one-frame window (the least it can do for that frame).
            t = read_index(list_segments(rec_dir / "live")[-1].idx).records["t_ns"]
            t_frame = int(t[np.searchsorted(t, t[-1] - int(rng.uniform(0.2, 3.0) * 1e9))])
            runs = [(_first_of_window, (rec_dir, "live", t_frame, t_frame + 3_000_000_000), first_ms),
                    (first_reader, (rec_dir, "live", t_frame, t_frame), base_ms)]
            for fn, window, out in runs if k % 2 == 0 else runs[::-1]:
                s, n = _timed(fn, *window)
                assert n == 1, f"{fn.__name__} got {n} frames for a one-frame window"
                out.append(s * 1e3)
            time.sleep(0.05)
        windows, base_windows = [], []
        for k in range(6):
            last = latest_record(rec_dir, "live")
            window = (rec_dir, "live", last.t_ns - 3_000_000_000 + 1, last.t_ns)
            pair = [(extract, windows), (first_reader, base_windows)]
            for fn, out in pair if k % 2 == 0 else pair[::-1]:
                out.append(_timed(fn, *window))
    finally:
        feed.stop.set()
        feed.thread.join()
        rec.close()
    p50, p95 = np.percentile(first_ms, [50, 95])
    b50, b95 = np.percentile(base_ms, [50, 95])
    w = ", ".join(f"{s:.3f}" for s, _ in windows) + f" s ({min(n for _, n in windows)}+ frames)"
    bw = ", ".join(f"{s:.3f}" for s, _ in base_windows) + " s"
    ratio = sum(s for s, _ in windows) / sum(s for s, _ in base_windows)
    return (f"trigger -> first decoded frame of a 3 s window (iter_extract, live 720p50 segment, {trials} trials, "
            f"decoder threads "
            f"{reader_mod.DECODE_THREADS}): p50 {p50:.1f} ms, p95 {p95:.1f} ms (target < 50 ms); first reader's way "
            f"p50 {b50:.1f} ms, p95 {b95:.1f} ms; ratio p95 {p95 / b95:.2f}\n"
            f"3 s 720p50 window extracted+decoded from the live segment: {w} (target < 0.6 s); "
            f"first reader's way {bw}; ratio {ratio:.2f}")


def entropy(tmp: Path, cfg: RecordingConfig, reps: int = 2) -> str:
    """Both entropy coders on a noisy sensor picture (the begira world, 1/500 s: what the
    analysis decodes on every trigger): bytes, encode and decode CPU, and whether the decoded
    pictures differ. The throughput rows above use clean synthetic frames (~6 Mbit/s)."""
    import dataclasses

    from appliance.analysis.measure import decode_clip
    from bench.h264 import write_gray_ts
    from hw_mocks.presets import make_world

    world = make_world("begira", 7, players=1, t_contact_s=2.5)
    t_ns = [int(1.0e9) + i * 20_000_000 for i in range(150)]
    renders = [world.render(t) for t in t_ns]
    rows, pictures = [], {}
    for coder in ("cabac", "cavlc") * reps:
        path = tmp / f"entropy_{coder}.ts"
        c0 = _cpu_s()
        write_gray_ts(path, renders, t_ns, 50.0, 1280, 720, dataclasses.replace(cfg, entropy=coder))
        c1 = _cpu_s()
        frames, _ = decode_clip(path)
        c2 = _cpu_s()
        pictures[coder] = frames
        rows.append(f"  {coder.upper()}: {path.stat().st_size / 1e6:.1f} MB ({path.stat().st_size * 8 / 3e6:.0f} Mbit/s), "
                    f"encode {c1 - c0:.2f} s CPU, decode {c2 - c1:.2f} s CPU")
    same = all(np.array_equal(a, b) for a, b in zip(pictures["cabac"], pictures["cavlc"]))
    return ("entropy coder on a noisy 720p50 window (begira world, 150 frames, CRF 20; default "
            f"{RecordingConfig().entropy.upper()}), decoded pictures {'identical' if same else 'DIFFERENT'}:\n" + "\n".join(rows))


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
    depth = []  # queued frames are RSS too (0.9 MB each at 720p): a busy machine shows as a climb
    while time.monotonic() < t_end:
        time.sleep(1.0)
        samples.append(_rss_mb())
        depth.append(rec.stats().queue_depth)
    feed.stop.set()
    feed.thread.join()
    rec.close()
    # Skip only the first 10 s: imports, the first encoder and the queue filling. The heap is
    # trimmed at every rotation, so no longer warm-up is needed (it was ~6 rotations without).
    warm = min(10, len(samples) // 2)
    base = np.mean(samples[warm : warm + 3])
    end = np.mean(samples[-3:])
    tail = samples[warm:]
    slope = np.polyfit(np.arange(len(tail)), tail, 1)[0] * 60  # MB a minute
    return (f"RSS over a {seconds:.0f} s paced 720p50 recording ({len(list_segments(rec_dir / 'rss'))} segments), "
            f"after {warm} s: start {base:.1f} MB, end {end:.1f} MB, drift {end - base:+.1f} MB, "
            f"range {min(tail):.1f}-{max(tail):.1f} MB, trend {slope:+.2f} MB/min "
            f"(target < 5 MB over 10 min; the full figure: --rss-seconds 600)\n"
            f"  highest RSS per minute (MB): {' '.join(f'{max(tail[i:i + 60]):.1f}' for i in range(0, len(tail), 60))}; "
            f"deepest queue {max(depth)} frames, load average {os.getloadavg()[0]:.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-1080", type=int, default=150)
    ap.add_argument("--frames-720", type=int, default=250)
    ap.add_argument("--two-seconds", type=float, default=10.0)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--rss-seconds", type=float, default=30.0, help="600 for the full 10-minute run")
    ap.add_argument("--preset", help="x264 preset instead of the config default")
    ap.add_argument("--tune", help="x264 tune instead of the config default ('' for none)")
    ap.add_argument("--crf", type=int, help="CRF instead of the config default")
    ap.add_argument("--entropy", choices=("cavlc", "cabac"), help="entropy coder instead of the config default")
    ap.add_argument("--only", choices=("throughput", "quality", "entropy", "two_cameras", "live_reads", "rss_drift"),
                    action="append",
                    help="run only these sections (repeatable)")
    ap.add_argument("--decode-threads", choices=("SLICE", "AUTO", "FRAME", "NONE"), help="reader decoder threads")
    args = ap.parse_args(argv)
    cfg = RecordingConfig()
    if args.preset:
        cfg.preset = args.preset
    if args.tune is not None:
        cfg.tune = args.tune
    if args.crf is not None:
        cfg.crf = args.crf
    if args.entropy:
        cfg.entropy = args.entropy
    if args.decode_threads:
        reader_mod.DECODE_THREADS = args.decode_threads
    print(f"settings: preset {cfg.preset}, tune {cfg.tune or 'none'}, crf {cfg.crf}, bitrate_kbps {cfg.bitrate_kbps}, "
          f"gop {cfg.gop_s} s, load average {os.getloadavg()[0]:.1f}, "
          f"High profile ({cfg.entropy.upper()}, 8x8 transform on), yuv420p; {os.cpu_count()} CPUs; ffmpeg CLI is Debian's (its own libx264 build)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_rec_"))
    try:
        sections = [
            (throughput, (tmp, cfg, 1920, 1080, args.frames_1080)),
            (throughput, (tmp, cfg, 1280, 720, args.frames_720)),
            (quality, (tmp, cfg)),
            (two_cameras, (tmp / "two", cfg, args.two_seconds)),
            (live_reads, (tmp / "live", cfg, args.trials)),
            (rss_drift, (tmp / "rss", cfg, args.rss_seconds)),
            (entropy, (tmp, cfg)),  # last: its renders would weigh on the RSS figure's start
        ]
        failed = 0
        sections = [(fn, a) for fn, a in sections if not args.only or fn.__name__ in args.only]
        for fn, fn_args in sections:  # one failing section must not hide the others' figures
            try:
                print(fn(*fn_args), flush=True)
            except Exception:
                failed += 1
                print(f"{fn.__name__}: FAILED\n{traceback.format_exc()}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
