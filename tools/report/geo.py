"""The events as GeoJSON (RFC 7946) and KML 2.2: one point per geotagged event, for QGIS, Google
Earth and ground stations. Coordinates are the events' geotags: WGS84 degrees, altitude above
mean sea level in metres."""

from __future__ import annotations

import html
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from vismem.tools.report.run import Event

__all__ = [
    "KML_NAMESPACE",
    "THUMB_WIDTH",
    "event_properties",
    "events_geojson",
    "events_kml",
    "below",
    "iso",
    "fmt",
]

KML_NAMESPACE = "http://www.opengis.net/kml/2.2"
THUMB_WIDTH = 480  # px: the thumbnails of the page and the KML balloons (an event JPEG is frame + overlay)


def below(path: Path, base: Path) -> bool:
    """Whether ``path`` lies inside ``base`` (both resolved)."""
    try:
        path.resolve().relative_to(base.resolve())
        return True
    except ValueError:
        return False


def _relative(path: Path, base: Path) -> str:
    """``path`` relative to ``base`` (POSIX), or absolute when it is not below it."""
    if not below(path, base):
        return str(path.resolve())
    try:
        return Path(os.path.relpath(path.resolve(), base.resolve())).as_posix()
    except ValueError:  # another drive (Windows)
        return str(path.resolve())


def iso(when: datetime | None) -> str | None:
    """ISO 8601 UTC with milliseconds and a Z, or None."""
    if when is None:
        return None
    return when.astimezone(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _altitude(value: float | None) -> float | None:
    return round(value, 3) if value is not None and math.isfinite(value) else None


def _known(value: float | None) -> float | None:
    """None for a number the report skipped (NaN inside a geotag): JSON has no NaN."""
    return value if value is not None and math.isfinite(value) else None


def event_properties(event: Event, base: Path) -> dict[str, Any]:
    """What GeoJSON and KML say about an event (``image`` relative to ``base``, the output folder)."""
    geotag = event.geotag
    return {
        "number": event.number,
        "frame": event.frame,
        "t": event.t_s,
        "time": iso(event.time_utc),
        "level": event.level,
        "score": event.score,
        "reason": event.reason,
        "image": _relative(event.image, base) if event.image is not None else event.logged_image,
        "image_index": event.image_index,
        "alt_m": _altitude(geotag.alt_m) if geotag else None,
        "relative_alt_m": _altitude(geotag.relative_alt_m) if geotag else None,
        "position_age_s": _known(geotag.age_s) if geotag else None,
    }


def events_geojson(events: Iterable[Event], base: Path) -> dict[str, Any]:
    """An RFC 7946 FeatureCollection: one Point per geotagged event, coordinates [lon, lat(, alt)]."""
    features = []
    for event in events:
        geotag = event.geotag
        if geotag is None:
            continue
        coordinates = [round(geotag.lon_deg, 7), round(geotag.lat_deg, 7)]
        if _altitude(geotag.alt_m) is not None:
            coordinates.append(round(geotag.alt_m, 3))
        features.append(
            {
                "type": "Feature",
                "id": event.number,
                "geometry": {"type": "Point", "coordinates": coordinates},
                "properties": event_properties(event, base),
            }
        )
    return {"type": "FeatureCollection", "features": features}


def _placemark(document: ET.Element, ns: str, event: Event, base: Path) -> None:
    geotag = event.geotag
    assert geotag is not None
    properties = event_properties(event, base)
    placemark = ET.SubElement(document, f"{ns}Placemark", id=f"event-{event.number}")
    ET.SubElement(placemark, f"{ns}name").text = f"#{event.number}"
    image = properties["image"]
    lines = [f"frame {event.frame}", f"t {fmt(event.t_s, 2)} s", f"level {fmt(event.level)}"]
    if properties["time"]:
        lines.append(f"time {properties['time']}")
    description = ", ".join(lines)
    if image:
        description += (
            f'<br/><img src="{html.escape(image)}" width="{THUMB_WIDTH}"/><br/>{html.escape(image)}'
        )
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
    if _altitude(geotag.alt_m) is not None:
        ET.SubElement(point, f"{ns}altitudeMode").text = "absolute"
        coordinates = f"{geotag.lon_deg:.7f},{geotag.lat_deg:.7f},{geotag.alt_m:.3f}"
    else:
        ET.SubElement(point, f"{ns}altitudeMode").text = "clampToGround"
        coordinates = f"{geotag.lon_deg:.7f},{geotag.lat_deg:.7f}"
    ET.SubElement(point, f"{ns}coordinates").text = coordinates


def events_kml(events: Iterable[Event], base: Path, name: str = "vismem events") -> bytes:
    """A KML 2.2 document: a <Placemark> per geotagged event (time, level, frame, image); UTF-8 bytes."""
    ET.register_namespace("", KML_NAMESPACE)
    ns = f"{{{KML_NAMESPACE}}}"
    root = ET.Element(f"{ns}kml")
    document = ET.SubElement(root, f"{ns}Document")
    ET.SubElement(document, f"{ns}name").text = name
    ET.SubElement(
        document, f"{ns}description"
    ).text = "Interesting frames detected by vismem, numbered like the report's map."
    for event in events:
        if event.geotag is not None:
            _placemark(document, ns, event, base)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"
