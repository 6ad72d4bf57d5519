"""A run folder read back into the report's model, through the one reader of run records.

The track is the per-frame log's geotags (``FrameRecord.geotag``), in frame order; a run whose
frames carry none gets its events' geotags joined in order instead. An event's time is the
autopilot's UTC (``EventRecord.utc_s``) where it sent one, else the companion computer's wall
clock; its image is ``EVENTS_DIR / EventRecord.image``, kept only while it resolves to a file
inside the events folder; its ``image_index`` is the CAMERA_IMAGE_CAPTURED index of the
MessageRecord the MAVLink link wrote for the same frame.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from vismem.core.errors import VismemError
from vismem.runtime.records import (
    EventRecord,
    FrameRecord,
    MessageRecord,
    RecordFile,
    RunLayout,
    events_log_in,
    read_records,
)
from vismem.runtime.vehicle import Geotag

__all__ = ["Event", "RunData", "load_run", "image_in"]


@dataclass
class Event:
    """One interesting frame, numbered from 1 in the order of the events log."""

    number: int
    frame: int
    t_s: float | None
    level: float | None
    score: float | None
    reason: str | None
    image: Path | None  # the saved frame, an existing file inside the events folder (None: not found)
    logged_image: str | None  # the file name the events log gives
    geotag: Geotag | None
    time_utc: datetime | None = None  # the autopilot's UTC time, else the companion computer's wall clock
    image_index: int | None = None  # the CAMERA_IMAGE_CAPTURED index the link sent for it

    @property
    def geotagged(self) -> bool:
        return self.geotag is not None


@dataclass
class RunData:
    """A run folder read back: frames, events, the track and what else the logs hold."""

    run_dir: Path
    frames_log: Path | None
    events_log: Path | None
    events_dir: Path | None
    frames: list[FrameRecord] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    track: list[Geotag] = field(default_factory=list)
    track_source: str = ""  # "per-frame log", "event positions" or ""
    audit: Counter = field(default_factory=Counter)  # AuditRecord.what -> count
    messages_sent: int = 0  # MAVLink messages the link recorded sending
    skipped_lines: int = 0

    @property
    def empty(self) -> bool:
        return not self.frames and not self.events

    @property
    def geotagged(self) -> list[Event]:
        return [event for event in self.events if event.geotag is not None]


def finite(value: float | None) -> float | None:
    """``value`` if it is a finite number, else None (a log may hold NaN for an unknown score)."""
    return value if value is not None and math.isfinite(value) else None


def image_in(events_dir: Path, name: str | None) -> Path | None:
    """The saved frame ``name`` in ``events_dir``, if it is a file that resolves inside that folder
    (a symbolic link out of it is refused: the report embeds what it finds)."""
    if not name:
        return None
    folder = events_dir.resolve()
    try:
        path = (events_dir / name).resolve()
        path.relative_to(folder)
    except (OSError, RuntimeError, ValueError):
        return None
    return path if path.is_file() else None


def _utc(seconds: float | None) -> datetime | None:
    if seconds is None or not math.isfinite(seconds) or seconds <= 0:
        return None
    try:
        return datetime.fromtimestamp(seconds, tz=timezone.utc)
    except (OverflowError, OSError, ValueError):
        return None


def _image_indices(messages: list[MessageRecord]) -> dict[int, int]:
    return {m.frame: m.image_index for m in messages if m.frame is not None and m.image_index is not None}


def _event(
    number: int, record: EventRecord | FrameRecord, events_dir: Path | None, image_indices: dict[int, int]
) -> Event:
    """The report's event from an EventRecord, or from a FrameRecord flagged ``event`` (no events log)."""
    logged = record.image if isinstance(record, EventRecord) else None
    when = None
    if isinstance(record, EventRecord):
        when = _utc(record.utc_s) or _utc(record.wall_time_s)
    return Event(
        number=number,
        frame=record.frame,
        t_s=finite(record.t_s),
        level=finite(record.level),
        score=finite(record.score),
        reason=record.reason if isinstance(record, EventRecord) else None,
        image=image_in(events_dir, logged) if events_dir is not None else None,
        logged_image=logged,
        geotag=record.geotag,
        time_utc=when,
        image_index=image_indices.get(record.frame),
    )


def _locate(
    run_dir: Path, frames_log: Path | None, events_dir: Path | None
) -> tuple[Path | None, Path | None]:
    """The two logs to read: given ones must exist, the layout's defaults may be missing."""
    layout = RunLayout(run_dir)
    if frames_log is None:
        frames_log = layout.frames_log if layout.frames_log.is_file() else None
    elif not frames_log.is_file():
        raise VismemError(f"--frames-log {frames_log}: no such file")
    if events_dir is not None and not events_dir.is_dir():
        raise VismemError(f"--events {events_dir}: no such folder")
    events_log = events_log_in(events_dir if events_dir is not None else layout.events_dir)
    if frames_log is None and not events_log.is_file():
        raise VismemError(
            f"{run_dir} holds no per-frame log ({RunLayout.FRAMES_LOG}) and no "
            f"{RunLayout.EVENTS_DIR}/{RunLayout.EVENTS_LOG}: not a run folder? "
            "(--frames-log FILE and --events DIR name other layouts)"
        )
    return frames_log, events_log if events_log.is_file() else None


def load_run(run_dir: Path, frames_log: Path | None = None, events_dir: Path | None = None) -> RunData:
    """Read a run folder (``RunLayout``: ``frames.jsonl`` and ``events/``) unless overridden."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise VismemError(f"no run folder {run_dir}")
    frames_log, events_log = _locate(
        run_dir, Path(frames_log) if frames_log else None, Path(events_dir) if events_dir else None
    )
    folder = events_log.parent if events_log is not None else None
    run = RunData(run_dir, frames_log, events_log, folder)
    logged = RecordFile(Path(), [])
    if frames_log is not None:
        read = read_records(frames_log)
        run.frames, run.skipped_lines = read.frames, read.skipped
    if events_log is not None:
        logged = read_records(events_log)
        run.skipped_lines += logged.skipped
    run.audit = Counter(record.what for record in logged.audits)
    run.messages_sent = sum(len(record.messages) for record in logged.messages)
    indices = _image_indices(logged.messages)
    sources: list[EventRecord | FrameRecord] = list(logged.events)
    if events_log is None:  # no events log: the per-frame log's events, without images
        sources = [frame for frame in run.frames if frame.event]
    run.events = [_event(number, record, folder, indices) for number, record in enumerate(sources, start=1)]
    run.track = [frame.geotag for frame in run.frames if frame.geotag is not None]
    run.track_source = "per-frame log" if run.track else ""
    if not run.track:
        run.track = [event.geotag for event in run.events if event.geotag is not None]
        run.track_source = "event positions" if run.track else ""
    return run
