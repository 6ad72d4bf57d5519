"""``vismem demo --flight``: the survey track, the autopilot stand-in on real loopback sockets, the
geotags of the events against the track, the map and the KML, and what a ground station hears.

One short flight (120 frames of the aerial survey, the small bundle, not paced) is flown once
for the module, with a ground-station listener on a free loopback port in place of 14550.
"""

from __future__ import annotations

import json
import math
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from mavlink_peers import mavlink, mavutil

from vismem.core.errors import VismemError
from vismem.runtime.records import read_records
from vismem.tools import demo, sequences
from vismem.tools.flight import ZURICH_FIELD, GeoPoint, flight_track
from vismem.tools.report.geo import KML_NAMESPACE

FRAMES = 120
THRESHOLD = 0.1  # the small bundle's levels on the survey's new ground are 0.05 - 0.12 (0.4 is for 256 px)
WGS84_A, WGS84_F = 6378137.0, 1 / 298.257223563


def _geodesic_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """An independent distance: haversine on the WGS84 sphere of the same area (metres)."""
    radius = (2 * WGS84_A + WGS84_A * (1 - WGS84_F)) / 3  # the IUGG mean radius
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * radius * math.asin(math.sqrt(h))


# ------------------------------------------------------------------------------------------------
# the track


def test_flight_track_puts_map_pixels_on_the_ground_north_up() -> None:
    home = GeoPoint(47.0, 8.0, 400.0)
    # 100 px east, then 50 px up the map (north), at 0.1 m/px and 10 fps
    centres = [(200 + 10 * i, 300) for i in range(11)] + [(300, 300 - 10 * i) for i in range(1, 6)]
    track = flight_track(np.array(centres), 0.1, 10.0, 25.0, home=home)
    assert len(track) == 16 and track.t_s[10] == pytest.approx(1.0)
    assert (track.lat_deg[0], track.lon_deg[0]) == (home.lat_deg, home.lon_deg)
    east = _geodesic_m(home.lat_deg, home.lon_deg, track.lat_deg[10], track.lon_deg[10])
    assert east == pytest.approx(10.0, abs=0.01) and track.lat_deg[10] == home.lat_deg
    assert track.lon_deg[10] > home.lon_deg  # pixel x grows east
    corner = (track.lat_deg[10], track.lon_deg[10])
    north = _geodesic_m(*corner, track.lat_deg[15], track.lon_deg[15])
    assert north == pytest.approx(5.0, abs=0.01) and track.lat_deg[15] > corner[0]  # pixel y grows south
    assert track.heading_deg[3] == pytest.approx(90.0) and track.heading_deg[12] == pytest.approx(0.0)
    assert track.velocity_m_s(3) == pytest.approx((0.0, 10.0, 0.0))  # 10 px/frame = 1 m, at 10 fps
    assert np.all(track.alt_m == 425.0) and np.all(track.relative_alt_m == 25.0)
    assert track.metres_from(10, track.lat_deg[15], track.lon_deg[15]) == pytest.approx(north, rel=1e-4)


def test_flight_track_heading_given_or_kept_while_hovering() -> None:
    still = np.array([(10.0, 10.0)] * 3 + [(10.0, 20.0), (10.0, 30.0)] + [(10.0, 30.0)] * 2)
    track = flight_track(still, 0.1, 10.0, 20.0)
    # hovering before the first move takes that move's heading (south), after it keeps the last one
    assert track.heading_deg.tolist() == pytest.approx([180.0] * 7)
    given = flight_track(still, 0.1, 10.0, 20.0, heading_deg=np.full(7, -90.0))
    assert given.heading_deg.tolist() == pytest.approx([270.0] * 7)
    assert given.home == ZURICH_FIELD


@pytest.mark.parametrize(
    "centres, mpp, fps, heading, words",
    [
        (np.zeros((4, 3)), 0.1, 10.0, None, "camera centres"),
        (np.array([[0.0, np.nan]]), 0.1, 10.0, None, "camera centres"),
        (np.zeros((4, 2)), 0.0, 10.0, None, "metres_per_pixel"),
        (np.zeros((4, 2)), 0.1, -1.0, None, "fps"),
        (np.zeros((4, 2)), 0.1, 10.0, np.zeros(3), "heading_deg"),
    ],
)
def test_flight_track_refuses_bad_input_in_one_line(centres, mpp, fps, heading, words) -> None:
    with pytest.raises(VismemError, match=words) as error:
        flight_track(centres, mpp, fps, 20.0, heading_deg=heading)
    assert "\n" not in str(error.value)


# ------------------------------------------------------------------------------------------------
# one short flight


class GroundStation:
    """A listener on a free loopback port (QGroundControl's place), collecting in a thread."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.conn.mav.robust_parsing = True
        self.port = self.conn.port.getsockname()[1]
        self.messages: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, daemon=True)

    def _listen(self) -> None:
        asked = False
        while not self._stop.is_set():
            message = self.conn.recv_msg()
            if message is None:
                self.conn.select(0.05)
            elif message.get_type() != "BAD_DATA":
                self.messages.append((time.time(), message))
                if not asked and message.get_type() == "HEARTBEAT" and message.get_srcComponent() == 191:
                    asked = True  # a ground station asks the component something, through the autopilot
                    self.conn.mav.param_request_read_send(1, 191, b"INT_THRESHOLD", -1)

    def __enter__(self) -> GroundStation:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.3)  # the last relayed messages
        self._stop.set()
        self._thread.join(2)
        self.conn.close()

    def of(self, kind: str, component: int | None = None) -> list:
        return [
            m
            for _, m in self.messages
            if m.get_type() == kind and (component is None or m.get_srcComponent() == component)
        ]


@pytest.fixture(scope="module")
def flight(small_bundle: Path, tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("flight")
    printed: list[str] = []
    with GroundStation() as gcs:
        result = demo.fly(
            small_bundle,
            folder,
            frames=FRAMES,
            gcs_port=gcs.port,
            paced=False,
            threshold=THRESHOLD,
            out=printed.append,
        )
    demo.print_flight(result, gcs.port, out=printed.append)
    return result, gcs, "\n".join(printed)


def test_the_flight_has_geotagged_events_on_new_ground(flight) -> None:
    result, _, printed = flight
    assert result.outcome.exit_status == 0 and result.outcome.loop.frames == FRAMES
    assert result.events, printed
    assert all(event.frame >= 40 for event in result.events)  # the learned hover is not interesting
    assert all(event.geotag is not None for event in result.events)
    for event in result.events:  # printed with their positions
        assert f"lat {event.geotag.lat_deg:.7f}  lon {event.geotag.lon_deg:.7f}" in printed
    assert (
        str(result.layout.report_file("map")) in printed and str(result.layout.report_file("kml")) in printed
    )


def test_event_geotags_are_the_track_position_of_their_frame(flight) -> None:
    result, _, _ = flight
    track = result.track
    assert len(track) == FRAMES
    for event in result.events:
        # 1e-7 degrees (MAVLink's integer position) is at most 1.1 cm: the frame's own position, or
        # on a machine so loaded that the fix was not read within the camera's latency, the one
        # before (see test_frames...); never any other
        assert _tagged_with(track, event.frame, event.geotag) in (event.frame, event.frame - 1)
        assert event.geotag.relative_alt_m == pytest.approx(demo.ALTITUDE_M, abs=1e-3)
        assert event.geotag.system_id == 1 and event.geotag.age_s < 0.5
    # the test tells a frame from its neighbour: where the survey pans, they are 0.5 m apart
    pans = [event.frame for event in result.events if 50 < event.frame < FRAMES - 1]
    assert pans
    for frame in pans:
        assert track.metres_from(frame + 1, track.lat_deg[frame], track.lon_deg[frame]) > 0.45


def test_every_frame_is_tagged_with_its_own_position(flight) -> None:
    result, _, _ = flight
    records = read_records(result.layout.frames_log).frames
    assert all(record.geotag is not None for record in records) and len(records) == FRAMES
    tagged_with = [_tagged_with(result.track, r.frame, r.geotag) for r in records]
    assert all(j in (r.frame, r.frame - 1) for j, r in zip(tagged_with, records))
    own = sum(j == r.frame for j, r in zip(tagged_with, records))
    assert own >= 0.95 * FRAMES, f"{FRAMES - own} frames tagged with the fix before theirs"


def _tagged_with(track, frame: int, geotag) -> int | None:
    """The frame at or before ``frame`` whose track position the geotag is (within 2 cm), or None."""
    for candidate in range(frame, max(-1, frame - 5), -1):
        if track.metres_from(candidate, geotag.lat_deg, geotag.lon_deg) < 0.02:
            return candidate
    return None


def test_the_standin_messages_arrive_on_a_real_socket(flight) -> None:
    result, gcs, _ = flight
    heartbeats = gcs.of("HEARTBEAT", component=1)
    assert heartbeats and all(m.get_srcSystem() == 1 for m in heartbeats)
    assert {(m.type, m.autopilot) for m in heartbeats} == {
        (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    }
    times = gcs.of("SYSTEM_TIME", component=1)
    assert times and all(abs(m.time_unix_usec / 1e6 - time.time()) < 600 for m in times)
    positions = gcs.of("GLOBAL_POSITION_INT", component=1)
    track = result.track
    points = {(round(lat * 1e7), round(lon * 1e7)) for lat, lon in zip(track.lat_deg, track.lon_deg)}
    assert len(positions) >= FRAMES  # one per frame at 10 fps, and 10 Hz while it waits
    assert all((m.lat, m.lon) in points for m in positions)  # every one a point of the track
    assert {(m.lat, m.lon) for m in positions} == points  # and the whole track flown
    assert all(m.relative_alt == round(demo.ALTITUDE_M * 1e3) for m in positions)
    # the component (system 1, component 191) is heard through the stand-in's routing, both ways
    assert gcs.of("HEARTBEAT", component=191)
    answers = [m for m in gcs.of("PARAM_VALUE", component=191) if m.param_id == "INT_THRESHOLD"]
    assert answers and answers[0].param_value == pytest.approx(THRESHOLD)
    assert "routed from the ground station 1," in result.autopilot
    assert "positions" in result.autopilot and result.autopilot.count("sent 0 positions") == 0


def test_a_ground_station_hears_camera_image_captured_at_the_events(flight) -> None:
    result, gcs, _ = flight
    captures = gcs.of("CAMERA_IMAGE_CAPTURED", component=191)
    assert len(captures) == len(result.events)
    for capture, event in zip(captures, result.events):
        assert capture.get_srcSystem() == 1 and capture.capture_result == 1
        assert capture.lat == round(event.geotag.lat_deg * 1e7) and capture.lon == round(
            event.geotag.lon_deg * 1e7
        )
        assert capture.relative_alt == round(event.geotag.relative_alt_m * 1e3)
    assert [c.image_index for c in captures] == list(range(len(captures)))


def test_map_and_kml_are_written_with_the_events(flight) -> None:
    result, _, _ = flight
    layout = result.layout
    image = layout.report_file("map").read_bytes()
    assert image.startswith(b"\x89PNG\r\n\x1a\n") and len(image) > 20_000
    root = ET.parse(layout.report_file("kml")).getroot()
    ns = {"k": KML_NAMESPACE}
    assert root.tag == f"{{{KML_NAMESPACE}}}kml"
    placemarks = root.findall("k:Document/k:Placemark", ns)
    assert len(placemarks) == len(result.events)
    for placemark, event in zip(placemarks, result.events):
        lon, lat, alt = (float(v) for v in placemark.find("k:Point/k:coordinates", ns).text.split(","))
        assert (lat, lon) == pytest.approx((event.geotag.lat_deg, event.geotag.lon_deg), abs=1e-7)
        assert alt == pytest.approx(event.geotag.alt_m, abs=1e-3)
        assert 47.39 < lat < 47.41 and 8.54 < lon < 8.56  # the field near Zurich
    assert layout.report_file("html").is_file() and layout.report_file("geojson").is_file()


def test_the_sequence_written_is_the_survey(flight) -> None:
    result, _, _ = flight
    folder = result.layout.root.parent / "sequence"
    assert (folder / "aerial_survey.mp4").is_file()
    meta = json.loads((folder / "aerial_survey.json").read_text())
    east = (sequences.camera_path(FRAMES)[:, 0] - 200) * meta["metres_per_pixel"]
    np.testing.assert_allclose(result.track.east_m, east)


def test_flight_refuses_a_source_in_one_line(tmp_path) -> None:
    with pytest.raises(VismemError, match="--flight flies its own"):
        demo.main(["--flight", "--out", str(tmp_path), "--source", "x.mp4", "--bundle", str(tmp_path)])


def test_gcs_port_without_flight_is_refused_in_one_line(tmp_path, capsys) -> None:
    from vismem.tools.cli import main as cli_main

    assert cli_main(["demo", "--out", str(tmp_path), "--gcs-port", "14560", "--bundle", str(tmp_path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--gcs-port" in lines[0] and "--flight" in lines[0], lines
    assert not any(tmp_path.iterdir())  # refused before any work


def _short_track():
    centres = np.stack([np.linspace(200, 220, 20), np.full(20, 150.0)], axis=1)
    return flight_track(centres, 0.2, 10.0, 50.0)


def test_a_standin_whose_gcs_link_fails_closes_its_companion_socket(monkeypatch) -> None:
    from vismem.tools.autopilot_standin import AutopilotStandIn

    opened = []
    connect = AutopilotStandIn._connect

    def recording(self, url: str):
        conn = connect(self, url)
        opened.append(conn)
        return conn

    monkeypatch.setattr(AutopilotStandIn, "_connect", recording)
    with pytest.raises(VismemError, match="cannot open udpout:127.0.0.1:notaport"):
        AutopilotStandIn(_short_track(), "udpout:127.0.0.1:notaport")
    (companion,) = opened
    assert companion.port.fileno() == -1  # the companion's socket was closed, not leaked


def test_close_unblocks_a_stuck_thread_and_says_when_it_does_not_stop(caplog) -> None:
    from vismem.tools.autopilot_standin import AutopilotStandIn

    standin = AutopilotStandIn(_short_track(), None)
    sockets = [conn.port for conn in standin.links]
    with standin:  # a normal flight: the thread stops and the sockets close
        assert standin.wait_for_companion(0.05) is False
    assert not standin._thread.is_alive() and all(sock.fileno() == -1 for sock in sockets)

    # A thread stuck in a receive: closing its socket ends it, with no traceback.
    stuck = AutopilotStandIn(_short_track(), None)
    errors = []
    stuck_socket = stuck._companion.port

    def blocked_receive() -> None:
        try:
            stuck_socket.settimeout(None)
            stuck_socket.recv(1)  # blocks until the socket is closed
        except OSError as error:
            errors.append(error)

    stuck._run = blocked_receive
    stuck.start()
    assert stuck.close(timeout=0.2) is True and not stuck._thread.is_alive()
    # A thread that ignores everything: close says so in one warning, after closing the sockets.
    release = threading.Event()
    ignoring = AutopilotStandIn(_short_track(), None)
    ignoring._run = lambda: release.wait(5)
    ignoring.start()
    with caplog.at_level("WARNING", logger="vismem.tools.autopilot_standin"):
        assert ignoring.close(timeout=0.05) is False
    assert ignoring._companion.port.fileno() == -1
    assert ["did not stop" in record.getMessage() for record in caplog.records] == [True]
    release.set()
    ignoring._thread.join(1)
