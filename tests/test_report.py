"""``vismem report``: map, GeoJSON/KML and the self-contained review page of a run folder.

The run folders are synthetic, written here in the layout and with the fields ``vismem run``
writes (``runtime/loop.py``: frames.jsonl, events/events.jsonl, events/frame_NNNNNN.jpg with
density overlays; ``runtime/mavlink.py``: ``geotagged``, ``image_index`` and the
CAMERA_IMAGE_CAPTURED sent, lat/lon degE7 and alt mm, under ``mavlink``). The page is opened in
a real headless Chromium driven over the DevTools protocol on 127.0.0.1 (a small websocket
client below): no failed request, nothing but file: and data: URLs, one thumbnail per event,
a click shows the frame large, and a screenshot is taken.
"""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import time
import urllib.parse
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from vismem.core.errors import VismemError
from vismem.runtime.outputs import JsonlLog, save_event_jpeg
from vismem.tools import report
from vismem.tools.cli import main as cli_main

pytest.importorskip("matplotlib", reason="vismem report draws its PNGs with matplotlib (dev extra)")

KML = "{http://www.opengis.net/kml/2.2}"
LAT0, LON0, ALT0 = 40.4406, -79.9959, 240.0  # Pittsburgh, a short flight over the Point
FPS = 10.0
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


# ---------------------------------------------------------------------------------------------
# synthetic run folders, as vismem run writes them


def _position(frame: int) -> tuple[float, float, float, float]:
    """A gentle arc: ~3 m/s east then north-east, climbing from 10 m to 30 m above home."""
    s = frame / FPS
    east, north = 3.0 * s, 0.04 * (3.0 * s) ** 1.5
    lat = LAT0 + north / 111_195.0
    lon = LON0 + east / (111_195.0 * math.cos(math.radians(LAT0)))
    relative = 10.0 + 0.5 * s
    return lat, lon, ALT0 + relative, relative


def _frame_image(index: int, size: tuple[int, int] = (480, 270)) -> np.ndarray:
    width, height = size
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([(x * 255 // width), (y * 255 // height), np.full_like(x, (index * 37) % 255)], axis=-1)
    image = image.astype(np.uint8)
    cv2.circle(image, (int(width * (0.2 + 0.6 * ((index * 0.13) % 1))), height // 2), height // 6, (255, 255, 255), -1)
    cv2.putText(image, f"frame {index}", (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 2)
    return image


def _capture(index: int, image_index: int, image: Path, geotagged: bool, time_utc_us: int) -> dict:
    lat, lon, alt, relative = _position(index) if geotagged else (0.0, 0.0, 0.0, 0.0)
    return {"msg": "CAMERA_IMAGE_CAPTURED", "time_boot_ms": int(index * 100), "time_utc": time_utc_us, "camera_id": 0,
            "lat": int(round(lat * 1e7)), "lon": int(round(lon * 1e7)), "alt": int(round(alt * 1e3)),
            "relative_alt": int(round(relative * 1e3)), "q": [None] * 4, "image_index": image_index,
            "capture_result": 1, "file_url": image.resolve().as_uri(), "geotagged": geotagged,
            "position_age_s": 0.08 if geotagged else None}


def make_run(root: Path, frames: int = 120, events: tuple[int, ...] = (5, 22, 40, 63, 85, 104),
             geotag: bool = True, untagged: tuple[int, ...] = (22,), track: bool = True,
             image_prefix: str = "runs/flight/run/events") -> tuple[Path, list[int]]:
    """A run folder: frames.jsonl, events/events.jsonl and a density-overlay JPEG per event.

    ``geotag``: events carry MAVLink geotags (those in ``untagged`` are "not geotagged"), and with
    ``track`` every frame of the per-frame log carries its position too (``geotagged`` and
    ``position`` [lat, lon degE7, alt, relative alt mm], as runtime/mavlink.py notes it). Image paths are logged relative to another working folder, as ``vismem run`` does.
    """
    run = root / "run"
    events_dir = run / "events"
    events_dir.mkdir(parents=True)
    epoch = 1_797_000_000.0
    with JsonlLog(run / "frames.jsonl") as frames_log, JsonlLog(events_dir / "events.jsonl") as events_log:
        if geotag:
            events_log.write({"kind": "mavlink", "what": "streams requested (autopilot heard)", "after_frame": 0,
                              "wall_time": epoch})
        image_index = 0
        for index in range(frames):
            t = index / FPS
            score = 0.08 + 0.03 * math.sin(index / 3.0) + (0.8 if index in events else 0.0)
            level = 0.1 + 0.02 * math.sin(index / 5.0) + (0.35 + 0.05 * (index % 4) if index in events else 0.0)
            record = {"frame": index, "t": round(t, 4), "score": score, "level": level, "event": index in events,
                      "preprocess_ms": 1.1, "encoder_ms": 9.5, "memory_ms": 3.2, "total_ms": 14.0 + index % 5}
            if geotag and track:  # as runtime/mavlink.py notes every frame: lat, lon degE7, alt, relative alt mm
                lat, lon, alt, relative = _position(index)
                record.update(geotagged=True, position=[round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                                                        round(relative * 1e3)])
            if index in events:
                image = events_dir / f"frame_{index:06d}.jpg"
                density = np.random.default_rng(index).random((4, 4)).astype(np.float32)
                save_event_jpeg(image, _frame_image(index), density)
                if geotag:
                    tagged = index not in untagged
                    if not tagged:
                        record.pop("position", None)
                    record.update(geotagged=tagged, image_index=image_index, mavlink=[
                        _capture(index, image_index, image, tagged, int((epoch + t) * 1e6)),
                        {"msg": "NAMED_VALUE_INT", "time_boot_ms": int(index * 100), "name": "INT_FRAME", "value": index}])
                    image_index += 1
                frames_log.write(record)
                events_log.write({**record, "reason": "threshold", "image": f"{image_prefix}/{image.name}",
                                  "wall_time": epoch + t})
            else:
                frames_log.write(record)
            if geotag and index == 50:
                events_log.write({"kind": "param", "name": "INT_THRESHOLD", "value": 0.3, "previous": 0.25,
                                  "source": [255, 190], "after_frame": index, "wall_time": epoch + t})
    return run, list(events)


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
# reading positions


def test_position_fields_accepted() -> None:
    capture = {"msg": "CAMERA_IMAGE_CAPTURED", "lat": 404406000, "lon": -799959000, "alt": 250000,
               "relative_alt": 10000, "geotagged": True}
    position = report.position_of({"frame": 1, "geotagged": True, "mavlink": [capture]})
    assert position == report.Position(40.4406, -79.9959, 250.0, 10.0)  # degE7 and mm -> degrees and metres
    # "not geotagged": MAVLink's zeros, the record's flag or the message's flag
    assert report.position_of({"frame": 1, "geotagged": False, "mavlink": [capture]}) is None
    assert report.position_of({"frame": 1, "mavlink": [{**capture, "geotagged": False}]}) is None
    assert report.position_of({"frame": 1, "mavlink": [{**capture, "lat": 0, "lon": 0}]}) is None
    assert report.position_of({"frame": 1, "mavlink": [{"msg": "NAMED_VALUE_FLOAT", "value": 0.3}]}) is None
    # per-frame fields: degrees and metres, nested, MAVLink integer units, GLOBAL_POSITION_INT
    assert report.position_of({"lat": 40.44, "lon": -79.99, "alt": 250.5}) == report.Position(40.44, -79.99, 250.5, None)
    assert report.position_of({"position": {"latitude": 40.44, "longitude": -79.99, "relative_alt": 12.0}}) == \
        report.Position(40.44, -79.99, None, 12.0)
    assert report.position_of({"lat": 404400000, "lon": -799900000, "alt": 250500}) == report.Position(40.44, -79.99, 250.5, None)
    assert report.position_of({"lat_e7": 404400000, "lon_e7": -799900000}) == report.Position(40.44, -79.99, None, None)
    glob = {"msg": "GLOBAL_POSITION_INT", "lat": 404400000, "lon": -799900000, "alt": 250500, "relative_alt": 10500}
    assert report.position_of({"mavlink": [glob]}) == report.Position(40.44, -79.99, 250.5, 10.5)
    # the per-frame note of runtime/mavlink.py: [lat, lon degE7, alt, relative alt mm]; degrees as floats
    assert report.position_of({"frame": 2, "geotagged": True, "position": [404400000, -799900000, 250500, 10500]}) == \
        report.Position(40.44, -79.99, 250.5, 10.5)
    assert report.position_of({"frame": 2, "geotagged": False, "position": [404400000, -799900000, 250500, 10500]}) is None
    assert report.position_of({"position": [40.44, -79.99]}) == report.Position(40.44, -79.99, None, None)
    assert report.position_of({"lat": 91.0, "lon": 0.5}) is None
    assert report.position_of({"frame": 3, "t": 0.1, "score": 0.2}) is None


# ---------------------------------------------------------------------------------------------
# GeoJSON and KML


def test_geojson_one_point_per_geotagged_event_lon_lat_alt(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    collection = json.loads(paths["geojson"].read_text())
    assert collection["type"] == "FeatureCollection"
    tagged = [f for f in events if f != 22]
    assert [f["properties"]["frame"] for f in collection["features"]] == tagged  # one per geotagged event, in order
    for feature in collection["features"]:
        frame = feature["properties"]["frame"]
        lat, lon, alt, relative = _position(frame)
        assert feature["type"] == "Feature" and feature["geometry"]["type"] == "Point"
        x, y, z = feature["geometry"]["coordinates"]
        assert x == pytest.approx(lon, abs=2e-7) and y == pytest.approx(lat, abs=2e-7)  # [lon, lat, alt]
        assert z == pytest.approx(alt, abs=1e-3)
        properties = feature["properties"]
        assert properties["number"] == events.index(frame) + 1  # numbered like the events, untagged ones included
        assert properties["t"] == pytest.approx(frame / FPS)
        assert properties["level"] > 0.4 and properties["reason"] == "threshold"
        assert properties["image"] == f"events/frame_{frame:06d}.jpg"  # relative to the run folder
        assert (run_dir / properties["image"]).is_file()
        assert properties["time"].startswith("2026-") and properties["time"].endswith("Z")
        assert properties["relative_alt_m"] == pytest.approx(relative, abs=1e-3)


def test_kml_is_valid_xml_with_a_placemark_per_geotagged_event(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    root = ET.parse(paths["kml"]).getroot()  # well-formed XML, or this raises
    assert root.tag == f"{KML}kml"
    document = root.find(f"{KML}Document")
    placemarks = document.findall(f"{KML}Placemark")
    tagged = [f for f in events if f != 22]
    assert len(placemarks) == len(tagged)
    for placemark, frame in zip(placemarks, tagged):
        lat, lon, alt, _ = _position(frame)
        lon_text, lat_text, alt_text = placemark.find(f"{KML}Point/{KML}coordinates").text.split(",")  # lon,lat,alt
        assert float(lon_text) == pytest.approx(lon, abs=2e-7) and float(lat_text) == pytest.approx(lat, abs=2e-7)
        assert float(alt_text) == pytest.approx(alt, abs=1e-3)
        assert placemark.find(f"{KML}Point/{KML}altitudeMode").text == "absolute"
        data = {d.get("name"): d.find(f"{KML}value").text for d in placemark.iter(f"{KML}Data")}
        assert int(data["frame"]) == frame and float(data["level"]) > 0.4
        assert data["image"] == f"events/frame_{frame:06d}.jpg"
        assert placemark.find(f"{KML}TimeStamp/{KML}when").text.endswith("Z")
        assert placemark.find(f"{KML}name").text == f"#{events.index(frame) + 1}"


def test_geojson_and_kml_of_no_geotagged_events_are_empty(tmp_path: Path) -> None:
    event = report.Event(1, 10, 1.0, 0.5, 0.9, "threshold", None, "events/frame_000010.jpg", None)
    assert report.events_geojson([event], tmp_path) == {"type": "FeatureCollection", "features": []}
    root = ET.fromstring(report.events_kml([event], tmp_path))
    assert root.find(f"{KML}Document") is not None and not root.findall(f".//{KML}Placemark")
    # a position without altitude: two coordinates, clamped to the ground
    event.position = report.Position(40.44, -79.99)
    (feature,) = report.events_geojson([event], tmp_path)["features"]
    assert feature["geometry"]["coordinates"] == [-79.99, 40.44]
    coordinates = ET.fromstring(report.events_kml([event], tmp_path)).find(f".//{KML}coordinates").text
    assert coordinates == "-79.9900000,40.4400000"


# ---------------------------------------------------------------------------------------------
# the run folders


def test_report_of_a_geotagged_run(geotagged_run) -> None:
    run_dir, events, paths = geotagged_run
    assert set(paths) == {"map", "timeline", "geojson", "kml", "html"}
    assert all(path.parent == run_dir and path.is_file() for path in paths.values())
    assert paths["map"].name == "map.png" and paths["html"].name == "report.html"
    map_image, timeline = _png(paths["map"]), _png(paths["timeline"])
    assert map_image.shape[0] > 400 and map_image.shape[1] > 800 and map_image.std() > 20
    assert timeline.shape[1] > 1000
    run = report.load_run(run_dir)
    assert run.track_source == "per-frame log" and len(run.track) == 120 - 1  # the untagged event has no position
    assert [e.frame for e in run.events] == events and all(e.image is not None for e in run.events)
    assert [e.geotagged for e in run.events] == [f != 22 for f in events]
    assert run.audit == {"mavlink": 1, "param": 1}
    page = paths["html"].read_text()
    assert page.count('class="thumb"') == len(events)
    assert "http://" not in page and "https://" not in page  # nothing to fetch
    assert page.count("data:image/png;base64,") == 2  # the timeline and the map
    assert "Nothing was geotagged" not in page and "1 of 6 events were not geotagged" in page
    assert 'href="events/frame_000005.jpg"' in page  # the full-size frame, relative to the page
    assert "40.44" in page and "79.99" in page and "° W" in page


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
    run_dir = tmp_path / "empty"
    (run_dir / "events").mkdir(parents=True)
    JsonlLog(run_dir / "frames.jsonl").close()
    JsonlLog(run_dir / "events" / "events.jsonl").close()
    assert cli_main(["report", str(run_dir)]) == 0
    assert "empty" in capsys.readouterr().out
    page = (run_dir / "report.html").read_text()
    assert 'id="empty-note"' in page and 'class="thumb"' not in page
    assert json.loads((run_dir / "events.geojson").read_text())["features"] == []
    for name in ("map.png", "timeline.png", "events.kml"):
        assert (run_dir / name).stat().st_size > 0


def test_overrides_a_torn_line_and_a_folder_that_is_no_run(tmp_path: Path, capsys) -> None:
    run, events = make_run(tmp_path / "a", frames=30, events=(4, 20), track=False)
    logs = tmp_path / "elsewhere"
    logs.mkdir()
    (run / "frames.jsonl").rename(logs / "flight.jsonl")
    shutil.move(str(run / "events"), str(logs / "ev"))
    with open(logs / "flight.jsonl", "a") as handle:
        handle.write('{"frame": 30, "t": 3.0, "sco')  # cut off mid-line by a power failure
    out = tmp_path / "review"
    paths = report.write_report(run, frames_log=logs / "flight.jsonl", events_dir=logs / "ev", out_dir=out)
    assert paths["html"] == out / "report.html"
    loaded = report.load_run(run, logs / "flight.jsonl", logs / "ev")
    assert len(loaded.frames) == 30 and loaded.skipped_lines == 1
    assert loaded.track_source == "event positions" and len(loaded.track) == 2  # no per-frame positions: the events joined
    page = paths["html"].read_text()
    assert page.count('class="thumb"') == 2 and "1 skipped" in page
    assert page.count('class="thumb" href="data:image/jpeg;base64,') == 2  # frames outside the page's folder: embedded
    assert json.loads(paths["geojson"].read_text())["features"][0]["properties"]["image"] == str((logs / "ev" / "frame_000004.jpg").resolve())
    with pytest.raises(VismemError, match="no per-frame log"):
        report.write_report(tmp_path)
    assert cli_main(["report", str(tmp_path / "missing")]) == 2
    assert "no run folder" in capsys.readouterr().err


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
        self.sock.sendall((f"GET {parts.path} HTTP/1.1\r\nHost: 127.0.0.1:{parts.port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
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
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=await_promise)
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
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", "--no-default-browser-check",
               f"--user-data-dir={profile}", "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
               "--window-size=1280,2000", "--hide-scrollbars", "about:blank"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    client = None
    try:
        active = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30.0
        while not (active.exists() and len(active.read_text().splitlines()) >= 2):
            if process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"chromium did not start: {process.stderr.read().decode(errors='replace')[-2000:]}")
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
    assert image is not None and image.shape[1] == 1280 and image.shape[0] >= 1500, None if image is None else image.shape
    return image


def test_page_in_a_headless_browser(geotagged_run, plain_run, chromium: DevTools, tmp_path: Path) -> None:
    for name, (run_dir, events, paths) in (("geotagged", geotagged_run), ("plain", plain_run)):
        chromium.events.clear()
        chromium.call("Page.navigate", url=paths["html"].resolve().as_uri())
        chromium.wait_for("Page.loadEventFired")
        state = chromium.evaluate("""JSON.stringify({
            thumbs: document.querySelectorAll('figure.event a.thumb img').length,
            broken: Array.from(document.images).filter(i => i.getAttribute('src') && !(i.complete && i.naturalWidth > 0)).length,
            figures: Array.from(document.querySelectorAll('img.figure')).map(i => i.naturalWidth),
            lightbox: document.getElementById('lightbox').hidden,
            note: !!document.getElementById('no-geotag-note'),
            external: Array.from(document.querySelectorAll('[src],[href]')).map(e => e.getAttribute('src') || e.getAttribute('href'))
                           .filter(u => /^(https?:)?\\/\\//.test(u)).length})""")
        state = json.loads(state)
        assert state["thumbs"] == len(events), (name, state)  # one thumbnail per event
        assert state["broken"] == 0 and state["external"] == 0 and state["lightbox"] is True, (name, state)
        assert len(state["figures"]) == (2 if name == "geotagged" else 1) and min(state["figures"]) > 500, state
        assert state["note"] is (name == "plain")
        page = _screenshot(chromium, tmp_path / f"{name}.png")
        assert page.std() > 25 and len(np.unique(page.reshape(-1, 3)[::97], axis=0)) > 200  # not a blank page
        size = chromium.call("Page.getLayoutMetrics")["cssContentSize"]
        whole = chromium.call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                              clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        (tmp_path / f"{name}-full.png").write_bytes(base64.b64decode(whole["data"]))
        assert cv2.imread(str(tmp_path / f"{name}-full.png")).shape[0] >= page.shape[0]
        # clicking a thumbnail shows that frame large (its full-size JPEG, loaded from beside the page)
        chromium.evaluate("document.querySelectorAll('a.thumb')[1].click()")
        big = chromium.evaluate("""new Promise(done => {
            const box = document.getElementById('lightbox'), img = box.querySelector('img');
            const report = () => done(JSON.stringify({hidden: box.hidden, width: img.naturalWidth, src: img.getAttribute('src'),
                                                     shown: img.getBoundingClientRect().width,
                                                     caption: box.querySelector('.caption').textContent}));
            if (img.complete && img.naturalWidth) { report(); } else { img.onload = report; img.onerror = report; }
        })""", await_promise=True)
        big = json.loads(big)
        assert big["hidden"] is False and big["width"] == 480 and big["shown"] > 400, big
        assert big["src"] == f"events/frame_{events[1]:06d}.jpg" and f"frame {events[1]}" in big["caption"], big
        if name == "geotagged":
            _screenshot(chromium, tmp_path / "lightbox.png")
        chromium.evaluate("document.dispatchEvent(new KeyboardEvent('keydown', {key: 'Escape'}))")
        assert chromium.evaluate("document.getElementById('lightbox').hidden") is True
        assert _problems(chromium.events) == [], name
