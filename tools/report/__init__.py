"""``vismem report RUN_DIR``: the flight review of one run - a map, GeoJSON/KML and one HTML page.

Reads what ``vismem run`` left in a run folder (``runtime.records.RunLayout``, what ``vismem
demo`` writes), through the one reader of run records (``runtime.records.read_records``):

- the per-frame log ``frames.jsonl`` (``--log``; override with ``--frames-log FILE``): a
  ``FrameRecord`` per frame, with its ``geotag`` where the vehicle's position was fresh;
- the events folder ``events/`` (``--events``; override with ``--events DIR``): ``events.jsonl``
  (an EventRecord per interesting frame, AuditRecords of parameter changes, commands and link
  notes, the MessageRecords of what the MAVLink link sent) and the saved frames
  with their density-map overlays, named by ``EventRecord.image``.

and writes into the run folder (or ``--out DIR``), under the names ``RunLayout.REPORT`` gives:

- ``map.png``: the vehicle's track (the per-frame geotags, else the events' own, joined in
  order) and a numbered marker per geotagged event, sized and coloured by level; north up,
  equal scale, metres east/north of the track's centre on the axes and degrees on the
  opposite axes, a scale bar. A run without positions gets a placeholder saying so.
- ``timeline.png``: the level (and the raw score) over time with the events marked and numbered.
- ``events.geojson`` (RFC 7946 FeatureCollection, one Point per geotagged event, coordinates
  ``[lon, lat, alt]``) and ``events.kml`` (a ``<Placemark>`` per geotagged event): time, level,
  frame index and image path for QGIS, Google Earth and ground stations. Nothing geotagged: an
  empty FeatureCollection / an empty Document.
- ``report.html``: one self-contained page (``page.py``).

An event's time is the autopilot's UTC (``EventRecord.utc_s``), else the companion computer's
wall clock (``wall_time_s``); its ``image_index`` is the CAMERA_IMAGE_CAPTURED index of the
link's MessageRecord for the same frame. The PNGs need matplotlib (in the dev and train extras).

The package: ``run.py`` reads a run folder into the report's model, ``geo.py`` writes GeoJSON
and KML, ``figures.py`` draws the map and the timeline, ``page.py`` renders the HTML,
``write.py`` writes them all, ``command.py`` is the command line.
"""

from __future__ import annotations

from vismem.tools.report.command import build_parser, main
from vismem.tools.report.geo import event_properties, events_geojson, events_kml
from vismem.tools.report.page import render_html
from vismem.tools.report.run import Event, RunData, load_run
from vismem.tools.report.write import write_report

__all__ = [
    "Event",
    "RunData",
    "load_run",
    "event_properties",
    "events_geojson",
    "events_kml",
    "render_html",
    "write_report",
    "build_parser",
    "main",
]
