"""The MAVLink link's transport: one pymavlink connection, opened and reopened by a receiver
thread, written by a sender thread from a bounded drop-oldest queue; signing set up on both.

The loop thread only ever calls :meth:`Transport.send` (a queue ``put``: microseconds, never
blocks). The sender thread packs, signs and writes, and sends the heartbeat; the receiver thread
opens the link (retrying every ``reconnect_s``: a TCP peer or a serial device that is not there
yet never blocks the loop), reads and hands each message to the protocol. Importing this module
selects MAVLink 2 before pymavlink is imported (signing, chunked STATUSTEXT); every other module
of the package gets pymavlink's ``mavlink`` from here.

Signing follows the MAVLink signing guide's timestamp rules: the timestamp this link signs with
starts at the larger of the clock and the one saved by the previous run (:class:`SigningTimestamp`,
``STATE.signing`` beside the state), follows a validly signed peer that is ahead, grows with
every message, and is saved every ``signing_save_s`` (at most a minute) and at close. A received
signature is checked before its timestamp is remembered, so a badly signed packet with a far
future timestamp cannot lock a peer's stream out (pymavlink's own check records it first).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import re
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 (signing, chunked STATUSTEXT)

from pymavlink import mavutil  # noqa: E402

from vismem.core.errors import VismemError  # noqa: E402
from vismem.core.files import write_atomic  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before, in MAVLink 1 mode
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

__all__ = [
    "mavlink",
    "COMPONENT_ID",
    "DEFAULT_SYSID",
    "MavlinkOptions",
    "parse_url",
    "passphrase_key",
    "load_key",
    "signing_timestamp_path",
    "SigningTimestamp",
    "DropOldestQueue",
    "Transport",
]

_LOG = logging.getLogger("vismem.mavlink")

COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
DEFAULT_SYSID = 1  # the ArduPilot/PX4 default, used until the autopilot is heard
HEARTBEAT_PERIOD_S = 1.0
_ALWAYS_ACCEPTED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
_SIGNING_EPOCH = 1420070400  # 2015-01-01, the MAVLink 2 signing timestamp's origin (10 us units)
_SIGNING_UNITS_PER_S = 100_000
_STALE_STREAM = 60 * _SIGNING_UNITS_PER_S  # a new stream more than a minute behind is a replay
_SIGNING_STAMP = struct.Struct("<IH")  # the 48-bit timestamp of a signature block
SIGNING_SAVE_S = 30.0  # the signing guide asks for at least once a minute
FIRST_OPEN_WAIT_S = 2.0  # start() waits at most this long for the receiver's first open attempt
_NETWORK = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


# ----------------------------------------------------------------------------------------------
# configuration


def parse_url(url: str) -> tuple[str, int | None]:
    """Check a link URL without opening it; returns (pymavlink device, serial baud or None)."""
    text = str(url).strip()
    if text.startswith(_NETWORK):
        address = text.split(":", 1)[1]
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            scheme = text.split(":", 1)[0]
            raise VismemError(f"--mavlink {url}: expected {scheme}:HOST:PORT, e.g. udpout:127.0.0.1:14550")
        return text, None
    if re.match(r"^[a-z]+://", text) or (":" in text and not text.startswith(("/", "COM"))):
        raise VismemError(
            f"--mavlink {url}: not a pymavlink link; use udpout:HOST:PORT, udpin:HOST:PORT, "
            "tcp:HOST:PORT or a serial device (/dev/ttyACM0 or /dev/ttyACM0,BAUD)"
        )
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
    """``--mavlink-key``: the path of a file holding the passphrase, or the passphrase itself.

    Anything that looks like a path (a path separator in it, or starting with ``~`` or ``.``)
    names a file, which must exist: a mistyped key file never silently becomes the passphrase.
    """
    text = str(spec)
    try:
        path = Path(text).expanduser()
    except RuntimeError:  # ~user of no such user
        path = Path(text)
    if path.is_file():
        try:
            passphrase = path.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as error:
            raise VismemError(f"--mavlink-key {text}: cannot read the key file ({error})") from None
        if not passphrase:
            raise VismemError(f"--mavlink-key {text}: the key file is empty")
        return passphrase_key(passphrase)
    if _looks_like_path(text):
        if path.exists():
            raise VismemError(f"--mavlink-key {text}: not a file (expected a file holding the passphrase)")
        raise VismemError(
            f"--mavlink-key {text}: no such key file (a passphrase may not contain a path separator "
            "or start with ~ or .)"
        )
    if not text.strip():
        raise VismemError("--mavlink-key: empty passphrase")
    return passphrase_key(text)


def _looks_like_path(text: str) -> bool:
    """A path separator in it, or a start with ``~`` or ``.``: meant as a file, not a passphrase."""
    return any(sep in text for sep in {"/", os.sep, os.altsep or "/"}) or text.startswith(("~", "."))


def signing_timestamp_path(state: str | os.PathLike) -> Path:
    """Where the signing timestamp of a run with ``--state STATE`` is kept: ``STATE.signing``."""
    state = Path(state)
    return state.with_name(state.name + ".signing")


@dataclass
class MavlinkOptions:
    """How the link runs (the tunable rates live in LiveParameters); checked before anything opens."""

    url: str
    sysid: int | None = None  # None: learn the autopilot's from its (signed, with a key) HEARTBEAT
    key: bytes | None = field(default=None, repr=False)  # None: no signing, accept everything
    heartbeat_gap_s: float = 3.0  # autopilot heartbeat silence after which it counts as lost
    position_interval_s: float = 0.2  # GLOBAL_POSITION_INT requested at 5 Hz
    time_interval_s: float = 1.0  # SYSTEM_TIME requested at 1 Hz
    queue_size: int = 256
    reconnect_s: float = 2.0  # wait between attempts to open the link
    flush_s: float = 1.0  # at close, how long the sender may keep emptying its queue
    signing_timestamp_path: Path | None = None  # None: the signing timestamp starts from the clock
    signing_save_s: float = SIGNING_SAVE_S

    def __post_init__(self) -> None:
        parse_url(self.url)
        if self.sysid is not None and not 1 <= int(self.sysid) <= 255:
            raise VismemError(f"--mavlink-sysid must be 1..255, got {self.sysid}")
        if self.key is not None and len(self.key) != 32:
            raise VismemError("a MAVLink 2 signing key is 32 bytes")
        if self.queue_size < 1:
            raise VismemError("the MAVLink queue needs room for at least one message")
        if not 0 < self.signing_save_s <= 60:
            raise VismemError("the signing timestamp must be saved at least once a minute")


# ----------------------------------------------------------------------------------------------
# signing


def _signing_now() -> int:
    """The current time as a MAVLink 2 signing timestamp (10 us units since 2015-01-01)."""
    return int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * _SIGNING_UNITS_PER_S)


class SigningTimestamp:
    """The signing timestamp a link persists between runs: a small JSON file,
    ``{"timestamp": N}``, N the least timestamp the next run may sign with (10 us units since
    2015-01-01). Written atomically; it never holds the key. A missing or damaged file reads as
    0 (the clock alone then decides), with a warning for a damaged one."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def load(self) -> int:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as error:
            _LOG.warning(
                "cannot read the MAVLink signing timestamp %s (%s); using the clock", self.path, error
            )
            return 0
        try:
            value = json.loads(text)["timestamp"]
        except (ValueError, TypeError, KeyError, IndexError):
            value = None
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**48:
            _LOG.warning("the MAVLink signing timestamp %s is damaged; using the clock", self.path)
            return 0
        return value

    def save(self, timestamp: int) -> None:
        """Raises VismemError (one line) when the file cannot be written."""
        text = json.dumps({"timestamp": int(timestamp)}) + "\n"
        write_atomic(self.path, text.encode("ascii"), what="MAVLink signing timestamp", fsync=True)


def _allow_unsigned(_mav: Any, message_id: int) -> bool:
    """With signing on, only HEARTBEAT and RADIO_STATUS may come unsigned (or badly signed)."""
    return message_id in _ALWAYS_ACCEPTED


def _encoder(sysid: int, key: bytes | None, timestamp: int) -> Any:
    """The sender thread's packer: every message it packs is signed when there is a key."""
    encoder = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
    if key is not None:
        encoder.signing.secret_key = key
        encoder.signing.sign_outgoing = True
        encoder.signing.link_id = 0
        encoder.signing.timestamp = timestamp
    return encoder


def _check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's signature check in the signing guide's order: the signature first, then the
    timestamp against its stream's (replays) or, for a new stream, against ours (a minute stale);
    only a valid packet's timestamp is remembered and may move ours forward."""
    signing = mav.signing
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    low, high = _SIGNING_STAMP.unpack(bytes(msgbuf[-12:-6]))
    timestamp = low + (high << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if (last is not None and timestamp <= last) or (
        last is None and timestamp + _STALE_STREAM < signing.timestamp
    ):
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def _verify_input(conn: Any, key: bytes) -> None:
    """Reject unsigned or badly signed input on the receiving parser (it never sends)."""
    conn.mav.signing.secret_key = key
    conn.mav.signing.sign_outgoing = False  # the sender thread signs, with its own encoder
    conn.mav.signing.allow_unsigned_callback = _allow_unsigned
    conn.mav.signing.timestamp = _signing_now()  # streams more than a minute stale are replays
    mav = conn.mav
    mav.check_signature = lambda msgbuf, system, component: _check_signature(mav, msgbuf, system, component)


# ----------------------------------------------------------------------------------------------
# the queue and the threads


class DropOldestQueue:
    """A bounded FIFO for the sender thread: ``put`` never blocks; when full the oldest goes."""

    def __init__(self, size: int) -> None:
        self._items: deque = deque()
        self._size = size
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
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


class Transport:
    """One pymavlink link and its two threads.

    ``sysid`` is the system id messages are sent with; the protocol changes it when it learns the
    autopilot's. ``stats`` is the link's shared counter (sent, send_errors, open_failures,
    link_errors, errors). ``heartbeat()`` builds the HEARTBEAT the sender sends every second.
    """

    def __init__(
        self,
        options: MavlinkOptions,
        stats: Counter[str],
        heartbeat: Callable[[], Any],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.options = options
        self.device, self.baud = parse_url(options.url)
        self.sysid = int(options.sysid) if options.sysid is not None else DEFAULT_SYSID
        self.stats = stats
        self.queue = DropOldestQueue(options.queue_size)
        self.clock = clock
        self._heartbeat = heartbeat
        self._signing_file = (
            SigningTimestamp(options.signing_timestamp_path)
            if options.key is not None and options.signing_timestamp_path is not None
            else None
        )
        stored = self._signing_file.load() if self._signing_file else 0
        self._encoder = _encoder(self.sysid, options.key, max(_signing_now(), stored))
        self._signing_saved_at: float | None = None
        self._signing_save_failed = False
        self._conn: Any = None
        self._connected = threading.Event()
        self._first_open_tried = threading.Event()
        self._stop = threading.Event()
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._open_error: str | None = None

    def start(self, on_message: Callable[[Any], None], on_idle: Callable[[float], None]) -> None:
        """Start both threads; the receiver calls ``on_message(message)`` for each message and
        ``on_idle(now)`` after each and whenever the link is quiet. Returns once the receiver has
        tried to open the link (at most :data:`FIRST_OPEN_WAIT_S`): a datagram link then listens, so
        what a peer sends straight away is not lost to a socket not yet bound, and an absent peer
        has been tried and counted."""
        for name, target, args in (
            ("mavlink-receive", self._receive_loop, (on_message, on_idle)),
            ("mavlink-send", self._send_loop, ()),
        ):
            thread = threading.Thread(target=target, args=args, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        self._first_open_tried.wait(FIRST_OPEN_WAIT_S)

    def send(self, message: Any) -> None:
        """Queue a message for the sender thread (any thread; never blocks, drops the oldest when full)."""
        self.queue.put(message)

    def close(self, timeout: float = 3.0) -> None:
        """Stop: the sender empties its queue for up to ``flush_s``, then both threads end (bounded)."""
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

    # ------------------------------------------------------------------ sender thread

    def _send_loop(self) -> None:
        try:
            self._send_until_closed()
        finally:
            self._save_signing_timestamp(final=True)

    def _send_until_closed(self) -> None:
        next_heartbeat = self.clock()
        flush_deadline: float | None = None
        while not self._stop.is_set():
            now = self.clock()
            if self._closing.is_set():
                if flush_deadline is None:
                    flush_deadline = now + self.options.flush_s
                if not len(self.queue) or now >= flush_deadline or self._conn is None:
                    return
            if self._signing_file and (
                self._signing_saved_at is None or now - self._signing_saved_at >= self.options.signing_save_s
            ):
                self._signing_saved_at = now
                self._save_signing_timestamp(final=False)
            conn = self._conn
            if conn is None:
                self._connected.wait(0.1)
                continue
            if now >= next_heartbeat:
                self._write(conn, self._heartbeat())
                next_heartbeat = max(next_heartbeat + HEARTBEAT_PERIOD_S, now + 0.5 * HEARTBEAT_PERIOD_S)
            message = self.queue.get(timeout=max(0.0, min(0.1, next_heartbeat - now)))
            if message is not None:
                self._write(conn, message)

    def _save_signing_timestamp(self, final: bool) -> None:
        """Persist the signing timestamp (sender thread): at close the next one this link would use;
        while running that plus the most it can grow until the next save, so that a run killed
        between two saves still never makes the next one sign with a timestamp it already used."""
        if self._signing_file is None:
            return
        timestamp = self._encoder.signing.timestamp
        if not final:
            timestamp += int(2 * self.options.signing_save_s * _SIGNING_UNITS_PER_S)
        try:
            self._signing_file.save(timestamp)
        except VismemError as error:  # a full or read-only disk: signing goes on, counted and said once
            self.stats["signing_save_errors"] += 1
            if not self._signing_save_failed:
                _LOG.warning("%s; the signing timestamp is not persisted", error)
            self._signing_save_failed = True
            return
        self._signing_save_failed = False

    def _write(self, conn: Any, message: Any) -> None:
        """Pack (and sign) on the sender thread only: the encoder's sequence and signing state are its own."""
        encoder = self._encoder
        encoder.srcSystem = self.sysid
        if encoder.signing.sign_outgoing:
            # an idle link must not fall behind real time, or a peer that restarts rejects us as stale;
            # a validly signed peer ahead of us moves us forward (the receiving parser follows it)
            encoder.signing.timestamp = max(
                encoder.signing.timestamp, _signing_now(), int(conn.mav.signing.timestamp or 0)
            )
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
            _verify_input(conn, self.options.key)
        return conn

    def _try_open(self, next_open: float) -> float:
        """Open the link if its retry time has come; returns when to try next."""
        now = self.clock()
        if now < next_open:
            self._stop.wait(min(0.2, next_open - now))
            return next_open
        try:
            self._conn = self._open()
        except Exception as error:
            message = f"{type(error).__name__}: {error}"
            if message != self._open_error:
                _LOG.warning(
                    "MAVLink link %s cannot be opened (%s); retrying every %.0f s",
                    self.options.url,
                    message,
                    self.options.reconnect_s,
                )
                self._open_error = message
            self.stats["open_failures"] += 1
            self._first_open_tried.set()
            return now + self.options.reconnect_s
        if self._open_error is not None:
            _LOG.warning("MAVLink link %s is open", self.options.url)
        self._open_error = None
        self._connected.set()
        self._first_open_tried.set()
        return next_open

    def _lost(self, conn: Any, error: Exception) -> float:
        """A read failed: a stream link (TCP, serial) is closed to be reopened; returns when to reopen."""
        self.stats["link_errors"] += 1
        if not (isinstance(conn, mavutil.mavtcp) or self.baud is not None):
            self._stop.wait(0.05)  # a datagram link stays open
            return 0.0
        _LOG.warning("MAVLink link %s lost (%s); reopening", self.options.url, error)
        self._connected.clear()
        self._conn = None
        try:
            conn.close()
        except Exception:
            pass
        return self.clock() + self.options.reconnect_s

    def _receive_loop(self, on_message: Callable[[Any], None], on_idle: Callable[[float], None]) -> None:
        next_open = 0.0
        while not self._stop.is_set():
            conn = self._conn
            if conn is None:
                next_open = self._try_open(next_open)
                continue
            try:
                message = conn.recv_msg()
            except Exception as error:
                next_open = self._lost(conn, error)
                continue
            if message is not None:
                self._guarded(on_message, message)
            self._guarded(on_idle, self.clock())
            if message is None:
                try:
                    conn.select(0.05)
                except Exception:
                    self._stop.wait(0.05)

    def _guarded(self, handler: Callable[[Any], None], argument: Any) -> None:
        """Call the protocol: a bug in a handler is counted and logged, it never ends the link."""
        try:
            handler(argument)
        except Exception:
            self.stats["errors"] += 1
            what = argument.get_type() if hasattr(argument, "get_type") else "periodic work"
            _LOG.exception("MAVLink %s could not be handled", what)
