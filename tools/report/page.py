"""The report page: one self-contained HTML file (no scripts, fonts or styles from anywhere: the
PNGs and the thumbnails are embedded as data URIs, the full-size frames linked relative to the
page when they sit below it, else embedded too): the summary, the timeline, the map, and every
event frame as a thumbnail with its time, level and position; clicking one shows it large."""

from __future__ import annotations

import base64
import html
import math
import os
import statistics
import urllib.parse
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from vismem.core.sources import image_problem
from vismem.runtime.vehicle import Geotag
from vismem.tools.report.geo import THUMB_WIDTH, below, fmt, iso
from vismem.tools.report.run import Event, RunData

__all__ = ["render_html", "folder_name", "bad_numbers_text"]

AUDIT_NAMES = {"param": "parameter changes", "command": "commands", "link": "MAVLink link notes"}


def folder_name(path: Path) -> str:
    """The run folder's name, with its parent's when the name alone says little ("runs/demo/run")."""
    parts = path.resolve().parts
    vague = len(parts) >= 3 and parts[-1] in ("run", "runs", "out", "output")
    return "/".join(parts[-2:]) if vague else parts[-1]


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _thumbnail(path: Path, width: int = THUMB_WIDTH) -> tuple[bytes, int, int] | None:
    """A small JPEG of a saved frame and its size, or None if it cannot be read or is too large to
    decode (its header names more than ``MAX_IMAGE_PIXELS``)."""
    import cv2
    import numpy as np

    if image_problem(path) is not None:
        return None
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


def _where(geotag: Geotag | None) -> str:
    if geotag is None:
        return "not geotagged"
    text = (
        f"{abs(geotag.lat_deg):.6f}° {'N' if geotag.lat_deg >= 0 else 'S'}, "
        f"{abs(geotag.lon_deg):.6f}° {'E' if geotag.lon_deg >= 0 else 'W'}"
    )
    heights = [
        f"{value:.1f} m {where}"
        for value, where in ((geotag.alt_m, "AMSL"), (geotag.relative_alt_m, "above home"))
        if math.isfinite(value)  # NaN: a height the report skipped as unusable
    ]
    if heights:
        text += ", " + heights[0] + (f" ({heights[1]})" if len(heights) == 2 else "")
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
body{margin:0;
  font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",Arial,sans-serif;
  color:var(--fg);background:var(--bg)}
header{background:var(--accent);color:#fff;padding:14px 24px}
header h1{margin:0;font-size:22px}
header p{margin:4px 0 0;opacity:.85}
main{max-width:1240px;margin:0 auto;padding:8px 24px 40px}
section{background:#fff;border:1px solid var(--line);border-radius:8px;margin:16px 0;
  padding:12px 18px}
h2{font-size:18px;margin:4px 0 10px}
table.summary{border-collapse:collapse}
table.summary th{text-align:left;font-weight:600;padding:3px 18px 3px 0;vertical-align:top;
  color:var(--muted)}
table.summary td{padding:3px 0}
img.figure{display:block;max-width:100%;height:auto;margin:0 auto}
.note{border-left:4px solid #e0a800;background:#fff8e1;padding:10px 14px;margin:8px 0}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(340px,1fr));gap:14px}
figure.event{margin:0;border:1px solid var(--line);border-radius:6px;overflow:hidden;
  background:#fafbfc}
figure.event a.thumb{display:block;background:#000;cursor:zoom-in}
figure.event img{display:block;width:100%;height:auto}
figure.event .missing{display:flex;align-items:center;justify-content:center;height:140px;
  color:var(--muted);background:#eceff3}
figure.event figcaption{padding:6px 9px;font-size:13px}
figure.event figcaption b{color:var(--accent)}
figure.event .pos{color:var(--muted)}
figure.event.untagged .pos{color:#a15c00}
table.events{border-collapse:collapse;font-size:13px;margin-top:8px}
table.events th,table.events td{border-bottom:1px solid var(--line);padding:3px 10px;
  text-align:right}
table.events th:last-child,table.events td:last-child{text-align:left}
#lightbox{position:fixed;inset:0;background:rgba(10,12,16,.92);display:flex;flex-direction:column;
  align-items:center;justify-content:center;z-index:10;cursor:zoom-out}
#lightbox[hidden]{display:none}
#lightbox img{width:94vw;height:84vh;object-fit:contain}
#lightbox .caption{color:#eee;margin-top:10px;font-size:15px;text-align:center;max-width:94vw}
#lightbox button{position:absolute;top:50%;transform:translateY(-50%);font-size:34px;
  background:rgba(255,255,255,.12);color:#fff;border:0;border-radius:6px;padding:6px 14px;
  cursor:pointer}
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


def _frames_row(run: RunData) -> str:
    if not run.frames:
        return "none in the per-frame log" if run.frames_log else "no per-frame log"
    frames = [record.frame for record in run.frames]
    text = f"{len(run.frames)} (frame {min(frames)} to {max(frames)})"
    times = [record.t_s for record in run.frames if record.t_s is not None]
    if len(times) >= 2:
        text += f", {_duration(max(times) - min(times))}"
    return text


def _summary_rows(run: RunData) -> list[tuple[str, str]]:
    rows = [("Run folder", str(run.run_dir.resolve())), ("Frames", _frames_row(run))]
    reasons = Counter(e.reason or "event" for e in run.events)
    text = f"{len(run.events)}"
    if reasons:
        text += " (" + ", ".join(f"{count} by {reason}" for reason, count in reasons.items()) + ")"
    rows.append(("Events", text))
    if run.events:
        tagged = len(run.geotagged)
        rows.append(("Geotagged", f"{tagged} of {len(run.events)}" if tagged else "none"))
    levels = [(f.level, f.frame) for f in run.frames if f.level is not None]
    if levels:
        top = max(levels, key=lambda item: item[0])
        rows.append(
            (
                "Level",
                f"mean {statistics.fmean(v for v, _ in levels):.3f}, max {top[0]:.3f} at frame {top[1]}",
            )
        )
    totals = [f.latency_ms["total"] for f in run.frames if "total" in f.latency_ms]
    if totals:
        rows.append(
            ("Time per frame", f"median {statistics.median(totals):.1f} ms, max {max(totals):.1f} ms")
        )
    if run.track:
        if run.track_source == "event positions":
            track = f"{len(run.track)} event positions joined in order (the per-frame log has no positions)"
        else:
            track = f"{len(run.track)} positions from the {run.track_source}"
        rows.append(("Track", track))
    logged = [f"{count} {AUDIT_NAMES.get(what, what)}" for what, count in run.audit.items()]
    if run.messages_sent:
        logged.append(f"{run.messages_sent} MAVLink messages sent")
    if logged:
        rows.append(("Also logged", ", ".join(logged)))
    logs = [str(p.resolve()) for p in (run.frames_log, run.events_log) if p is not None]
    rows.append(("Read", "; ".join(logs)))
    if run.skipped_lines:
        rows.append(("Unreadable lines", f"{run.skipped_lines} skipped (a log cut off mid-line?)"))
    if run.bad_numbers:
        rows.append(("Unusable numbers", bad_numbers_text(run)))
    return rows


def bad_numbers_text(run: RunData) -> str:
    """How many logged numbers were skipped as unusable, by field (the page and the command line)."""
    fields = ", ".join(f"{name} {count}" for name, count in sorted(run.bad_numbers.items()))
    total = sum(run.bad_numbers.values())
    return f"{total} skipped (NaN, infinite or out of range: {fields})"


def _caption(event: Event) -> tuple[str, str, str | None]:
    """The event's heading, its full caption (with position and time) and its ISO time."""
    parts = [
        f"#{event.number}",
        f"frame {event.frame}",
        f"t {event.t_s:.2f} s" if event.t_s is not None else None,
        f"level {event.level:.3f}" if event.level is not None else None,
    ]
    head = " · ".join(p for p in parts if p)
    when = iso(event.time_utc)
    return head, f"{head} · {_where(event.geotag)}" + (f" · {when}" if when else ""), when


def _event_figure(event: Event, out_dir: Path, embed_frames: bool) -> str:
    head, caption, when = _caption(event)
    small = _thumbnail(event.image) if event.image is not None else None
    classes = "event" if event.geotagged else "event untagged"
    lines = [f'<figure class="{classes}" id="event-{event.number}">']
    if small is None:
        why = "image not found" if event.image is None else "image unreadable"
        lines.append(
            f'<div class="missing">{html.escape(why)}: '
            f"{html.escape(event.logged_image or 'no image logged')}</div>"
        )
    else:
        data, width, height = small
        assert event.image is not None
        if not embed_frames and below(event.image, out_dir):
            relative = Path(os.path.relpath(event.image.resolve(), out_dir.resolve()))
            href = urllib.parse.quote(relative.as_posix())
        else:
            href = _data_uri(event.image.read_bytes(), "image/jpeg")
        lines.append(
            f'<a class="thumb" href="{html.escape(href)}" data-caption="{html.escape(caption)}" '
            f'title="show event {event.number} large">'
            f'<img src="{_data_uri(data, "image/jpeg")}" width="{width}" height="{height}" '
            f'alt="event {event.number}"></a>'
        )
    lines.append(
        f"<figcaption><b>{html.escape(head)}</b><br>"
        f'<span class="pos">{html.escape(_where(event.geotag))}</span>'
        + (f"<br>{html.escape(when)}" if when else "")
        + "</figcaption></figure>"
    )
    return "".join(lines)


def _events_table(run: RunData) -> str:
    names = ("#", "frame", "t (s)", "level", "score", "lat (°)", "lon (°)", "alt (m)", "image")
    head = "".join(f"<th>{name}</th>" for name in names)
    rows = []
    for e in run.events:
        g = e.geotag
        cells = [
            str(e.number),
            str(e.frame),
            fmt(e.t_s, 2),
            fmt(e.level),
            fmt(e.score),
            fmt(g.lat_deg, 7) if g else "-",
            fmt(g.lon_deg, 7) if g else "-",
            fmt(g.alt_m, 1) if g else "-",
            e.image.name if e.image is not None else (e.logged_image or "-"),
        ]
        rows.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return f'<table class="events"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def _summary_section(run: RunData) -> str:
    rows = "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in _summary_rows(run)
    )
    body = [f'<section id="summary"><h2>Summary</h2><table class="summary">{rows}</table>']
    if run.bad_numbers:
        body.append(
            '<p class="note" id="bad-numbers-note">Some numbers in the logs are unusable (NaN, '
            f"infinite or out of range: a damaged or hand-edited log): {html.escape(bad_numbers_text(run))}. "
            "They are left out of the figures, the table and the GeoJSON/KML as unknown.</p>"
        )
    if run.empty:
        body.append(
            '<p class="note" id="empty-note">This run is empty: the logs hold no frames and no '
            "events, so there is no timeline, no map and no interesting frame to show.</p>"
        )
    elif not run.geotagged:
        body.append(
            '<p class="note" id="no-geotag-note">Nothing was geotagged: no event carries a position '
            "(a video file, or no autopilot position over MAVLink), so there is no map and "
            "events.geojson / events.kml are empty.</p>"
        )
    return "".join(body) + "</section>"


def _figure_sections(run: RunData, timeline_png: bytes | None, map_png: bytes | None) -> str:
    body = ['<section id="timeline"><h2>Level timeline</h2>']
    if timeline_png:
        body.append(
            f'<img class="figure" src="{_data_uri(timeline_png, "image/png")}" '
            'alt="interest level over the run, events marked and numbered">'
        )
    body.append("</section>")
    body.append('<section id="map"><h2>Map</h2>')
    if run.geotagged and map_png:
        body.append(
            f'<img class="figure" src="{_data_uri(map_png, "image/png")}" '
            'alt="track and geotagged events, north up">'
        )
        untagged = len(run.events) - len(run.geotagged)
        if untagged:
            body.append(
                f'<p class="note">{untagged} of {len(run.events)} events were not geotagged '
                "(no position, or one too old) and are not on the map.</p>"
            )
    else:
        body.append('<p class="note">No map: nothing was geotagged in this run.</p>')
    body.append("</section>")
    return "".join(body)


def _events_section(run: RunData, out_dir: Path, embed_frames: bool) -> str:
    body = [f'<section id="events"><h2>Interesting frames ({len(run.events)})</h2>']
    if run.events:
        body.append(
            "<p>Each frame with its density map (red: what the memory did not recall). "
            "Click a frame to see it large; arrow keys step through them, Esc closes.</p>"
        )
        figures = "".join(_event_figure(e, out_dir, embed_frames) for e in run.events)
        body.append(f'<div class="grid">{figures}</div>')
        body.append(f"<details><summary>Event table</summary>{_events_table(run)}</details>")
    else:
        body.append(
            '<p class="note" id="no-events-note">No frame of this run was interesting enough '
            "for an event.</p>"
        )
    return "".join(body) + "</section>"


_LIGHTBOX = (
    '<div id="lightbox" hidden><button class="close" type="button" aria-label="close">×</button>'
    '<button class="prev" type="button" aria-label="previous">‹</button><img alt="">'
    '<div class="caption"></div>'
    '<button class="next" type="button" aria-label="next">›</button></div>'
)


def render_html(
    run: RunData,
    out_dir: Path,
    timeline_png: bytes | None,
    map_png: bytes | None,
    embed_frames: bool = False,
    title: str | None = None,
) -> str:
    """The report page as one string (everything inline; nothing fetched from anywhere)."""
    from vismem import __version__

    name = title or f"Flight review: {folder_name(run.run_dir)}"
    generated = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    body = _summary_section(run)
    if not run.empty:
        body += _figure_sections(run, timeline_png, map_png) + _events_section(run, out_dir, embed_frames)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(name)}</title><style>{_CSS}</style></head><body>"
        f"<header><h1>{html.escape(name)}</h1><p>{len(run.frames)} frames · {len(run.events)} events · "
        f"{len(run.geotagged)} geotagged</p></header><main>{body}</main>"
        f"<footer>vismem {html.escape(__version__)} · report generated {generated}</footer>"
        f"{_LIGHTBOX}<script>{_SCRIPT}</script></body></html>\n"
    )
