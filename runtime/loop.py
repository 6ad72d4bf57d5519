"""The online loop: frames in, interest out, the memory learning as it goes (paper section V-C).

Per frame: preprocess exactly as the manifest says, encode, then one fused step graph that
reads the memory, scores the frame and writes it (read before write: a frame never explains
itself). The level is the event signal of the score; the event detector (its threshold from a
preflight calibration or the recent history) decides which frames are interesting; interesting
frames are saved with their density map and handed to listeners (MAVLink, a GUI). The memory
state stays inside onnxruntime and is checkpointed on a timer and at exit.

Other threads (the MAVLink link) never touch the memory or the policy directly: they ``post``
a request that ``run`` executes on the loop thread between frames (and while a live source is
silent), so a live parameter change or a command is never concurrent with a frame. The queue
is bounded (a full one refuses), identical waiting requests are merged, and one drain runs only
a few requests for a few milliseconds and none after a stop request: no flood of requests can
keep frames from being scored or a SIGTERM from being honoured.
The loop writes the run records (``vismem.runtime.records``): a FrameRecord per frame, an
EventRecord per interesting frame, geotagged from the ``VehicleState`` the MAVLink receiver
feeds. Listeners only read a result; what they do they publish as their own records
(``publish``), and live changes become AuditRecords (``audit``, on the loop thread). A full or
failing disk never stops the scoring: each output counts what it could not write and tries again
with backoff (``output_health``); the logs are appended to, so a restart keeps every line.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vismem.core.errors import VismemError
from vismem.core.sources import Frame, FrameSource
from vismem.runtime.bundle import Bundle, load_bundle
from vismem.runtime.calibration import DEFAULT_K, ScoreCalibration
from vismem.runtime.engine import MemoryEngine, ReadResult
from vismem.runtime.events import (
    DEFAULT_HISTORY,
    DEFAULT_REARM,
    DEFAULT_SIGNAL,
    DEFAULT_SIGNAL_CELLS,
    DEFAULT_SIGNAL_FRAMES,
    DEFAULT_THRESHOLD_RULE,
    DEFAULT_WARMUP,
    Decision,
    EventDetector,
    EventPolicy,
    EventSignal,
    RankPolicy,
    ThresholdPolicy,
)
from vismem.runtime.inference import FeatureExtractor
from vismem.runtime.outputs import (
    AnnotatedVideoWriter,
    LatencyStats,
    OutputHealth,
    save_event_jpeg,
    video_is_readable,
)
from vismem.runtime.records import (
    AuditRecord,
    EventRecord,
    FrameRecord,
    Record,
    RecordLog,
    event_image_name,
    events_log_in,
    next_image_index,
    set_aside_unreadable,
    unused_path,
)
from vismem.runtime.vehicle import Geotag, VehicleState

_LOG = logging.getLogger(__name__)


@dataclass
class FrameResult:
    """What the loop concluded about one frame."""

    frame: Frame
    t: float  # seconds: video time for files, wall-clock for live sources
    score: float
    level: float  # the event signal (EventSignal) the detector held to its threshold
    reason: str | None  # why the event policy fired; None: not an event
    latency_ms: dict[str, float]
    feature: np.ndarray = field(repr=False)
    score_map: np.ndarray = field(repr=False)  # (h, w): the per-cell novelty the score summarises
    image_path: Path | None = None  # the saved event frame
    geotag: Geotag | None = None  # where the vehicle was, if a fresh position was known
    threshold: float | None = None  # what the level was held to (None: warming up, or the rank policy)

    @property
    def event(self) -> bool:
        """Whether the event policy marked this frame interesting."""
        return self.reason is not None


class FrameListener(Protocol):
    """Anything that wants each frame's result (the MAVLink link, a GUI, a test); it must not change it."""

    def on_frame(self, result: FrameResult) -> None: ...


@dataclass
class LoopOptions:
    """Settings of the online loop that are not in the bundle."""

    smoothing_frames: int = DEFAULT_SIGNAL_FRAMES  # the K of the event signal (events.SIGNAL_KINDS)
    signal: str = DEFAULT_SIGNAL  # the event signal's kind
    signal_cells: int = DEFAULT_SIGNAL_CELLS  # the C of the per-cell signals (local_rise, cell_rise)
    policy: str = "threshold"  # or "rank"
    threshold: float | None = None  # an explicit threshold; None: median + k MAD (calibration or online)
    threshold_k: float = DEFAULT_K
    rearm: float | None = DEFAULT_REARM  # hysteresis (None: none)
    history_frames: int = DEFAULT_HISTORY  # the online threshold's (and the z-score's) history
    threshold_rule: str = DEFAULT_THRESHOLD_RULE  # how calibration and history combine (THRESHOLD_RULES)
    warmup_frames: int = DEFAULT_WARMUP  # no events before this many frames without a calibration
    calibration: ScoreCalibration | None = None  # from the state ('vismem learn'); its score key must match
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
    fp16: bool = False  # the encoder's TensorRT engine in FP16 (FeatureExtractor(fp16=True))
    recent_frames: int = 25  # features kept for "mark the current scene uninteresting"
    turned_recall: str = "off"  # veto a frame about to fire that the memory recalls turned (TURNED_RECALL)
    realtime: bool = False  # pace files and folders at their frame rate (replays, ground-station tests)


#: Requests from other threads that may wait for the loop at most; more are refused, so a flood
#: (of MAVLink commands, say) can never pile up work for the loop thread.
MAX_PENDING_REQUESTS = 64
#: One drain runs at most this many requests, or for about this long, then the next frame is scored.
DRAIN_MAX_REQUESTS = 8
DRAIN_MAX_S = 0.05

#: ``done(outcome, error)``: how a posted request went (its return value, or the exception it raised).
RequestDone = Callable[[Any, Exception | None], None]


class Posted(enum.Enum):
    """What ``OnlineLoop.post`` did with a request."""

    QUEUED = "queued"
    MERGED = "merged"  # into an identical request still waiting: it runs once for both
    REFUSED = "refused"  # the queue is full: the request never runs


@dataclass
class PendingRequest:
    """A request waiting for the loop thread, and everyone waiting for its outcome."""

    action: Callable[[], Any]
    merge_key: Hashable | None = None
    callers: list[RequestDone] = field(default_factory=list)

    def run(self) -> None:
        """Run the action once and tell every caller (loop thread); nothing raised escapes."""
        outcome, error = None, None
        try:
            outcome = self.action()
        except Exception as failure:
            _LOG.exception("request %r from another thread failed", self.action)
            error = failure
        for done in self.callers:
            try:
                done(outcome, error)
            except Exception:
                _LOG.exception("the completion of request %r failed", self.action)


class RequestQueue:
    """The loop's bounded FIFO of requests from other threads; identical ones (same merge key) that
    are still waiting are merged. Thread-safe."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._pending: deque[PendingRequest] = deque()
        self._by_key: dict[Hashable, PendingRequest] = {}
        self._lock = threading.Lock()

    def put(self, action: Callable[[], Any], merge_key: Hashable | None, done: RequestDone | None) -> Posted:
        with self._lock:
            waiting = self._by_key.get(merge_key) if merge_key is not None else None
            if waiting is not None:
                if done is not None:
                    waiting.callers.append(done)
                return Posted.MERGED
            if len(self._pending) >= self.size:
                return Posted.REFUSED
            request = PendingRequest(action, merge_key, [done] if done is not None else [])
            self._pending.append(request)
            if merge_key is not None:
                self._by_key[merge_key] = request
            return Posted.QUEUED

    def take(self) -> PendingRequest | None:
        """The oldest waiting request (no longer mergeable), or None."""
        with self._lock:
            if not self._pending:
                return None
            request = self._pending.popleft()
            if request.merge_key is not None:
                self._by_key.pop(request.merge_key, None)
            return request

    def __len__(self) -> int:
        return len(self._pending)


def event_signal(options: LoopOptions) -> EventSignal:
    """The event signal the loop computes from each frame's raw score and scored cells (kind, K,
    history and C of ``options``)."""
    return EventSignal(options.signal, options.smoothing_frames, options.history_frames, options.signal_cells)


def build_detector(options: LoopOptions, score_key: str) -> EventDetector:
    """The loop's event detector from its options; a calibration of another score (``Bundle.score_key``),
    or one this signal cannot be replayed over, is not used (each said in a warning)."""
    policy: EventPolicy
    if options.policy == "rank":
        policy = RankPolicy(
            options.rank_top_k,
            options.rank_window,
            min_gap_s=options.min_gap_s,
            budget_per_minute=options.budget_per_minute,
        )
    else:
        # the detector sets the policy's threshold every frame; 0.0 only until the first one
        policy = ThresholdPolicy(
            0.0, min_gap_s=options.min_gap_s, budget_per_minute=options.budget_per_minute
        )
    calibration = options.calibration
    if calibration is not None and calibration.score_key != score_key:
        _LOG.warning(
            "the state's calibration is of the %s score, this bundle scores %s: not used",
            calibration.score_key,
            score_key,
        )
        calibration = None
    detector = EventDetector(
        policy,
        event_signal(options),
        threshold=options.threshold,
        k=options.threshold_k,
        rearm=options.rearm,
        calibration=calibration,
        history=options.history_frames,
        warmup=options.warmup_frames,
        rule=options.threshold_rule,
    )
    if calibration is not None and detector.threshold_source == "adaptive":
        needs = "score maps" if detector.signal.uses_cells else "scores"
        _LOG.warning(
            "the state's calibration of the %s signal kept too little to replay through the %s signal "
            "(the held-out frames' %s): not used, 'vismem learn' again records them",
            calibration.signal,
            detector.signal.name,
            needs,
        )
    return detector


#: The turned recall's turns by name (``--turned-recall``), in quarter turns: the half turn recalls a
#: thing seen from the opposite heading, the quarter turns every right-angled heading (on an oblong
#: input the half turn alone: a quarter turn would change its shape).
TURNED_RECALL = {"off": (), "half": (2,), "quarters": (1, 2, 3)}


class OnlineLoop:
    """One bundle, one memory, frames from any source; ``process`` one frame or ``run`` a source."""

    def __init__(
        self,
        bundle: Bundle | str | Path,
        memory: MemoryEngine | None = None,
        options: LoopOptions | None = None,
        providers: list[str] | None = None,
        threads: int | None = None,
        vehicle: VehicleState | None = None,
    ) -> None:
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.options = options or LoopOptions()
        if self.options.turned_recall not in TURNED_RECALL:
            raise ValueError(
                f"turned recall must be one of {', '.join(TURNED_RECALL)}, got {self.options.turned_recall!r}"
            )
        self.extractor = FeatureExtractor(
            self.bundle, providers, threads, int8=self.options.int8, fp16=self.options.fp16
        )
        self.memory = memory or MemoryEngine(self.bundle, self.bundle.initial_state(), providers, threads)
        self.detector = build_detector(self.options, self.bundle.score_key)
        spec, turns = self.bundle.input, TURNED_RECALL[self.options.turned_recall]
        # the bundle and the option are fixed for the run: the turns are worked out once, not per frame
        self._turns = turns if spec.height == spec.width else tuple(q for q in turns if q == 2)
        self.latency = LatencyStats()
        self.listeners: list[FrameListener] = []
        self.frames = 0
        self.events = 0
        self.dropped = 0
        self.stop_requested = False
        self.vehicle = vehicle  # geotags for the records; None: no position source
        self.recent_features: deque[np.ndarray] = deque(maxlen=max(1, int(self.options.recent_frames)))
        self._requests = RequestQueue(MAX_PENDING_REQUESTS)
        self._open_outputs()

    def _open_outputs(self) -> None:
        """Open the logs for appending (a restart keeps the last run's lines) and continue the
        events' image numbering; the video, which cannot be appended to, goes to a free name."""
        options = self.options
        self.first_image_index = 0  # the first CAMERA_IMAGE_CAPTURED index this run sends
        self._events_log: RecordLog | None = None
        self._frames_log: RecordLog | None = None
        if options.events_dir:
            events_log = events_log_in(options.events_dir)
            for log in (events_log, options.log_path):
                aside = set_aside_unreadable(log) if log else None
                if aside:  # an older vismem's log, or not a run log: keep it, start a readable one
                    _LOG.warning("%s is not a run log this vismem reads: moved to %s", log, aside.name)
            self.first_image_index = next_image_index(events_log)
            try:
                options.events_dir.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise VismemError(
                    f"cannot create the events folder {options.events_dir}: {error.strerror or error}"
                ) from None
            self._events_log = RecordLog(events_log, append=True, what="events log")
        if options.log_path:
            self._frames_log = RecordLog(options.log_path, append=True, what="frame log")
        self._images = OutputHealth("event images", options.events_dir or Path(), "images")
        self.video_path = unused_path(options.video_path) if options.video_path else None
        self._video_health = OutputHealth("video", self.video_path or Path(), "frames")
        self._video: AnnotatedVideoWriter | None = None

    def output_health(self) -> dict[str, OutputHealth]:
        """How each output asked for fared, by the summary's names ("log", "events", "images", "video")."""
        health = {}
        if self._frames_log:
            health["log"] = self._frames_log.health
        if self._events_log:
            health["events"] = self._events_log.health
            health["images"] = self._images
        if self.video_path:
            health["video"] = self._video_health
        return health

    # ------------------------------------------------------------------ one frame

    def process(self, frame: Frame) -> FrameResult:
        """Score one frame (at its time ``frame.t``) and let the memory learn it."""
        start = time.perf_counter()
        image = self.extractor.preprocess(frame.image)
        prepared = time.perf_counter()
        feature = self.extractor.encode(image)
        encoded = time.perf_counter()
        recall_s: list[float] = []
        recall = None
        if self._turns:

            def recall() -> np.ndarray:
                began = time.perf_counter()
                cells = self.turned_cells(image)
                recall_s.append(time.perf_counter() - began)
                return cells

        decisions: list[Decision] = []

        def decide(read: ReadResult) -> None:  # before the write: the recall must not see this frame
            cells = self.bundle.scored_cells(read.score_map)
            decisions.append(self.detector.update(frame.index, frame.t, read.score, cells, recall))

        if self.options.online_writes:
            read = self.memory.observe(feature, before_write=decide)
        else:
            read = self.memory.read(feature)
            decide(read)
        decision = decisions[0]
        stepped = time.perf_counter()
        latency = {
            "preprocess_ms": 1e3 * (prepared - start),
            "encoder_ms": 1e3 * (encoded - prepared),
            "memory_ms": 1e3 * (stepped - encoded - sum(recall_s)),
        }
        if self._turns:
            latency["recall_ms"] = 1e3 * sum(recall_s)
        self.recent_features.append(feature)  # the extractor hands out a new array each frame: no copy needed
        geotag = self.vehicle.geotag() if self.vehicle is not None else None
        result = FrameResult(
            frame,
            frame.t,
            read.score,
            decision.signal,
            decision.reason,
            latency,
            feature[0],
            read.score_map,
            geotag=geotag,
            threshold=decision.threshold,
        )
        if decision.event:
            self.events += 1
            result.image_path = self._save_event(result)
        latency["total_ms"] = 1e3 * (time.perf_counter() - start)
        for stage, value in latency.items():
            self.latency.add(stage.removesuffix("_ms"), value)
        self.frames += 1
        for listener in self.listeners:
            try:
                listener.on_frame(result)
            except Exception:  # a listener's bug must not stop the scoring
                _LOG.exception("frame listener %r failed", listener)
        self._record(result)
        return result

    def turns(self) -> tuple[int, ...]:
        """The quarter turns of the turned recall on this bundle's input (TURNED_RECALL; none: off)."""
        return self._turns

    def describe_turns(self) -> str:
        """The turned recall's turns in degrees, and what it applies to, in a few words."""
        degrees = ", ".join(f"{90 * quarters}" for quarters in self.turns())
        applies = self.detector.uses_threshold and self.detector.signal.uses_cells
        return f"{degrees} degrees" + (
            "" if applies else "; not used: it needs the threshold policy and a per-cell signal"
        )

    def turned_cells(self, image: np.ndarray) -> np.ndarray:
        """Each scored cell's novelty when the preprocessed ``image`` is read turned: the lowest over
        the turns (:meth:`turns`), each turned map turned back onto the frame's cells.

        The memory recalls under translation only (paper section IV-B); a thing seen before from
        another heading (the vehicle yawed, or the thing turned) is no new thing. Read only: the
        memory is not changed.
        """
        maps = []
        for quarters in self.turns():
            turned = np.ascontiguousarray(np.rot90(image, quarters, axes=(-2, -1)))
            score_map = self.memory.read(self.extractor.encode(turned)).score_map
            maps.append(self.bundle.scored_cells(np.rot90(score_map, -quarters)))
        return np.min(maps, axis=0)

    # ------------------------------------------------------------------ requests from other threads

    def post(
        self,
        request: Callable[[], Any],
        merge_key: Hashable | None = None,
        done: RequestDone | None = None,
    ) -> Posted:
        """Run ``request()`` on the loop thread between frames (thread-safe, never blocks).

        A request with the ``merge_key`` of one still waiting is merged into it: it runs once and
        every caller's ``done(outcome, error)`` hears how it went. At most MAX_PENDING_REQUESTS
        wait; beyond that a request is refused (``Posted.REFUSED``) and never runs.
        """
        return self._requests.put(request, merge_key, done)

    def drain_requests(self, max_requests: int = DRAIN_MAX_REQUESTS, max_s: float = DRAIN_MAX_S) -> int:
        """Execute posted requests, oldest first (call on the loop thread); returns how many ran.

        Stops when none is left, a stop is requested, ``max_requests`` ran or ``max_s`` seconds
        passed: the rest wait for the next drain, so a flood of requests never keeps a frame
        from being scored or a stop (SIGTERM) from being honoured.
        """
        done = 0
        deadline = time.perf_counter() + max_s
        while done < max_requests and not self.stop_requested:
            request = self._requests.take()
            if request is None:
                break
            done += 1
            request.run()
            if time.perf_counter() >= deadline:
                break
        return done

    def use_calibration(self, calibration: ScoreCalibration) -> None:
        """Derive the threshold from this preflight calibration from the next frame on (before
        the first frame: a calibration made after the loop was built, as eval's preflight rows do)."""
        self.options = replace(self.options, calibration=calibration)
        self.detector = build_detector(self.options, self.bundle.score_key)

    def prepare_reset(self) -> None:
        """Load the bundle's initial memory into RAM now, so that even the first ``reset_memory``
        costs a copy (the MAVLink link calls this when it starts)."""
        self.memory.keep_initial()

    def reset_memory(self) -> None:
        """Forget everything: the bundle's initial memory refilled in place (kept in RAM, no disk
        read), a fresh event signal, no calibration (it was measured on the memory that is gone:
        the threshold adapts online again, with its warm-up), a fresh policy and no recent frames
        (loop thread). Checkpoints from here on carry no calibration."""
        self.memory.reset()
        self.detector.reset()
        self.options = replace(self.options, calibration=None)
        self.recent_features.clear()

    def mark_uninteresting(self, frames: int | None = None) -> int:
        """Write the last ``frames`` (default: all kept) features into the memory again, so the
        current scene reads as familiar; returns how many were written (loop thread)."""
        recent = list(self.recent_features)
        if frames is not None and frames > 0:
            recent = recent[-int(frames) :]
        for feature in recent:
            self.memory.write(feature)
        return len(recent)

    def audit(self, what: str, **details: Any) -> None:
        """Record a live change (``what``: "param", "command" or "link") in the events log (any thread)."""
        self.publish(AuditRecord(what, self.frames - 1, time.time(), details))

    def publish(self, record: Record) -> None:
        """Add a record to the events log (any thread: the log is thread-safe); no events log, no-op.
        Never raises for a full disk: the log keeps the record and retries."""
        if self._events_log:
            self._events_log.write(record)

    def _save_event(self, result: FrameResult) -> Path | None:
        """The event's JPEG, or None if it could not be written: then the event is logged and
        announced without a picture, counted as lost, and later events try again after a backoff."""
        if not self.options.events_dir:
            return None
        if not self._images.due():
            self._images.lost += 1
            return None
        path = self.options.events_dir / event_image_name(result.frame.index)
        try:
            save_event_jpeg(path, result.frame.image, result.score_map)
        except VismemError as error:  # write_atomic's one line: full disk, read-only folder
            self._images.failed(str(error), lost=1)
            return None
        self._images.succeeded()
        return path

    def _record(self, result: FrameResult) -> None:
        latency = {key.removesuffix("_ms"): round(value, 3) for key, value in result.latency_ms.items()}
        if self._frames_log:
            self._frames_log.write(
                FrameRecord(
                    result.frame.index,
                    result.t,
                    result.score,
                    result.level,
                    result.event,
                    latency,
                    result.geotag,
                )
            )
        if result.reason is not None and self._events_log:
            utc_us = self.vehicle.utc_us() if self.vehicle is not None else 0
            self._events_log.write(
                EventRecord(
                    result.frame.index,
                    result.t,
                    result.score,
                    result.level,
                    result.reason,
                    time.time(),
                    image=result.image_path.name if result.image_path else None,
                    utc_s=utc_us / 1e6 if utc_us else None,
                    geotag=result.geotag,
                )
            )
        if self.video_path:
            self._write_video(result)

    def _write_video(self, result: FrameResult) -> None:
        """One frame into the annotated video, opened at the first frame (its size); a video that
        cannot be opened is tried again after a backoff, its frames meanwhile counted as lost."""
        health = self._video_health
        if self._video is None:
            if not health.due():
                health.lost += 1
                return
            height, width = result.frame.image.shape[:2]
            try:
                self._video = AnnotatedVideoWriter(self.video_path, 25.0, (width, height))
            except VismemError as error:
                health.failed(str(error), lost=1)
                return
        self._video.write(result.frame.image, result.level, result.threshold, result.event)
        health.succeeded()

    # ------------------------------------------------------------------ a whole source

    def run(
        self, source: FrameSource, on_idle: Callable[[], None] | None = None, idle_s: float = 0.5
    ) -> None:
        """Process frames until the source ends, ``max_frames`` or ``stop_requested``.

        ``on_idle`` runs at least every ``idle_s`` seconds even when a live source is silent
        (checkpoints, heartbeats), and after every frame.
        """
        paced_from: tuple[float, float] | None = None  # (wall clock, t) of the first paced frame
        while not self.stop_requested:
            self.drain_requests()
            if self.options.max_frames is not None and self.frames >= self.options.max_frames:
                break
            frame = source.read(timeout=idle_s)
            if frame is None:
                if not source.live:
                    break
                self.drain_requests()
                if on_idle:
                    on_idle()
                continue
            if self.options.realtime and not source.live:
                if paced_from is None:
                    paced_from = (time.perf_counter(), frame.t)
                self._wait_until(paced_from[0] + (frame.t - paced_from[1]), on_idle, idle_s)
                if self.stop_requested:
                    break
            self.process(frame)
            self.dropped = source.dropped
            if on_idle:
                on_idle()

    def _wait_until(self, deadline: float, on_idle: Callable[[], None] | None, idle_s: float) -> None:
        """Sleep until ``deadline`` (perf_counter), serving posted requests meanwhile."""
        last_idle = time.perf_counter()
        while not self.stop_requested:
            now = time.perf_counter()
            if now >= deadline:
                return
            time.sleep(min(deadline - now, 0.02))
            self.drain_requests()
            if on_idle and time.perf_counter() - last_idle >= idle_s:
                on_idle()
                last_idle = time.perf_counter()

    def close(self) -> None:
        """Close every output: the logs make a last try at what waits unwritten, and the video is
        checked (OpenCV's writer does not report a full disk, an unreadable file does)."""
        for log_file in (self._frames_log, self._events_log):
            if log_file is not None:
                log_file.close()
        if self._video is not None:
            self._video.close()
            self._video = None
            if not video_is_readable(self.video_path):
                self._video_health.all_lost(f"video {self.video_path} is unreadable (was the disk full?)")
