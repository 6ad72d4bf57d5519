"""The demo flight's vehicle: an autopilot stand-in and the camera it carries, on one clock.

``vismem demo --flight`` has no drone, so this plays one on loopback, as a simulator (ArduPilot
SITL with a simulated camera) would:

- :class:`AutopilotStandIn` is the autopilot: system 1, component 1, a quadcopter running
  ArduPilot as far as its HEARTBEAT says. It sends HEARTBEAT (1 Hz), SYSTEM_TIME (1 Hz) and
  GLOBAL_POSITION_INT along a :class:`~vismem.tools.flight.FlightTrack` (at most
  ``position_hz``, 10), answers MAV_CMD_SET_MESSAGE_INTERVAL with an ACK (it streams at its own
  rate, as ArduPilot does with ``SRn_POSITION`` = 10 on a companion link), and **routes**
  between its two links as ArduPilot routes between its MAVLink ports (or mavlink-router on a
  companion computer): what the companion sends goes on to the ground station, what the
  ground station sends goes on to the companion, unless it is addressed to the autopilot
  itself. The vismem component therefore runs exactly as on a vehicle, with one ``--mavlink``
  link to its autopilot (``companion_url``), and the ground station (QGroundControl on
  udpout:127.0.0.1:14550) sees the vehicle fly and the component's CAMERA_IMAGE_CAPTURED
  markers, as it would through the autopilot's telemetry radio.
- :class:`SurveyCamera` is the camera: the constructed sequence's frames, a ``FrameSource``
  handed to the run. The flight's clock is its frame clock: frame i is captured at
  t = i / fps of flight time (paced at the frame rate in wall time, or as fast as the run
  takes frames), and at each capture the autopilot reports where the vehicle is at that
  instant - the track's position of that frame - and the frame reaches the component
  ``CAMERA_LATENCY_S`` later, as a camera's does. So each event's geotag is the track position
  of its frame; only a receiver thread starved for longer than that (a heavily loaded machine)
  tags a frame with the fix before, one frame's travel away. (A real autopilot's fixes are not
  aligned to the camera's frames: there the geotag is up to one fix interval old, which
  INT_GEO_AGE bounds.) The vehicle waits on its home position until the component is heard (a
  pre-arm check), then flies.

Nothing in ``runtime/`` knows about any of this: it hears an autopilot and gets frames.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from vismem.core.errors import VismemError
from vismem.core.sources import Frame, FrameSource, VideoFileSource
from vismem.runtime.mavlink.transport import mavlink, mavutil
from vismem.tools.flight import FlightTrack

log = logging.getLogger(__name__)

__all__ = ["AutopilotStandIn", "SurveyCamera", "GCS_PORT"]

#: QGroundControl's (and MAVProxy's) default UDP port: where the stand-in relays everything.
GCS_PORT = 14550
AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1
COPTER_AUTO_MODE = 3  # ArduCopter's custom_mode for AUTO: flying a mission
#: From a frame's exposure to the frame reaching the computer (a USB or CSI camera: tens of ms).
#: The position of the exposure reaches the component's receiver thread meanwhile.
CAMERA_LATENCY_S = 0.02


def _close_link(conn: Any) -> None:
    """Close a link; its socket shut down first, which (unlike close alone) wakes a thread blocked in
    a receive on it."""
    sock = getattr(conn, "port", None)
    if isinstance(sock, socket.socket):
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass  # an unconnected UDP socket says ENOTCONN, and is shut down all the same
    conn.close()


class AutopilotStandIn:
    """A loopback autopilot flying ``track``: links to the companion (vismem) and a ground station.

    ``companion_url`` is what the component passes as ``--mavlink`` (the stand-in listens on a
    free loopback port); ``gcs_url`` is where it relays to (None: no ground station link).
    :meth:`capture` is called by the camera at each frame. ``stats`` counts what was sent,
    routed and answered. ``start()`` starts the thread, ``close()`` ends it.
    """

    def __init__(
        self,
        track: FlightTrack,
        gcs_url: str | None = f"udpout:127.0.0.1:{GCS_PORT}",
        position_hz: float = 10.0,
        sysid: int = 1,
    ) -> None:
        if not (math.isfinite(position_hz) and position_hz > 0):
            raise VismemError(f"position_hz must be a positive number, got {position_hz}")
        self.track = track
        self.sysid = sysid
        self.position_period_s = 1.0 / position_hz
        self.stats: Counter[str] = Counter()
        self._companion = self._connect("udpin:127.0.0.1:0")
        port = self._companion.port.getsockname()[1]
        self.companion_url = f"udpout:127.0.0.1:{port}"
        self.gcs_url = gcs_url
        try:
            self._gcs = self._connect(gcs_url) if gcs_url else None
        except BaseException:
            self._companion.close()  # no half-opened stand-in keeps its companion port
            raise
        self._lock = threading.Lock()  # one sender at a time: the camera's capture and this thread
        self._frame = 0  # the frame the vehicle is at
        self._next_fix_t: float | None = None  # flight time of the next fix due at a capture
        self._last_sent: float | None = None  # wall clock (monotonic) of the last position sent
        self._companion_heard = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._boot = time.monotonic()

    def _connect(self, url: str) -> Any:
        try:
            conn = mavutil.mavlink_connection(
                url, source_system=self.sysid, source_component=AUTOPILOT_COMPONENT
            )
        except (OSError, ValueError) as error:
            raise VismemError(f"autopilot stand-in: cannot open {url} ({error})") from None
        conn.mav.robust_parsing = True
        return conn

    @property
    def links(self) -> list[Any]:
        return [conn for conn in (self._companion, self._gcs) if conn is not None]

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> AutopilotStandIn:
        self._thread = threading.Thread(target=self._run, name="autopilot-standin", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 2.0) -> bool:
        """Stop the thread and close the links; whether the thread stopped (a warning if not).

        The thread sees the stop between two polls (20 ms); one still running after ``timeout``
        (stuck in a send or a receive) is unblocked by closing its sockets, then given
        ``timeout`` again: a closed link ends its loop, never with a traceback.
        """
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        for conn in self.links:
            _close_link(conn)
        if thread is None or not thread.is_alive():
            return True
        thread.join(timeout)
        if thread.is_alive():
            log.warning(
                "autopilot stand-in: its thread did not stop within %.1f s of closing its links", 2 * timeout
            )
            return False
        return True

    def __enter__(self) -> AutopilotStandIn:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_for_companion(self, timeout: float) -> bool:
        """Whether the component was heard (and answered with a HEARTBEAT) within ``timeout`` s."""
        return self._companion_heard.wait(timeout)

    # ------------------------------------------------------------------ the camera's clock

    def capture(self, frame: int) -> None:
        """The camera captures ``frame``: the vehicle is at its track position, and reports it if a
        fix is due (at most every ``position_period_s`` of flight time). Returns once it is sent."""
        frame = min(max(int(frame), 0), len(self.track) - 1)
        t = float(self.track.t_s[frame])
        with self._lock:
            due = self._next_fix_t
            if due is None or t >= due - 1e-9 or t < due - 2 * self.position_period_s:  # (a replay went back)
                self._next_fix_t = t + self.position_period_s
                self._send_position(frame)
            self._frame = frame

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        try:
            self._loop()
        except (OSError, ValueError):
            if not self._stop.is_set():
                raise  # a link failing while flying is a real error; once closing, the expected end

    def _loop(self) -> None:
        next_heartbeat = next_time = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                next_heartbeat = now + 1.0
                self._send_all(self._heartbeat(), "heartbeats")
            if now >= next_time:
                next_time = now + 1.0
                self._send_all(self._system_time(), "system_times")
            with self._lock:  # between captures (before, after, a slow frame): where it is now
                if self._last_sent is None or now - self._last_sent >= self.position_period_s:
                    self._send_position(self._frame)
            for conn in self.links:
                self._serve(conn)
            fds = [conn.fd for conn in self.links if conn.fd is not None]
            wait = max(0.0, min(0.02, next_heartbeat - time.monotonic()))
            try:
                select.select(fds, [], [], wait)
            except (OSError, ValueError):
                time.sleep(wait)

    def _serve(self, link: Any) -> None:
        """What waits on a link: commands for the autopilot answered, everything else routed on."""
        while True:
            try:
                message = link.recv_msg()
            except OSError:
                return
            if message is None:
                return
            if message.get_type() == "BAD_DATA":
                continue
            if link is self._companion and not self._companion_heard.is_set():
                self._send(link, self._heartbeat(), "heartbeats")  # so it learns its autopilot at once
                self._companion_heard.set()
            target = (getattr(message, "target_system", 0), getattr(message, "target_component", 0))
            if message.get_type() == "COMMAND_LONG" and target[0] == self.sysid and target[1] in (0, 1):
                self._answer(link, message)
            if target[0] == self.sysid and target[1] == AUTOPILOT_COMPONENT:
                continue  # for the autopilot itself: not routed
            for other in self.links:
                if other is not link:
                    with self._lock:
                        other.write(bytes(message.get_msgbuf()))
                    self.stats["routed_to_gcs" if other is self._gcs else "routed_to_companion"] += 1

    def _answer(self, link: Any, command: Any) -> None:
        """COMMAND_ACK: stream requests accepted (it streams at its own rate), anything else unsupported."""
        accepted = command.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        self.stats["stream_requests" if accepted else "unsupported_commands"] += 1
        ack = mavlink.MAVLink_command_ack_message(
            command.command,
            mavlink.MAV_RESULT_ACCEPTED if accepted else mavlink.MAV_RESULT_UNSUPPORTED,
            0,
            0,
            command.get_srcSystem(),
            command.get_srcComponent(),
        )
        self._send(link, ack, "acks")

    # ------------------------------------------------------------------ messages

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1e3) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self._companion_heard.is_set() else 0
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed,
            COPTER_AUTO_MODE,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )

    def _system_time(self) -> Any:
        return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), self._boot_ms())

    def _send_position(self, frame: int) -> None:
        """GLOBAL_POSITION_INT (and ATTITUDE, for the ground station's heading) of ``frame`` on
        every link; the caller holds the lock."""
        track = self.track
        north, east, down = track.velocity_m_s(frame)
        heading = float(track.heading_deg[frame])
        position = mavlink.MAVLink_global_position_int_message(
            self._boot_ms(),
            round(float(track.lat_deg[frame]) * 1e7),
            round(float(track.lon_deg[frame]) * 1e7),
            round(float(track.alt_m[frame]) * 1e3),
            round(float(track.relative_alt_m[frame]) * 1e3),
            _cm_s(north),
            _cm_s(east),
            _cm_s(down),
            round(heading * 100) % 36000,
        )
        attitude = mavlink.MAVLink_attitude_message(
            self._boot_ms(), 0.0, 0.0, math.radians(heading if heading <= 180 else heading - 360), 0, 0, 0
        )
        for conn in self.links:
            self._write(conn, position, "positions" if conn is self._companion else None)
            self._write(conn, attitude, None)
        self._last_sent = time.monotonic()

    def _send_all(self, message: Any, counter: str) -> None:
        with self._lock:
            for conn in self.links:
                self._write(conn, message, counter if conn is self._companion else None)

    def _send(self, conn: Any, message: Any, counter: str) -> None:
        with self._lock:
            self._write(conn, message, counter)

    def _write(self, conn: Any, message: Any, counter: str | None) -> None:
        """Pack with the link's own encoder (its sequence numbers) and write; the caller holds the lock."""
        try:
            conn.write(message.pack(conn.mav))
            conn.mav.seq = (conn.mav.seq + 1) % 256
        except OSError:
            self.stats["send_errors"] += 1
            return
        if counter and (conn is not self._companion or self._companion_heard.is_set()):
            self.stats[counter] += 1  # (to the companion only once it is there to hear it)

    def summary(self) -> str:
        s = self.stats
        gcs = f", relayed to {self.gcs_url}: {s['routed_to_gcs']}" if self._gcs is not None else ""
        return (
            f"autopilot stand-in (system {self.sysid}, ArduPilot quadcopter) on {self.companion_url}: "
            f"sent {s['positions']} positions, {s['heartbeats']} heartbeats, {s['system_times']} system "
            f"times; routed from the ground station {s['routed_to_companion']}{gcs}"
        )


def _cm_s(metres_per_second: float) -> int:
    """m/s as GLOBAL_POSITION_INT's int16 cm/s."""
    return int(max(-32767, min(32767, round(metres_per_second * 100))))


class SurveyCamera(FrameSource):
    """The camera under the stand-in's vehicle: the frames of ``video`` (the constructed sequence),
    each captured at its video time on the flight's clock (module docstring).

    ``paced``: frames come at the video's frame rate in wall time, as a camera delivers them;
    otherwise as fast as the run takes them (tests). The first frame waits (up to
    ``ready_timeout_s``) until the autopilot has heard the component; without it the vehicle
    still flies, untagged until the component hears it.
    """

    kind = "video"
    live = False

    def __init__(
        self, video: Path, autopilot: AutopilotStandIn, paced: bool = True, ready_timeout_s: float = 10.0
    ) -> None:
        super().__init__(str(video))
        self._video = VideoFileSource(Path(video))
        self._autopilot = autopilot
        self._paced = paced
        self._ready_timeout_s = ready_timeout_s
        self._clock_start: float | None = None  # perf_counter at flight time 0

    @property
    def fps(self) -> float | None:
        return self._video.fps

    def read(self, timeout: float | None = None) -> Frame | None:
        if self._closed:
            return None
        frame = self._video.read()
        if frame is None:
            return None
        if self._clock_start is None:
            self._autopilot.wait_for_companion(self._ready_timeout_s)
            self._clock_start = time.perf_counter() - frame.t
        if self._paced:
            delay = self._clock_start + frame.t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        self._autopilot.capture(frame.index)  # the exposure: the autopilot reports where it is
        time.sleep(CAMERA_LATENCY_S)  # then the frame's readout and transfer to the computer
        return frame

    def close(self) -> None:
        super().close()
        self._video.close()
