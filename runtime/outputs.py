"""What a run leaves behind: JSON Lines logs, event JPEGs with density overlays, an annotated
video, and per-stage latency statistics with the final summary.

- :class:`OutputHealth`: what each output wrote, failed to write and lost. A full or read-only
  disk is counted and retried with backoff, never raised into the loop: outputs are records of
  the flight, not the flight.
- :class:`JsonlLog`: one JSON object per line, flushed line by line, so a crash or power cut
  loses at most the line being written (used for the per-frame log and the events log); lines
  that cannot be written wait in a bounded buffer for the next try.
- :func:`density_overlay` / :func:`save_event_jpeg`: the paper's density-map figures (VI-F):
  per-cell difference between the feature and its recollection, upsampled to the frame,
  colour-mapped and blended over it; an event JPEG puts the plain frame on the left and that
  overlay on the right (:func:`event_picture`), so what made the frame interesting stays visible.
- :func:`draw_level_bar` / :class:`AnnotatedVideoWriter`: the interest level as a bar at the
  frame's right edge, like the paper's figures.
- :class:`LatencyStats` / :func:`format_summary`: per-stage latency percentiles and the summary
  printed at the end of ``vismem run``.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vismem.core.errors import VismemError
from vismem.core.files import write_atomic

__all__ = [
    "OutputHealth",
    "JsonlLog",
    "density_overlay",
    "draw_level_bar",
    "event_picture",
    "save_event_jpeg",
    "AnnotatedVideoWriter",
    "LatencyStats",
    "format_summary",
    "to_jsonable",
    "video_is_readable",
]

_LOG = logging.getLogger(__name__)
#: Backlogged log lines written per new record once the disk has room again (all of them at close).
BACKLOG_BATCH = 256


# ----------------------------------------------------------------------------------------------
# write failures


@dataclass
class OutputHealth:
    """How one output of a run fared: what was written, what failed, and what was given up on.

    Writers count here instead of raising, so a full or read-only disk never stops the scoring
    (the memory checkpoints do the same, ``runtime.persistence.Checkpointer``). After a failure
    the output waits ``retry_first_s`` before it is tried again, the wait doubling up to
    ``retry_max_s`` while it keeps failing (``due``); a success resets it. One warning is logged
    when an output starts failing and one when it recovers, never one per frame.
    """

    what: str  # "frame log", "events log", "event images", "video"
    path: Path
    unit: str = "lines"  # what ``written`` and ``lost`` count
    written: int = 0
    failures: int = 0  # write attempts that failed
    lost: int = 0  # items given up on
    last_error: str | None = None
    retry_first_s: float = 1.0
    retry_max_s: float = 16.0
    clock: Callable[[], float] = field(default=time.monotonic, repr=False)
    _wait_s: float = field(default=0.0, init=False, repr=False)
    _retry_at: float = field(default=-math.inf, init=False, repr=False)

    def due(self) -> bool:
        """Whether the output may be tried now (never failed, or its backoff has passed)."""
        return self.clock() >= self._retry_at

    def succeeded(self, count: int = 1) -> None:
        if self._wait_s:
            _LOG.warning("%s %s is writable again", self.what, self.path)
        self.written += count
        self._wait_s, self._retry_at = 0.0, -math.inf

    def failed(self, error: str, lost: int = 0, retrying: bool = True) -> None:
        """One failed attempt (``error``: the one-line reason), giving up on ``lost`` items."""
        if not retrying:
            _LOG.warning("%s", error)
        elif not self._wait_s:
            _LOG.warning("%s (scoring goes on; retrying with backoff)", error)
        self.failures += 1
        self.lost += lost
        self.last_error = error
        self._wait_s = min(self.retry_max_s, 2 * self._wait_s if self._wait_s else self.retry_first_s)
        self._retry_at = self.clock() + self._wait_s

    def all_lost(self, error: str) -> None:
        """The whole output turned out unreadable: everything counted as written is lost."""
        self.failed(error, lost=self.written, retrying=False)
        self.written = 0

    @property
    def saved(self) -> bool:
        """Whether the output is on disk: something was written, or nothing had to be and nothing failed."""
        return self.written > 0 or (self.failures == 0 and self.path.exists())

    def problem(self) -> str | None:
        """What of this output was not saved, in a few words; None if nothing was lost."""
        if not self.lost:
            return None
        if not self.written:
            return f"{self.what} never written"
        return f"{self.what} lost {self.lost} {self.unit}"

    def report(self) -> str | None:
        """Every failure, recovered or not, for the summary; None if there was none."""
        if not self.failures:
            return None
        outcome = f"{self.lost} {self.unit} lost" if self.lost else f"all {self.unit} written on a later try"
        attempts = f"{self.failures} failed write{'s' if self.failures != 1 else ''}"
        return f"{self.what}: {attempts}, {outcome} (last: {self.last_error})"


# ----------------------------------------------------------------------------------------------
# JSON Lines


def to_jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, paths, tuples and sets to plain JSON values.

    Non-finite floats (NaN, +-inf) become ``null``: JSON has no spelling for them, and a log that
    ``jq`` or a browser cannot parse is worse than a missing value.
    """
    if isinstance(value, (str, bool)) or value is None:
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()] if value.ndim else to_jsonable(value.item())
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    raise TypeError(f"cannot write a {type(value).__name__} to a JSON Lines log: {value!r}")


class JsonlLog:
    """JSON Lines log: one object per line, each line written whole or not at all.

    ``append=False`` starts a fresh file; ``append=True`` continues an existing one on a fresh
    line (a torn last line, left by a crash mid-write, stays a line of its own that readers skip).
    Parent folders are created. A record that cannot be encoded raises TypeError without writing
    anything. A line that cannot be written (full disk, file size limit, I/O error) never raises:
    the file is cut back to its last whole line and the line waits, with any after it, in a
    bounded buffer (``max_unwritten`` lines; beyond that the oldest are lost, and counted); they
    are written in order by the first ``write`` after the backoff (:class:`OutputHealth`), and
    ``close`` makes a last try. ``health`` counts it all. Each line is flushed to the operating
    system at once, so a crash loses at most the line being written; ``fsync=True`` also forces
    it to the disk (survives power loss, costs a disk sync per line).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        append: bool = False,
        fsync: bool = False,
        max_unwritten: int = 10_000,
        what: str = "log",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._max_unwritten = max(1, int(max_unwritten))
        self._unwritten: deque[bytes] = deque()
        self.health = OutputHealth(what, self.path, "lines", clock=clock)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab" if append else "wb", buffering=0)
            self._torn = append and _ends_mid_line(self.path)  # the next line starts with a newline
        except OSError as exc:
            raise VismemError(f"cannot open log {self.path} for writing: {exc.strerror or exc}") from None

    @property
    def lines(self) -> int:
        """Lines this log has written to the file."""
        return self.health.written

    @property
    def unwritten(self) -> int:
        """Lines waiting in the buffer for the next try."""
        return len(self._unwritten)

    def write(self, record: Mapping[str, Any]) -> bool:
        """Add one record as one line and write what is due; True if nothing is left unwritten."""
        if self._file.closed:
            raise VismemError(f"log {self.path} is already closed")
        line = json.dumps(to_jsonable(record), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
        if len(self._unwritten) >= self._max_unwritten:
            self._unwritten.popleft()
            self.health.lost += 1
        self._unwritten.append(line.encode("utf-8") + b"\n")
        if self.health.due():
            # A backlog after a full disk goes out a batch per record, not all at once under the
            # caller's lock: the loop thread must not stall for 10 000 lines.
            self._write_unwritten(BACKLOG_BATCH)
        return not self._unwritten

    def _write_unwritten(self, limit: int | None = None) -> None:
        """Write the buffered lines in order (at most ``limit``) until one fails; a failed line is cut
        back off the file."""
        descriptor = self._file.fileno()
        written = 0
        while self._unwritten and (limit is None or written < limit):
            written += 1
            data = b"\n" + self._unwritten[0] if self._torn else self._unwritten[0]
            end = None
            try:
                end = os.fstat(descriptor).st_size
                _write_all(descriptor, data)
                if self._fsync:
                    os.fsync(descriptor)
            except OSError as exc:
                self._torn = self._torn or not _cut_back(descriptor, end)
                self.health.failed(f"cannot write to log {self.path}: {exc.strerror or exc}")
                return
            self._torn = False
            self._unwritten.popleft()
            self.health.succeeded()

    def close(self) -> None:
        """Make a last try at the unwritten lines (due or not), count what is left as lost, close."""
        if self._file.closed:
            return
        if self._unwritten:
            self._write_unwritten()
        if self._unwritten:
            self.health.lost += len(self._unwritten)
            _LOG.warning("%s %s: %d lines could not be written", self.health.what, self.path, self.unwritten)
            self._unwritten.clear()
        try:
            self._file.close()
        except OSError as exc:
            self.health.failed(f"cannot close log {self.path}: {exc.strerror or exc}")

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> JsonlLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ends_mid_line(path: Path) -> bool:
    """Whether a file's last byte is something other than a newline (an empty file does not)."""
    with open(path, "rb") as handle:
        if handle.seek(0, os.SEEK_END) == 0:
            return False
        handle.seek(-1, os.SEEK_END)
        return handle.read(1) != b"\n"


def _write_all(descriptor: int, data: bytes) -> None:
    """Write all of ``data``; a short write is continued, and one that writes nothing is an OSError."""
    view = memoryview(data)
    while view:
        count = os.write(descriptor, view)
        if count <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = view[count:]


def _cut_back(descriptor: int, end: int | None) -> bool:
    """Truncate the file to ``end`` bytes (where the failed line began); False if that failed too."""
    if end is None:
        return False
    try:
        os.ftruncate(descriptor, end)
        os.lseek(descriptor, end, os.SEEK_SET)
    except OSError:
        return False
    return True


# ----------------------------------------------------------------------------------------------
# images


def _check_bgr(image: np.ndarray, what: str = "image") -> np.ndarray:
    """``image`` itself if it is BGR uint8 (H, W, 3), what every frame is (``core.sources.to_bgr``)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{what} must be (H, W, 3) BGR, got shape {image.shape}")
    return image


def density_overlay(
    image_bgr: np.ndarray,
    density: np.ndarray,
    alpha: float = 0.45,
    vmax: float | None = None,
) -> np.ndarray:
    """Blend the colour-mapped density map over the frame, as in the paper's density figures.

    ``density`` is the (h, w) per-cell difference between feature and recollection (1 - cosine
    over channels, values in [0, 2]). By default its colours are normalised per map (min -> blue,
    max -> red), as the paper does "for better visualization"; pass ``vmax`` for a fixed scale
    (0 -> blue, vmax -> red) that is comparable across frames. A constant map comes out all blue.
    The map is upsampled to the frame with bicubic interpolation, coloured with COLORMAP_JET and
    blended with weight ``alpha``. Returns a new BGR uint8 image of the frame's size.
    """
    frame = _check_bgr(image_bgr)
    d = np.asarray(density, dtype=np.float32)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"density map must be (h, w), got shape {np.shape(density)}")
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    d = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    if vmax is None:
        lo, hi = float(d.min()), float(d.max())
        span = hi - lo
        unit = (d - lo) / span if span > 1e-12 else np.zeros_like(d)
    else:
        if not (math.isfinite(vmax) and vmax > 0):
            raise ValueError(f"vmax must be a positive finite number, got {vmax!r}")
        unit = d / np.float32(vmax)
    height, width = frame.shape[:2]
    up = cv2.resize(
        np.clip(unit, 0.0, 1.0).astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC
    )
    heat = cv2.applyColorMap(np.round(np.clip(up, 0.0, 1.0) * 255.0).astype(np.uint8), cv2.COLORMAP_JET)
    return cv2.addWeighted(frame, 1.0 - float(alpha), heat, float(alpha), 0.0)


_RED, _YELLOW, _GREEN, _WHITE, _DARK = (0, 0, 255), (0, 215, 255), (0, 200, 0), (255, 255, 255), (40, 40, 40)


def draw_level_bar(
    image_bgr: np.ndarray,
    level: float,
    threshold: float | None = None,
    event: bool = False,
) -> np.ndarray:
    """Draw the interest level as a vertical bar at the frame's right edge; returns a copy.

    The bar's filled height is the level clipped to [0, 1] (filled from the bottom), over a dark
    track. Colour: red for an event; yellow when the level is at or above the threshold but the
    frame is not an event (held back by the gap or budget); green otherwise. A white tick marks
    the threshold, and the level is written as text left of the bar's top.
    """
    out = _check_bgr(image_bgr).copy()
    height, width = out.shape[:2]
    bar_w = int(min(width, max(6, width // 32)))
    x0 = width - bar_w
    value = float(level)
    shown = 0.0 if not math.isfinite(value) else min(max(value, 0.0), 1.0)
    out[:, x0:] = _DARK
    if event:
        colour = _RED
    elif threshold is not None and math.isfinite(value) and value >= threshold:
        colour = _YELLOW
    else:
        colour = _GREEN
    filled = int(round(shown * height))
    if filled > 0:
        out[height - filled :, x0:] = colour
    if threshold is not None and math.isfinite(float(threshold)):
        y = int(round((1.0 - min(max(float(threshold), 0.0), 1.0)) * (height - 1)))
        tick = max(1, height // 120)
        out[max(0, y - tick // 2) : min(height, y - tick // 2 + tick), x0:] = _WHITE
    scale = max(0.3, height / 600.0)
    thickness = max(1, int(round(scale * 2)))
    text = f"{value:.2f}" if math.isfinite(value) else "nan"
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    org = (max(0, x0 - tw - 4), th + 4)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(
        out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour if event else _WHITE, thickness, cv2.LINE_AA
    )
    return out


def event_picture(image_bgr: np.ndarray, density: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """The frame and its density overlay side by side (H, 2W): the left half is the frame as the
    camera saw it, the right half the same frame under its density map. A blended overlay alone
    hides the small thing that made the frame interesting under the colours."""
    frame = _check_bgr(image_bgr)
    return np.concatenate([frame, density_overlay(frame, density, alpha=alpha)], axis=1)


def save_event_jpeg(
    path: str | os.PathLike[str],
    image_bgr: np.ndarray,
    density: np.ndarray | None,
    quality: int = 90,
    alpha: float = 0.45,
) -> Path:
    """Write an interesting frame beside its density overlay (:func:`event_picture`) as a JPEG;
    returns the path.

    Encoded with ``cv2.imencode`` and written to a temporary file that is then renamed into
    place, rather than ``cv2.imwrite``: imwrite only says False without a reason, and a half
    written file could be picked up by a ground station the frame is announced to. Parent
    folders are created. ``density=None`` saves the plain frame. A path that cannot be written
    raises a one-line :class:`VismemError` naming it.
    """
    path = Path(path)
    if path.suffix.lower() not in (".jpg", ".jpeg"):
        raise VismemError(f"event frame path must end in .jpg or .jpeg: {path}")
    if (
        isinstance(quality, bool)
        or not isinstance(quality, (int, np.integer))
        or not 1 <= int(quality) <= 100
    ):
        raise ValueError(f"JPEG quality must be an integer in [1, 100], got {quality!r}")
    picture = _check_bgr(image_bgr) if density is None else event_picture(image_bgr, density, alpha=alpha)
    ok, encoded = cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise VismemError(f"cannot encode event frame {path} as JPEG")
    write_atomic(path, encoded.tobytes(), what="event frame")
    return path


class AnnotatedVideoWriter:
    """An MP4 (mp4v) video of the run with the interest level bar drawn on every frame.

    ``frame_size`` is (width, height). Frames (BGR uint8) of another size are resized to it (a
    camera that changes resolution mid-run must not corrupt the file).
    """

    def __init__(self, path: str | os.PathLike[str], fps: float, frame_size: tuple[int, int]) -> None:
        self.path = Path(path)
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"video fps must be a positive number, got {fps!r}")
        try:
            width, height = (int(v) for v in frame_size)
        except (TypeError, ValueError):
            raise ValueError(f"frame_size must be (width, height), got {frame_size!r}") from None
        if width <= 0 or height <= 0:
            raise ValueError(f"frame_size must be positive (width, height), got {frame_size!r}")
        self.fps, self.frame_size = fps, (width, height)
        self.frames_written = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VismemError(
                f"cannot create the folder for video {self.path}: {exc.strerror or exc}"
            ) from None
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not self._writer.isOpened():
            self._writer.release()
            raise VismemError(
                f"cannot open video {self.path} for writing (mp4v, {width}x{height} at {fps:g} fps)"
            )

    def write_raw(self, image_bgr: np.ndarray) -> None:
        """Write one frame as it is (resized to the video size if needed)."""
        if self._writer is None:
            raise VismemError(f"video {self.path} is already closed")
        frame = _check_bgr(image_bgr)
        if (frame.shape[1], frame.shape[0]) != self.frame_size:
            frame = cv2.resize(frame, self.frame_size, interpolation=cv2.INTER_AREA)
        self._writer.write(np.ascontiguousarray(frame))
        self.frames_written += 1

    def write(
        self, image_bgr: np.ndarray, level: float, threshold: float | None = None, event: bool = False
    ) -> None:
        """Draw the level bar (see :func:`draw_level_bar`) and write the frame."""
        self.write_raw(draw_level_bar(image_bgr, level, threshold, event))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> AnnotatedVideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def video_is_readable(path: str | os.PathLike[str]) -> bool:
    """Whether a closed video opens and has frames. OpenCV's writer reports no write errors: a
    disk that fills up mid-run leaves an MP4 without its index, which this finds."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return False
    capture = cv2.VideoCapture(str(path))
    try:
        return bool(capture.isOpened()) and capture.get(cv2.CAP_PROP_FRAME_COUNT) > 0
    finally:
        capture.release()


# ----------------------------------------------------------------------------------------------
# latency statistics and the final summary


class _Samples:
    """The most recent ``capacity`` float samples, in a numpy ring that grows by doubling."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.buf = np.empty(min(capacity, 1024), dtype=np.float64)
        self.count = 0  # all samples ever added

    def add(self, value: float) -> None:
        if self.count < self.buf.size:
            self.buf[self.count] = value
        elif self.buf.size < self.capacity:
            grown = np.empty(min(self.capacity, self.buf.size * 2), dtype=np.float64)
            grown[: self.buf.size] = self.buf
            self.buf = grown
            self.buf[self.count] = value
        else:
            self.buf[self.count % self.capacity] = value
        self.count += 1

    def values(self) -> np.ndarray:
        return self.buf[: min(self.count, self.buf.size)]


class LatencyStats:
    """Per-stage durations in milliseconds, by stage name, in the order stages first appear.

    Percentiles are over the most recent ``max_samples`` durations of each stage (default one
    million, 8 MB per stage at most), so a mission of any length keeps bounded memory.
    """

    def __init__(self, max_samples: int = 1_000_000) -> None:
        if isinstance(max_samples, bool) or not isinstance(max_samples, int) or max_samples < 1:
            raise ValueError(f"max_samples must be a positive integer, got {max_samples!r}")
        self.max_samples = max_samples
        self._stages: dict[str, _Samples] = {}

    def add(self, stage: str, ms: float) -> None:
        """Record one duration of ``stage`` in milliseconds."""
        value = float(ms)
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"latency of stage {stage!r} must be a finite number of ms >= 0, got {ms!r}")
        samples = self._stages.get(stage)
        if samples is None:
            samples = self._stages[stage] = _Samples(self.max_samples)
        samples.add(value)

    record = add

    @contextmanager
    def time(self, stage: str) -> Iterator[None]:
        """Time the ``with`` block (perf_counter) and record it under ``stage``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, (time.perf_counter() - start) * 1000.0)

    @property
    def stages(self) -> list[str]:
        return list(self._stages)

    def counts(self) -> dict[str, int]:
        """How many durations were recorded per stage (all of them, not only those retained)."""
        return {name: s.count for name, s in self._stages.items()}

    def values(self, stage: str) -> np.ndarray:
        """The retained durations of one stage (ms); order is not guaranteed once the ring wraps."""
        return self._stages[stage].values().copy()

    def percentiles(self) -> dict[str, dict[str, float]]:
        """{stage: {p50, p90, p99, max, mean}} in ms (numpy's default linear percentiles)."""
        out: dict[str, dict[str, float]] = {}
        for name, samples in self._stages.items():
            v = samples.values()
            p50, p90, p99 = np.percentile(v, [50, 90, 99])
            out[name] = {
                "p50": float(p50),
                "p90": float(p90),
                "p99": float(p99),
                "max": float(v.max()),
                "mean": float(v.mean()),
            }
        return out


def format_summary(
    frames: int,
    elapsed_s: float,
    stats: LatencyStats,
    dropped: int,
    events: int,
    outputs: Mapping[str, str | os.PathLike[str]],
    failures: Sequence[str] = (),
) -> str:
    """The readable multi-line summary printed at the end of a run.

    Frames and FPS (processed frames over wall time), a per-stage latency table (p50, p90, p99,
    max, mean in ms, and the sample count), dropped frames (live sources skip to the newest
    frame; given also as a share of all frames captured), events, where every output went (only
    those on disk), and every write failure (``OutputHealth.report``).
    """
    frames, dropped, events = int(frames), int(dropped), int(events)
    elapsed = float(elapsed_s)
    fps = f"{frames / elapsed:.2f} FPS" if elapsed > 0 and math.isfinite(elapsed) else "FPS n/a"
    captured = frames + dropped
    share = f" ({100.0 * dropped / captured:.1f}% of {captured} captured)" if captured else ""
    lines = [
        "vismem run summary",
        f"  frames    {frames} in {elapsed:.2f} s ({fps})",
        f"  dropped   {dropped}{share}",
        f"  events    {events}",
    ]
    table = stats.percentiles()
    if table:
        counts = stats.counts()
        name_w = max(5, *(len(name) for name in table))
        lines.append("  latency (ms)")
        header = f"    {'stage':<{name_w}}" + "".join(
            f"{col:>10}" for col in ("p50", "p90", "p99", "max", "mean", "n")
        )
        lines.append(header)
        for name, row in table.items():
            cells = "".join(f"{row[col]:>10.2f}" for col in ("p50", "p90", "p99", "max", "mean"))
            lines.append(f"    {name:<{name_w}}{cells}{counts[name]:>10d}")
    else:
        lines.append("  latency   no stages recorded")
    if outputs:
        lines.append("  outputs")
        key_w = max(len(str(k)) for k in outputs)
        for key, where in outputs.items():
            lines.append(f"    {str(key):<{key_w}}  {os.fspath(where)}")
    else:
        lines.append("  outputs   none written")
    if failures:
        lines.append("  write failures")
        lines.extend(f"    {failure}" for failure in failures)
    return "\n".join(lines)
