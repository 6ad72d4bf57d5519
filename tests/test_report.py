"""``vismem report``: map, GeoJSON/KML and the self-contained review page of a run folder.

The run folders are synthetic, written here with the one writer of run records (``RecordLog``)
in the layout ``vismem run`` writes (``RunLayout``: frames.jsonl, events/events.jsonl and a
density-overlay JPEG per event; the MAVLink link's MessageRecords with the
CAMERA_IMAGE_CAPTURED index, its link AuditRecords). The page is opened in a real headless
Chromium driven over the DevTools protocol on 127.0.0.1 (a small websocket client below): no
failed request, nothing but file: and data: URLs, one thumbnail per event, a click shows the
frame large, and a screenshot is taken.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import time
import urllib.parse
import xml.etree.ElementTree as ET
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest

from vismem.core.errors import VismemError
from vismem.runtime.outputs import save_event_jpeg
from vismem.runtime.records import (
    AuditRecord,
    EventRecord,
    FrameRecord,
    MessageRecord,
    RecordLog,
    RunLayout,
    event_image_name,
)
from vismem.runtime.vehicle import Geotag
from vismem.tools import report
from vismem.tools.cli import main as cli_main

pytest.importorskip("matplotlib", reason="vismem report draws its PNGs with matplotlib (dev extra)")

KML = "{http://www.opengis.net/kml/2.2}"
LAT0, LON0, ALT0 = 40.4406, -79.9959, 240.0  # Pittsburgh, a short flight over the Point
FPS = 10.0
EPOCH = 1_797_000_000.0  # the flight's wall clock at frame 0 (December 2026)
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


# ---------------------------------------------------------------------------------------------
# synthetic run folders, as vismem run writes them


def _position(frame: int) -> Geotag:
    """A gentle arc: ~3 m/s east then north-east, climbing from 10 m to 30 m above home."""
    s = frame / FPS
    east, north = 3.0 * s, 0.04 * (3.0 * s) ** 1.5
    lat = LAT0 + north / 111_195.0
    lon = LON0 + east / (111_195.0 * math.cos(math.radians(LAT0)))
    relative = 10.0 + 0.5 * s
    return Geotag(lat, lon, ALT0 + relative, relative, 0.08, 1)


def _frame_image(index: int, size: tuple[int, int] = (480, 270)) -> np.ndarray:
    width, height = size
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([(x * 255 // width), (y * 255 // height), np.full_like(x, (index * 37) % 255)], axis=-1)
    image = image.astype(np.uint8)
    cv2.circle(
        image,
        (int(width * (0.2 + 0.6 * ((index * 0.13) % 1))), height // 2),
        height // 6,
        (255, 255, 255),
        -1,
    )
    cv2.putText(image, f"frame {index}", (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2)
    return image


def _capture(index: int, image_index: int, geotag: Geotag | None) -> MessageRecord:
    """What the MAVLink link records sending for an event: CAMERA_IMAGE_CAPTURED and INT_FRAME."""
    lat, lon = (round(geotag.lat_deg * 1e7), round(geotag.lon_deg * 1e7)) if geotag else (0, 0)
    return MessageRecord(
        EPOCH + index / FPS,
        [
            {
                "msg": "CAMERA_IMAGE_CAPTURED",
                "time_utc": int((EPOCH + index / FPS) * 1e6),
                "lat": lat,
                "lon": lon,
                "image_index": image_index,
                "capture_result": 1,
                "file_url": event_image_name(index),
            },
            {"msg": "NAMED_VALUE_INT", "name": "INT_FRAME", "value": index},
        ],
        frame=index,
        image_index=image_index,
    )


def _level(index: int, events: tuple[int, ...]) -> tuple[float, float]:
    score = 0.08 + 0.03 * math.sin(index / 3.0) + (0.8 if index in events else 0.0)
    level = 0.1 + 0.02 * math.sin(index / 5.0) + (0.35 + 0.05 * (index % 4) if index in events else 0.0)
    return score, level


def make_run(
    root: Path,
    frames: int = 120,
    events: tuple[int, ...] = (5, 22, 40, 63, 85, 104),
    geotag: bool = True,
    untagged: tuple[int, ...] = (22,),
    track: bool = True,
) -> tuple[Path, list[int]]:
    """A run folder: frames.jsonl, events/events.jsonl and a density-overlay JPEG per event.

    ``geotag``: the events carry geotags (those in ``untagged`` do not: no fresh position), the
    autopilot's UTC time and the link's MessageRecords; with ``track`` every frame's FrameRecord
    carries its geotag too (but the untagged events').
    """
    layout = RunLayout(root / "run")
    layout.events_dir.mkdir(parents=True)
    with RecordLog(layout.frames_log) as frames_log, RecordLog(layout.events_log) as events_log:
        if geotag:
            events_log.write(AuditRecord("link", -1, EPOCH, {"state": "autopilot heard", "system_id": 1}))
        image_index = 0
        for index in range(frames):
            t = index / FPS
            score, level = _level(index, events)
            tagged = geotag and index not in untagged
            latency = {"preprocess": 1.1, "encoder": 9.5, "memory": 3.2, "total": 14.0 + index % 5}
            frames_log.write(
                FrameRecord(
                    index,
                    round(t, 4),
                    score,
                    level,
                    index in events,
                    latency,
                    _position(index) if tagged and track else None,
                )
            )
            if index in events:
                name = event_image_name(index)
                density = np.random.default_rng(index).random((4, 4)).astype(np.float32)
                save_event_jpeg(layout.events_dir / name, _frame_image(index), density)
                events_log.write(
                    EventRecord(
                        index,
                        round(t, 4),
                        score,
                        level,
                        "threshold",
                        EPOCH + t,
                        name,
                        utc_s=EPOCH + t - 0.25 if geotag else None,
                        geotag=_position(index) if tagged else None,
                    )
                )
                if geotag:
                    events_log.write(_capture(index, image_index, _position(index) if tagged else None))
                    image_index += 1
            if geotag and index == 50:
                events_log.write(
                    AuditRecord(
                        "param", index, EPOCH + t, {"name": "INT_THRESHOLD", "value": 0.3, "previous": 0.25}
                    )
                )
    return layout.root, list(events)


@pytest.fixture(scope="module")
def geotagged_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[int], dict[str, Path]]:
    run, events = make_run(tmp_path_factory.mktemp("geotagged"))
    return run, events, report.write_report(run)


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[int], dict[str, Path]]:
    run, events = make_run(tmp_path_factory.mktemp("plain"), geotag=False, events=(12, 47, 90))
    return run, events, report.write_report(run)


def _png(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} is not a readable PNG"
    return image


# ---------------------------------------------------------------------------------------------
# reading the records


def test_the_run_is_read_from_the_records(geotagged_run, plain_run) -> None:
    run_dir, events, _ = geotagged_run
    run = report.load_run(run_dir)
    assert [e.frame for e in run.events] == events and [e.number for e in run.events] == [1, 2, 3, 4, 5, 6]
    assert [e.image_index for e in run.events] == [0, 1, 2, 3, 4, 5]  # the link's MessageRecord of each frame
    assert [e.geotagged for e in run.events] == [f != 22 for f in events]
    first = run.events[0]
    assert first.geotag == _position(5) and first.reason == "threshold" and first.t_s == 0.5
    assert first.image == (run_dir / "events" / "frame_000005.jpg").resolve()
    assert first.logged_image == "frame_000005.jpg"
    assert first.time_utc == datetime.fromtimestamp(EPOCH + 0.25, tz=timezone.utc)  # the autopilot's UTC
    assert run.audit == {"link": 1, "param": 1} and run.messages_sent == 12 and run.skipped_lines == 0
    assert run.track == [_position(i) for i in range(120) if i != 22] and run.track_source == "per-frame log"
    assert run.frames[7].latency_ms["total"] == 16.0
    plain = report.load_run(plain_run[0])
    assert plain.events[0].time_utc == datetime.fromtimestamp(EPOCH + 1.2, tz=timezone.utc)  # wall clock
    assert plain.events[0].image_index is None and not plain.track and plain.track_source == ""


# ---------------------------------------------------------------------------------------------
# GeoJSON and KML


def test_geojson_one_point_per_geotagged_event_lon_lat_alt(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    collection = json.loads(paths["geojson"].read_text())
    assert collection["type"] == "FeatureCollection"
    tagged = [f for f in events if f != 22]
    # one per geotagged event, in order
    assert [f["properties"]["frame"] for f in collection["features"]] == tagged
    for feature in collection["features"]:
        frame = feature["properties"]["frame"]
        position = _position(frame)
        assert feature["type"] == "Feature" and feature["geometry"]["type"] == "Point"
        x, y, z = feature["geometry"]["coordinates"]
        assert x == pytest.approx(position.lon_deg, abs=2e-7)
        assert y == pytest.approx(position.lat_deg, abs=2e-7)
        assert z == pytest.approx(position.alt_m, abs=1e-3)  # [lon, lat, alt]
        properties = feature["properties"]
        assert properties["number"] == events.index(frame) + 1  # numbered like the events, untagged ones too
        assert properties["t"] == pytest.approx(frame / FPS)
        assert properties["level"] > 0.4 and properties["reason"] == "threshold"
        assert properties["image"] == f"events/frame_{frame:06d}.jpg"  # relative to the run folder
        assert (run_dir / properties["image"]).is_file()
        assert properties["time"].startswith("2026-") and properties["time"].endswith("Z")
        assert properties["relative_alt_m"] == pytest.approx(position.relative_alt_m, abs=1e-3)
        assert properties["image_index"] == events.index(frame) and properties["position_age_s"] == 0.08


def test_kml_is_valid_xml_with_a_placemark_per_geotagged_event(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    root = ET.parse(paths["kml"]).getroot()  # well-formed XML, or this raises
    assert root.tag == f"{KML}kml"
    document = root.find(f"{KML}Document")
    placemarks = document.findall(f"{KML}Placemark")
    tagged = [f for f in events if f != 22]
    assert len(placemarks) == len(tagged)
    for placemark, frame in zip(placemarks, tagged):
        position = _position(frame)
        lon_text, lat_text, alt_text = placemark.find(f"{KML}Point/{KML}coordinates").text.split(",")
        assert float(lon_text) == pytest.approx(position.lon_deg, abs=2e-7)
        assert float(lat_text) == pytest.approx(position.lat_deg, abs=2e-7)
        assert float(alt_text) == pytest.approx(position.alt_m, abs=1e-3)
        assert placemark.find(f"{KML}Point/{KML}altitudeMode").text == "absolute"
        data = {d.get("name"): d.find(f"{KML}value").text for d in placemark.iter(f"{KML}Data")}
        assert int(data["frame"]) == frame and float(data["level"]) > 0.4
        assert data["image"] == f"events/frame_{frame:06d}.jpg"
        assert placemark.find(f"{KML}TimeStamp/{KML}when").text.endswith("Z")
        assert placemark.find(f"{KML}name").text == f"#{events.index(frame) + 1}"


def test_geojson_and_kml_of_no_geotagged_events_are_empty(tmp_path: Path) -> None:
    event = report.Event(1, 10, 1.0, 0.5, 0.9, "threshold", None, "frame_000010.jpg", None)
    assert report.events_geojson([event], tmp_path) == {"type": "FeatureCollection", "features": []}
    root = ET.fromstring(report.events_kml([event], tmp_path))
    assert root.find(f"{KML}Document") is not None and not root.findall(f".//{KML}Placemark")
    event.geotag = Geotag(40.44, -79.99, 250.5, 10.5, 0.1)
    (feature,) = report.events_geojson([event], tmp_path)["features"]
    assert feature["geometry"]["coordinates"] == [-79.99, 40.44, 250.5]
    assert feature["properties"]["image"] == "frame_000010.jpg"  # not found: the name the log gives
    # an altitude that is no number (NaN in a hand-edited log): two coordinates, clamped to the ground
    event.geotag = Geotag(40.44, -79.99, math.nan, math.nan, 0.1)
    (feature,) = report.events_geojson([event], tmp_path)["features"]
    assert feature["geometry"]["coordinates"] == [-79.99, 40.44] and feature["properties"]["alt_m"] is None
    point = ET.fromstring(report.events_kml([event], tmp_path)).find(f".//{KML}Point")
    assert point.find(f"{KML}coordinates").text == "-79.9900000,40.4400000"
    assert point.find(f"{KML}altitudeMode").text == "clampToGround"


# ---------------------------------------------------------------------------------------------
# the run folders


def test_report_of_a_geotagged_run(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    assert set(paths) == {"map", "timeline", "geojson", "kml", "html"}
    assert all(path.parent == run_dir and path.is_file() for path in paths.values())
    assert {key: path.name for key, path in paths.items()} == RunLayout.REPORT
    assert paths["map"].name == "map.png" and paths["html"].name == "report.html"
    map_image, timeline = _png(paths["map"]), _png(paths["timeline"])
    assert map_image.shape[0] > 400 and map_image.shape[1] > 800 and map_image.std() > 20
    assert timeline.shape[1] > 1000
    assert not list(run_dir.glob(".*.tmp"))  # written atomically: no temporary file left over
    page = paths["html"].read_text()
    assert page.count('class="thumb"') == len(events)
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    assert page.count("data:image/png;base64,") == 2  # the timeline and the map
    assert "Nothing was geotagged" not in page and "1 of 6 events were not geotagged" in page
    assert 'href="events/frame_000005.jpg"' in page  # the full-size frame, relative to the page
    assert "40.44" in page and "79.99" in page and "° W" in page
    assert "1 MAVLink link notes, 1 parameter changes, 12 MAVLink messages sent" in page


def test_report_without_geotags_has_timeline_thumbnails_and_a_note(plain_run) -> None:
    run_dir, events, paths = plain_run
    assert all(path.is_file() for path in paths.values())  # map.png is a placeholder: all four files exist
    assert json.loads(paths["geojson"].read_text()) == {"type": "FeatureCollection", "features": []}
    root = ET.parse(paths["kml"]).getroot()
    assert root.find(f"{KML}Document") is not None and not root.findall(f".//{KML}Placemark")
    page = paths["html"].read_text()
    assert 'id="no-geotag-note"' in page and "Nothing was geotagged" in page
    assert page.count('class="thumb"') == len(events)
    assert page.count("data:image/png;base64,") == 1  # the timeline; the map is a note
    assert "not geotagged" in page


def test_empty_run_says_so(tmp_path: Path, capsys) -> None:
    layout = RunLayout(tmp_path / "empty")
    RecordLog(layout.frames_log).close()
    RecordLog(layout.events_log).close()
    assert cli_main(["report", str(layout.root)]) == 0
    assert "empty" in capsys.readouterr().out
    page = layout.report_file("html").read_text()
    assert 'id="empty-note"' in page and 'class="thumb"' not in page
    assert json.loads(layout.report_file("geojson").read_text())["features"] == []
    for name in ("map", "timeline", "kml"):
        assert layout.report_file(name).stat().st_size > 0


def test_overrides_a_torn_line_and_a_folder_that_is_no_run(tmp_path: Path, capsys) -> None:
    run, events = make_run(tmp_path / "a", frames=30, events=(4, 20), track=False)
    logs = tmp_path / "elsewhere"
    logs.mkdir()
    (run / "frames.jsonl").rename(logs / "flight.jsonl")
    shutil.move(str(run / "events"), str(logs / "ev"))
    with open(logs / "flight.jsonl", "a") as handle:
        handle.write('{"schema": 1, "kind": "frame", "frame": 30, "t_s": 3.0, "sco')  # a power failure
    out = tmp_path / "review"
    paths = report.write_report(run, frames_log=logs / "flight.jsonl", events_dir=logs / "ev", out_dir=out)
    assert paths["html"] == out / "report.html"
    loaded = report.load_run(run, logs / "flight.jsonl", logs / "ev")
    assert len(loaded.frames) == 30 and loaded.skipped_lines == 1
    # no per-frame positions: the events' positions joined
    assert loaded.track_source == "event positions" and len(loaded.track) == 2
    page = paths["html"].read_text()
    assert page.count('class="thumb"') == 2 and "1 skipped" in page
    # the frames lie outside the page's folder: embedded
    assert page.count('class="thumb" href="data:image/jpeg;base64,') == 2
    image = json.loads(paths["geojson"].read_text())["features"][0]["properties"]["image"]
    assert image == str((logs / "ev" / "frame_000004.jpg").resolve())
    with pytest.raises(VismemError, match="no per-frame log"):
        report.write_report(tmp_path)
    assert cli_main(["report", str(tmp_path / "missing")]) == 2
    assert "no run folder" in capsys.readouterr().err


def test_a_log_that_is_no_run_log_is_one_line(tmp_path: Path, capsys) -> None:
    layout = RunLayout(tmp_path / "old")
    layout.root.mkdir()
    old = {"frame": 0, "t": 0.0, "score": 0.1, "lat": 40.44, "lon": -79.99}  # the days of guessed keys
    layout.frames_log.write_text(json.dumps(old) + "\n")
    assert cli_main(["report", str(layout.root)]) == 2
    error = capsys.readouterr().err.strip()
    assert (
        error == f"vismem report: error: {layout.frames_log} line 1: not a vismem run log "
        '(expected "schema": 1 on every line)'
    )
    assert not layout.report_file("html").exists()


def test_an_image_outside_the_events_folder_is_neither_linked_nor_embedded(tmp_path: Path) -> None:
    run, events = make_run(tmp_path, frames=30, events=(4, 20), geotag=False)
    outside = tmp_path / "secret.jpg"
    save_event_jpeg(outside, _frame_image(99), None)
    layout = RunLayout(run)
    # a symbolic link that leads out of the events folder
    (layout.events_dir / event_image_name(20)).unlink()
    (layout.events_dir / event_image_name(20)).symlink_to(outside)
    # and a record whose image names a path out of it (the reader skips that line)
    with RecordLog(layout.events_log, append=True) as log:
        log.write(EventRecord(25, 2.5, 0.9, 0.6, "threshold", EPOCH + 2.5, "../secret.jpg"))
    loaded = report.load_run(run)
    assert [e.frame for e in loaded.events] == [4, 20] and loaded.skipped_lines == 1
    assert loaded.events[0].image == (layout.events_dir / "frame_000004.jpg").resolve()
    assert loaded.events[1].image is None and loaded.events[1].logged_image == "frame_000020.jpg"
    paths = report.write_report(run, embed_frames=True)
    page = paths["html"].read_text()
    assert page.count('class="thumb"') == 1 and "image not found: frame_000020.jpg" in page
    uris = re.findall(r"data:image/jpeg;base64,([A-Za-z0-9+/=]+)", page)
    embedded = [base64.b64decode(data) for data in uris]
    assert len(embedded) == 2 and outside.read_bytes() not in embedded  # event 4: its thumbnail and its frame
    assert "secret" not in page and "1 skipped" in page


def _write_lines(path: Path, *lines: dict, mode: str = "a") -> None:
    """Hand-written log lines: json.dumps writes NaN and Infinity as the JSON reader's constants."""
    with open(path, mode) as handle:
        for line in lines:
            handle.write(json.dumps({"schema": 1, **line}) + "\n")


def test_the_report_reads_nothing_outside_the_run_folder(tmp_path: Path, capsys) -> None:
    run, _ = make_run(tmp_path / "a", frames=30, events=(4, 20), geotag=False)
    layout = RunLayout(run)
    secret = tmp_path / "secret.jpg"
    save_event_jpeg(secret, _frame_image(99), None)
    event = {"kind": "event", "frame": 25, "t_s": 2.5, "score": 0.9, "level": 0.6, "reason": "threshold"}
    names = [
        str(secret),
        "../secret.jpg",
        f"file://{secret}",
        "..\\secret.jpg",
        "file:secret.jpg",
        "%2e%2e%2fsecret.jpg",
    ]
    _write_lines(layout.events_log, *({**event, "wall_time_s": EPOCH, "image": name} for name in names))
    loaded = report.load_run(run)
    assert loaded.skipped_lines == 4  # a path, not a name in the events folder: the reader skips the line
    assert [e.logged_image for e in loaded.events[2:]] == ["file:secret.jpg", "%2e%2e%2fsecret.jpg"]
    assert all(e.image is None for e in loaded.events[2:])  # plain names that are not in the folder
    page = report.write_report(run, embed_frames=True)["html"].read_text()
    embedded = [
        base64.b64decode(data) for data in re.findall(r"data:image/jpeg;base64,([A-Za-z0-9+/=]+)", page)
    ]
    assert len(embedded) == 4 and secret.read_bytes() not in embedded  # events 4 and 20: thumbnail and frame
    assert str(secret) not in page and str(tmp_path / "secret") not in page
    # the run folder's own logs and events folder must not lead out of it either
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.move(str(layout.events_dir), str(outside / "events"))
    (outside / "events" / event_image_name(4)).write_bytes(secret.read_bytes())
    layout.events_dir.symlink_to(outside / "events")
    with pytest.raises(VismemError, match="leads outside the run folder"):
        report.load_run(run)
    assert cli_main(["report", str(run)]) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and f"{layout.events_dir} leads outside the run folder" in error
    assert "give --events DIR to read it anyway" in error
    assert len(report.load_run(run, events_dir=outside / "events").events) == 4  # named on purpose: read
    layout.events_dir.unlink()
    shutil.move(str(outside / "events"), str(layout.events_dir))
    layout.events_log.rename(outside / "events.jsonl")
    layout.events_log.symlink_to(outside / "events.jsonl")  # the events log itself
    with pytest.raises(VismemError, match="leads outside its events folder"):
        report.load_run(run)
    layout.events_log.unlink()
    layout.frames_log.rename(outside / "frames.jsonl")
    layout.frames_log.symlink_to(outside / "frames.jsonl")  # and the per-frame log
    with pytest.raises(VismemError, match="frames.jsonl leads outside the run folder"):
        report.load_run(run)
    assert len(report.load_run(run, frames_log=layout.frames_log).frames) == 30


def test_an_event_image_above_the_pixel_limit_is_not_decoded(tmp_path: Path, monkeypatch) -> None:
    run, _ = make_run(tmp_path, frames=30, events=(4, 20), geotag=False)
    huge = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    huge = huge[:16] + struct.pack(">II", 20000, 20000) + huge[24:]  # the header claims 400 megapixels
    (RunLayout(run).events_dir / event_image_name(20)).write_bytes(huge)
    decoded: list[int] = []
    imdecode = cv2.imdecode
    monkeypatch.setattr(
        cv2, "imdecode", lambda data, flags: decoded.append(data.size) or imdecode(data, flags)
    )
    page = report.write_report(run)["html"].read_text()
    assert len(decoded) == 1  # event 4 only
    assert page.count('class="thumb"') == 1 and "image unreadable: frame_000020.jpg" in page


def test_unusable_numbers_are_skipped_with_a_note(tmp_path: Path, capsys) -> None:
    layout = RunLayout(tmp_path / "run")
    layout.events_dir.mkdir(parents=True)
    nan, inf = math.nan, math.inf
    fine = {"kind": "frame", "score": 0.1, "level": 0.1, "event": False}
    where = {"lat_deg": LAT0, "lon_deg": LON0, "alt_m": ALT0, "relative_alt_m": 10.0, "age_s": 0.1}
    frames = [
        {**fine, "frame": i, "t_s": i / FPS, "geotag": {**where, "lat_deg": LAT0 + i * 1e-5}}
        for i in range(8)
    ]
    frames[1].update(score=nan, level=inf)
    frames[2].update(t_s=1e308, score=1e308, level=-inf, event=True)
    frames[3]["geotag"].update(alt_m=nan, relative_alt_m=1e308, age_s=inf)
    frames[4]["latency_ms"] = {"total": nan, "encoder": 9.5, "memory": "fast"}
    frames[5]["frame"] = 10**400  # an index beyond any float: the frame is left out
    _write_lines(layout.frames_log, *frames)
    _write_lines(
        layout.events_log,
        {
            "kind": "event",
            "frame": 2,
            "t_s": 1e308,
            "score": nan,
            "level": 1e308,
            "reason": 42,
            "wall_time_s": inf,
            "utc_s": 1e308,
            "image": None,
            "geotag": {**where, "alt_m": 1e308, "relative_alt_m": nan, "age_s": nan},
        },
        {
            "kind": "event",
            "frame": 6,
            "t_s": 0.6,
            "score": 0.9,
            "level": 0.7,
            "reason": "threshold",
            "wall_time_s": EPOCH,
            "utc_s": -inf,
            "geotag": where,
        },
        {"kind": "audit", "what": {"not": "a name"}, "after_frame": 3, "wall_time_s": EPOCH},
        {"kind": "mavlink", "wall_time_s": EPOCH, "messages": 5, "frame": 6, "image_index": 0},
    )
    assert cli_main(["report", str(layout.root)]) == 0  # no "Axis limits cannot be NaN or Inf"
    out = capsys.readouterr().out
    counts = {
        "frame": 1,
        "geotag.age_s": 2,
        "geotag.alt_m": 2,
        "geotag.relative_alt_m": 2,
        "latency_ms": 2,
        "level": 3,
        "score": 3,
        "t_s": 2,
        "utc_s": 2,
        "wall_time_s": 1,
    }
    run = report.load_run(layout.root)
    assert dict(run.bad_numbers) == counts
    assert [f.frame for f in run.frames] == [0, 1, 2, 3, 4, 6, 7]
    assert (run.frames[1].score, run.frames[1].level, run.frames[2].t_s) == (None, None, None)
    assert run.frames[4].latency_ms == {"encoder": 9.5}
    first = run.events[0]
    assert (first.t_s, first.level, first.score, first.reason, first.time_utc) == (
        None,
        None,
        None,
        None,
        None,
    )
    assert run.events[1].time_utc == datetime.fromtimestamp(EPOCH, tz=timezone.utc)  # no UTC: the wall clock
    assert run.audit == {"other": 1} and run.messages_sent == 0
    text = "20 skipped (NaN, infinite or out of range: frame 1, geotag.age_s 2, geotag.alt_m 2"
    assert f"unusable numbers: {text}" in out
    page = layout.report_file("html").read_text()
    assert 'id="bad-numbers-note"' in page and text in page
    shown = re.sub(r"base64,[A-Za-z0-9+/=]+", "", page).replace("(NaN, infinite", "")
    assert not re.search(r"\b(nan|inf|infinity)\b", shown, re.IGNORECASE)  # no number shown as NaN or inf
    strict = {"parse_constant": lambda name: pytest.fail(f"{name} in the GeoJSON")}
    features = json.loads(layout.report_file("geojson").read_text(), **strict)["features"]
    assert features[0]["properties"]["alt_m"] is None and features[0]["properties"]["position_age_s"] is None
    assert features[0]["geometry"]["coordinates"] == [LON0, LAT0]  # no altitude: two coordinates
    ET.parse(layout.report_file("kml"))
    assert _png(layout.report_file("map")).std() > 5 and _png(layout.report_file("timeline")).std() > 5


def test_missing_matplotlib_is_one_line(monkeypatch, tmp_path: Path) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(VismemError, match="matplotlib"):
        report.write_report(tmp_path)


# ---------------------------------------------------------------------------------------------
# the page in a real browser: Chromium over the DevTools protocol, loopback only


class DevTools:
    """A minimal DevTools-protocol client: one websocket (RFC 6455, text frames) to one target."""

    def __init__(self, url: str, timeout: float = 20.0) -> None:
        parts = urllib.parse.urlparse(url)
        assert parts.hostname == "127.0.0.1", url
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {parts.path} HTTP/1.1\r\nHost: 127.0.0.1:{parts.port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            assert chunk, "DevTools closed the connection during the handshake"
            head += chunk
        head, self.buffer = head.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n", 1)[0], head
        self.ids = 0
        self.events: list[dict] = []

    def _read(self, count: int) -> bytes:
        while len(self.buffer) < count:
            chunk = self.sock.recv(65536)
            assert chunk, "DevTools closed the connection"
            self.buffer += chunk
        data, self.buffer = self.buffer[:count], self.buffer[count:]
        return data

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        length = len(payload)
        header = bytes([0x80 | opcode])
        if length < 126:
            header += bytes([0x80 | length])
        elif length < 1 << 16:
            header += bytes([0x80 | 126]) + struct.pack(">H", length)
        else:
            header += bytes([0x80 | 127]) + struct.pack(">Q", length)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(header + mask + masked)

    def _message(self) -> dict:
        parts = []
        while True:
            first, second = self._read(2)
            length = second & 0x7F
            if length == 126:
                length = struct.unpack(">H", self._read(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(length)
            opcode = first & 0x0F
            if opcode == 9:  # ping
                self._send_frame(10, payload)
                continue
            if opcode == 8:
                raise ConnectionError("DevTools closed the websocket")
            if opcode in (0, 1, 2):
                parts.append(payload)
                if first & 0x80:
                    return json.loads(b"".join(parts))

    def call(self, method: str, **params) -> dict:
        self.ids += 1
        self._send_frame(1, json.dumps({"id": self.ids, "method": method, "params": params}).encode())
        while True:
            message = self._message()
            if message.get("id") == self.ids:
                assert "error" not in message, (method, message["error"])
                return message.get("result", {})
            self.events.append(message)

    def wait_for(self, method: str, timeout: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout
        seen = len(self.events)
        for message in self.events[:seen]:
            if message.get("method") == method:
                return message
        while time.monotonic() < deadline:
            message = self._message()
            self.events.append(message)
            if message.get("method") == method:
                return message
        raise TimeoutError(method)

    def evaluate(self, expression: str, await_promise: bool = False):
        result = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=await_promise
        )
        assert "exceptionDetails" not in result, result["exceptionDetails"]
        return result["result"].get("value")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def chromium(tmp_path: Path):
    """A headless Chromium with an empty profile and DevTools on 127.0.0.1; yields its page's client."""
    if CHROMIUM is None:
        pytest.skip("no chromium binary (Debian: apt-get install -y chromium): the browser test needs one")
    profile = tmp_path / "profile"
    profile.mkdir()
    command = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--no-default-browser-check",
        f"--user-data-dir={profile}",
        "--remote-debugging-address=127.0.0.1",
        "--remote-debugging-port=0",
        "--window-size=1280,2000",
        "--hide-scrollbars",
        "about:blank",
    ]
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    client = None
    try:
        active = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30.0
        while not (active.exists() and len(active.read_text().splitlines()) >= 2):
            if process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"chromium did not start: {process.stderr.read().decode(errors='replace')[-2000:]}"
                )
            time.sleep(0.05)
        port = int(active.read_text().splitlines()[0])
        browser = DevTools(f"ws://127.0.0.1:{port}{active.read_text().splitlines()[1]}")
        targets = browser.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        browser.close()
        client = DevTools(f"ws://127.0.0.1:{port}/devtools/page/{page['targetId']}")
        for domain in ("Network", "Page", "Runtime", "Log"):
            client.call(f"{domain}.enable")
        yield client
    finally:
        if client is not None:
            client.close()
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGTERM)  # the browser we started and its helpers
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(10)
        process.stderr.close()


def _problems(events: list[dict]) -> list[str]:
    """Failed requests, error responses, non-local URLs, script errors and console errors."""
    problems = []
    for message in events:
        method, params = message.get("method"), message.get("params", {})
        if method == "Network.loadingFailed":
            problems.append(f"request failed: {params.get('errorText')}")
        elif method == "Network.requestWillBeSent":
            url = params["request"]["url"]
            if not url.startswith(("file:", "data:", "about:")):
                problems.append(f"network request: {url[:120]}")
        elif method == "Network.responseReceived" and params["response"].get("status", 200) >= 400:
            problems.append(f"HTTP {params['response']['status']}: {params['response']['url'][:120]}")
        elif method == "Runtime.exceptionThrown":
            problems.append(f"script error: {params['exceptionDetails'].get('text')}")
        elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
            problems.append(f"console: {params['entry'].get('text')}")
        elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
            problems.append("console.error called")
    return problems


def _screenshot(client: DevTools, path: Path) -> np.ndarray:
    shot = client.call("Page.captureScreenshot", format="png")
    path.write_bytes(base64.b64decode(shot["data"]))
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[1] == 1280 and image.shape[0] >= 1500, (
        None if image is None else image.shape
    )
    return image


def test_page_in_a_headless_browser(geotagged_run, plain_run, chromium: DevTools, tmp_path: Path) -> None:
    for name, (_run_dir, events, paths) in (("geotagged", geotagged_run), ("plain", plain_run)):
        chromium.events.clear()
        chromium.call("Page.navigate", url=paths["html"].resolve().as_uri())
        chromium.wait_for("Page.loadEventFired")
        state = chromium.evaluate(
            """JSON.stringify({
            thumbs: document.querySelectorAll('figure.event a.thumb img').length,
            broken: Array.from(document.images).filter(i => i.getAttribute('src') """
            """&& !(i.complete && i.naturalWidth > 0)).length,
            figures: Array.from(document.querySelectorAll('img.figure')).map(i => i.naturalWidth),
            lightbox: document.getElementById('lightbox').hidden,
            note: !!document.getElementById('no-geotag-note'),
            external: Array.from(document.querySelectorAll('[src],[href]'))"""
            """.map(e => e.getAttribute('src') || e.getAttribute('href'))
                           .filter(u => /^(https?:)?\\/\\//.test(u)).length})"""
        )
        state = json.loads(state)
        assert state["thumbs"] == len(events), (name, state)  # one thumbnail per event
        assert state["broken"] == 0 and state["external"] == 0 and state["lightbox"] is True, (name, state)
        assert len(state["figures"]) == (2 if name == "geotagged" else 1) and min(state["figures"]) > 500, (
            state
        )
        assert state["note"] is (name == "plain")
        page = _screenshot(chromium, tmp_path / f"{name}.png")
        assert page.std() > 25 and len(np.unique(page.reshape(-1, 3)[::97], axis=0)) > 200  # not a blank page
        size = chromium.call("Page.getLayoutMetrics")["cssContentSize"]
        whole = chromium.call(
            "Page.captureScreenshot",
            format="png",
            captureBeyondViewport=True,
            clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1},
        )
        (tmp_path / f"{name}-full.png").write_bytes(base64.b64decode(whole["data"]))
        assert cv2.imread(str(tmp_path / f"{name}-full.png")).shape[0] >= page.shape[0]
        # clicking a thumbnail shows that frame large (its full-size JPEG, loaded from beside the page)
        chromium.evaluate("document.querySelectorAll('a.thumb')[1].click()")
        big = chromium.evaluate(
            """new Promise(done => {
            const box = document.getElementById('lightbox'), img = box.querySelector('img');
            const report = () => done(JSON.stringify({hidden: box.hidden, width: img.naturalWidth, """
            """src: img.getAttribute('src'),
                                                     shown: img.getBoundingClientRect().width,
                                                     caption: box.querySelector('.caption').textContent}));
            if (img.complete && img.naturalWidth) { report(); } """
            """else { img.onload = report; img.onerror = report; }
        })""",
            await_promise=True,
        )
        big = json.loads(big)
        # the event JPEG is the 480 px frame beside its overlay
        assert big["hidden"] is False and big["width"] == 2 * 480 and big["shown"] > 400, big
        assert big["src"] == f"events/frame_{events[1]:06d}.jpg" and f"frame {events[1]}" in big["caption"], (
            big
        )
        if name == "geotagged":
            _screenshot(chromium, tmp_path / "lightbox.png")
        chromium.evaluate("document.dispatchEvent(new KeyboardEvent('keydown', {key: 'Escape'}))")
        assert chromium.evaluate("document.getElementById('lightbox').hidden") is True
        assert _problems(chromium.events) == [], name
