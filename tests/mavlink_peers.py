"""Real MAVLink peers for the MAVLink tests, on loopback only (docs/design.md section 6).

- An **autopilot stand-in** (there is no ArduPilot/PX4 SITL offline), run as a process:
  ``python tests/mavlink_peers.py --companion udpin:127.0.0.1:A --gcs udpout:127.0.0.1:B``.
  System 1, component 1, a quadcopter running ArduPilot as far as its HEARTBEAT says. It sends
  HEARTBEAT at 1 Hz on every link; answers MAV_CMD_SET_MESSAGE_INTERVAL with COMMAND_ACK and
  then streams GLOBAL_POSITION_INT / SYSTEM_TIME at the requested interval *on the link that
  asked* (ArduPilot's intervals are per link); and routes everything else between its links as
  ArduPilot does (a message for the autopilot itself stays, any other is forwarded unchanged -
  signed packets keep their signature). Every position it sends and every request it gets is
  written to ``--record`` (JSON Lines), so a test can check geotags against exactly what was
  sent. Each position is different (the vehicle creeps north-east and climbs). With ``--key``
  its own messages are signed (ArduPilot uses one key on all links). It exits on SIGTERM or
  after ``--lifetime`` seconds, whichever comes first.
- :class:`MavProxy`: a headless MAVProxy ground station driven through its stdin, logging a tlog.
- :func:`read_tlog`: a tlog read back with ``mavlogdump.py --format json``.
- :class:`Peer`: a pymavlink peer inside the test process (a second ground station, a rogue).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)
mavlink = mavutil.mavlink

HERE = Path(__file__).resolve()
LAT0, LON0, ALT0_MM, REL0_MM = 473977419, 85455938, 488000, 10000  # Zurich, 10 m above home
PEER_ENV = {**os.environ, "MAVLINK20": "1", "PYTHONUNBUFFERED": "1"}


# ------------------------------------------------------------------------------------------------
# the autopilot stand-in (a process)


class _Link:
    def __init__(self, name: str, url: str, sysid: int) -> None:
        self.name = name
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=1)
        self.conn.mav.robust_parsing = True
        self.intervals: dict[int, float] = {}  # message id -> seconds
        self.next_due: dict[int, float] = {}

    def write(self, buffer: bytes) -> None:
        try:
            self.conn.write(buffer)
        except OSError:
            pass


class _Autopilot:
    """The stand-in's state: its links, its signing encoder, the record of what it sent."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.sysid = args.sysid
        self.links = [_Link("companion", args.companion, args.sysid)]
        self.links += [_Link(f"gcs{i}", url, args.sysid) for i, url in enumerate(args.gcs)]
        self.encoder = mavlink.MAVLink(None, srcSystem=args.sysid, srcComponent=1)
        if args.key:
            import hashlib

            self.encoder.signing.secret_key = hashlib.sha256(args.key.encode("ascii")).digest()
            self.encoder.signing.sign_outgoing = True
            self.encoder.signing.link_id = 1
            self.encoder.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.record = open(args.record, "a", buffering=1) if args.record else None
        self.boot = time.monotonic()
        self.sent_positions = args.offset

    def note(self, **fields) -> None:
        if self.record:
            self.record.write(json.dumps({"wall": time.time(), **fields}) + "\n")

    def send(self, link: _Link, message) -> None:
        if self.encoder.signing.sign_outgoing:
            self.encoder.signing.timestamp = max(
                self.encoder.signing.timestamp, int((time.time() - 1420070400) * 1e5)
            )
        buffer = message.pack(self.encoder)
        self.encoder.seq = (self.encoder.seq + 1) % 256
        link.write(buffer)

    def boot_ms(self) -> int:
        return int((time.monotonic() - self.boot) * 1e3)

    def heartbeat(self) -> None:
        for link in self.links:
            self.send(
                link,
                mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR,
                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                    3,
                ),
            )

    def stream(self, now: float) -> None:
        """The requested streams that are due, on the link that asked for each."""
        for link in self.links:
            for message_id, interval in list(link.intervals.items()):
                if now < link.next_due.get(message_id, 0.0):
                    continue
                link.next_due[message_id] = now + interval
                if message_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                    n = self.sent_positions
                    self.sent_positions += 1
                    fix = dict(
                        lat=LAT0 + 3 * n, lon=LON0 + 5 * n, alt=ALT0_MM + 7 * n, relative_alt=REL0_MM + 7 * n
                    )
                    self.send(
                        link,
                        mavlink.MAVLink_global_position_int_message(
                            self.boot_ms(),
                            fix["lat"],
                            fix["lon"],
                            fix["alt"],
                            fix["relative_alt"],
                            10,
                            20,
                            0,
                            9000,
                        ),
                    )
                    self.note(event="position", link=link.name, **fix)
                elif message_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
                    self.send(
                        link, mavlink.MAVLink_system_time_message(int(time.time() * 1e6), self.boot_ms())
                    )

    def set_interval(self, link: _Link, message) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: start (or stop) a stream on this link, acknowledged."""
        message_id, interval_us = int(message.param1), message.param2
        if interval_us < 0:
            link.intervals.pop(message_id, None)
        else:
            link.intervals[message_id] = interval_us / 1e6 if interval_us > 0 else 1.0
        link.next_due[message_id] = 0.0
        self.note(
            event="interval",
            link=link.name,
            message_id=message_id,
            interval_us=interval_us,
            source=[message.get_srcSystem(), message.get_srcComponent()],
            signed=message.get_signed(),
        )
        self.send(
            link,
            mavlink.MAVLink_command_ack_message(
                message.command,
                mavlink.MAV_RESULT_ACCEPTED,
                0,
                0,
                message.get_srcSystem(),
                message.get_srcComponent(),
            ),
        )

    def serve(self, link: _Link) -> None:
        """Everything waiting on a link: stream requests answered, the rest routed as ArduPilot does."""
        while True:
            try:
                message = link.conn.recv_msg()
            except OSError:
                return
            if message is None:
                return
            if message.get_type() == "BAD_DATA":
                continue
            target = (getattr(message, "target_system", 0), getattr(message, "target_component", 0))
            for_me = target[0] == self.sysid and target[1] in (0, 1)
            if (
                message.get_type() == "COMMAND_LONG"
                and for_me
                and message.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            ):
                self.set_interval(link, message)
            if target[0] == self.sysid and target[1] == 1:
                continue  # for the autopilot itself: not routed
            for other in self.links:
                if other is not link:
                    other.write(bytes(message.get_msgbuf()))


def run_autopilot(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="autopilot stand-in for the vismem MAVLink tests")
    parser.add_argument("--companion", required=True, help="link to the companion computer (vismem)")
    parser.add_argument("--gcs", action="append", default=[], help="link(s) to ground stations")
    parser.add_argument("--sysid", type=int, default=1)
    parser.add_argument("--key", help="signing passphrase: sign what the stand-in itself sends")
    parser.add_argument("--record", type=Path, help="JSON Lines of the positions sent and requests received")
    parser.add_argument("--lifetime", type=float, default=120.0)
    parser.add_argument("--offset", type=int, default=0, help="start the position path this many steps along")
    args = parser.parse_args(argv)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    autopilot = _Autopilot(args)
    autopilot.note(event="start", pid=os.getpid())
    deadline = time.monotonic() + args.lifetime
    next_heartbeat = 0.0
    while not stop and time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_heartbeat:
            next_heartbeat = now + 1.0
            autopilot.heartbeat()
        autopilot.stream(now)
        for link in autopilot.links:
            autopilot.serve(link)
        fds = [link.conn.fd for link in autopilot.links if link.conn.fd is not None]
        timeout = max(0.0, min(0.01, next_heartbeat - time.monotonic()))
        if fds:
            select.select(fds, [], [], timeout)
        else:
            time.sleep(timeout)
    autopilot.note(event="stop")
    return 0


def start_autopilot(
    companion: str,
    gcs: list[str],
    record: Path,
    key: str | None = None,
    lifetime: float = 60.0,
    offset: int = 0,
) -> subprocess.Popen:
    """The stand-in as a child process (killed by the caller; it also ends by itself after ``lifetime``)."""
    command = [
        sys.executable,
        str(HERE),
        "--companion",
        companion,
        "--record",
        str(record),
        "--lifetime",
        str(lifetime),
        "--offset",
        str(offset),
    ]
    for url in gcs:
        command += ["--gcs", url]
    if key:
        command += ["--key", key]
    return subprocess.Popen(command, env=PEER_ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def read_record(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def stop_process(process: subprocess.Popen | None, timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL: every test process ends, whatever state it is in."""
    if process is None or process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout)


# ------------------------------------------------------------------------------------------------
# MAVProxy, the ground station


class MavProxy:
    """A headless MAVProxy on ``master`` (e.g. ``udpin:127.0.0.1:PORT``) writing ``workdir/gcs.tlog``;
    commands go to its stdin exactly as a person would type them."""

    MODULES = "link,signing,log,param,cmdlong,misc"

    def __init__(self, workdir: Path, master: str) -> None:
        self.workdir = workdir
        self.tlog = workdir / "gcs.tlog"
        self.console = workdir / "mavproxy.out"
        self.master = master
        self.process: subprocess.Popen | None = None

    def start(self, *commands: str) -> MavProxy:
        command = [
            sys.executable,
            "-m",
            "MAVProxy.mavproxy",
            f"--master={self.master}",
            f"--logfile={self.tlog}",
            f"--state-basedir={self.workdir}",
            f"--default-modules={self.MODULES}",
            "--mav20",
            "--cmd=" + ";".join(("set flushlogs 1", *commands)),
        ]
        self._out = open(self.console, "w")
        env = {**PEER_ENV, "HOME": str(self.workdir)}  # its ~/.mavproxy goes into the test's folder
        self.process = subprocess.Popen(
            command,
            cwd=self.workdir,
            env=env,
            stdin=subprocess.PIPE,
            stdout=self._out,
            stderr=subprocess.STDOUT,
            text=True,
        )
        return self

    def send(self, *lines: str) -> None:
        assert self.process is not None and self.process.stdin is not None
        for line in lines:
            self.process.stdin.write(line + "\n")
        self.process.stdin.flush()

    def output(self) -> str:
        return self.console.read_text(errors="replace") if self.console.exists() else ""

    def wait_for(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.process is not None and self.process.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        if self.process is None:
            return
        try:
            if self.process.stdin:
                self.process.stdin.close()  # EOF ends MAVProxy's input loop
        except OSError:
            pass
        try:
            self.process.wait(5)
        except subprocess.TimeoutExpired:
            stop_process(self.process)
        self._out.close()


def read_tlog(path: Path) -> list[dict]:
    """A tlog as mavlogdump.py prints it:
    [{"meta": {type, timestamp, srcSystem, srcComponent}, "data": {...}}]."""
    command = [
        sys.executable,
        "-m",
        "pymavlink.tools.mavlogdump",
        "--format",
        "json",
        "--show-source",
        str(path),
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60, env=PEER_ENV)
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]


# ------------------------------------------------------------------------------------------------
# an in-process peer


class Peer:
    """A pymavlink endpoint in the test process: a ground station or a rogue, signed or not."""

    def __init__(self, url: str, sysid: int = 255, compid: int = 190, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid)
        self.conn.mav.robust_parsing = True
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *_: True)
        self.received: list = []
        self._unseen: list = []  # received, not yet looked at by ``wait``

    @property
    def mav(self):
        return self.conn.mav

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self, seconds: float) -> list:
        """Receive for ``seconds``; returns (and keeps) the messages that came."""
        got = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            message = self.conn.recv_msg()
            if message is None:
                self.conn.select(min(0.02, max(0.0, deadline - time.monotonic())))
                continue
            got.append(message)
        self.received += got
        return got

    def wait(self, predicate, timeout: float, heartbeat: bool = True):
        """The next message (not yet looked at by an earlier wait) for which ``predicate`` holds, or
        None after ``timeout``; messages before it are passed over. Sends a HEARTBEAT every 0.5 s."""
        deadline = time.monotonic() + timeout
        next_heartbeat = 0.0
        while True:
            while self._unseen:
                message = self._unseen.pop(0)
                if predicate(message):
                    return message
            if time.monotonic() >= deadline:
                return None
            if heartbeat and time.monotonic() >= next_heartbeat:
                self.heartbeat()
                next_heartbeat = time.monotonic() + 0.5
            self._unseen += self.pump(0.05)

    def close(self) -> None:
        self.conn.close()


if __name__ == "__main__":
    raise SystemExit(run_autopilot())
