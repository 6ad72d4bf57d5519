"""Signing protects the vehicle's identity (docs/design.md section 6): with a key, only signed
traffic names the autopilot, sets the system id and feeds the geotags; a badly signed packet
cannot lock out a signed peer; the signing timestamp persists and never goes back across
restarts; a key that names a missing file is an error; the key is never written anywhere.
Loopback only, every wait bounded."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ["MAVLINK20"] = "1"

from mavlink_peers import Peer, mavlink, start_autopilot, stop_process  # noqa: E402
from media import free_port, sample_video  # noqa: E402

from vismem.core.errors import VismemError  # noqa: E402
from vismem.runtime.loop import OnlineLoop  # noqa: E402
from vismem.runtime.mavlink import MavlinkLink, MavlinkOptions, load_key, transport  # noqa: E402
from vismem.runtime.mavlink_params import LiveParameters  # noqa: E402
from vismem.runtime.vehicle import VehicleState  # noqa: E402

KEY = "vismem-signing-test"


def _udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def _spoof_heartbeat(peer: Peer) -> None:
    """A HEARTBEAT that claims to be an ArduPilot quadcopter's (component 1)."""
    peer.mav.heartbeat_send(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink.MAV_STATE_ACTIVE
    )


def test_only_a_signed_autopilot_names_the_vehicle_and_feeds_its_position(
    small_bundle: Path, tmp_path: Path
) -> None:
    """Unsigned and wrong-key HEARTBEATs claiming to be autopilot 66 / 65 come first: they are let
    through (MAVLink allows unsigned heartbeats) but name nothing. The signed autopilot 1 is then
    heard and its positions geotag; a wrong-key packet forged on the autopilot's own stream with a
    far-future timestamp does not lock it out."""
    port = _udp_port()
    loop = OnlineLoop(small_bundle, vehicle=VehicleState())
    params = LiveParameters(loop, stream_hz=0.0)
    options = MavlinkOptions(f"udpin:127.0.0.1:{port}", key=load_key(KEY), heartbeat_gap_s=5.0)
    link = MavlinkLink(loop, params, options).start()
    unsigned = Peer(f"udpout:127.0.0.1:{port}", sysid=66, compid=1)
    wrong = Peer(f"udpout:127.0.0.1:{port}", sysid=65, compid=1, key=load_key("a wrong key"))
    autopilot = None
    try:
        for _ in range(5):
            _spoof_heartbeat(unsigned)
            _spoof_heartbeat(wrong)
            unsigned.mav.global_position_int_send(0, 10, 20, 30, 40, 0, 0, 0, 0)
            time.sleep(0.05)
        deadline = time.monotonic() + 3
        while link.counters()["untrusted_heartbeats"] < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.counters()["untrusted_heartbeats"] >= 10
        assert loop.vehicle.system_id is None and link.transport.sysid == transport.DEFAULT_SYSID
        autopilot = start_autopilot(
            f"udpout:127.0.0.1:{port}", [], tmp_path / "autopilot.jsonl", key=KEY, lifetime=30
        )
        deadline = time.monotonic() + 10
        while loop.vehicle.fix() is None and time.monotonic() < deadline:
            _spoof_heartbeat(unsigned)
            time.sleep(0.1)
        assert loop.vehicle.fix() is not None, "the signed autopilot's positions never arrived"
        assert loop.vehicle.system_id == 1 and link.transport.sysid == 1
        assert link.autopilot.sysid_source == "learned"
        first = loop.vehicle.fix()[0]
        # a wrong-key packet on the autopilot's stream (system 1, component 1, link 1), from the future
        forger = Peer(f"udpout:127.0.0.1:{port}", sysid=1, compid=1, key=load_key("a wrong key"))
        forger.mav.signing.link_id = 1
        forger.mav.signing.timestamp = 2**48 - 1000
        forger.mav.global_position_int_send(0, 1, 2, 3, 4, 0, 0, 0, 0)
        forger.close()
        time.sleep(1.0)
        fix, age = loop.vehicle.fix()
        assert fix != first and age < 0.6, "the autopilot was locked out by a forged timestamp"
        assert (fix.lat_e7, fix.lon_e7) != (1, 2) and (fix.lat_e7, fix.lon_e7) != (10, 20)
    finally:
        stop_process(autopilot)
        link.close()
        unsigned.close()
        wrong.close()
        loop.close()
    assert link.counters()["rejected"] >= 6  # the unsigned positions and the forged one


def _signed_timestamps(sock: socket.socket, seconds: float) -> list[int]:
    """The signing timestamps of the signed MAVLink 2 packets arriving on ``sock``."""
    stamps = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(4096)
        except TimeoutError:
            break
        if data[:1] == b"\xfd" and data[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            low, high = struct.unpack("<IH", data[-12:-6])
            stamps.append(low + (high << 32))
    return stamps


def test_the_signing_timestamp_persists_and_never_goes_back(
    small_bundle: Path, tmp_path: Path, monkeypatch
) -> None:
    """A run saves its signing timestamp at least every ``signing_save_s`` and when it closes; the next
    run starts after it even if the clock went back an hour. The file holds no key."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    port = receiver.getsockname()[1]
    path = tmp_path / "state.npz.signing"
    loop = OnlineLoop(small_bundle)
    params = LiveParameters(loop, stream_hz=0.0)

    def options() -> MavlinkOptions:
        return MavlinkOptions(
            f"udpout:127.0.0.1:{port}",
            sysid=3,
            key=load_key(KEY),
            signing_timestamp_path=path,
            signing_save_s=0.3,
        )

    try:
        first = MavlinkLink(loop, params, options()).start()
        early = _signed_timestamps(receiver, 1.2)
        saved = json.loads(path.read_text())["timestamp"]
        later = _signed_timestamps(receiver, 1.0)
        assert json.loads(path.read_text())["timestamp"] > saved  # saved while running
        first.close()
        final = json.loads(path.read_text())["timestamp"]
        sent = early + later + _signed_timestamps(receiver, 0.3)
        assert len(sent) >= 2 and sent == sorted(sent) and final > max(sent)
        text = path.read_bytes()
        assert (
            KEY.encode() not in text
            and load_key(KEY).hex().encode() not in text
            and load_key(KEY) not in text
        )
        back = transport._signing_now() - 3600 * 100_000  # the clock is an hour behind now
        monkeypatch.setattr(transport, "_signing_now", lambda: back)
        second = MavlinkLink(loop, params, options()).start()
        resumed = _signed_timestamps(receiver, 1.2)
        second.close()
        assert resumed and min(resumed) > max(sent), "the signing timestamp went back across a restart"
    finally:
        receiver.close()
        loop.close()


def test_a_damaged_signing_timestamp_file_falls_back_to_the_clock(tmp_path: Path, caplog) -> None:
    path = tmp_path / "state.npz.signing"
    for text in ("", "{", '{"timestamp": "soon"}', "[1, 2]", '{"timestamp": -5}'):
        path.write_text(text)
        assert transport.SigningTimestamp(path).load() == 0, text
    assert "signing timestamp" in caplog.text
    assert transport.SigningTimestamp(tmp_path / "absent").load() == 0


def test_a_key_that_looks_like_a_path_must_exist(
    small_bundle: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    """A --mavlink-key with a path separator, or starting with ~ or ., names a file: a missing one is a
    one-line error, never taken as the passphrase. Anything else is a passphrase."""
    monkeypatch.chdir(tmp_path)
    for spec in (
        "./mavlink.key",
        "keys/mavlink.key",
        "~/no-such-vismem.key",
        "~no-such-vismem-user/key",
        ".mavlink-key",
        str(tmp_path / "x"),
    ):
        with pytest.raises(VismemError, match="no such key file") as raised:
            load_key(spec)
        assert "\n" not in str(raised.value)
    (tmp_path / "folder").mkdir()
    with pytest.raises(VismemError, match="not a file"):
        load_key("folder/")
    assert load_key("correct horse battery staple") == transport.passphrase_key(
        "correct horse battery staple"
    )
    from vismem.tools.cli import main

    code = main(
        [
            "run",
            "--bundle",
            str(small_bundle),
            "--source",
            "0",
            "--mavlink",
            "udpout:127.0.0.1:9",
            "--mavlink-key",
            "./k",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "no such key file" in err, err


def test_the_key_is_never_written(small_bundle: Path, tmp_path: Path) -> None:
    """`vismem run` with a signing passphrase: neither the passphrase nor the key is in what it prints,
    its logs, its state or its signing timestamp file, which sits next to the state."""
    state, events, frames = tmp_path / "state.npz", tmp_path / "events", tmp_path / "frames.jsonl"
    command = [
        sys.executable,
        "-c",
        "from vismem.tools.cli import entry; raise SystemExit(entry())",
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--max-frames",
        "5",
        "--state",
        str(state),
        "--events",
        str(events),
        "--log",
        str(frames),
        "--mavlink",
        f"udpout:127.0.0.1:{_udp_port()}",
        "--mavlink-key",
        KEY,
    ]
    result = subprocess.run(command, capture_output=True, timeout=120, env={**os.environ, "MAVLINK20": "1"})
    assert result.returncode == 0, result.stderr.decode()
    signing = tmp_path / "state.npz.signing"
    assert json.loads(signing.read_text())["timestamp"] > 0
    key = load_key(KEY)
    written = [result.stdout, result.stderr] + [
        path.read_bytes() for path in tmp_path.rglob("*") if path.is_file()
    ]
    for secret in (KEY.encode(), key, key.hex().encode(), key.hex().upper().encode()):
        assert not any(secret in blob for blob in written)
    assert str(signing).encode() in result.stdout  # where the timestamp lives is said at start


def test_a_signing_timestamp_that_cannot_be_saved_is_counted_and_signing_goes_on(
    small_bundle: Path, tmp_path: Path
) -> None:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")  # the timestamp's folder is a file: every save fails
    loop = OnlineLoop(small_bundle)
    options = MavlinkOptions(
        f"udpout:127.0.0.1:{receiver.getsockname()[1]}",
        sysid=3,
        key=load_key(KEY),
        signing_timestamp_path=blocker / "state.npz.signing",
        signing_save_s=0.2,
    )
    try:
        link = MavlinkLink(loop, LiveParameters(loop, stream_hz=0.0), options).start()
        stamps = _signed_timestamps(receiver, 1.2)
        link.close()
    finally:
        receiver.close()
        loop.close()
    assert len(stamps) >= 1 and link.counters()["signing_save_errors"] >= 2
