"""V4L2 driver overhead per frame at 1080p50, beside a plain numpy copy of the same frame.

The real driver (drivers/v4l2.py) runs on the fake device (hw_mocks/v4l2_device.py). Each frame is
made ready by the fake *before* the clock starts, so the figure is "buffer ready → Frame delivered"
(select, DQBUF, building the Frame, QBUF of the previous buffer) — including the fake's own ioctl
emulation, which a kernel does faster. Allocations are measured with tracemalloc: the bytes
allocated at peak inside one read() (steady state: no pixel memory, only the small Frame record)
and the net growth over the run.
"""

from __future__ import annotations

import statistics
import time
import tracemalloc

import numpy as np

from drivers.v4l2 import V4L2Camera
from hw_mocks.v4l2_device import FakeFormat, FakeV4L2, FakeV4L2Device

W, H, FPS = 1920, 1080, 50.0
N_TIME, N_ALLOC, WARMUP = 300, 100, 20


class _Still:
    """A fixed picture: rendering is not what is measured."""

    def __init__(self) -> None:
        self.img = (np.arange(W * H, dtype=np.uint32) % 251).astype(np.uint8).reshape(H, W)

    def __call__(self, t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray:
        return self.img


def _measure(fourcc: str, copy: bool = False) -> dict[str, float]:
    dev = FakeV4L2Device("/dev/video0", formats=[FakeFormat(fourcc, fourcc, [(W, H)])], frame_rates=(FPS,), source=_Still(), record=False)
    with FakeV4L2(dev), V4L2Camera("bench", "/dev/video0", width=W, height=H, pixel_format=fourcc, fps=FPS, copy=copy) as cam:
        cam.start()
        frame = None
        for _ in range(WARMUP):
            dev.produce()
            frame = cam.read()
        read_ns: list[int] = []
        copy_ns: list[int] = []
        for _ in range(N_TIME):
            dev.produce()
            t0 = time.perf_counter_ns()
            frame = cam.read()
            t1 = time.perf_counter_ns()
            kept = frame.data.copy()  # the baseline: one plain copy of the same frame
            t2 = time.perf_counter_ns()
            read_ns.append(t1 - t0)
            copy_ns.append(t2 - t1)
            del kept
        # Allocations, in a separate pass (tracemalloc slows everything down).
        tracemalloc.start()
        # preallocated, so the bookkeeping itself does not grow the traced memory
        read_peak = np.zeros(N_ALLOC, np.int64)
        copy_peak = np.zeros(N_ALLOC, np.int64)
        start_bytes, _ = tracemalloc.get_traced_memory()
        for i in range(N_ALLOC):
            dev.produce()
            before, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            frame = cam.read()
            _, peak = tracemalloc.get_traced_memory()
            read_peak[i] = peak - before
            before, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            kept = frame.data.copy()
            _, peak = tracemalloc.get_traced_memory()
            copy_peak[i] = peak - before
            del kept
        assert frame is not None
        frame_bytes = frame.data.nbytes
        frame = None  # a copy made under tracing would otherwise count as growth
        end_bytes, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        stats = cam.stats()
    return {
        "frame_bytes": float(frame_bytes),
        "read_median_us": statistics.median(read_ns) / 1e3,
        "read_p99_us": float(np.percentile(read_ns, 99)) / 1e3,
        "copy_median_us": statistics.median(copy_ns) / 1e3,
        "read_alloc_bytes": float(np.median(read_peak)),
        "copy_alloc_bytes": float(np.median(copy_peak)),
        "net_growth_bytes_per_frame": (end_bytes - start_bytes) / N_ALLOC,
        "dropped": float(stats.frames_dropped),
    }


def main() -> int:
    print(f"V4L2 driver (fake device), {W}x{H} @ {FPS:g} fps, {N_TIME} timed frames, {N_ALLOC} traced frames")
    print(f"{'format':<7} {'frame':>8} {'read med':>9} {'read p99':>9} {'np.copy':>8} {'ratio':>6} "
          f"{'read alloc':>11} {'copy alloc':>11} {'net/frame':>10}")
    for fourcc, copy in (("YUYV", False), ("GREY", False), ("YUYV", True)):
        r = _measure(fourcc, copy)
        label = fourcc + ("+cp" if copy else "")
        ratio = r["read_median_us"] / r["copy_median_us"]
        print(f"{label:<7} {r['frame_bytes'] / 2**20:>6.2f}MB {r['read_median_us']:>7.1f}us {r['read_p99_us']:>7.1f}us "
              f"{r['copy_median_us']:>6.0f}us {ratio:>6.3f} {r['read_alloc_bytes']:>9.0f} B {r['copy_alloc_bytes']:>9.0f} B "
              f"{r['net_growth_bytes_per_frame']:>8.1f} B")
    print("ratio = driver read (buffer ready → Frame) / plain numpy copy of the same frame; "
          "+cp = copy=True (frames own their pixels, as drivers.factory opens them); "
          "frame budget at 50 fps: 20000 us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
