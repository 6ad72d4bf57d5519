"""``vismem report RUN_DIR``: the flight review of one run - a map, GeoJSON/KML and one HTML page.

Reads what ``vismem run`` left in a run folder (the layout ``vismem demo`` writes):

- the per-frame log ``frames.jsonl`` (``--log``; override with ``--frames-log FILE``): ``frame``,
  ``t``, ``score``, ``level``, ``event`` per frame, and a position where the runtime logged one;
- the events folder ``events/`` (``--events``; override with ``--events DIR``): ``events.jsonl``
  (one record per interesting frame - ``frame``, ``t``, ``level``, ``reason``, ``image`` and,
  with MAVLink, ``geotagged`` and the CAMERA_IMAGE_CAPTURED sent, under ``mavlink`` - plus audit
  records with a ``kind``: parameter changes, commands, link notes) and the saved frames
  ``frame_NNNNNN.jpg`` with their density-map overlays.

and writes into the run folder (or ``--out DIR``):

- ``map.png``: the vehicle's track from the logged positions (the per-frame log's, else the
  events' own geotags) and a numbered marker per geotagged event, sized and coloured by level;
  north up, equal scale, metres east/north of the track's centre on the axes and degrees on the
  opposite axes, a scale bar. A run without positions gets a placeholder saying so.
- ``timeline.png``: the level (and the raw score) over time with the events marked and numbered.
- ``events.geojson`` (RFC 7946 FeatureCollection, one Point per geotagged event, coordinates
  ``[lon, lat, alt]``) and ``events.kml`` (a ``<Placemark>`` per geotagged event): time, level,
  frame index and image path for QGIS, Google Earth and ground stations. Nothing geotagged: an
  empty FeatureCollection / an empty Document.
- ``report.html``: one self-contained page (no scripts, fonts or styles from anywhere: the PNGs
  and the thumbnails are embedded as data URIs, the full-size frames linked relative to the page
  when they sit below it, else embedded too): the summary, the timeline, the map, and every
  event frame as a thumbnail with its time, level and position; clicking one shows it large.

Positions are read from these fields (the first that a record has wins):

1. ``geotagged: false`` on a record (the MAVLink link notes it on every frame) means no position,
   whatever else it carries;
2. top-level ``lat``/``lon`` (or ``latitude``/``longitude``), with ``alt``/``altitude`` and
   ``relative_alt``: degrees and metres, or degE7 and millimetres when the values are integers
   out of the degree range (MAVLink's units) or the keys end in ``_e7`` / ``_mm``;
3. ``position`` (or ``geotag`` / ``geo`` / ``gps`` / ``location``): the same keys in a nested
   object, or a list ``[lat, lon, alt, relative_alt]`` - all integers: degE7 and mm, as
   ``runtime/mavlink.py`` notes it on every frame with a fresh position; else degrees and metres;
4. a ``CAMERA_IMAGE_CAPTURED`` (or ``GLOBAL_POSITION_INT``) message in the record's ``mavlink``
   list, as ``runtime/mavlink.py`` logs it: ``lat``/``lon`` degE7, ``alt``/``relative_alt`` mm,
   skipped when its own ``geotagged`` is false. Its ``time_utc`` (us, 0 = unknown) gives the
   event's UTC time, else the record's ``wall_time``.

(0, 0) is never a position: MAVLink sends it for "not geotagged".
The PNGs need matplotlib (in the dev and train extras).
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import os
import statistics
import sys
import urllib.parse
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from vismem.core.errors import VismemError
from vismem.runtime.outputs import write_bytes_atomic
from vismem.tools.plotting import pyplot

__all__ = [
    "Position",
    "Event",
    "RunData",
    "load_run",
    "position_of",
    "events_geojson",
    "events_kml",
    "write_report",
    "main",
]

FRAMES_LOG = "frames.jsonl"
EVENTS_DIR = "events"
EVENTS_LOG = "events.jsonl"
OUTPUTS = {"map": "map.png", "timeline": "timeline.png", "geojson": "events.geojson", "kml": "events.kml",
           "html": "report.html"}
KML_NAMESPACE = "http://www.opengis.net/kml/2.2"
EARTH_RADIUS_M = 6_371_008.8  # mean radius: plenty for a local map
THUMB_WIDTH = 320

_POSITION_MESSAGES = ("CAMERA_IMAGE_CAPTURED", "GLOBAL_POSITION_INT")
_NESTED = ("position", "geotag", "geo", "gps", "location")
_LAT_KEYS = ("lat", "latitude", "lat_deg")
_LON_KEYS = ("lon", "lng", "longitude", "lon_deg")
_LAT_E7_KEYS = ("lat_e7", "lat_deg_e7", "latitude_e7")
_LON_E7_KEYS = ("lon_e7", "lon_deg_e7", "longitude_e7")
_ALT_KEYS = ("alt", "altitude", "alt_m", "altitude_m", "alt_msl")
_ALT_MM_KEYS = ("alt_mm", "altitude_mm")
_REL_KEYS = ("relative_alt", "relative_alt_m", "alt_rel", "relative_altitude")
_REL_MM_KEYS = ("relative_alt_mm",)


# ----------------------------------------------------------------------------------------------
# what a run folder holds


@dataclass(frozen=True)
class Position:
    """A WGS84 position: degrees, altitude above mean sea level and above home in metres (None = unknown)."""

    lat: float
    lon: float
    alt: float | None = None
    relative_alt: float | None = None


@dataclass
class Event:
    """One interesting frame, numbered from 1 in the order of the events log."""

    number: int
    frame: int | None
    t: float | None
    level: float | None
    score: float | None
    reason: str | None
    image: Path | None  # the saved frame, resolved to an existing file (None: not found)
    logged_image: str | None  # the path as the log wrote it
    position: Position | None
    time_utc: datetime | None = None  # the autopilot's UTC time, else the host's wall clock
    image_index: int | None = None
    position_age_s: float | None = None

    @property
    def geotagged(self) -> bool:
        return self.position is not None


@dataclass
class FramePoint:
    frame: int | None
    t: float | None
    score: float | None
    level: float | None
    event: bool
    total_ms: float | None = None


@dataclass
class RunData:
    """A run folder read back: frames, events, the track and what else the logs hold."""

    run_dir: Path
    frames_log: Path | None
    events_log: Path | None
    events_dir: Path | None
    frames: list[FramePoint] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    track: list[Position] = field(default_factory=list)
    track_source: str = ""  # "per-frame log", "events log" (its other records), "event positions" or ""
    audit: Counter = field(default_factory=Counter)  # kinds of the events log's other records
    skipped_lines: int = 0

    @property
    def empty(self) -> bool:
        return not self.frames and not self.events

    @property
    def geotagged(self) -> list[Event]:
        return [event for event in self.events if event.position is not None]


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _integer(value: Any) -> int | None:
    number = _number(value)
    return int(number) if number is not None and number == int(number) else None


def _first(record: Mapping[str, Any], keys: Sequence[str]) -> tuple[str, Any] | None:
    for key in keys:
        if key in record and record[key] is not None:
            return key, record[key]
    return None


def _valid(lat: float | None, lon: float | None) -> bool:
    return (lat is not None and lon is not None and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0
            and not (lat == 0.0 and lon == 0.0))


def _coordinates(record: Mapping[str, Any], e7: bool | None = None) -> Position | None:
    """lat/lon/alt from one flat mapping; ``e7`` forces MAVLink units (degE7, mm), None guesses."""
    lat_item, lon_item = _first(record, _LAT_E7_KEYS), _first(record, _LON_E7_KEYS)
    scaled = lat_item is not None and lon_item is not None
    if not scaled:
        lat_item, lon_item = _first(record, _LAT_KEYS), _first(record, _LON_KEYS)
    if lat_item is None or lon_item is None:
        return None
    lat, lon = _number(lat_item[1]), _number(lon_item[1])
    if lat is None or lon is None:
        return None
    if e7 is None:
        integers = all(isinstance(item[1], int) and not isinstance(item[1], bool) for item in (lat_item, lon_item))
        e7 = scaled or (integers and (abs(lat) > 90 or abs(lon) > 180))
    if e7:
        lat, lon = lat / 1e7, lon / 1e7
    if not _valid(lat, lon):
        return None

    def height(metre_keys: Sequence[str], mm_keys: Sequence[str]) -> float | None:
        item = _first(record, mm_keys)
        if item is not None:
            value = _number(item[1])
            return None if value is None else value / 1e3
        item = _first(record, metre_keys)
        value = None if item is None else _number(item[1])
        if value is None:
            return None
        return value / 1e3 if e7 else value

    return Position(lat, lon, height(_ALT_KEYS, _ALT_MM_KEYS), height(_REL_KEYS, _REL_MM_KEYS))


def _sequence(values: Sequence[Any]) -> Position | None:
    """``[lat, lon, alt, relative_alt]`` (alt optional): all integers = MAVLink's degE7 and mm, as
    ``runtime/mavlink.py`` logs ``position``; otherwise degrees and metres."""
    numbers = [_number(v) for v in values]
    if numbers[0] is None or numbers[1] is None:
        return None
    integers = all(isinstance(v, int) and not isinstance(v, bool) for v in values if v is not None)
    angle, height = (1e7, 1e3) if integers else (1.0, 1.0)
    lat, lon = numbers[0] / angle, numbers[1] / angle
    if not _valid(lat, lon):
        return None
    heights = [None if v is None else v / height for v in numbers[2:]] + [None, None]
    return Position(lat, lon, heights[0], heights[1])


def _messages(record: Mapping[str, Any]) -> Iterator[Mapping[str, Any]]:
    messages = record.get("mavlink")
    if isinstance(messages, list):
        for message in messages:
            if isinstance(message, Mapping) and message.get("msg") in _POSITION_MESSAGES:
                yield message


def position_of(record: Mapping[str, Any]) -> Position | None:
    """The position a log record carries, or None (see the module docstring for the fields read)."""
    if record.get("geotagged") is False:
        return None
    position = _coordinates(record)
    if position is not None:
        return position
    for key in _NESTED:
        nested = record.get(key)
        if isinstance(nested, Mapping) and nested.get("geotagged") is not False:
            position = _coordinates(nested)
            if position is not None:
                return position
        elif isinstance(nested, (list, tuple)) and 2 <= len(nested) <= 4:
            position = _sequence(nested)
            if position is not None:
                return position
    found = None
    for message in _messages(record):
        if message.get("geotagged") is False:
            continue
        position = _coordinates(message, e7=True)
        if position is not None and (found is None or message.get("msg") == "CAMERA_IMAGE_CAPTURED"):
            found = position
    return found


def _utc(value: Any) -> datetime | None:
    """A UTC time from epoch seconds, milliseconds or microseconds (0 = unknown), or an ISO string."""
    if isinstance(value, str):
        try:
            parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            return None
        return parsed if parsed.tzinfo else parsed.replace(tzinfo=timezone.utc)
    number = _number(value)
    if number is None or number <= 0:
        return None
    for scale in (1.0, 1e3, 1e6, 1e9):  # s, ms, us, ns: whichever lands after 2001
        seconds = number / scale
        if 1e9 <= seconds < 1e10:
            try:
                return datetime.fromtimestamp(seconds, tz=timezone.utc)
            except (OverflowError, OSError, ValueError):
                return None
    return None


def _event_time(record: Mapping[str, Any]) -> datetime | None:
    for message in _messages(record):
        if message.get("msg") == "CAMERA_IMAGE_CAPTURED":
            when = _utc(message.get("time_utc"))
            if when is not None:
                return when
    for key in ("time_utc", "utc", "wall_time"):
        when = _utc(record.get(key))
        if when is not None:
            return when
    return None


def _read_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    """The objects of a JSON Lines file and how many lines were unreadable (a torn last line...)."""
    records, skipped = [], 0
    try:
        handle = open(path, encoding="utf-8", errors="replace")
    except OSError as error:
        raise VismemError(f"cannot read {path}: {error.strerror or error}") from None
    with handle:
        for line in handle:
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                skipped += 1
                continue
            if isinstance(record, dict):
                records.append(record)
            else:
                skipped += 1
    return records, skipped


def _is_frame(record: Mapping[str, Any]) -> bool:
    return "kind" not in record and _integer(record.get("frame")) is not None


def _is_event(record: Mapping[str, Any]) -> bool:
    return _is_frame(record) and (record.get("event") is True or isinstance(record.get("reason"), str))


def _file_url_path(record: Mapping[str, Any]) -> Path | None:
    for message in _messages(record):
        url = message.get("file_url")
        if isinstance(url, str) and url.startswith("file://"):
            return Path(urllib.parse.unquote(urllib.parse.urlparse(url).path))
    return None


def _resolve_image(record: Mapping[str, Any], run_dir: Path, events_dir: Path | None) -> Path | None:
    """The saved frame of an event record: the log's path is relative to where ``vismem run`` ran,
    so look beside the events log first, then as logged, then by the frame's standard name."""
    logged = record.get("image")
    candidates: list[Path] = []
    if isinstance(logged, str) and logged:
        path = Path(logged)
        if events_dir is not None:
            candidates.append(events_dir / path.name)
        candidates += [path] if path.is_absolute() else [run_dir / path, Path.cwd() / path]
    url_path = _file_url_path(record)
    if url_path is not None:
        candidates += [url_path] + ([events_dir / url_path.name] if events_dir is not None else [])
    frame = _integer(record.get("frame"))
    if events_dir is not None and frame is not None:
        candidates.append(events_dir / f"frame_{frame:06d}.jpg")
    for candidate in candidates:
        try:
            if candidate.is_file():
                return candidate
        except OSError:
            continue
    return None


def _make_event(number: int, record: Mapping[str, Any], run_dir: Path, events_dir: Path | None) -> Event:
    capture = next((m for m in _messages(record) if m.get("msg") == "CAMERA_IMAGE_CAPTURED"), {})
    image_index = _integer(record.get("image_index"))
    if image_index is None:
        image_index = _integer(capture.get("image_index"))
    age = _number(capture.get("position_age_s"))
    logged = record.get("image")
    return Event(
        number=number,
        frame=_integer(record.get("frame")),
        t=_number(record.get("t")),
        level=_number(record.get("level")),
        score=_number(record.get("score")),
        reason=record.get("reason") if isinstance(record.get("reason"), str) else None,
        image=_resolve_image(record, run_dir, events_dir),
        logged_image=logged if isinstance(logged, str) else None,
        position=position_of(record),
        time_utc=_event_time(record),
        image_index=image_index,
        position_age_s=age,
    )


def load_run(run_dir: Path, frames_log: Path | None = None, events_dir: Path | None = None) -> RunData:
    """Read a run folder: ``RUN_DIR/frames.jsonl`` and ``RUN_DIR/events/`` unless overridden."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise VismemError(f"no run folder {run_dir}")
    if frames_log is None:
        frames_log = run_dir / FRAMES_LOG
        if not frames_log.is_file():
            others = [p for p in sorted(run_dir.glob("*.jsonl")) if p.name != EVENTS_LOG]
            frames_log = others[0] if len(others) == 1 else None
    elif not Path(frames_log).is_file():
        raise VismemError(f"--frames-log {frames_log}: no such file")
    if events_dir is None:
        events_dir = run_dir / EVENTS_DIR
        if not (events_dir / EVENTS_LOG).is_file() and (run_dir / EVENTS_LOG).is_file():
            events_dir = run_dir
        elif not events_dir.is_dir():
            events_dir = None
    elif not Path(events_dir).is_dir():
        raise VismemError(f"--events {events_dir}: no such folder")
    events_log = Path(events_dir) / EVENTS_LOG if events_dir is not None else None
    if events_log is not None and not events_log.is_file():
        events_log = None
    if frames_log is None and events_log is None:
        raise VismemError(f"{run_dir} holds no per-frame log ({FRAMES_LOG}) and no {EVENTS_DIR}/{EVENTS_LOG}: "
                          "not a run folder? (--frames-log FILE and --events DIR name other layouts)")
    run = RunData(run_dir, Path(frames_log) if frames_log else None, events_log,
                  Path(events_dir) if events_dir is not None else None)

    frame_records: list[dict[str, Any]] = []
    if run.frames_log is not None:
        frame_records, skipped = _read_jsonl(run.frames_log)
        run.skipped_lines += skipped
        frame_records = [r for r in frame_records if _is_frame(r)]
    track: list[Position] = []
    between_events = False  # a position on a frame that is not an event: the runtime logs a real track
    for record in frame_records:
        point = FramePoint(_integer(record.get("frame")), _number(record.get("t")), _number(record.get("score")),
                           _number(record.get("level")), _is_event(record), _number(record.get("total_ms")))
        run.frames.append(point)
        position = position_of(record)
        if position is not None:
            track.append(position)
            between_events = between_events or not point.event

    event_records: list[dict[str, Any]] = []
    logged_positions: list[Position] = []  # every position in the events log, in its order
    audit_positions = False  # ... some of them on records that are not events
    if run.events_log is not None:
        records, skipped = _read_jsonl(run.events_log)
        run.skipped_lines += skipped
        for record in records:
            event = _is_event(record)
            if event:
                event_records.append(record)
            else:
                run.audit[str(record.get("kind", "other"))] += 1
            position = position_of(record)
            if position is not None:
                logged_positions.append(position)
                audit_positions = audit_positions or not event
    if not event_records:  # no events log: the per-frame log's events (without their image paths)
        event_records = [r for r in frame_records if _is_event(r)]
    run.events = [_make_event(number, record, run.run_dir, run.events_dir)
                  for number, record in enumerate(event_records, start=1)]
    if between_events:
        run.track, run.track_source = track, "per-frame log"
    elif audit_positions:
        run.track, run.track_source = logged_positions, "events log"
    else:
        run.track = [e.position for e in run.events if e.position is not None]
        run.track_source = "event positions" if run.track else ""
    return run


# ----------------------------------------------------------------------------------------------
# GeoJSON and KML


def _relative(path: Path | None, base: Path) -> str | None:
    """``path`` relative to ``base`` (POSIX), or absolute when it is not below it."""
    if path is None:
        return None
    try:
        return Path(os.path.relpath(path.resolve(), base.resolve())).as_posix() if _below(path, base) else str(path.resolve())
    except ValueError:  # another drive (Windows)
        return str(path.resolve())


def _below(path: Path, base: Path) -> bool:
    try:
        path.resolve().relative_to(base.resolve())
        return True
    except ValueError:
        return False


def _image_reference(event: Event, base: Path) -> str | None:
    return _relative(event.image, base) if event.image is not None else event.logged_image


def _iso(when: datetime | None) -> str | None:
    return when.astimezone(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z") if when else None


def _round(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)


def event_properties(event: Event, base: Path) -> dict[str, Any]:
    """What GeoJSON and KML say about an event (``image`` relative to ``base``, the output folder)."""
    position = event.position
    return {
        "number": event.number,
        "frame": event.frame,
        "t": event.t,
        "time": _iso(event.time_utc),
        "level": event.level,
        "score": event.score,
        "reason": event.reason,
        "image": _image_reference(event, base),
        "image_index": event.image_index,
        "alt_m": _round(position.alt, 3) if position else None,
        "relative_alt_m": _round(position.relative_alt, 3) if position else None,
        "position_age_s": event.position_age_s,
    }


def events_geojson(events: Iterable[Event], base: Path) -> dict[str, Any]:
    """An RFC 7946 FeatureCollection: one Point per geotagged event, coordinates [lon, lat(, alt)]."""
    features = []
    for event in events:
        position = event.position
        if position is None:
            continue
        coordinates = [round(position.lon, 7), round(position.lat, 7)]
        if position.alt is not None:
            coordinates.append(round(position.alt, 3))
        features.append({"type": "Feature", "id": event.number,
                         "geometry": {"type": "Point", "coordinates": coordinates},
                         "properties": event_properties(event, base)})
    return {"type": "FeatureCollection", "features": features}


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def events_kml(events: Iterable[Event], base: Path, name: str = "vismem events") -> bytes:
    """A KML 2.2 document: a <Placemark> per geotagged event (time, level, frame, image); UTF-8 bytes."""
    ET.register_namespace("", KML_NAMESPACE)
    ns = f"{{{KML_NAMESPACE}}}"
    root = ET.Element(f"{ns}kml")
    document = ET.SubElement(root, f"{ns}Document")
    ET.SubElement(document, f"{ns}name").text = name
    ET.SubElement(document, f"{ns}description").text = "Interesting frames detected by vismem, numbered like the report's map."
    for event in events:
        position = event.position
        if position is None:
            continue
        properties = event_properties(event, base)
        placemark = ET.SubElement(document, f"{ns}Placemark", id=f"event-{event.number}")
        ET.SubElement(placemark, f"{ns}name").text = f"#{event.number}"
        image = properties["image"]
        lines = [f"frame {event.frame}", f"t {_fmt(event.t, 2)} s", f"level {_fmt(event.level)}"]
        if properties["time"]:
            lines.append(f"time {properties['time']}")
        description = ", ".join(lines)
        if image:
            description += f'<br/><img src="{html.escape(image)}" width="{THUMB_WIDTH}"/><br/>{html.escape(image)}'
        ET.SubElement(placemark, f"{ns}description").text = description
        if properties["time"]:
            stamp = ET.SubElement(placemark, f"{ns}TimeStamp")
            ET.SubElement(stamp, f"{ns}when").text = properties["time"]
        style = ET.SubElement(placemark, f"{ns}Style")
        icon = ET.SubElement(style, f"{ns}IconStyle")
        ET.SubElement(icon, f"{ns}scale").text = f"{0.8 + 1.2 * min(max(event.level or 0.0, 0.0), 1.0):.2f}"
        extended = ET.SubElement(placemark, f"{ns}ExtendedData")
        for key, value in properties.items():
            if value is None:
                continue
            data = ET.SubElement(extended, f"{ns}Data", name=key)
            ET.SubElement(data, f"{ns}value").text = str(value)
        point = ET.SubElement(placemark, f"{ns}Point")
        if position.alt is not None:
            ET.SubElement(point, f"{ns}altitudeMode").text = "absolute"
            coordinates = f"{position.lon:.7f},{position.lat:.7f},{position.alt:.3f}"
        else:
            ET.SubElement(point, f"{ns}altitudeMode").text = "clampToGround"
            coordinates = f"{position.lon:.7f},{position.lat:.7f}"
        ET.SubElement(point, f"{ns}coordinates").text = coordinates
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


# ----------------------------------------------------------------------------------------------
# the PNGs


def _pyplot():
    return pyplot()


def _save_figure(figure, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        figure.savefig(tmp, format="png", metadata={"Software": None}, bbox_inches="tight", pad_inches=0.12)
        os.replace(tmp, path)
    except OSError as error:
        raise VismemError(f"cannot write {path}: {error.strerror or error}") from None
    finally:
        import matplotlib.pyplot as plt

        plt.close(figure)
        if tmp.exists():
            tmp.unlink()


def _placeholder(plt, path: Path, text: str, size: tuple[float, float]) -> None:
    figure = plt.figure(figsize=size, dpi=100)
    figure.text(0.5, 0.5, text, ha="center", va="center", fontsize=13, color="#555", wrap=True)
    _save_figure(figure, path)


def _time_axis(run: RunData) -> tuple[list[float] | None, str, float]:
    """x values of the frames for the timeline, the axis label, and the offset subtracted."""
    times = [point.t for point in run.frames]
    if run.frames and all(t is not None for t in times):
        offset = times[0] if times[0] is not None and times[0] > 1e6 else 0.0  # live sources log wall-clock t
        label = "seconds since the first frame" if offset else "t (s)"
        return [t - offset for t in times], label, offset  # type: ignore[operator]
    if run.frames and all(point.frame is not None for point in run.frames):
        return [float(point.frame) for point in run.frames], "frame", 0.0  # type: ignore[arg-type]
    return None, "t (s)", 0.0


def draw_timeline(plt, run: RunData, path: Path) -> None:
    """The level over time with each event marked and numbered like the map."""
    from matplotlib import patheffects

    xs, label, offset = _time_axis(run)
    figure, axis = plt.subplots(figsize=(11, 3.4), dpi=110, layout="constrained")
    if xs is not None:
        scores = [math.nan if p.score is None else p.score for p in run.frames]
        levels = [math.nan if p.level is None else p.level for p in run.frames]
        axis.plot(xs, scores, color="#9aa7b8", linewidth=0.8, alpha=0.8, label="score (raw)")
        axis.plot(xs, levels, color="#1f4e9c", linewidth=1.6, label="level (smoothed)")
    by_frame = {p.frame: x for p, x in zip(run.frames, xs)} if xs is not None else {}
    event_x, event_y, numbers, tagged = [], [], [], []
    for event in run.events:
        if label == "frame":
            x = event.frame
        elif event.t is not None:
            x = event.t - offset
        else:
            x = by_frame.get(event.frame)
        if x is None:
            continue
        event_x.append(x)
        event_y.append(event.level if event.level is not None else (event.score or 0.0))
        numbers.append(event.number)
        tagged.append(event.geotagged)
    if event_x:
        for x in event_x:
            axis.axvline(x, color="#d62728", linewidth=0.7, alpha=0.35, zorder=1)
        some = any(tagged)  # only a run with geotags tells geotagged and untagged events apart
        filled = [i for i, g in enumerate(tagged) if g or not some]
        hollow = [i for i, g in enumerate(tagged) if some and not g]
        if filled:
            axis.scatter([event_x[i] for i in filled], [event_y[i] for i in filled], s=42, color="#d62728",
                         edgecolor="black", linewidth=0.6, zorder=4, label="event (geotagged)" if some else "event")
        if hollow:
            axis.scatter([event_x[i] for i in hollow], [event_y[i] for i in hollow], s=42, facecolor="white",
                         edgecolor="#d62728", linewidth=1.4, zorder=4, label="event (not geotagged)")
        every = max(1, math.ceil(len(event_x) / 30))  # at most ~30 numbers: the thumbnails list them all
        for i, (x, y, number) in enumerate(zip(event_x, event_y, numbers)):
            if i % every == 0:
                axis.annotate(str(number), (x, y), xytext=(0, 7), textcoords="offset points", ha="center",
                              fontsize=8, fontweight="bold", color="#8b0000", zorder=5,
                              path_effects=[patheffects.withStroke(linewidth=2.5, foreground="white")])
    axis.set_xlabel(label)
    axis.set_ylabel("interest")
    tops = [v for v in ([p.level for p in run.frames] + [p.score for p in run.frames] + event_y) if v is not None]
    axis.set_ylim(0.0, max(tops + [0.1]) * 1.15)
    axis.grid(True, alpha=0.3)
    frames = f"{len(run.frames)} frames" if run.frames else "no per-frame log"
    axis.set_title(f"Interest level over the run: {frames}, {len(run.events)} events")
    if xs is not None or event_x:
        figure.legend(loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    _save_figure(figure, path)


def _nice_length(span: float) -> float:
    """A 1-2-5 length near a fifth of ``span``."""
    target = max(span / 5.0, 1e-9)
    power = 10 ** math.floor(math.log10(target))
    for step in (5, 2, 1):
        if step * power <= target:
            return step * power
    return power


def draw_map(plt, run: RunData, path: Path) -> None:
    """Track and geotagged events in a local east/north frame (metres or km), north up, equal scale."""
    from matplotlib import patheffects
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, MaxNLocator
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    events = run.geotagged
    points = run.track + [e.position for e in events if e.position is not None]
    lats, lons = [p.lat for p in points], [p.lon for p in points]
    lat0, lon0 = (min(lats) + max(lats)) / 2.0, (min(lons) + max(lons)) / 2.0
    k_north = math.radians(1.0) * EARTH_RADIUS_M  # metres per degree of latitude
    k_east = k_north * math.cos(math.radians(lat0))
    spans = (max(lons) - min(lons)) * k_east, (max(lats) - min(lats)) * k_north
    unit, scale = ("km", 1e3) if max(spans) > 5e3 else ("m", 1.0)

    def east(lon: float) -> float:
        return (lon - lon0) * k_east / scale

    def north(lat: float) -> float:
        return (lat - lat0) * k_north / scale

    xs_all = [east(p.lon) for p in points]
    ys_all = [north(p.lat) for p in points]
    minimum = 10.0 / scale  # show at least 10 m around a hover
    half_x = max(max(xs_all) - min(xs_all), minimum) / 2.0 * 1.15
    half_y = max(max(ys_all) - min(ys_all), minimum) / 2.0 * 1.15
    half_y, half_x = max(half_y, 0.4 * half_x), max(half_x, 0.4 * half_y)  # between 2:5 and 5:2
    cx, cy = (max(xs_all) + min(xs_all)) / 2.0, (max(ys_all) + min(ys_all)) / 2.0
    height = min(11.0, max(4.0, 5.8 * half_y / half_x + 1.9))
    figure, axis = plt.subplots(figsize=(9.0, height), dpi=110, layout="constrained")
    handles: list = []
    if run.track:
        axis.plot([east(p.lon) for p in run.track], [north(p.lat) for p in run.track], color="#4c72b0",
                  linewidth=1.8, alpha=0.85, zorder=2,
                  label="track" + (" (joining the event positions)" if run.track_source == "event positions" else ""))
        first, last = run.track[0], run.track[-1]
        axis.scatter([east(first.lon)], [north(first.lat)], marker="^", s=70, color="#2ca02c", edgecolor="black",
                     zorder=3, label="start")
        axis.scatter([east(last.lon)], [north(last.lat)], marker="s", s=55, color="#555555", edgecolor="black",
                     zorder=3, label="end")
    if events:
        levels = [e.level if e.level is not None else (e.score or 0.0) for e in events]
        low, high = min(levels), max(levels)
        biggest = 600.0 if len(events) <= 12 else max(160.0, 600.0 * math.sqrt(12 / len(events)))
        smallest = biggest / 6.0
        xs = [east(e.position.lon) for e in events]  # type: ignore[union-attr]
        ys = [north(e.position.lat) for e in events]  # type: ignore[union-attr]
        if high - low > 1e-9:
            sizes = [smallest + (biggest - smallest) * (v - low) / (high - low) for v in levels]
            cloud = axis.scatter(xs, ys, s=sizes, c=levels, cmap="plasma", vmin=low, vmax=high,
                                 edgecolor="black", linewidth=0.8, alpha=0.85, zorder=4)
            bar = figure.colorbar(cloud, ax=axis, shrink=0.7, pad=0.01)
            bar.set_label("level at the event")
            what = "event, numbered (size, colour: level)"
        else:  # one level for all: nothing to scale by
            axis.scatter(xs, ys, s=(smallest + biggest) / 2.0, color="#cc4778", edgecolor="black", linewidth=0.8,
                         alpha=0.85, zorder=4)
            what = f"event, numbered (level {low:.3f})"
        handles.append(Line2D([], [], linestyle="", marker="o", markersize=10, markerfacecolor="#cc4778",
                              markeredgecolor="black", label=what))
    axis.set_xlim(cx - half_x, cx + half_x)
    axis.set_ylim(cy - half_y, cy + half_y)
    axis.set_aspect("equal", adjustable="box")  # equal metres both ways, north up
    axis.set_xlabel(f"east of the centre ({unit})")
    axis.set_ylabel(f"north of the centre ({unit})")
    axis.grid(True, alpha=0.3)
    axis.xaxis.set_major_locator(MaxNLocator(6))
    axis.yaxis.set_major_locator(MaxNLocator(6))
    digits = max(4, min(7, 2 - int(math.floor(math.log10(max(2 * min(half_x, half_y) * scale / k_north, 1e-7))))))
    degrees = FuncFormatter(lambda value, _pos: f"{value:.{digits}f}°")
    top = axis.secondary_xaxis("top", functions=(lambda x: lon0 + x * scale / k_east, lambda lon: (lon - lon0) * k_east / scale))
    top.set_xlabel("longitude (°, east +)")
    top.xaxis.set_major_locator(MaxNLocator(4))
    top.xaxis.set_major_formatter(degrees)
    right = axis.secondary_yaxis("right", functions=(lambda y: lat0 + y * scale / k_north, lambda lat: (lat - lat0) * k_north / scale))
    right.set_ylabel("latitude (°, north +)")
    right.yaxis.set_major_locator(MaxNLocator(5))
    right.yaxis.set_major_formatter(degrees)
    length = _nice_length(2 * half_x)
    label = f"{length:g} {unit}" if length >= 1 or unit == "m" else f"{length * 1e3:g} m"
    def crowd(left: bool) -> int:  # points in that bottom corner, where the scale bar would cover them
        x_edge = cx - half_x * 0.45 if left else cx + half_x * 0.45
        return sum(1 for x, y in zip(xs_all, ys_all)
                   if (x < x_edge if left else x > x_edge) and y < cy - half_y * 0.3)

    corner = "lower left" if crowd(True) <= crowd(False) else "lower right"
    axis.add_artist(AnchoredSizeBar(axis.transData, length, label, loc=corner, pad=0.6, borderpad=0.8,
                                    sep=4, frameon=True, size_vertical=half_y / 100.0, color="black"))
    axis.annotate("N", xy=(0.95, 0.96), xytext=(0.95, 0.85), xycoords="axes fraction", textcoords="axes fraction",
                  ha="center", va="center", fontsize=12, fontweight="bold",
                  arrowprops={"arrowstyle": "-|>", "color": "black", "linewidth": 1.5})
    tagged = f"{len(events)} of {len(run.events)} events geotagged"
    axis.set_title(f"Track and interesting events ({tagged})\ncentre {lat0:.6f}°, {lon0:.6f}°", fontsize=11)
    figure.legend(handles=axis.get_legend_handles_labels()[0] + handles, loc="outside lower center", ncol=4, fontsize=8,
                  frameon=False)
    if events:
        _number_markers(axis, xs, ys, [e.number for e in events], patheffects)
    _save_figure(figure, path)


def _number_markers(axis, xs: Sequence[float], ys: Sequence[float], numbers: Sequence[int], patheffects) -> None:
    """Number the event markers; a label that would sit on an earlier one moves round its marker."""
    figure = axis.figure
    figure.canvas.draw()  # final limits and layout, so data -> pixels is what gets saved
    offsets = [(8, 8), (-8, 8), (8, -12), (-8, -12), (14, -2), (-14, -2), (0, 14), (0, -16)]
    placed: list[tuple[float, float]] = []
    points_per_pixel = 72.0 / figure.dpi
    for x, y, number in zip(xs, ys, numbers):
        px, py = axis.transData.transform((x, y))
        choice = offsets[0]
        for dx, dy in offsets:
            lx, ly = px + dx / points_per_pixel, py + dy / points_per_pixel
            if all(abs(lx - qx) > 16 or abs(ly - qy) > 14 for qx, qy in placed):
                choice = (dx, dy)
                break
        placed.append((px + choice[0] / points_per_pixel, py + choice[1] / points_per_pixel))
        axis.annotate(str(number), (x, y), xytext=choice, textcoords="offset points", ha="center", va="center",
                      fontsize=9, fontweight="bold", zorder=5,
                      path_effects=[patheffects.withStroke(linewidth=3, foreground="white")])


# ----------------------------------------------------------------------------------------------
# the page


def _folder_name(path: Path) -> str:
    """The run folder's name, with its parent's when the name alone says little ("runs/demo/run")."""
    parts = path.resolve().parts
    return "/".join(parts[-2:]) if len(parts) >= 3 and parts[-1] in ("run", "runs", "out", "output") else parts[-1]


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _thumbnail(path: Path, width: int = THUMB_WIDTH) -> tuple[bytes, int, int] | None:
    """A small JPEG of a saved frame and its size, or None if it cannot be read."""
    import cv2
    import numpy as np

    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        return None
    height, original = image.shape[:2]
    if original > width:
        height = max(1, round(height * width / original))
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 82])
    return (encoded.tobytes(), image.shape[1], image.shape[0]) if ok else None


def _where(position: Position | None) -> str:
    if position is None:
        return "not geotagged"
    text = f"{abs(position.lat):.6f}° {'N' if position.lat >= 0 else 'S'}, {abs(position.lon):.6f}° {'E' if position.lon >= 0 else 'W'}"
    if position.alt is not None:
        text += f", {position.alt:.1f} m AMSL"
    if position.relative_alt is not None:
        text += f" ({position.relative_alt:.1f} m above home)"
    return text


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.2f} s"
    total = int(round(seconds))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours} h {minutes:02d} min {secs:02d} s" if hours else f"{minutes} min {secs:02d} s"


_CSS = """
:root{--fg:#1d2330;--muted:#5b6475;--line:#d9dee7;--accent:#1f4e9c;--bg:#f6f7f9}
*{box-sizing:border-box}
body{margin:0;font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",Arial,sans-serif;color:var(--fg);background:var(--bg)}
header{background:var(--accent);color:#fff;padding:14px 24px}
header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;opacity:.85}
main{max-width:1240px;margin:0 auto;padding:8px 24px 40px}
section{background:#fff;border:1px solid var(--line);border-radius:8px;margin:16px 0;padding:12px 18px}
h2{font-size:18px;margin:4px 0 10px}
table.summary{border-collapse:collapse}
table.summary th{text-align:left;font-weight:600;padding:3px 18px 3px 0;vertical-align:top;color:var(--muted)}
table.summary td{padding:3px 0}
img.figure{display:block;max-width:100%;height:auto;margin:0 auto}
.note{border-left:4px solid #e0a800;background:#fff8e1;padding:10px 14px;margin:8px 0}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(250px,1fr));gap:14px}
figure.event{margin:0;border:1px solid var(--line);border-radius:6px;overflow:hidden;background:#fafbfc}
figure.event a.thumb{display:block;background:#000;cursor:zoom-in}
figure.event img{display:block;width:100%;height:auto}
figure.event .missing{display:flex;align-items:center;justify-content:center;height:140px;color:var(--muted);background:#eceff3}
figure.event figcaption{padding:6px 9px;font-size:13px}
figure.event figcaption b{color:var(--accent)}
figure.event .pos{color:var(--muted)}
figure.event.untagged .pos{color:#a15c00}
table.events{border-collapse:collapse;font-size:13px;margin-top:8px}
table.events th,table.events td{border-bottom:1px solid var(--line);padding:3px 10px;text-align:right}
table.events th:last-child,table.events td:last-child{text-align:left}
#lightbox{position:fixed;inset:0;background:rgba(10,12,16,.92);display:flex;flex-direction:column;align-items:center;justify-content:center;z-index:10;cursor:zoom-out}
#lightbox[hidden]{display:none}
#lightbox img{width:94vw;height:84vh;object-fit:contain}
#lightbox .caption{color:#eee;margin-top:10px;font-size:15px;text-align:center;max-width:94vw}
#lightbox button{position:absolute;top:50%;transform:translateY(-50%);font-size:34px;background:rgba(255,255,255,.12);color:#fff;border:0;border-radius:6px;padding:6px 14px;cursor:pointer}
#lightbox button.prev{left:12px}#lightbox button.next{right:12px}
#lightbox button.close{top:28px;right:12px;font-size:26px}
footer{color:var(--muted);font-size:12px;text-align:center;margin:20px 0}
"""

_SCRIPT = """
(function () {
  var box = document.getElementById('lightbox');
  if (!box) { return; }
  var big = box.querySelector('img'), caption = box.querySelector('.caption');
  var thumbs = Array.prototype.slice.call(document.querySelectorAll('a.thumb'));
  var current = -1;
  function show(i) {
    if (i < 0 || i >= thumbs.length) { return; }
    current = i;
    big.src = thumbs[i].getAttribute('href');
    big.alt = thumbs[i].getAttribute('data-caption');
    caption.textContent = thumbs[i].getAttribute('data-caption');
    box.hidden = false;
  }
  function hide() { box.hidden = true; current = -1; }
  thumbs.forEach(function (a, i) {
    a.addEventListener('click', function (e) { e.preventDefault(); show(i); });
  });
  box.addEventListener('click', function (e) {
    var t = e.target;
    if (t.classList.contains('prev')) { show(current - 1); }
    else if (t.classList.contains('next')) { show(current + 1); }
    else { hide(); }
  });
  document.addEventListener('keydown', function (e) {
    if (box.hidden) { return; }
    if (e.key === 'Escape') { hide(); }
    else if (e.key === 'ArrowLeft') { show(current - 1); }
    else if (e.key === 'ArrowRight') { show(current + 1); }
  });
})();
"""


def _summary_rows(run: RunData, out_dir: Path) -> list[tuple[str, str]]:
    rows = [("Run folder", str(run.run_dir.resolve()))]
    if run.frames:
        frames = [p.frame for p in run.frames if p.frame is not None]
        text = f"{len(run.frames)}"
        if frames:
            text += f" (frame {min(frames)} to {max(frames)})"
        times = [p.t for p in run.frames if p.t is not None]
        if len(times) >= 2:
            text += f", {_duration(max(times) - min(times))}"
        rows.append(("Frames", text))
    else:
        rows.append(("Frames", "none in the per-frame log" if run.frames_log else "no per-frame log"))
    reasons = Counter(e.reason or "event" for e in run.events)
    text = f"{len(run.events)}"
    if reasons:
        text += " (" + ", ".join(f"{count} by {reason}" for reason, count in reasons.items()) + ")"
    rows.append(("Events", text))
    if run.events:
        tagged = len(run.geotagged)
        rows.append(("Geotagged", f"{tagged} of {len(run.events)}" if tagged else "none"))
    levels = [(p.level, p.frame) for p in run.frames if p.level is not None]
    if levels:
        top = max(levels, key=lambda item: item[0])
        rows.append(("Level", f"mean {statistics.fmean(v for v, _ in levels):.3f}, max {top[0]:.3f} at frame {top[1]}"))
    totals = [p.total_ms for p in run.frames if p.total_ms is not None]
    if totals:
        rows.append(("Time per frame", f"median {statistics.median(totals):.1f} ms, max {max(totals):.1f} ms"))
    if run.track:
        rows.append(("Track", f"{len(run.track)} positions from the {run.track_source}" if run.track_source != "event positions"
                      else f"{len(run.track)} event positions joined in order (the per-frame log has no positions)"))
    if run.audit:
        names = {"param": "parameter changes", "command": "commands", "mavlink": "MAVLink link notes"}
        rows.append(("Also logged", ", ".join(f"{count} {names.get(kind, kind)}" for kind, count in run.audit.items())))
    logs = [str(p.resolve()) for p in (run.frames_log, run.events_log) if p is not None]
    rows.append(("Read", "; ".join(logs)))
    if run.skipped_lines:
        rows.append(("Unreadable lines", f"{run.skipped_lines} skipped (a log cut off mid-line?)"))
    return rows


def _event_figure(event: Event, out_dir: Path, embed_frames: bool) -> str:
    parts = [f"#{event.number}", f"frame {event.frame}" if event.frame is not None else None,
             f"t {event.t:.2f} s" if event.t is not None else None,
             f"level {event.level:.3f}" if event.level is not None else None]
    head = " · ".join(p for p in parts if p)
    when = _iso(event.time_utc)
    caption = f"{head} · {_where(event.position)}" + (f" · {when}" if when else "")
    small = _thumbnail(event.image) if event.image is not None else None
    classes = "event" if event.geotagged else "event untagged"
    lines = [f'<figure class="{classes}" id="event-{event.number}">']
    if small is None:
        why = "image not found" if event.image is None else "image unreadable"
        lines.append(f'<div class="missing">{html.escape(why)}: {html.escape(event.logged_image or "no path logged")}</div>')
    else:
        data, width, height = small
        assert event.image is not None
        if not embed_frames and _below(event.image, out_dir):
            href = urllib.parse.quote(Path(os.path.relpath(event.image.resolve(), out_dir.resolve())).as_posix())
        else:
            href = _data_uri(event.image.read_bytes(), "image/jpeg")
        lines.append(f'<a class="thumb" href="{html.escape(href)}" data-caption="{html.escape(caption)}" '
                     f'title="show event {event.number} large">'
                     f'<img src="{_data_uri(data, "image/jpeg")}" width="{width}" height="{height}" '
                     f'alt="event {event.number}"></a>')
    lines.append(f"<figcaption><b>{html.escape(head)}</b><br>"
                 f'<span class="pos">{html.escape(_where(event.position))}</span>'
                 + (f"<br>{html.escape(when)}" if when else "") + "</figcaption></figure>")
    return "".join(lines)


def _events_table(run: RunData) -> str:
    head = "".join(f"<th>{h}</th>" for h in ("#", "frame", "t (s)", "level", "score", "lat (°)", "lon (°)", "alt (m)", "image"))
    rows = []
    for e in run.events:
        p = e.position
        cells = [str(e.number), "-" if e.frame is None else str(e.frame), _fmt(e.t, 2), _fmt(e.level), _fmt(e.score),
                 _fmt(p.lat, 7) if p else "-", _fmt(p.lon, 7) if p else "-", _fmt(p.alt, 1) if p else "-",
                 e.image.name if e.image is not None else (e.logged_image or "-")]
        rows.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return f'<table class="events"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def render_html(run: RunData, out_dir: Path, timeline_png: bytes | None, map_png: bytes | None,
                embed_frames: bool = False, title: str | None = None) -> str:
    """The report page as one string (everything inline; nothing fetched from anywhere)."""
    from vismem import __version__

    name = title or f"Flight review: {_folder_name(run.run_dir)}"
    generated = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    body: list[str] = []
    summary = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in _summary_rows(run, out_dir))
    body.append(f'<section id="summary"><h2>Summary</h2><table class="summary">{summary}</table>')
    if run.empty:
        body.append('<p class="note" id="empty-note">This run is empty: the logs hold no frames and no events, '
                    "so there is no timeline, no map and no interesting frame to show.</p>")
    elif not run.geotagged:
        body.append('<p class="note" id="no-geotag-note">Nothing was geotagged: no event carries a position '
                    "(a video file, or no autopilot position over MAVLink), so there is no map and "
                    "events.geojson / events.kml are empty.</p>")
    body.append("</section>")
    if not run.empty:
        body.append('<section id="timeline"><h2>Level timeline</h2>')
        if timeline_png:
            body.append(f'<img class="figure" src="{_data_uri(timeline_png, "image/png")}" '
                        'alt="interest level over the run, events marked and numbered">')
        body.append("</section>")
        body.append('<section id="map"><h2>Map</h2>')
        if run.geotagged and map_png:
            body.append(f'<img class="figure" src="{_data_uri(map_png, "image/png")}" '
                        'alt="track and geotagged events, north up">')
            untagged = len(run.events) - len(run.geotagged)
            if untagged:
                body.append(f'<p class="note">{untagged} of {len(run.events)} events were not geotagged '
                            "(no position, or one too old) and are not on the map.</p>")
        else:
            body.append('<p class="note">No map: nothing was geotagged in this run.</p>')
        body.append("</section>")
        body.append(f'<section id="events"><h2>Interesting frames ({len(run.events)})</h2>')
        if run.events:
            body.append("<p>Each frame with its density map (red: what the memory did not recall). "
                        "Click a frame to see it large; arrow keys step through them, Esc closes.</p>")
            body.append('<div class="grid">' + "".join(_event_figure(e, out_dir, embed_frames) for e in run.events) + "</div>")
            body.append(f"<details><summary>Event table</summary>{_events_table(run)}</details>")
        else:
            body.append('<p class="note" id="no-events-note">No frame of this run was interesting enough for an event.</p>')
        body.append("</section>")
    lightbox = ('<div id="lightbox" hidden><button class="close" type="button" aria-label="close">×</button>'
                '<button class="prev" type="button" aria-label="previous">‹</button><img alt="">'
                '<div class="caption"></div><button class="next" type="button" aria-label="next">›</button></div>')
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(name)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{html.escape(name)}</h1><p>{len(run.frames)} frames · {len(run.events)} events · "
        f"{len(run.geotagged)} geotagged</p></header><main>{''.join(body)}</main>"
        f"<footer>vismem {html.escape(__version__)} · report generated {generated}</footer>"
        f"{lightbox}<script>{_SCRIPT}</script></body></html>\n"
    )


# ----------------------------------------------------------------------------------------------
# writing it all


def _write_bytes(path: Path, data: bytes) -> None:
    write_bytes_atomic(path, data, what="report file")


def write_report(run_dir: Path, frames_log: Path | None = None, events_dir: Path | None = None,
                 out_dir: Path | None = None, embed_frames: bool = False, title: str | None = None) -> dict[str, Path]:
    """Read the run folder and write map.png, timeline.png, events.geojson, events.kml and report.html.

    ``frames_log`` / ``events_dir`` override ``RUN_DIR/frames.jsonl`` and ``RUN_DIR/events``;
    ``out_dir`` (default ``run_dir``) is where the files go; ``embed_frames`` puts the full-size
    frames into the page too (a page that survives being mailed alone). Returns the files by name
    (``map``, ``timeline``, ``geojson``, ``kml``, ``html``). A run without positions gets a
    placeholder map.png and empty GeoJSON/KML; an empty run a page that says so.
    """
    return _write_report(run_dir, frames_log, events_dir, out_dir, embed_frames, title)[0]


def _write_report(run_dir: Path, frames_log: Path | None, events_dir: Path | None, out_dir: Path | None,
                  embed_frames: bool, title: str | None) -> tuple[dict[str, Path], RunData]:
    plt = _pyplot()  # fail before anything is written
    run = load_run(Path(run_dir), Path(frames_log) if frames_log else None, Path(events_dir) if events_dir else None)
    out = Path(out_dir) if out_dir is not None else run.run_dir
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise VismemError(f"cannot create {out}: {error.strerror or error}") from None
    paths = {key: out / name for key, name in OUTPUTS.items()}

    if run.empty:
        _placeholder(plt, paths["timeline"], "This run is empty: no frames were logged.", (11, 3.4))
        _placeholder(plt, paths["map"], "This run is empty: no frames, no positions.", (8.6, 7.6))
    else:
        draw_timeline(plt, run, paths["timeline"])
        if run.geotagged or run.track:
            draw_map(plt, run, paths["map"])
        else:
            _placeholder(plt, paths["map"], "Nothing was geotagged in this run:\nno event and no frame carries a position.",
                         (8.6, 7.6))
    kml_name = title or f"vismem events: {_folder_name(run.run_dir)}"
    _write_bytes(paths["geojson"], (json.dumps(events_geojson(run.events, out), indent=1, allow_nan=False) + "\n").encode())
    _write_bytes(paths["kml"], events_kml(run.events, out, name=kml_name))
    page = render_html(run, out, None if run.empty else paths["timeline"].read_bytes(),
                       paths["map"].read_bytes() if run.geotagged or run.track else None,
                       embed_frames=embed_frames, title=title)
    _write_bytes(paths["html"], page.encode("utf-8"))
    return paths, run


# ----------------------------------------------------------------------------------------------
# command line


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog, description="A run folder -> map.png, timeline.png, events.geojson, events.kml and report.html "
                               "(one self-contained page) for the flight review.")
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="the run folder: frames.jsonl and events/ (as 'vismem demo' writes runs/demo/run)")
    parser.add_argument("--frames-log", type=Path, metavar="FILE", help="per-frame log (default RUN_DIR/frames.jsonl)")
    parser.add_argument("--events", type=Path, metavar="DIR", help="events folder with events.jsonl and the saved frames "
                                                                   "(default RUN_DIR/events)")
    parser.add_argument("--out", type=Path, metavar="DIR", help="write the report here instead of into RUN_DIR")
    parser.add_argument("--embed-frames", action="store_true",
                        help="embed the full-size frames in report.html too (default: thumbnails embedded, "
                             "full-size frames linked relative to the page)")
    parser.add_argument("--title", help="the page's title (default: 'Flight review: RUN_DIR')")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    paths, run = _write_report(args.run_dir, args.frames_log, args.events, args.out, args.embed_frames, args.title)
    if run.empty:
        print("the run is empty: no frames or events logged")
    elif not run.geotagged:
        print(f"{len(run.frames)} frames, {len(run.events)} events, nothing geotagged (map.png is a placeholder)")
    else:
        print(f"{len(run.frames)} frames, {len(run.events)} events, {len(run.geotagged)} geotagged")
    for key in ("html", "map", "timeline", "geojson", "kml"):
        print(f"  {key:<8} {paths[key]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
