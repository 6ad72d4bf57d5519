"""MAVLink for the online loop (docs/design.md section 6): tag interesting frames to the autopilot and
the ground station, geotagged, tunable live, optionally signed.

One :class:`MavlinkLink` is one MAVLink 2 component on one pymavlink link (``udpout:``,
``udpin:``, ``udp:``, ``udpbcast:``, ``tcp:``, ``tcpin:`` URLs, or a serial device as
``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``):

- **Identity.** Component 191 (MAV_COMP_ID_ONBOARD_COMPUTER) of the autopilot's system: the
  system id is ``--mavlink-sysid`` if given, else learned from the first autopilot HEARTBEAT
  (component 1, a real autopilot type); until then 1, the ArduPilot/PX4 default, so that a
  peer listening on UDP hears us at all. HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE.
- **Threads.** The loop thread only *enqueues* (``on_frame``): building a few message objects,
  microseconds. A sender thread packs, signs and writes them from a bounded queue (drop-oldest,
  counted in ``stats["dropped"]``) and sends the heartbeat; a receiver thread opens the link
  (retrying with a delay: a TCP peer or serial device that is not there yet never blocks the
  loop), parses, answers, and re-requests the position streams. Anything that must change the
  loop (a parameter, a command) is posted to the loop and executed there between frames.
- **Geotags and time.** GLOBAL_POSITION_INT (5 Hz) and SYSTEM_TIME (1 Hz) are requested from
  the autopilot with MAV_CMD_SET_MESSAGE_INTERVAL when it is first heard, again when its
  heartbeat returns after a gap (``heartbeat_gap_s``), and every 5 s while its heartbeat comes
  but no position does. A frame is geotagged with the latest position only if that position is
  at most INT_GEO_AGE seconds old; otherwise the tag says "not geotagged" (lat/lon/alt 0) and
  the STATUSTEXT says why. ``time_utc`` is the autopilot's SYSTEM_TIME carried forward on the
  monotonic clock (0 until one arrived); ``time_boot_ms`` is this component's uptime.
- **Per interesting frame:** CAMERA_IMAGE_CAPTURED (image_index from 0 in each run,
  capture_result 1, file_url ``file://`` of the saved JPEG, q unknown = NaN), STATUSTEXT at
  INFO (texts over 50 characters go in MAVLink 2 chunks: one ``id``, ``chunk_seq`` 0, 1, ...,
  the last chunk shorter than 50 or an empty terminator) and NAMED_VALUE_INT ``INT_FRAME`` =
  the frame index; each is also written to the events log (``notes["mavlink"]``).
  NAMED_VALUE_FLOAT ``INT_SCORE`` = the frame's raw score, at most INT_STREAM_HZ per second
  (noted in the per-frame log of the frames it was sent for).
- **From the ground** (messages addressed to this system and component 191; PARAM_REQUEST_*
  also to component 0): the PARAM protocol over :class:`~vismem.runtime.mavlink_params.
  LiveParameters` (all REAL32; an out-of-range PARAM_SET is refused and the current value is
  re-sent); COMMAND_LONG / COMMAND_INT answered with COMMAND_ACK: MAV_CMD_USER_1 resets the
  memory, MAV_CMD_USER_2 marks the current scene uninteresting (writes the last ``param1``
  frames, 0 = all kept, into the memory), MAV_CMD_REQUEST_MESSAGE for CAMERA_IMAGE_CAPTURED
  (``param2`` = image index, -1 = the latest) re-sends that capture, anything else is
  MAV_RESULT_UNSUPPORTED.
- **Signing.** With a key (sha256 of a passphrase, as MAVProxy's ``signing key`` derives it)
  every message sent is signed, and input that is unsigned or badly signed is rejected except
  HEARTBEAT and RADIO_STATUS; without one, everything is accepted. Malformed packets, rejected
  packets and packets addressed to us that we do not understand are counted, never fatal.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
import threading
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 (signing, chunked STATUSTEXT)

from pymavlink import mavutil  # noqa: E402

from vismem.core.errors import VismemError  # noqa: E402
from vismem.runtime.mavlink_params import LiveParameters  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before, in MAVLink 1 mode
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

__all__ = ["MavlinkLink", "MavlinkOptions", "parse_url", "load_key", "passphrase_key", "statustext_chunks",
           "COMPONENT_ID", "CMD_RESET_MEMORY", "CMD_MARK_UNINTERESTING"]

_LOG = logging.getLogger("vismem.mavlink")

COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
DEFAULT_SYSID = 1
CMD_RESET_MEMORY = mavlink.MAV_CMD_USER_1  # 31010
CMD_MARK_UNINTERESTING = mavlink.MAV_CMD_USER_2  # 31011
STATUSTEXT_LENGTH = 50
NAMED_VALUE_LENGTH = 10
FILE_URL_LENGTH = 205
HEARTBEAT_PERIOD_S = 1.0
STREAM_RETRY_S = 5.0
KEPT_IMAGES = 1000  # captures kept for MAV_CMD_REQUEST_MESSAGE re-sends
_ALWAYS_ACCEPTED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
_NOT_AUTOPILOTS = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
                             mavlink.MAV_TYPE_ADSB, mavlink.MAV_TYPE_CAMERA})
_SIGNING_EPOCH = 1420070400  # 2015-01-01, the MAVLink 2 signing timestamp's origin (10 us units)
_NETWORK = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")
_UNKNOWN = getattr(mavlink, "MAVLink_unknown", ())  # a message id this dialect does not know
_RESULT_NAMES = {value: name for name, value in vars(mavlink).items()
                 if name.startswith("MAV_RESULT_") and isinstance(value, int) and name != "MAV_RESULT_ENUM_END"}


# ----------------------------------------------------------------------------------------------
# configuration


def parse_url(url: str) -> tuple[str, int | None]:
    """Check a link URL without opening it; returns (pymavlink device, serial baud or None)."""
    text = str(url).strip()
    if text.startswith(_NETWORK):
        address = text.split(":", 1)[1]
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise VismemError(f"--mavlink {url}: expected {text.split(':', 1)[0]}:HOST:PORT, e.g. udpout:127.0.0.1:14550")
        return text, None
    if re.match(r"^[a-z]+://", text) or (":" in text and not text.startswith(("/", "COM"))):
        raise VismemError(f"--mavlink {url}: not a pymavlink link; use udpout:HOST:PORT, udpin:HOST:PORT, "
                          "tcp:HOST:PORT or a serial device (/dev/ttyACM0 or /dev/ttyACM0,BAUD)")
    device, baud = text, 57600
    if "," in text:
        device, _, rate = text.rpartition(",")
        if not rate.isdigit() or int(rate) <= 0:
            raise VismemError(f"--mavlink {url}: the serial baud rate after ',' must be a positive integer")
        baud = int(rate)
    if not device:
        raise VismemError(f"--mavlink {url}: no serial device named")
    return device, baud


def passphrase_key(passphrase: str) -> bytes:
    """The 32-byte MAVLink 2 signing key of a passphrase: sha256, as MAVProxy's ``signing key``."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(spec: str) -> bytes:
    """``--mavlink-key``: the path of a file holding the passphrase, or the passphrase itself."""
    text = str(spec)
    path = Path(text).expanduser()
    if path.is_file():
        try:
            passphrase = path.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as error:
            raise VismemError(f"--mavlink-key {text}: cannot read the key file ({error})") from None
        if not passphrase:
            raise VismemError(f"--mavlink-key {text}: the key file is empty")
        return passphrase_key(passphrase)
    if not text.strip():
        raise VismemError("--mavlink-key: empty passphrase")
    return passphrase_key(text)


@dataclass
class MavlinkOptions:
    """How the link runs (the tunable rates live in LiveParameters)."""

    url: str
    sysid: int | None = None  # None: learn the autopilot's from its HEARTBEAT
    key: bytes | None = None  # None: no signing, accept everything
    heartbeat_gap_s: float = 3.0  # autopilot heartbeat silence after which it counts as lost
    position_interval_s: float = 0.2  # GLOBAL_POSITION_INT requested at 5 Hz
    time_interval_s: float = 1.0  # SYSTEM_TIME requested at 1 Hz
    queue_size: int = 256
    reconnect_s: float = 2.0  # wait between attempts to open the link
    flush_s: float = 1.0  # at close, how long the sender may keep emptying its queue

    def __post_init__(self) -> None:
        parse_url(self.url)
        if self.sysid is not None and not 1 <= int(self.sysid) <= 255:
            raise VismemError(f"--mavlink-sysid must be 1..255, got {self.sysid}")
        if self.key is not None and len(self.key) != 32:
            raise VismemError("a MAVLink 2 signing key is 32 bytes")
        if self.queue_size < 1:
            raise VismemError("the MAVLink queue needs room for at least one message")


def statustext_chunks(text: str, severity: int = mavlink.MAV_SEVERITY_INFO, chunk_id: int = 1) -> list:
    """STATUSTEXT messages for ``text``: one (id 0) if it fits 50 characters, else MAVLink 2 chunks
    sharing ``chunk_id`` with ``chunk_seq`` 0, 1, ...; a text filling its last chunk exactly is
    followed by an empty chunk, since a chunk without a NUL is read as "more follows"."""
    data = text.encode("ascii", errors="replace")
    if len(data) <= STATUSTEXT_LENGTH:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    pieces = [data[i:i + STATUSTEXT_LENGTH] for i in range(0, len(data), STATUSTEXT_LENGTH)]
    if len(pieces[-1]) == STATUSTEXT_LENGTH:
        pieces.append(b"")
    return [mavlink.MAVLink_statustext_message(severity, piece, chunk_id, seq) for seq, piece in enumerate(pieces)]


def describe(message: Any) -> dict[str, Any]:
    """A message as a JSON-ready dict: {"msg": TYPE, field: value, ...} (NaN becomes null in the logs)."""
    record: dict[str, Any] = {"msg": message.get_type()}
    for name in message.get_fieldnames():
        value = getattr(message, name)
        if isinstance(value, (bytes, bytearray)):
            value = bytes(value).split(b"\x00", 1)[0].decode("ascii", errors="replace")
        elif isinstance(value, (list, tuple)):
            value = [float(v) if isinstance(v, float) else v for v in value]
        record[name] = value
    return record


class _DropOldestQueue:
    """A bounded FIFO for the sender thread: ``put`` never blocks; when full the oldest goes."""

    def __init__(self, size: int) -> None:
        self._items: deque = deque()
        self._size = size
        self._cond = threading.Condition()
        self.dropped = 0
        self.dropped_types: Counter[str] = Counter()

    def put(self, item: Any) -> None:
        with self._cond:
            if len(self._items) >= self._size:
                old = self._items.popleft()
                self.dropped += 1
                self.dropped_types[old.get_type()] += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float) -> Any | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def __len__(self) -> int:
        return len(self._items)


class _LinkClosed(ConnectionError):
    """The peer closed a stream link (TCP EOF or reset)."""


def _raise_closed(*_args: Any) -> None:
    raise _LinkClosed("the peer closed the connection")


# ----------------------------------------------------------------------------------------------


class MavlinkLink:
    """The MAVLink component beside an :class:`~vismem.runtime.loop.OnlineLoop` (a frame listener).

    ``loop`` needs ``post``, ``log_event``, ``reset_memory``, ``mark_uninteresting`` and
    ``listeners``; ``params`` is the loop's :class:`LiveParameters`. ``start()`` adds the link to
    the loop's listeners and starts its two threads; ``close()`` stops them (bounded).
    """

    def __init__(self, loop: Any, params: LiveParameters, options: MavlinkOptions,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.loop = loop
        self.params = params
        self.options = options
        self.clock = clock
        self.device, self.baud = parse_url(options.url)
        self.sysid = int(options.sysid) if options.sysid is not None else DEFAULT_SYSID
        self.sysid_source = "given" if options.sysid is not None else "default"
        self.stats: Counter[str] = Counter()
        self._boot = clock()
        self._queue = _DropOldestQueue(options.queue_size)
        self._encoder = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPONENT_ID)
        if options.key is not None:
            self._encoder.signing.secret_key = options.key
            self._encoder.signing.sign_outgoing = True
            self._encoder.signing.link_id = 0
            self._encoder.signing.timestamp = _signing_now()
        self._conn: Any = None
        self._connected = threading.Event()
        self._stop = threading.Event()
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._open_error: str | None = None
        # autopilot and its streams (written by the receiver thread, read anywhere)
        self.autopilot_sysid: int | None = None
        self._autopilot_seen: float | None = None
        self._autopilot_lost = False
        self._last_stream_request: float | None = None
        self._position: tuple[int, int, int, int, float] | None = None  # lat, lon, alt, rel alt, clock
        self._system_time: tuple[int, float] | None = None  # time_unix_usec, clock
        # what was sent (loop thread)
        self._image_index = 0
        self._images: OrderedDict[int, tuple[Any, dict[str, Any]]] = OrderedDict()
        self._images_lock = threading.Lock()
        self._statustext_id = 0
        self._last_score: float = -math.inf
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "GLOBAL_POSITION_INT": self._on_position,
            "SYSTEM_TIME": self._on_system_time,
            "COMMAND_ACK": self._on_command_ack,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
        }

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> "MavlinkLink":
        if self not in self.loop.listeners:
            self.loop.listeners.append(self)
        for name, target in (("mavlink-receive", self._receive_loop), ("mavlink-send", self._send_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def close(self, timeout: float = 3.0) -> None:
        """Stop: the sender empties its queue for up to ``flush_s``, then both threads end (bounded)."""
        if self in self.loop.listeners:
            self.loop.listeners.remove(self)
        self._closing.set()
        deadline = time.monotonic() + max(0.0, timeout)
        sender = next((t for t in self._threads if t.name == "mavlink-send"), None)
        if sender is not None:
            sender.join(max(0.0, min(self.options.flush_s, deadline - time.monotonic())) + 0.2)
        self._stop.set()
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass

    def __enter__(self) -> "MavlinkLink":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._conn is not None

    @property
    def queued(self) -> int:
        return len(self._queue)

    def summary(self) -> str:
        """One line for the end of a run."""
        s = self.stats
        autopilot = (f"autopilot {self.autopilot_sysid} ({'lost' if self._autopilot_lost else 'heard'}, "
                     f"{s['autopilot_lost']} heartbeat gaps, streams requested {s['stream_requests']}x)"
                     if self.autopilot_sysid is not None else "no autopilot heard")
        dropped = self._queue.dropped
        return (f"mavlink   {self.options.url} as {self.sysid}:{COMPONENT_ID} ({self.sysid_source} system id"
                f"{', signed' if self.options.key else ''}): sent {s['sent']}, dropped {dropped} (queue full), "
                f"received {s['received']}, rejected {s['rejected']} (signing), malformed {s['malformed']}, "
                f"unexpected {s['unexpected']}; {autopilot}")

    COUNTERS = ("sent", "dropped", "send_errors", "received", "rejected", "malformed", "unexpected", "errors",
                "open_failures", "link_errors", "autopilot_lost", "stream_requests", "stream_acks", "param_sets",
                "param_refused", "commands", "unsupported_commands", "resends")

    def counters(self) -> dict[str, int]:
        """All counters (those of ``COUNTERS`` always present), the queue's drops included: a snapshot."""
        return {**dict.fromkeys(self.COUNTERS, 0), **self.stats, "dropped": self._queue.dropped}

    # ------------------------------------------------------------------ loop thread

    def on_frame(self, result: Any) -> None:
        """Enqueue what this frame sends (loop thread; never blocks, never raises into the loop)."""
        now = self.clock()
        sent: list[dict[str, Any]] = []
        hz = self.params.stream_hz
        if hz > 0 and now - self._last_score >= 1.0 / hz:
            self._last_score = now
            message = mavlink.MAVLink_named_value_float_message(self._boot_ms(now), b"INT_SCORE", float(result.score))
            sent.append(describe(message))
            self._enqueue(message)
        position = self._position
        age = None if position is None else now - position[4]
        geotagged = age is not None and age <= self.params.geotag_max_age_s
        result.notes["geotagged"] = geotagged
        if geotagged:
            result.notes["position"] = list(position[:4])  # type: ignore[index]  lat, lon degE7; alt, relative alt mm
        if result.event:
            sent.extend(self._event_messages(result, now, position, age, geotagged))
        if sent:
            result.notes["mavlink"] = sent

    def _event_messages(self, result: Any, now: float, position: Any, age: float | None, geotagged: bool) -> list[dict[str, Any]]:
        index = self._image_index
        self._image_index += 1
        lat, lon, alt, relative_alt = position[:4] if geotagged else (0, 0, 0, 0)
        boot_ms = self._boot_ms(now)
        url = _file_url(result.image_path)
        capture = mavlink.MAVLink_camera_image_captured_message(
            boot_ms, self._utc_us(now), 0, lat, lon, alt, relative_alt, [math.nan] * 4, index, 1, url.encode("ascii"))
        frame_index = int(result.frame.index)
        if geotagged:
            where = f"at {lat / 1e7:.7f},{lon / 1e7:.7f} {relative_alt / 1e3:.1f}m"
        elif position is None:
            where = "not geotagged (no position)"
        else:
            where = f"not geotagged (position {age:.1f}s old)"
        text = f"vismem: interesting frame {frame_index} (score {result.score:.2f}) image {index} {where}"
        self._statustext_id = self._statustext_id % 65535 + 1
        messages = [capture, *statustext_chunks(text, chunk_id=self._statustext_id),
                    mavlink.MAVLink_named_value_int_message(boot_ms, b"INT_FRAME", frame_index)]
        records = [describe(message) for message in messages]  # before the sender thread has them
        for message in messages:
            self._enqueue(message)
        records[0]["geotagged"] = geotagged
        records[0]["position_age_s"] = None if age is None else round(age, 3)
        records[1]["full_text"] = text
        with self._images_lock:
            self._images[index] = (capture, records[0])
            while len(self._images) > KEPT_IMAGES:
                self._images.popitem(last=False)
        result.notes["image_index"] = index
        return records

    def _boot_ms(self, now: float) -> int:
        return int((now - self._boot) * 1e3) & 0xFFFFFFFF

    def _utc_us(self, now: float) -> int:
        reference = self._system_time
        if reference is None:
            return 0
        return int(reference[0] + (now - reference[1]) * 1e6)

    def _enqueue(self, message: Any) -> None:
        self._queue.put(message)

    # ------------------------------------------------------------------ sender thread

    def _send_loop(self) -> None:
        next_heartbeat = self.clock()
        flush_deadline: float | None = None
        while not self._stop.is_set():
            now = self.clock()
            if self._closing.is_set():
                if flush_deadline is None:
                    flush_deadline = now + self.options.flush_s
                if not len(self._queue) or now >= flush_deadline or self._conn is None:
                    return
            conn = self._conn
            if conn is None:
                self._connected.wait(0.1)
                continue
            if now >= next_heartbeat:
                self._write(conn, self._heartbeat())
                next_heartbeat = max(next_heartbeat + HEARTBEAT_PERIOD_S, now + 0.5 * HEARTBEAT_PERIOD_S)
            message = self._queue.get(timeout=max(0.0, min(0.1, next_heartbeat - now)))
            if message is not None:
                self._write(conn, message)

    def _heartbeat(self) -> Any:
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                 0, 0, mavlink.MAV_STATE_ACTIVE, 3)

    def _write(self, conn: Any, message: Any) -> None:
        """Pack (and sign) on the sender thread only: the encoder's sequence and signing state are its own."""
        encoder = self._encoder
        encoder.srcSystem = self.sysid
        if encoder.signing.sign_outgoing:
            # an idle link must not fall behind real time, or a peer that restarts rejects us as stale
            encoder.signing.timestamp = max(encoder.signing.timestamp, _signing_now())
        try:
            buffer = message.pack(encoder)
            encoder.seq = (encoder.seq + 1) % 256
            conn.write(buffer)
        except Exception as error:  # a dead serial port, a closed socket: count, keep going
            self.stats["send_errors"] += 1
            _LOG.debug("MAVLink send of %s failed: %s", message.get_type(), error)
            return
        self.stats["sent"] += 1
        self.stats[f"sent_{message.get_type()}"] += 1

    # ------------------------------------------------------------------ receiver thread

    def _open(self) -> Any:
        kwargs: dict[str, Any] = {"source_system": self.sysid, "source_component": COMPONENT_ID}
        if self.baud is not None:
            kwargs.update(baud=self.baud, autoreconnect=True)
        else:
            kwargs.update(autoreconnect=False, retries=1)  # one attempt: this thread retries on its own clock
        conn = mavutil.mavlink_connection(self.device, **kwargs)
        if isinstance(conn, mavutil.mavtcp):
            conn.handle_eof = conn.handle_disconnect = _raise_closed  # we reconnect ourselves, no prints
        conn.mav.robust_parsing = True
        if self.options.key is not None:
            conn.mav.signing.secret_key = self.options.key
            conn.mav.signing.sign_outgoing = False  # this parser never sends: the sender thread does
            conn.mav.signing.allow_unsigned_callback = _allow_unsigned
            conn.mav.signing.timestamp = _signing_now()  # streams more than a minute stale are replays
        return conn

    def _receive_loop(self) -> None:
        next_open = 0.0
        while not self._stop.is_set():
            now = self.clock()
            if self._conn is None:
                if now < next_open:
                    self._stop.wait(min(0.2, next_open - now))
                    continue
                try:
                    self._conn = self._open()
                except Exception as error:
                    message = f"{type(error).__name__}: {error}"
                    if message != self._open_error:
                        _LOG.warning("MAVLink link %s cannot be opened (%s); retrying every %.0f s",
                                     self.options.url, message, self.options.reconnect_s)
                        self._open_error = message
                    self.stats["open_failures"] += 1
                    next_open = now + self.options.reconnect_s
                    continue
                if self._open_error is not None:
                    _LOG.warning("MAVLink link %s is open", self.options.url)
                self._open_error = None
                self._connected.set()
                continue
            conn = self._conn
            try:
                message = conn.recv_msg()
            except Exception as error:
                self.stats["link_errors"] += 1
                if isinstance(conn, mavutil.mavtcp) or self.baud is not None:
                    _LOG.warning("MAVLink link %s lost (%s); reopening", self.options.url, error)
                    self._connected.clear()
                    self._conn = None
                    try:
                        conn.close()
                    except Exception:
                        pass
                    next_open = self.clock() + self.options.reconnect_s
                else:
                    self._stop.wait(0.05)
                continue
            if message is None:
                self._periodic(self.clock())
                try:
                    conn.select(0.05)
                except Exception:
                    self._stop.wait(0.05)
                continue
            try:
                self._handle(message)
            except Exception:  # a bug in a handler must not end the link
                self.stats["errors"] += 1
                _LOG.exception("MAVLink message %s could not be handled", message.get_type())
            self._periodic(self.clock())

    def _handle(self, message: Any) -> None:
        kind = message.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(message, "reason", ""))
            self.stats["rejected" if "signature" in reason.lower() else "malformed"] += 1
            return
        if isinstance(message, _UNKNOWN):
            self.stats["unexpected"] += 1
            return
        source = (message.get_srcSystem(), message.get_srcComponent())
        if source == (self.sysid, COMPONENT_ID):
            return  # our own messages, echoed back by a router
        self.stats["received"] += 1
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(message)
        elif self._addressed(message, broadcast=False):
            self.stats["unexpected"] += 1

    def _addressed(self, message: Any, broadcast: bool) -> bool:
        """Whether a message's target is this component (or, if ``broadcast``, any component of ours)."""
        system = getattr(message, "target_system", None)
        component = getattr(message, "target_component", None)
        if system is None or component is None:
            return False
        if broadcast:
            return system in (0, self.sysid) and component in (0, COMPONENT_ID)
        return system == self.sysid and component == COMPONENT_ID

    def _periodic(self, now: float) -> None:
        seen = self._autopilot_seen
        if seen is None:
            return
        if not self._autopilot_lost and now - seen > self.options.heartbeat_gap_s:
            self._autopilot_lost = True
            self.stats["autopilot_lost"] += 1
            _LOG.warning("MAVLink: no heartbeat from autopilot %s for %.1f s", self.autopilot_sysid, now - seen)
            self._audit({"kind": "mavlink", "what": "autopilot heartbeat lost", "silent_s": round(now - seen, 2)})
            return
        if self._autopilot_lost or self._last_stream_request is None:
            return
        position = self._position
        waiting = position is None or position[4] < self._last_stream_request
        if waiting and now - self._last_stream_request >= STREAM_RETRY_S:
            self._request_streams(now, "no position since the last request")

    def _audit(self, record: dict[str, Any]) -> None:
        """An events-log record, written by the loop thread."""
        self.loop.post(lambda: self.loop.log_event(record))

    # ------------------------------------------------------------------ autopilot

    def _on_heartbeat(self, message: Any) -> None:
        system, component = message.get_srcSystem(), message.get_srcComponent()
        if (component != mavlink.MAV_COMP_ID_AUTOPILOT1 or message.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                or message.type in _NOT_AUTOPILOTS):
            return
        if self.options.sysid is not None and system != self.options.sysid:
            return
        if self.autopilot_sysid is None:
            self.autopilot_sysid = system
            if self.options.sysid is None:
                self.sysid, self.sysid_source = system, "learned"
            _LOG.info("MAVLink: autopilot %s heard; this component is %s:%s", system, self.sysid, COMPONENT_ID)
        elif system != self.autopilot_sysid:
            return
        now = self.clock()
        first = self._autopilot_seen is None
        returned = self._autopilot_lost
        self._autopilot_seen = now
        if first or returned:
            self._autopilot_lost = False
            if returned:
                _LOG.warning("MAVLink: autopilot %s heard again", system)
                self._audit({"kind": "mavlink", "what": "autopilot heartbeat back"})
            self._request_streams(now, "autopilot heard" if first else "autopilot heard again after a gap")

    def _request_streams(self, now: float, why: str) -> None:
        self._last_stream_request = now
        self.stats["stream_requests"] += 1
        target = self.autopilot_sysid or self.sysid
        sent = []
        for message_id, interval in ((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self.options.position_interval_s),
                                     (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, self.options.time_interval_s)):
            command = mavlink.MAVLink_command_long_message(
                target, mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                float(message_id), float(int(interval * 1e6)), 0, 0, 0, 0, 0)
            self._enqueue(command)
            sent.append(describe(command))
        self._audit({"kind": "mavlink", "what": f"streams requested ({why})", "mavlink": sent})

    def _on_position(self, message: Any) -> None:
        if self._from_autopilot(message):
            self._position = (int(message.lat), int(message.lon), int(message.alt), int(message.relative_alt), self.clock())

    def _on_system_time(self, message: Any) -> None:
        if self._from_autopilot(message) and message.time_unix_usec > 0:
            self._system_time = (int(message.time_unix_usec), self.clock())

    def _on_command_ack(self, message: Any) -> None:
        if self._addressed(message, broadcast=True) and message.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            accepted = message.result == mavlink.MAV_RESULT_ACCEPTED
            self.stats["stream_acks" if accepted else "stream_refusals"] += 1

    def _from_autopilot(self, message: Any) -> bool:
        return (self.autopilot_sysid is not None and message.get_srcSystem() == self.autopilot_sysid
                and message.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1)

    # ------------------------------------------------------------------ parameters

    def _param_value(self, name: str) -> Any:
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), self.params.get(name), mavlink.MAV_PARAM_TYPE_REAL32, len(self.params),
            self.params.index(name))

    def _on_param_request_list(self, message: Any) -> None:
        if not self._addressed(message, broadcast=True):
            return
        for name in self.params.names():
            self._enqueue(self._param_value(name))

    def _on_param_request_read(self, message: Any) -> None:
        if not self._addressed(message, broadcast=True):
            return
        names = self.params.names()
        if message.param_index >= 0:
            name = names[message.param_index] if message.param_index < len(names) else None
        else:
            name = message.param_id if message.param_id in self.params else None
        if name is None:
            if message.target_component == COMPONENT_ID:
                self.stats["unexpected"] += 1
            return
        self._enqueue(self._param_value(name))

    def _on_param_set(self, message: Any) -> None:
        if not self._addressed(message, broadcast=False):
            return
        name, value = message.param_id, float(message.param_value)
        source = [message.get_srcSystem(), message.get_srcComponent()]
        if name not in self.params:
            self.stats["unexpected"] += 1
            return
        problem = self.params.check(name, value)
        if problem:
            self._refuse(name, value, problem, source)
            return

        def apply() -> None:  # on the loop thread, between frames
            previous = self.params.get(name)
            try:
                now = self.params.set(name, value)
            except ValueError as error:
                self._refuse(name, value, str(error), source)
                return
            self.stats["param_sets"] += 1
            reply = self._param_value(name)
            self._enqueue(reply)
            self.loop.log_event({"kind": "param", "name": name, "value": now, "previous": previous,
                                 "source": source, "mavlink": [describe(reply)]})

        self.loop.post(apply)

    def _refuse(self, name: str, value: float, problem: str, source: list[int]) -> None:
        self.stats["param_refused"] += 1
        _LOG.warning("MAVLink PARAM_SET refused: %s", problem)
        reply = self._param_value(name)
        self._enqueue(reply)
        self._audit({"kind": "param", "name": name, "requested": value, "refused": problem,
                     "value": self.params.get(name), "source": source, "mavlink": [describe(reply)]})

    # ------------------------------------------------------------------ commands

    def _ack(self, message: Any, result: int) -> dict[str, Any]:
        ack = mavlink.MAVLink_command_ack_message(message.command, result, 0, 0, message.get_srcSystem(),
                                                  message.get_srcComponent())
        self._enqueue(ack)
        return describe(ack)

    def _on_command(self, message: Any) -> None:
        if not self._addressed(message, broadcast=False):
            return
        command = message.command
        source = [message.get_srcSystem(), message.get_srcComponent()]
        known = mavlink.enums.get("MAV_CMD", {}).get(command)
        record: dict[str, Any] = {"kind": "command", "command": command, "name": known.name if known else str(command),
                                  "source": source}
        if command == CMD_RESET_MEMORY:
            self._on_loop(message, lambda: self.loop.reset_memory(), {**record, "name": "reset memory"})
        elif command == CMD_MARK_UNINTERESTING:
            count = message.param1
            frames = int(count) if math.isfinite(count) and count >= 1 else None
            self._on_loop(message, lambda: self.loop.mark_uninteresting(frames),
                          {**record, "name": "mark the current scene uninteresting"})
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self._on_request_message(message, record)
        else:
            self.stats["unsupported_commands"] += 1
            ack = self._ack(message, mavlink.MAV_RESULT_UNSUPPORTED)
            self._audit({**record, "result": "MAV_RESULT_UNSUPPORTED", "mavlink": [ack]})

    def _on_loop(self, message: Any, action: Callable[[], Any], record: dict[str, Any]) -> None:
        """Run a command's action on the loop thread, then acknowledge it with the outcome."""

        def run() -> None:
            try:
                outcome = action()
            except Exception as error:
                _LOG.exception("MAVLink command %s failed", record["name"])
                result, extra = mavlink.MAV_RESULT_FAILED, {"error": str(error)}
            else:
                result, extra = mavlink.MAV_RESULT_ACCEPTED, ({"frames_written": outcome} if outcome is not None else {})
            self.stats["commands"] += 1
            ack = self._ack(message, result)
            self.loop.log_event({**record, **extra, "result": _RESULT_NAMES.get(result, result), "mavlink": [ack]})

        self.loop.post(run)

    def _on_request_message(self, message: Any, record: dict[str, Any]) -> None:
        wanted = message.param1
        record["name"] = "request message"
        if wanted == mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
            index = int(message.param2) if math.isfinite(message.param2) else -2
            with self._images_lock:
                if index == -1 and self._images:
                    index = next(reversed(self._images))
                kept = self._images.get(index)
            if kept is None:
                ack = self._ack(message, mavlink.MAV_RESULT_DENIED)
                self._audit({**record, "image_index": index, "result": "MAV_RESULT_DENIED", "mavlink": [ack]})
                return
            ack = self._ack(message, mavlink.MAV_RESULT_ACCEPTED)
            capture, described = kept
            self._enqueue(capture)
            self.stats["resends"] += 1
            self._audit({**record, "image_index": index, "result": "MAV_RESULT_ACCEPTED", "mavlink": [ack, described]})
        elif wanted == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            ack = self._ack(message, mavlink.MAV_RESULT_ACCEPTED)
            self._enqueue(self._heartbeat())
            self._audit({**record, "message_id": 0, "result": "MAV_RESULT_ACCEPTED", "mavlink": [ack]})
        else:
            self.stats["unsupported_commands"] += 1
            ack = self._ack(message, mavlink.MAV_RESULT_UNSUPPORTED)
            self._audit({**record, "message_id": wanted, "result": "MAV_RESULT_UNSUPPORTED", "mavlink": [ack]})


def _allow_unsigned(_mav: Any, message_id: int) -> bool:
    """With signing on, only HEARTBEAT and RADIO_STATUS may come unsigned (or badly signed)."""
    return message_id in _ALWAYS_ACCEPTED


def _signing_now() -> int:
    """The current time as a MAVLink 2 signing timestamp (10 us units since 2015-01-01)."""
    return int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * 1e5)


def _file_url(path: Any) -> str:
    """file:// URL of the saved JPEG ('' if none); a path too long for the field falls back to the name."""
    if not path:
        return ""
    url = Path(path).resolve().as_uri()
    if len(url.encode("ascii", errors="replace")) > FILE_URL_LENGTH:
        url = Path(path).name
    return url[:FILE_URL_LENGTH]
