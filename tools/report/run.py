"""A run folder read back into the report's model, through the one reader of run records.

The track is the per-frame log's geotags (``FrameRecord.geotag``), in frame order; a run whose
frames carry none gets its events' geotags joined in order instead. An event's time is the
autopilot's UTC (``EventRecord.utc_s``) where it sent one, else the companion computer's wall
clock; its image is ``EVENTS_DIR / EventRecord.image``, kept only while it resolves to a file
inside the events folder; its ``image_index`` is the CAMERA_IMAGE_CAPTURED index of the
MessageRecord the MAVLink link wrote for the same frame.

Only files under the run folder are read: the default logs and events folder must resolve
(symbolic links followed) inside it, and every image inside the events folder (``--frames-log``
and ``--events`` name other places on purpose). A logged number the report cannot use - NaN,
infinite, or beyond :data:`PLAUSIBLE` (a damaged or hand-edited log) - is skipped: left out of
the figures and files as unknown (None; NaN inside a geotag) and counted by field in
``RunData.bad_numbers``, which the page and the command line report.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

from vismem.core.errors import VismemError
from vismem.runtime.records import (
    AuditRecord,
    EventRecord,
    FrameRecord,
    MessageRecord,
    RecordFile,
    RunLayout,
    events_log_in,
    read_records,
)
from vismem.runtime.vehicle import Geotag

__all__ = ["Event", "RunData", "load_run", "image_in", "PLAUSIBLE"]

#: The closed range a logged number must lie in for the report to use it, by field. Far wider
#: than any real run (scores are about 0 to 2, t_s a video time or a Unix time, altitudes metres):
#: what lies outside is damage, and would overflow the figures' axes.
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "frame": (0, 2**53),
    "score": (-1e6, 1e6),
    "level": (-1e6, 1e6),
    "t_s": (-1e11, 1e11),  # seconds: video time, or Unix time up to the year 5138
    "wall_time_s": (0, 1e11),
    "utc_s": (0, 1e11),
    "latency_ms": (0, 1e9),
    "geotag.alt_m": (-1e6, 1e6),
    "geotag.relative_alt_m": (-1e6, 1e6),
    "geotag.age_s": (0, 1e6),
}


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
    bad_numbers: Counter = field(default_factory=Counter)  # field -> logged numbers skipped as unusable

    @property
    def empty(self) -> bool:
        return not self.frames and not self.events

    @property
    def geotagged(self) -> list[Event]:
        return [event for event in self.events if event.geotag is not None]


class NumberCheck:
    """Takes the logged numbers the report can use and counts, by field, those it cannot."""

    def __init__(self) -> None:
        self.bad: Counter = Counter()

    def number(self, name: str, value: object) -> float | None:
        """``value`` as a float if it is a finite number within ``PLAUSIBLE[name]``; else None,
        counted (a missing value, None, is not counted)."""
        if value is None:
            return None
        low, high = PLAUSIBLE[name]
        if not isinstance(value, bool) and isinstance(value, (int, float)):
            try:
                number = float(value)
            except OverflowError:  # an integer beyond any float
                number = math.inf
            if low <= number <= high:  # False for NaN
                return number
        self.bad[name] += 1
        return None

    def frame(self, record: FrameRecord) -> FrameRecord | None:
        """The frame with its unusable numbers as None (None: its frame index itself is unusable)."""
        if self.number("frame", record.frame) is None:
            return None
        latency = record.latency_ms if isinstance(record.latency_ms, dict) else {}
        if not isinstance(record.latency_ms, dict):
            self.bad["latency_ms"] += 1
        return replace(
            record,
            t_s=self.number("t_s", record.t_s),
            score=self.number("score", record.score),
            level=self.number("level", record.level),
            latency_ms={
                str(stage): ms
                for stage, ms in ((k, self.number("latency_ms", v)) for k, v in latency.items())
                if ms is not None
            },
            geotag=self.geotag(record.geotag),
        )

    def geotag(self, geotag: Geotag | None) -> Geotag | None:
        """The geotag with an unusable altitude or age as NaN (the reader has checked lat/lon)."""
        if geotag is None:
            return None
        values = {
            name: self.number(f"geotag.{name}", getattr(geotag, name))
            for name in ("alt_m", "relative_alt_m", "age_s")
        }
        return replace(geotag, **{k: math.nan if v is None else v for k, v in values.items()})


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
    number: int,
    record: EventRecord | FrameRecord,
    events_dir: Path | None,
    image_indices: dict[int, int],
    check: NumberCheck,
) -> Event:
    """The report's event from an EventRecord, or from a FrameRecord flagged ``event`` (no events log)."""
    logged = record.image if isinstance(record, EventRecord) else None
    when, reason = None, None
    if isinstance(record, EventRecord):
        utc_s, wall_s = check.number("utc_s", record.utc_s), check.number("wall_time_s", record.wall_time_s)
        when = _utc(utc_s) or _utc(wall_s)
        reason = record.reason if isinstance(record.reason, str) else None
    return Event(
        number=number,
        frame=record.frame,
        t_s=check.number("t_s", record.t_s),
        level=check.number("level", record.level),
        score=check.number("score", record.score),
        reason=reason,
        image=image_in(events_dir, logged) if events_dir is not None else None,
        logged_image=logged,
        geotag=check.geotag(record.geotag),
        time_utc=when,
        image_index=image_indices.get(record.frame),
    )


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` resolves (symbolic links followed) to a place inside ``folder``."""
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except (OSError, RuntimeError, ValueError):
        return False


def _in_run_folder(path: Path, run_dir: Path, flag: str) -> Path:
    """A default log or folder of the run, refused in one line if it leads out of the run folder."""
    if path.exists() and not _inside(path, run_dir):
        raise VismemError(
            f"{path} leads outside the run folder (to {path.resolve()}); the report reads only files "
            f"under {run_dir}: give {flag} to read it anyway"
        )
    return path


def _locate(
    run_dir: Path, frames_log: Path | None, events_dir: Path | None
) -> tuple[Path | None, Path | None]:
    """The two logs to read: given ones must exist, the layout's defaults may be missing."""
    layout = RunLayout(run_dir)
    if frames_log is None:
        frames_log = _in_run_folder(layout.frames_log, run_dir, "--frames-log FILE")
        frames_log = frames_log if frames_log.is_file() else None
    elif not frames_log.is_file():
        raise VismemError(f"--frames-log {frames_log}: no such file")
    if events_dir is not None and not events_dir.is_dir():
        raise VismemError(f"--events {events_dir}: no such folder")
    if events_dir is None:
        events_dir = _in_run_folder(layout.events_dir, run_dir, "--events DIR")
    events_log = events_log_in(events_dir)
    if events_log.exists() and not _inside(events_log, events_dir):
        raise VismemError(f"{events_log} leads outside its events folder (to {events_log.resolve()})")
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
    check = NumberCheck()
    logged = RecordFile(Path(), [])
    if frames_log is not None:
        read = read_records(frames_log)
        run.frames = [frame for frame in map(check.frame, read.frames) if frame is not None]
        run.skipped_lines = read.skipped
    if events_log is not None:
        logged = read_records(events_log)
        run.skipped_lines += logged.skipped
    run.audit = Counter(_audit_kind(record) for record in logged.audits)
    run.messages_sent = sum(len(r.messages) for r in logged.messages if isinstance(r.messages, list))
    indices = _image_indices(logged.messages)
    sources: list[EventRecord | FrameRecord] = [
        record for record in logged.events if check.number("frame", record.frame) is not None
    ]
    if events_log is None:  # no events log: the per-frame log's events, without images
        sources = [frame for frame in run.frames if frame.event]
    run.events = [
        _event(number, record, folder, indices, check) for number, record in enumerate(sources, start=1)
    ]
    run.bad_numbers = check.bad
    run.track = [frame.geotag for frame in run.frames if frame.geotag is not None]
    run.track_source = "per-frame log" if run.track else ""
    if not run.track:
        run.track = [event.geotag for event in run.events if event.geotag is not None]
        run.track_source = "event positions" if run.track else ""
    return run


def _audit_kind(record: AuditRecord) -> str:
    return record.what if isinstance(record.what, str) else "other"
