"""Decode and detect at once: the decoder's frames go to the detector as they come.

The decoder (libavcodec, which releases the GIL) runs on a thread and the detector works on each
frame as it arrives (BallDetector.stream), so the two share the cores instead of taking turns.
On the 2-core box a 3 s 720p50 window (CAVLC) took 0.9–1.0 s decoded, then detected, and
0.7–0.85 s this way: the gain is bounded by the CPU the two need together (~1.1 s).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, TypeVar

import numpy as np

T = TypeVar("T")
_END = object()


@dataclass(frozen=True)
class _Failed:
    error: BaseException


class _WholeWindow:
    """The stream of a detector that only has detect(frames): it runs on the finished window."""

    def __init__(self, detector: Any) -> None:
        self._detector, self._frames = detector, []  # type: ignore[var-annotated]

    def push(self, frame: np.ndarray) -> None:
        self._frames.append(frame)

    def finish(self) -> list[list[Any]]:
        return self._detector.detect(self._frames)


def detect_while_decoding(items: Iterable[T], detector: Any, gray_of: Callable[[T], np.ndarray],
                          timings: dict[str, float], decode_key: str = "decode",
                          check_first: Callable[[np.ndarray], None] | None = None,
                          ) -> tuple[list[T], list[list[Any]]]:
    """Run `items` (a decoder's frames) on a thread and detect each frame as it arrives
    (BallDetector.stream): the decoder and the detector share the cores instead of taking turns.
    Returns the items and the detections, the same as detecting the finished list. Whatever the
    decoder or `check_first` (called with the first frame, e.g. to refuse a calibration of
    another image size before any work) raises is raised here, and the decoder is stopped.
    timings: `decode_key` (the decoder's wall time) and `detect` (the detector's own time; the two
    overlap)."""
    q: "queue.Queue[Any]" = queue.Queue(maxsize=32)  # bounded: a stalled detector holds few frames
    stop = threading.Event()
    t0 = time.perf_counter()

    def produce() -> None:
        it = iter(items)
        try:
            for item in it:
                if stop.is_set():
                    break
                q.put(item)
        except BaseException as exc:  # handed to the consumer, raised there
            q.put(_Failed(exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()  # a generator's finally (the reader's held segments) runs now
            timings[decode_key] = (time.perf_counter() - t0) * 1e3
            q.put(_END)

    thread = threading.Thread(target=produce, name="decode", daemon=True)
    thread.start()
    stream = detector.stream() if hasattr(detector, "stream") else _WholeWindow(detector)
    got: list[T] = []
    busy = 0.0
    error: BaseException | None = None
    try:
        while True:
            item = q.get()
            if item is _END:
                break
            if isinstance(item, _Failed):
                error = item.error
                continue
            gray = gray_of(item)
            if not got and check_first is not None:
                check_first(gray)
            got.append(item)
            t1 = time.perf_counter()
            stream.push(gray)
            busy += time.perf_counter() - t1
    except BaseException:
        stop.set()
        while q.get() is not _END:  # let the decoder finish its put and stop
            pass
        raise
    finally:
        thread.join()
    if error is not None:
        raise error
    t1 = time.perf_counter()
    detections = stream.finish() if got else []
    timings["detect"] = (busy + time.perf_counter() - t1) * 1e3
    return got, detections
