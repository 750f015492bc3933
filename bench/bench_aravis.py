"""Aravis driver overhead at 1080p against `arv-fake-gv-camera-0.8` (loopback, private netns).

Figures: driver time from "buffer popped from the stream" to "Frame returned by read()", Python
allocations per frame in steady state (tracemalloc: numpy's pixel allocations are traced), the
frame rate the fake camera reached on loopback with 1500-byte packets, and beside them a plain
numpy copy of the same frame measured in the same run.

    .venv/bin/python bench/bench_aravis.py            (re-runs itself inside `unshare -n`)
"""

from __future__ import annotations

import json
import statistics
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WIDTH, HEIGHT, FPS = 1920, 1080, 50.0
N_FRAMES = 150


class _TimedStream:
    """Stands in front of the Aravis stream to stamp the moment a buffer is handed over."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.popped_ns = 0

    def timeout_pop_buffer(self, timeout_us: int) -> Any:
        buffer = self._stream.timeout_pop_buffer(timeout_us)
        self.popped_ns = time.perf_counter_ns()
        return buffer

    def push_buffer(self, buffer: Any) -> None:
        self._stream.push_buffer(buffer)

    def get_info_uint64_by_name(self, name: str) -> int:
        return self._stream.get_info_uint64_by_name(name)


def _inside() -> dict[str, Any]:
    import numpy as np

    from drivers.aravis import AravisCamera
    from hw_mocks.aravis_fake import FakeGvCamera

    with FakeGvCamera():
        cam = AravisCamera("127.0.0.1", name="bench", width=WIDTH, height=HEIGHT, fps=FPS,
                           exposure_us=2000.0, n_buffers=16)
        cam.open()
        cam.start()
        timed = _TimedStream(cam._stream)
        cam._stream = timed  # bench-only hook: the driver reads its stream through this attribute
        for _ in range(10):  # warm-up: pool primed, clock offset settled
            cam.read(2.0)
        # Pass 1, timing (tracemalloc off: it slows every allocation).
        overhead_ns: list[int] = []
        t0 = time.monotonic()
        first_seq = last_seq = None
        for _ in range(N_FRAMES):
            frame = cam.read(2.0)
            overhead_ns.append(time.perf_counter_ns() - timed.popped_ns)
            first_seq = frame.seq if first_seq is None else first_seq
            last_seq = frame.seq
            del frame
        wall_s = time.monotonic() - t0
        # Pass 2, allocations.
        tracemalloc.start()
        for _ in range(5):
            cam.read(2.0)
        base_current, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(N_FRAMES // 3):
            frame = cam.read(2.0)
            del frame
        current, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        stats = cam.stats()
        frame = cam.read(2.0)
        data = frame.data
        cam.close()

    # The baseline: one plain numpy copy of the same frame, same process, same run.
    copy_ns: list[int] = []
    tracemalloc.start()
    tracemalloc.reset_peak()
    copy_base, _ = tracemalloc.get_traced_memory()
    for _ in range(N_FRAMES):
        t = time.perf_counter_ns()
        c = data.copy()
        copy_ns.append(time.perf_counter_ns() - t)
        del c
    _, copy_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "width": WIDTH, "height": HEIGHT, "requested_fps": FPS, "frames": N_FRAMES,
        "reached_fps": (last_seq - first_seq) / wall_s if wall_s > 0 else 0.0,
        "delivered_fps": N_FRAMES / wall_s,
        "dropped": stats.frames_dropped, "n_failures": stats.extra.get("n_failures"),
        "n_underruns": stats.extra.get("n_underruns"),
        "overhead_us_median": statistics.median(overhead_ns) / 1e3,
        "overhead_us_p95": sorted(overhead_ns)[int(0.95 * len(overhead_ns))] / 1e3,
        "alloc_peak_bytes_per_frame_cycle": peak - base_current,
        "alloc_net_bytes_per_frame": (current - base_current) / (N_FRAMES // 3),
        "copy_us_median": statistics.median(copy_ns) / 1e3,
        "copy_alloc_peak_bytes": copy_peak - copy_base,
        "frame_bytes": int(np.prod(data.shape)),
    }


def main() -> int:
    if "--inside" in sys.argv:
        print(json.dumps(_inside()))
        return 0
    from hw_mocks.aravis_fake import netns_unavailable_reason, run_in_private_netns

    reason = netns_unavailable_reason()
    if reason:
        print(f"bench_aravis: skipped ({reason})")
        return 0
    proc = run_in_private_netns([sys.executable, __file__, "--inside"], timeout_s=120, cwd=str(ROOT))
    if proc.returncode != 0:
        print(proc.stderr[-2000:], file=sys.stderr)
        return 1
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"aravis {r['width']}x{r['height']} Mono8 over loopback, packet size 1500, {r['frames']} frames")
    print(f"  camera rate reached: {r['reached_fps']:.1f} fps of {r['requested_fps']:g} requested "
          f"(dropped {r['dropped']}, failed buffers {r['n_failures']}, underruns {r['n_underruns']})")
    print(f"  driver overhead buffer-ready → Frame: median {r['overhead_us_median']:.1f} µs, "
          f"p95 {r['overhead_us_p95']:.1f} µs")
    print(f"  allocations: peak {r['alloc_peak_bytes_per_frame_cycle']} B above steady state, "
          f"net {r['alloc_net_bytes_per_frame']:.1f} B/frame (frame is {r['frame_bytes']} B)")
    print(f"  baseline numpy copy of the frame: median {r['copy_us_median']:.1f} µs, "
          f"allocates {r['copy_alloc_peak_bytes']} B")
    ratio = r["overhead_us_median"] / r["copy_us_median"] if r["copy_us_median"] else float("nan")
    print(f"  ratio driver overhead / numpy copy: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
