"""Renderer speed: ms per 720p frame (begira and rally, with blur, noise, players) beside the cost of a
plain numpy copy of a frame, a 3 s 720p50 clip end to end (issue bar: < 10 s), MockCamera's
simulated frame rate, and what two mock cameras give one process's capture threads with their frames
rendered in those threads against on sensor processes of their own (hw_mocks.render_process).
"""

from __future__ import annotations

import tempfile
import time

import numpy as np


def _ms_per_frame(world, times_ns: list[int]) -> float:
    rng = np.random.default_rng(0)
    world.render(times_ns[0], rng=rng)  # warm the static layers and noise bank
    t = time.perf_counter()
    for tn in times_ns:
        world.render(tn, rng=rng)
    return (time.perf_counter() - t) / len(times_ns) * 1e3


def _two_cameras_fps(sensor_process: bool, seconds: float = 4.0) -> float:
    """Frames/s two MockCameras give together, each read as fast as it goes by its own thread of
    one process (the daemon's capture threads), on 640x360 rally worlds (the ten-rally test's size until 2026-12-24; 960x540 since)."""
    import functools
    import threading

    from hw_mocks.camera import MockCamera
    from hw_mocks.presets import make_world

    cams = []
    for view in ("a", "b"):
        factory = functools.partial(make_world, "rally", 2, camera=view, width=640, height=360, period_s=2.5)
        cams.append(MockCamera(factory(), name=view, realtime=False, world_factory=factory if sensor_process else None))
    counts = [0, 0]
    for cam in cams:
        cam.open()
        cam.start()
        cam.read()  # warm
    stop = threading.Event()

    def run(i: int) -> None:
        while not stop.is_set():
            cams[i].read()
            counts[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    time.sleep(seconds)
    stop.set()
    for th in threads:
        th.join()
    elapsed = time.perf_counter() - t
    for cam in cams:
        cam.shutdown()
    return sum(counts) / elapsed


def main() -> int:
    from hw_mocks.camera import MockCamera
    from hw_mocks.presets import make_world
    from hw_mocks.render import render_clip

    frame = np.zeros((720, 1280), np.uint8)
    n = 200
    t = time.perf_counter()
    for _ in range(n):
        frame.copy()
    copy_ms = (time.perf_counter() - t) / n * 1e3

    t = time.perf_counter()
    world = make_world("begira", 1)
    init_s = time.perf_counter() - t
    tb = world.bounces()[0].t_ns
    times = [tb - 1_000_000_000 + i * 20_000_000 for i in range(100)]  # the ball in view most of the time
    begira_ms = _ms_per_frame(world, times)
    rally = make_world("rally", 1)
    rally_ms = _ms_per_frame(rally, [i * 20_000_000 for i in range(100, 200)])

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        clip = render_clip(make_world("begira", 2), d, 3.0)
        clip_s = time.perf_counter() - t

    cam = MockCamera(make_world("rally", 3), realtime=False)
    cam.open()
    cam.start()
    t = time.perf_counter()
    for _ in range(100):
        cam.read()
    mock_fps = 100 / (time.perf_counter() - t)

    in_thread_fps = _two_cameras_fps(False)
    in_process_fps = _two_cameras_fps(True)

    print(f"numpy copy of a 720p frame (baseline): {copy_ms:.3f} ms")
    print(f"world set-up (begira 720p):            {init_s:.2f} s")
    print(f"render begira 720p, ball in view:      {begira_ms:.2f} ms/frame  ({begira_ms / copy_ms:.0f}x a copy; target <= 8 ms)")
    print(f"render rally 720p, 2 players:          {rally_ms:.2f} ms/frame  ({rally_ms / copy_ms:.0f}x a copy)")
    print(f"3 s 720p50 clip, render + x264 + truth: {clip_s:.2f} s for {clip.n_frames} frames (issue bar < 10 s)")
    print(f"MockCamera simulated read, 720p:       {mock_fps:.0f} fps (realtime needs 50)")
    print("two MockCameras 640x360 read by two threads of one process (the daemon's capture; realtime needs 100):")
    print(f"  rendered in the reading threads (baseline): {in_thread_fps:.0f} frames/s together")
    print(f"  rendered on their sensor processes:         {in_process_fps:.0f} frames/s together "
          f"(ratio {in_process_fps / in_thread_fps:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
