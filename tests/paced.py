"""The loop side of the MAVLink tests: frames delivered in real time, as a camera gives them
(:class:`PacedSource`), and when each frame was scored (:class:`Recorder`). Apart from
``mavlink_peers`` so that the autopilot stand-in process stays light (no OpenCV)."""

from __future__ import annotations

import time

import numpy as np

from vismem.core.sources import Frame, FrameSource


class PacedSource(FrameSource):
    """Frames delivered at ``fps`` in real time (a camera), for ``seconds``; ends like a file."""

    kind = "test"

    def __init__(self, images: list[np.ndarray], fps: float, seconds: float) -> None:
        super().__init__("paced")
        self.images, self.period, self.count = images, 1.0 / fps, int(seconds * fps)
        self.index, self.start = 0, None

    @property
    def fps(self) -> float:
        return 1.0 / self.period

    def read(self, timeout: float | None = None) -> Frame | None:
        if self._closed or self.index >= self.count:
            return None
        if self.start is None:
            self.start = time.perf_counter()
        delay = self.start + self.index * self.period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        frame = Frame(self.index, self.images[self.index % len(self.images)], self.index * self.period)
        self.index += 1
        return frame


class Recorder:
    """A frame listener noting when each frame finished, whether it was an event and geotagged."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def on_frame(self, result) -> None:
        self.rows.append(
            {
                "frame": result.frame.index,
                "clock": time.perf_counter(),
                "wall": time.time(),
                "total_ms": result.latency_ms["total_ms"],
                "event": result.event,
                "score": result.score,
                "geotagged": result.geotag is not None,
            }
        )
