"""The online loop: frames in, interest out, the memory learning as it goes (paper section V-C).

Per frame: preprocess exactly as the manifest says, encode, then one fused step graph that
reads the memory, scores the frame and writes it (read before write: a frame never explains
itself). The level is the smoothed score; an event policy decides which frames are
interesting; interesting frames are saved with their density map and handed to listeners
(MAVLink, logs). The memory state stays inside onnxruntime and is checkpointed on a timer and
at exit.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from vismem.runtime.bundle import Bundle, load_bundle
from vismem.runtime.engine import EncoderEngine, MemoryEngine
from vismem.runtime.events import EventPolicy, LevelSmoother, RankPolicy, ThresholdPolicy
from vismem.runtime.outputs import AnnotatedVideoWriter, JsonlLog, LatencyStats, save_event_jpeg
from vismem.runtime.preprocess import Preprocessor
from vismem.runtime.sources import Frame, FrameSource

log = logging.getLogger(__name__)
NORM_EPS = 1e-8


def density_map(feature: np.ndarray, readout: np.ndarray) -> np.ndarray:
    """Per-cell novelty (paper VI-F): 1 - cosine over channels between x and its recall, (h, w)."""
    inner = (feature * readout).sum(axis=0)
    norms = np.maximum(np.linalg.norm(feature, axis=0), NORM_EPS) * np.maximum(np.linalg.norm(readout, axis=0), NORM_EPS)
    return 1.0 - inner / norms


@dataclass
class FrameResult:
    """What the loop concluded about one frame."""

    frame: Frame
    t: float  # seconds: video time for files, wall-clock for live sources
    score: float
    level: float
    event: str | None  # the policy's reason, or None
    latency_ms: dict[str, float]
    feature: np.ndarray = field(repr=False)
    readout: np.ndarray = field(repr=False)
    image_path: Path | None = None


class FrameListener(Protocol):
    """Anything that wants each frame's result (the MAVLink link, a GUI, a test)."""

    def on_frame(self, result: FrameResult) -> None: ...


@dataclass
class LoopOptions:
    """Settings of the online loop that are not in the bundle."""

    window: int = 3
    policy: str = "threshold"  # or "rank"
    threshold: float = 0.25
    min_gap_s: float = 1.0
    budget_per_minute: int | None = None
    rank_top_k: int = 1
    rank_window: int = 100
    log_path: Path | None = None
    events_dir: Path | None = None
    video_path: Path | None = None
    max_frames: int | None = None
    online_writes: bool = True  # False: the paper's "no online learning" ablation
    int8: bool = False


def build_policy(options: LoopOptions) -> EventPolicy:
    if options.policy == "rank":
        return RankPolicy(options.rank_top_k, options.rank_window, min_gap_s=options.min_gap_s,
                          budget_per_minute=options.budget_per_minute)
    return ThresholdPolicy(options.threshold, min_gap_s=options.min_gap_s, budget_per_minute=options.budget_per_minute)


class OnlineLoop:
    """One bundle, one memory, frames from any source; ``process`` one frame or ``run`` a source."""

    def __init__(
        self,
        bundle: Bundle | str | Path,
        memory: MemoryEngine | None = None,
        options: LoopOptions | None = None,
        providers: list[str] | None = None,
        threads: int | None = None,
    ) -> None:
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.options = options or LoopOptions()
        self.preprocess = Preprocessor(self.bundle.input)
        self.encoder = EncoderEngine(self.bundle, providers, threads, int8=self.options.int8)
        self.memory = memory or MemoryEngine(self.bundle, self.bundle.initial_state(), providers, threads)
        self.smoother = LevelSmoother(self.options.window)
        self.policy = build_policy(self.options)
        self.latency = LatencyStats()
        self.listeners: list[FrameListener] = []
        self.frames = 0
        self.events = 0
        self.dropped = 0
        self.stop_requested = False
        self._log = JsonlLog(self.options.log_path) if self.options.log_path else None
        self._events_log = None
        if self.options.events_dir:
            self.options.events_dir.mkdir(parents=True, exist_ok=True)
            self._events_log = JsonlLog(self.options.events_dir / "events.jsonl")
        self._video: AnnotatedVideoWriter | None = None

    # ------------------------------------------------------------------ one frame

    def process(self, frame: Frame, t: float) -> FrameResult:
        """Score one frame and let the memory learn it."""
        start = time.perf_counter()
        image = self.preprocess(frame.image)
        prepared = time.perf_counter()
        feature = self.encoder(image)
        encoded = time.perf_counter()
        if self.options.online_writes:
            read, _ = self.memory.observe(feature)
        else:
            read = self.memory.read(feature)
        stepped = time.perf_counter()
        level = self.smoother.update(read.score)
        event = self.policy.decide(frame.index, t, level)
        latency = {
            "preprocess_ms": 1e3 * (prepared - start),
            "encoder_ms": 1e3 * (encoded - prepared),
            "memory_ms": 1e3 * (stepped - encoded),
        }
        result = FrameResult(frame, t, read.score, level, event, latency, feature[0], read.readout[0])
        if event:
            self.events += 1
            result.image_path = self._save_event(result)
        latency["total_ms"] = 1e3 * (time.perf_counter() - start)
        for stage, value in latency.items():
            self.latency.add(stage.removesuffix("_ms"), value)
        self.frames += 1
        self._record(result)
        for listener in self.listeners:
            listener.on_frame(result)
        return result

    def _save_event(self, result: FrameResult) -> Path | None:
        if not self.options.events_dir:
            return None
        path = self.options.events_dir / f"frame_{result.frame.index:06d}.jpg"
        save_event_jpeg(path, result.frame.image, density_map(result.feature, result.readout))
        return path

    def _record(self, result: FrameResult) -> None:
        record = {
            "frame": result.frame.index,
            "t": round(result.t, 4),
            "score": result.score,
            "level": result.level,
            "event": result.event is not None,
            **{key: round(value, 3) for key, value in result.latency_ms.items()},
        }
        if self._log:
            self._log.write(record)
        if result.event and self._events_log:
            self._events_log.write({**record, "reason": result.event, "image": str(result.image_path) if result.image_path else None,
                                    "wall_time": time.time()})
        if self.options.video_path:
            if self._video is None:
                height, width = result.frame.image.shape[:2]
                self._video = AnnotatedVideoWriter(self.options.video_path, 25.0, (width, height))
            threshold = getattr(self.policy, "threshold", None)
            self._video.write(result.frame.image, result.level, threshold, result.event is not None)

    # ------------------------------------------------------------------ a whole source

    def run(self, source: FrameSource, on_idle: Callable[[], None] | None = None, idle_s: float = 0.5) -> None:
        """Process frames until the source ends, ``max_frames`` or ``stop_requested``.

        ``on_idle`` runs at least every ``idle_s`` seconds even when a live source is silent
        (checkpoints, heartbeats), and after every frame.
        """
        fps = source.fps or 25.0
        while not self.stop_requested:
            if self.options.max_frames is not None and self.frames >= self.options.max_frames:
                break
            frame = source.read(timeout=idle_s)
            if frame is None:
                if not source.live:
                    break
                if on_idle:
                    on_idle()
                continue
            if source.live:
                t = frame.timestamp
            elif frame.pos_ms is not None and frame.pos_ms > 0:
                t = frame.pos_ms / 1e3
            else:
                t = frame.index / fps
            self.process(frame, t)
            self.dropped = source.dropped
            if on_idle:
                on_idle()

    def close(self) -> None:
        for output in (self._log, self._events_log, self._video):
            if output is not None:
                output.close()
