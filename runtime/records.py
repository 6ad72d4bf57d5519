"""The run records: what ``vismem run`` logs, as typed records with units in their names, one
writer and one reader; and the run folder's layout, defined here once.

Two JSON Lines files per run (docs/design.md section 5):

- the per-frame log (``frames.jsonl``): one :class:`FrameRecord` per frame;
- the events log (``events/events.jsonl``): one :class:`EventRecord` per interesting frame, the
  :class:`AuditRecord` of every live change (parameter, command, link state) and the
  :class:`MessageRecord` of what the MAVLink link sent.

Every line carries ``schema`` (:data:`SCHEMA_VERSION`) and ``kind``. The reader refuses a newer
schema in one line, skips (and counts) lines it cannot parse, such as the torn last line of a
run that lost power, and never guesses a field's name or unit.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from vismem.core.errors import VismemError
from vismem.runtime.outputs import JsonlLog, OutputHealth
from vismem.runtime.vehicle import Geotag

__all__ = [
    "SCHEMA_VERSION",
    "FrameRecord",
    "EventRecord",
    "AuditRecord",
    "MessageRecord",
    "Record",
    "RecordLog",
    "RecordFile",
    "read_records",
    "next_image_index",
    "RunLayout",
    "unused_path",
]

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class FrameRecord:
    """One frame's outcome. ``t_s``: video time for files, wall-clock time for live sources."""

    kind: ClassVar[str] = "frame"
    frame: int
    t_s: float
    score: float
    level: float
    event: bool
    latency_ms: dict[str, float] = field(default_factory=dict)  # stage -> milliseconds
    geotag: Geotag | None = None


@dataclass(frozen=True)
class EventRecord:
    """One interesting frame. ``image`` is the saved JPEG's name, relative to the events log's folder."""

    kind: ClassVar[str] = "event"
    frame: int
    t_s: float
    score: float
    level: float
    reason: str  # why the policy fired, e.g. "level 0.52 >= 0.40"
    wall_time_s: float  # Unix time on the companion computer
    image: str | None = None
    utc_s: float | None = None  # the autopilot's UTC time, when it sent one
    geotag: Geotag | None = None


@dataclass(frozen=True)
class AuditRecord:
    """A change while running: ``what`` is "param", "command" or "link"; ``details`` say which."""

    kind: ClassVar[str] = "audit"
    what: str
    after_frame: int  # the last frame processed before the change (-1: before the first)
    wall_time_s: float
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class MessageRecord:
    """MAVLink messages the link sent, as decoded fields; ``frame`` is the frame they tag, if any."""

    kind: ClassVar[str] = "mavlink"
    wall_time_s: float
    messages: list[dict[str, Any]]
    frame: int | None = None
    image_index: int | None = None  # the CAMERA_IMAGE_CAPTURED index, for an event's messages


Record = FrameRecord | EventRecord | AuditRecord | MessageRecord
_TYPES: dict[str, type] = {cls.kind: cls for cls in (FrameRecord, EventRecord, AuditRecord, MessageRecord)}


def to_line(record: Record) -> dict[str, Any]:
    """The JSON object of one record: schema, kind, then its fields (a geotag as a nested object)."""
    line: dict[str, Any] = {"schema": SCHEMA_VERSION, "kind": record.kind}
    for item in fields(record):
        value = getattr(record, item.name)
        if isinstance(value, Geotag):
            value = {name.name: getattr(value, name.name) for name in fields(Geotag)}
        line[item.name] = value
    return line


def _geotag(value: Any) -> Geotag | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError("geotag must be an object")
    geotag = Geotag(**value)
    for name in ("lat_deg", "lon_deg", "alt_m", "relative_alt_m", "age_s"):
        if not isinstance(getattr(geotag, name), (int, float)):
            raise ValueError(f"geotag {name} must be a number")
    if not (-90 <= geotag.lat_deg <= 90 and -180 <= geotag.lon_deg <= 180):
        raise ValueError("geotag outside WGS84 ranges")
    return geotag


def _number(value: Any, name: str, optional: bool = False) -> Any:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number")
    return value


def from_line(line: dict[str, Any]) -> Record:
    """Parse one JSON object into its record; ValueError/TypeError if it is not one."""
    cls = _TYPES.get(line.get("kind"))  # type: ignore[arg-type]
    if cls is None:
        raise ValueError(f"unknown kind {line.get('kind')!r}")
    values = {key: value for key, value in line.items() if key not in ("schema", "kind")}
    if "geotag" in values:
        values["geotag"] = _geotag(values["geotag"])
    record = cls(**values)
    for name in ("frame", "after_frame", "image_index"):
        if hasattr(record, name):
            value = getattr(record, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{name} must be an integer")
    for name in ("t_s", "score", "level", "wall_time_s"):
        if hasattr(record, name):
            _number(getattr(record, name), name, optional=name in ("score", "level"))
    if isinstance(record, EventRecord) and record.image is not None and not _plain_name(record.image):
        raise ValueError(f"image {record.image!r} is not a file name in the events folder")
    return record


def _plain_name(name: Any) -> bool:
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name


class RecordLog:
    """The one writer of run records: a JSON Lines file, one record per line, flushed per line.

    Thread-safe, so the MAVLink link can publish its own records from its threads while the
    loop writes frames. A write never raises for a full or failing disk: the records wait and
    are retried with backoff (:class:`vismem.runtime.outputs.JsonlLog`), counted in ``health``.
    ``append=True`` continues an existing log on a fresh line (what ``vismem run`` does, so a
    restart keeps every line of the run before it).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        append: bool = False,
        fsync: bool = False,
        what: str = "run log",
        max_unwritten: int = 10_000,
    ) -> None:
        self._log = JsonlLog(path, append=append, fsync=fsync, max_unwritten=max_unwritten, what=what)
        self._lock = threading.Lock()

    @property
    def path(self) -> Path:
        return self._log.path

    @property
    def lines(self) -> int:
        return self._log.lines

    @property
    def health(self) -> OutputHealth:
        return self._log.health

    def write(self, record: Record) -> bool:
        """Write one record; True if it (and every record before it) is in the file."""
        with self._lock:
            return self._log.write(to_line(record))

    def close(self) -> None:
        with self._lock:
            self._log.close()

    def __enter__(self) -> RecordLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RecordFile:
    """One log read back: its records in order, and how many lines could not be read."""

    path: Path
    records: list[Record]
    skipped: int = 0

    def of(self, cls: type) -> list:
        return [record for record in self.records if isinstance(record, cls)]

    @property
    def frames(self) -> list[FrameRecord]:
        return self.of(FrameRecord)

    @property
    def events(self) -> list[EventRecord]:
        return self.of(EventRecord)

    @property
    def audits(self) -> list[AuditRecord]:
        return self.of(AuditRecord)

    @property
    def messages(self) -> list[MessageRecord]:
        return self.of(MessageRecord)


def read_records(path: str | os.PathLike[str]) -> RecordFile:
    """The one reader of run records. A file from a newer vismem is refused in one line."""
    path = Path(path)
    try:
        handle = open(path, encoding="utf-8", errors="replace")
    except OSError as error:
        raise VismemError(f"cannot read run log {path}: {error.strerror or error}") from None
    records: list[Record] = []
    skipped = 0
    with handle:
        for number, text in enumerate(handle, start=1):
            if not text.strip():
                continue
            try:
                line = json.loads(text, parse_constant=lambda _: math.nan)
            except ValueError:
                skipped += 1
                continue
            if not isinstance(line, dict):
                skipped += 1
                continue
            schema = line.get("schema")
            if isinstance(schema, int) and not isinstance(schema, bool) and schema > SCHEMA_VERSION:
                raise VismemError(
                    f"{path} line {number}: run-record schema {schema} is newer than this vismem reads "
                    f"({SCHEMA_VERSION}): upgrade vismem"
                )
            if schema != SCHEMA_VERSION:
                raise VismemError(
                    f'{path} line {number}: not a vismem run log (expected "schema": {SCHEMA_VERSION} '
                    "on every line)"
                )
            try:
                records.append(from_line(line))
            except (TypeError, ValueError):
                skipped += 1
    return RecordFile(path, records, skipped)


def next_image_index(events_log: str | os.PathLike[str]) -> int:
    """One more than the highest CAMERA_IMAGE_CAPTURED ``image_index`` an events log records (0 for
    none, or no log): where a restarted run goes on counting, as MAVLink's camera protocol wants
    image indices that only grow."""
    events_log = Path(events_log)
    if not events_log.exists():
        return 0
    indices = [m.image_index for m in read_records(events_log).messages if m.image_index is not None]
    return max(indices) + 1 if indices else 0


def set_aside_unreadable(log: Path) -> Path | None:
    """Move a log this vismem cannot read (another schema, not a run log) aside to
    ``NAME.unreadable-<time>``, so a run appends to a log it can read back; returns where it went."""
    if not log.is_file() or _first_line_is_a_record(log):
        return None
    aside = log.with_name(f"{log.name}.unreadable-{time.strftime('%Y%m%d-%H%M%S')}")
    os.replace(log, aside)
    return aside


def _first_line_is_a_record(log: Path) -> bool:
    """Whether the first line of a log carries this schema (the reader refuses a file whose lines do
    not): a look at one line, so a long flight's log costs nothing at start."""
    with open(log, encoding="utf-8", errors="replace") as handle:
        for text in handle:
            if text.strip():
                try:
                    line = json.loads(text)
                except ValueError:
                    return True  # a torn line: the reader skips it
                return isinstance(line, dict) and line.get("schema") == SCHEMA_VERSION
    return True  # empty


@dataclass(frozen=True)
class RunLayout:
    """Where each output of a run lives under its folder (what ``vismem demo`` writes and
    ``vismem report`` reads by default; ``--log`` and ``--events`` may put them elsewhere)."""

    root: Path

    FRAMES_LOG: ClassVar[str] = "frames.jsonl"
    EVENTS_DIR: ClassVar[str] = "events"
    EVENTS_LOG: ClassVar[str] = "events.jsonl"
    VIDEO: ClassVar[str] = "annotated.mp4"
    STATE: ClassVar[str] = "memory.npz"
    REPORT: ClassVar[dict[str, str]] = {
        "html": "report.html",
        "map": "map.png",
        "timeline": "timeline.png",
        "geojson": "events.geojson",
        "kml": "events.kml",
    }

    @property
    def frames_log(self) -> Path:
        return self.root / self.FRAMES_LOG

    @property
    def events_dir(self) -> Path:
        return self.root / self.EVENTS_DIR

    @property
    def events_log(self) -> Path:
        return events_log_in(self.events_dir)

    @property
    def video(self) -> Path:
        return self.root / self.VIDEO

    @property
    def state(self) -> Path:
        return self.root / self.STATE

    def report_file(self, name: str) -> Path:
        return self.root / self.REPORT[name]


def events_log_in(events_dir: Path) -> Path:
    """The events log inside an events folder (``--events DIR``)."""
    return Path(events_dir) / RunLayout.EVENTS_LOG


def event_image_name(frame: int) -> str:
    """The saved JPEG of an interesting frame, inside the events folder."""
    return f"frame_{int(frame):06d}.jpg"


def unused_path(path: str | os.PathLike[str]) -> Path:
    """``path`` if nothing is there, else the first free ``NAME.1.SUFFIX``, ``NAME.2.SUFFIX``...: for
    outputs that cannot be appended to (a video), so a restart never overwrites the last run's."""
    path = Path(path)
    number = 0
    candidate = path
    while candidate.exists():
        number += 1
        candidate = path.with_name(f"{path.stem}.{number}{path.suffix}")
    return candidate
