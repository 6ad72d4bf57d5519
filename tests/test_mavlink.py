"""MAVLink against real peers on loopback: a headless MAVProxy ground station, an autopilot
stand-in written with pymavlink (tests/mavlink_peers.py), rogue peers; and the pieces on their own.

Every process and port is started here, bounded in time (timeouts on every wait, lifetimes on
every peer) and stopped in ``finally`` blocks.
"""

from __future__ import annotations

import importlib.util
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from mavlink_peers import (  # noqa: E402
    LAT0,
    MavProxy,
    Peer,
    mavlink,
    read_record,
    read_tlog,
    start_autopilot,
    stop_process,
)
from media import free_port, sample_video  # noqa: E402
from paced import PacedSource, Recorder  # noqa: E402

from vismem.core.errors import VismemError  # noqa: E402
from vismem.core.sources import Frame, FrameSource, open_source  # noqa: E402
from vismem.runtime.bundle import load_bundle  # noqa: E402
from vismem.runtime.calibration import DEFAULT_K  # noqa: E402
from vismem.runtime.engine import MemoryEngine  # noqa: E402
from vismem.runtime.events import EventSignal  # noqa: E402
from vismem.runtime.inference import FeatureExtractor  # noqa: E402
from vismem.runtime.loop import LoopOptions, OnlineLoop  # noqa: E402
from vismem.runtime.mavlink import (  # noqa: E402
    CMD_MARK_UNINTERESTING,
    CMD_RESET_MEMORY,
    COMPONENT_ID,
    MavlinkLink,
    MavlinkOptions,
    load_key,
    parse_url,
    statustext_chunks,
)
from vismem.runtime.mavlink.transport import DropOldestQueue  # noqa: E402
from vismem.runtime.mavlink_params import LiveParameters  # noqa: E402
from vismem.runtime.records import MessageRecord, RecordFile, read_records  # noqa: E402
from vismem.runtime.state import load_state  # noqa: E402
from vismem.runtime.vehicle import VehicleState  # noqa: E402

KEY = "vismem-test-passphrase"
PARAMS = [
    "INT_WRITE_RATE",
    "INT_READ_RATE",
    "INT_THR_K",
    "INT_THRESHOLD",
    "INT_REARM",
    "INT_MIN_GAP",
    "INT_BUDGET",
    "INT_STREAM_HZ",
    "INT_GEO_AGE",
]


def _udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@pytest.fixture(scope="module")
def clip_frames() -> list[np.ndarray]:
    with open_source(sample_video("bikes.mp4"), frame_range=(0, 100)) as source:
        return [frame.image for frame in source]


@pytest.fixture(scope="module")
def mavproxy_installed() -> None:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.fail(
            "MAVProxy is missing: pip install pymavlink pyserial && pip install --no-deps MAVProxy",
            pytrace=False,
        )


def _run_in_thread(loop: OnlineLoop, source: FrameSource) -> threading.Thread:
    thread = threading.Thread(target=loop.run, args=(source,), daemon=True)
    thread.start()
    return thread


def _vismem(*args: str) -> subprocess.Popen:
    command = [sys.executable, "-c", "from vismem.tools.cli import entry; raise SystemExit(entry())", *args]
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "MAVLINK20": "1"},
    )


def _sent_for(log: RecordFile) -> dict[int, MessageRecord]:
    """The link's MessageRecords by the frame they were sent for (one per frame at most)."""
    by_frame = {record.frame: record for record in log.messages}
    assert len(by_frame) == len(log.messages), "one MessageRecord per frame"
    return by_frame


def _of_type(record: MessageRecord, kind: str) -> list[dict]:
    return [message for message in record.messages if message["msg"] == kind]


def _from_us(rows: list[dict], kind: str | None = None) -> list[dict]:
    return [
        row
        for row in rows
        if row["meta"]["srcSystem"] == 1
        and row["meta"]["srcComponent"] == COMPONENT_ID
        and (kind is None or row["meta"]["type"] == kind)
    ]


def _reassemble(statustexts: list[dict]) -> list[str]:
    """MAVLink 2 STATUSTEXT chunks back into texts, as a ground station does."""
    texts, parts = [], {}
    for data in statustexts:
        if data["id"] == 0:
            texts.append(data["text"])
            continue
        parts.setdefault(data["id"], {})[data["chunk_seq"]] = data["text"]
        if len(data["text"]) < 50:
            chunks = parts.pop(data["id"])
            texts.append("".join(chunks[i] for i in sorted(chunks)))
    return texts


# ---------------------------------------------------------------------------------------------- pieces


def test_statustext_chunks_round_trip_through_pymavlink() -> None:
    short = statustext_chunks("vismem: hello")
    assert len(short) == 1 and short[0].id == 0 and short[0].severity == mavlink.MAV_SEVERITY_INFO
    text = "vismem: interesting frame 123 (score 0.91) image 4 at 47.3977419,8.5455938 10.0m"
    chunks = statustext_chunks(text, chunk_id=9)
    assert [c.chunk_seq for c in chunks] == [0, 1] and {c.id for c in chunks} == {9}
    encoder, decoder = mavlink.MAVLink(None, 1, 191), mavlink.MAVLink(None)
    decoded = [decoder.parse_char(chunk.pack(encoder)) for chunk in chunks]
    assert all(len(m.text) <= 50 for m in decoded)
    assert _reassemble([{"id": m.id, "chunk_seq": m.chunk_seq, "text": m.text} for m in decoded]) == [text]
    exact = statustext_chunks("x" * 100, chunk_id=3)  # fills its last chunk: an empty chunk ends it
    assert [len(c.text) for c in exact] == [50, 50, 0]


def test_signing_key_is_mavproxys_and_may_come_from_a_file(tmp_path: Path, mavproxy_installed) -> None:
    from MAVProxy.modules.mavproxy_signing import SigningModule

    assert load_key(KEY) == SigningModule.passphrase_to_key(None, KEY)
    key_file = tmp_path / "key.txt"
    key_file.write_text(KEY + "\n")
    assert load_key(str(key_file)) == load_key(KEY)
    empty = tmp_path / "empty"
    empty.write_text("\n")
    with pytest.raises(VismemError, match="empty"):
        load_key(str(empty))


def test_link_urls_are_checked_before_anything_opens() -> None:
    assert parse_url("udpout:127.0.0.1:14550") == ("udpout:127.0.0.1:14550", None)
    assert parse_url("tcp:localhost:5760") == ("tcp:localhost:5760", None)
    assert parse_url("/dev/ttyACM0") == ("/dev/ttyACM0", 57600)
    assert parse_url("/dev/ttyAMA0,921600") == ("/dev/ttyAMA0", 921600)
    for bad in (
        "udpout:127.0.0.1",
        "udpin::x",
        "http://drone:80",
        "rtsp://x/y",
        "/dev/ttyS0,fast",
        "host:1234",
    ):
        with pytest.raises(VismemError, match="--mavlink"):
            parse_url(bad)
    with pytest.raises(VismemError, match="sysid"):
        MavlinkOptions("udpout:127.0.0.1:14550", sysid=300)


def test_live_parameters_are_range_checked_real32_and_restorable(small_bundle: Path) -> None:
    loop = OnlineLoop(small_bundle, options=LoopOptions(threshold=0.3, min_gap_s=2.0))
    params = LiveParameters(loop, stream_hz=4.0, geotag_max_age_s=0.5)
    assert params.names() == PARAMS and all(len(name) <= 16 for name in PARAMS)
    bundle = load_bundle(small_bundle)
    assert params.values() == pytest.approx(
        {
            "INT_WRITE_RATE": bundle.memory.writing_rate,
            "INT_READ_RATE": bundle.memory.reading_rate,
            "INT_THRESHOLD": 0.3,
            "INT_THR_K": DEFAULT_K,
            "INT_REARM": 0.5,
            "INT_MIN_GAP": 2.0,
            "INT_BUDGET": 0.0,
            "INT_STREAM_HZ": 4.0,
            "INT_GEO_AGE": 0.5,
        }
    )
    for name, value in (
        ("INT_WRITE_RATE", 0.0),
        ("INT_WRITE_RATE", math.nan),
        ("INT_THRESHOLD", 2500.0),
        ("INT_STREAM_HZ", 50.0),
        ("INT_BUDGET", 2.5),
        ("INT_MIN_GAP", -1.0),
        ("NOPE", 1.0),
    ):
        with pytest.raises(ValueError):
            params.set(name, value)
    assert params.set("INT_WRITE_RATE", 2.5) == 2.5 and loop.memory.writing_rate == 2.5
    assert params.set("INT_THRESHOLD", 0.4) == pytest.approx(
        0.4
    ) and loop.detector.threshold == pytest.approx(0.4)
    assert params.set("INT_BUDGET", 6) == 6 and loop.detector.budget_per_minute == 6
    fresh = LiveParameters(OnlineLoop(small_bundle))
    applied = fresh.restore({**params.values(), "INT_UNKNOWN": 3.0, "INT_MIN_GAP": 1e9})
    assert applied["INT_WRITE_RATE"] == 2.5 and "INT_UNKNOWN" not in applied and "INT_MIN_GAP" not in applied
    assert fresh.loop.memory.writing_rate == 2.5 and fresh.loop.detector.threshold == pytest.approx(0.4)
    # hysteresis off persists as off (-1), not as rearm 1.0 (on)
    off = LiveParameters(OnlineLoop(small_bundle, options=LoopOptions(rearm=None)))
    assert off.values()["INT_REARM"] == -1.0
    resumed = LiveParameters(OnlineLoop(small_bundle))
    assert resumed.restore(off.values())["INT_REARM"] == -1.0 and resumed.loop.detector.rearm is None
    assert resumed.set("INT_REARM", 0.25) == 0.25 and resumed.loop.detector.rearm == 0.25
    vehicle = VehicleState(max_age_s=3.0)  # with a position source, INT_GEO_AGE is its limit: one place
    tagged = LiveParameters(OnlineLoop(small_bundle, vehicle=vehicle), geotag_max_age_s=0.5)
    assert vehicle.max_age_s == 0.5 and tagged.set("INT_GEO_AGE", 2.0) == 2.0 and vehicle.max_age_s == 2.0
    vehicle.max_age_s = 4.0
    assert tagged.values()["INT_GEO_AGE"] == 4.0


def test_the_outgoing_queue_drops_the_oldest_and_counts() -> None:
    queue = DropOldestQueue(3)
    messages = [mavlink.MAVLink_named_value_int_message(0, b"INT_FRAME", i) for i in range(5)]
    for message in messages:
        queue.put(message)
    assert queue.dropped == 2 and len(queue) == 3
    assert [queue.get(0).value for _ in range(3)] == [2, 3, 4] and queue.get(0.01) is None


def test_the_runtime_link_imports_no_torch() -> None:
    code = (
        "import sys, vismem.runtime.mavlink, vismem.tools.run; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_demo_sends_to_the_local_ground_station_port(small_bundle: Path, tmp_path: Path, monkeypatch) -> None:
    from vismem.tools import demo, learn, run

    seen = {}
    monkeypatch.setattr(learn, "main", lambda argv: 0)
    monkeypatch.setattr(
        run,
        "run_session",
        lambda args, source: (
            seen.setdefault("args", args) and run.RunOutcome(type("L", (), {"frames": 1})(), {}, [], [])
        ),
    )
    assert demo.main(["--bundle", str(small_bundle), "--out", str(tmp_path)]) == 0
    assert seen["args"].mavlink == "udpout:127.0.0.1:14550"


# ------------------------------------------------------------------------------------------- in-process peers


def test_component_speaks_the_protocols_to_a_ground_station(
    small_bundle: Path, tmp_path: Path, clip_frames
) -> None:
    """Heartbeat, PARAM list/read/set (range-checked, applied between frames), commands and their
    ACKs, the re-send of a capture; garbage, bad CRCs, unknown ids and other targets ignored and counted."""
    port = _udp_port()
    loop = OnlineLoop(
        small_bundle,
        options=LoopOptions(events_dir=tmp_path / "events", min_gap_s=0.5, threshold=0.35, signal="score"),
    )
    params = LiveParameters(loop, stream_hz=5.0)
    link = MavlinkLink(loop, params, MavlinkOptions(f"udpin:127.0.0.1:{port}", sysid=7)).start()
    gcs = Peer(f"udpout:127.0.0.1:{port}")
    runner = _run_in_thread(loop, PacedSource(clip_frames, fps=25, seconds=30))
    ours = lambda m, kind: (
        m.get_type() == kind and (m.get_srcSystem(), m.get_srcComponent()) == (7, COMPONENT_ID)
    )  # noqa: E731
    try:
        heartbeat = gcs.wait(lambda m: ours(m, "HEARTBEAT"), 5)
        assert heartbeat is not None and (heartbeat.type, heartbeat.autopilot) == (18, 8)
        assert heartbeat.system_status == mavlink.MAV_STATE_ACTIVE

        gcs.mav.param_request_list_send(7, 0)  # component 0: every component of system 7 answers
        listed = {}
        deadline = time.monotonic() + 5
        while len(listed) < len(PARAMS) and time.monotonic() < deadline:
            for m in gcs.pump(0.1):
                if ours(m, "PARAM_VALUE"):
                    listed[m.param_id] = m
        assert sorted(listed) == sorted(PARAMS)
        assert {(m.param_type, m.param_count) for m in listed.values()} == {
            (mavlink.MAV_PARAM_TYPE_REAL32, len(PARAMS))
        }
        assert sorted(m.param_index for m in listed.values()) == list(range(len(PARAMS)))

        gcs.mav.param_request_read_send(7, COMPONENT_ID, b"INT_MIN_GAP", -1)
        read = gcs.wait(lambda m: ours(m, "PARAM_VALUE") and m.param_id == "INT_MIN_GAP", 3)
        assert read is not None and read.param_value == pytest.approx(0.5)
        gcs.mav.param_request_read_send(7, COMPONENT_ID, b"", PARAMS.index("INT_STREAM_HZ"))
        read = gcs.wait(lambda m: ours(m, "PARAM_VALUE") and m.param_id == "INT_STREAM_HZ", 3)
        assert read is not None and read.param_value == 5.0

        gcs.mav.param_set_send(7, COMPONENT_ID, b"INT_WRITE_RATE", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
        echo = gcs.wait(lambda m: ours(m, "PARAM_VALUE") and m.param_id == "INT_WRITE_RATE", 3)
        assert echo is not None and echo.param_value == 2.5 and loop.memory.writing_rate == 2.5
        gcs.mav.param_set_send(
            7, COMPONENT_ID, b"INT_THRESHOLD", 7000.0, mavlink.MAV_PARAM_TYPE_REAL32
        )  # out of range (0 to 1000)
        echo = gcs.wait(lambda m: ours(m, "PARAM_VALUE") and m.param_id == "INT_THRESHOLD", 3)
        assert (
            echo is not None and echo.param_value == pytest.approx(0.35) and loop.detector.threshold == 0.35
        )  # unchanged
        gcs.mav.param_set_send(
            7, 1, b"INT_MIN_GAP", 9.0, mavlink.MAV_PARAM_TYPE_REAL32
        )  # for the autopilot, not us
        gcs.mav.param_set_send(7, COMPONENT_ID, b"INT_NOPE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)  # not ours

        def command(number, *values, component=COMPONENT_ID, timeout=3.0):
            gcs.mav.command_long_send(7, component, number, 0, *(list(values) + [0.0] * (7 - len(values))))
            return gcs.wait(lambda m: ours(m, "COMMAND_ACK") and m.command == number, timeout)

        def usage_on_the_loop() -> float:
            seen = []
            loop.post(lambda: seen.append(float(loop.memory.state().usage.sum())))
            deadline = time.monotonic() + 3
            while not seen and time.monotonic() < deadline:
                time.sleep(0.01)
            return seen[0]

        ack = command(CMD_MARK_UNINTERESTING, 10)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (255, 190)
        used = usage_on_the_loop()
        ack = command(CMD_RESET_MEMORY)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert (
            used > 3 and usage_on_the_loop() < used - 2
        )  # the initial memory again, a frame or two written since
        assert command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert (
            command(mavlink.MAV_CMD_USER_3, component=1, timeout=1.0) is None
        )  # for the autopilot: not ours to answer

        ack = command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, 0)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        again = gcs.wait(lambda m: ours(m, "CAMERA_IMAGE_CAPTURED") and m.image_index == 0, 3)
        assert again is not None and again.capture_result == 1 and again.file_url.endswith("frame_000000.jpg")
        assert (
            command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, 999).result
            == mavlink.MAV_RESULT_DENIED
        )

        before = link.counters()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        good = mavlink.MAVLink_param_request_list_message(7, COMPONENT_ID).pack(
            mavlink.MAVLink(None, 255, 190)
        )
        bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
        unknown = bytearray(
            mavlink.MAVLink_named_value_int_message(0, b"X", 1).pack(mavlink.MAVLink(None, 255, 190))
        )
        unknown[7:10] = (60000).to_bytes(
            3, "little"
        )  # a message id no dialect has (its CRC is then unknowable)
        for packet in (b"\x00garbage\xff" * 5, bad_crc, good[:7], bytes(unknown)):
            raw.sendto(packet, ("127.0.0.1", port))
        raw.close()
        gcs.pump(0.5)
        after = link.counters()
        assert after["malformed"] - before["malformed"] >= 2
        assert after["unexpected"] >= 1  # INT_NOPE
        assert runner.is_alive() and loop.frames > 20  # none of it stopped the loop
    finally:
        loop.stop_requested = True
        runner.join(10)
        link.close()
        gcs.close()
        loop.close()
    log = read_records(tmp_path / "events" / "events.jsonl")
    assert log.skipped == 0
    params_log = [r.details for r in log.audits if r.what == "param"]
    assert [(r["name"], r.get("refused") is None) for r in params_log] == [
        ("INT_WRITE_RATE", True),
        ("INT_THRESHOLD", False),
    ]
    commands = {r.details["name"]: r.details for r in log.audits if r.what == "command"}
    assert commands["mark the current scene uninteresting"]["frames_written"] == 10
    assert commands["reset memory"]["result"] == "MAV_RESULT_ACCEPTED"
    resent = [
        r.details
        for r in log.audits
        if r.details.get("result") == "MAV_RESULT_ACCEPTED" and r.details["name"] == "request message"
    ]
    assert [(r["image_index"], [m["msg"] for m in r["mavlink"]]) for r in resent] == [
        (0, ["COMMAND_ACK", "CAMERA_IMAGE_CAPTURED"])
    ]  # the ack, then the capture sent again
    sent = _sent_for(log)
    assert log.events and all(
        {m["msg"] for m in sent[e.frame].messages}
        >= {"CAMERA_IMAGE_CAPTURED", "STATUSTEXT", "NAMED_VALUE_INT"}
        for e in log.events
    )
    assert [sent[e.frame].image_index for e in log.events] == list(range(len(log.events)))
    texts = [text for e in log.events for text in _reassemble(_of_type(sent[e.frame], "STATUSTEXT"))]
    assert len(texts) == len(log.events) and all(t.endswith("not geotagged (no position)") for t in texts)
    assert not any(e.geotag for e in log.events)  # no autopilot on this link: nothing to tag with
    assert all(
        r.image_index is None and {m["msg"] for m in r.messages} == {"NAMED_VALUE_FLOAT"}
        for frame, r in sent.items()
        if frame not in {e.frame for e in log.events}
    )  # INT_SCORE alone


def test_dead_absent_or_slow_peers_never_slow_the_scoring(small_bundle: Path, clip_frames) -> None:
    """Every frame an event and the score streamed at the cap: the most a frame ever sends. Per-frame
    latency with a dead UDP peer, an absent TCP peer or serial device, a TCP peer that never reads,
    stays that of no MAVLink at all; the absent peer's backlog is bounded and its drops counted."""
    frames = clip_frames[:60]
    slow_server = socket.socket()
    slow_server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow_server.bind(("127.0.0.1", 0))
    slow_server.listen(1)
    held = []
    threading.Thread(target=lambda: held.append(slow_server.accept()), daemon=True).start()
    closed_port = free_port()
    peers = {
        "none": None,
        "dead udp": f"udpout:127.0.0.1:{_udp_port()}",
        "absent tcp": f"tcp:127.0.0.1:{closed_port}",
        "absent serial": "/dev/ttyVISMEM_ABSENT,57600",
        "slow tcp": f"tcp:127.0.0.1:{slow_server.getsockname()[1]}",
    }
    loop = OnlineLoop(
        small_bundle, options=LoopOptions(threshold=0.0, min_gap_s=0.0, signal="score", rearm=None)
    )
    params = LiveParameters(loop, stream_hz=5.0)
    medians, counters = {}, {}
    try:
        for frame in frames[:10]:  # warm up onnxruntime
            loop.process(Frame(0, frame, 0.0))
        for name in [*peers, "none"]:  # no MAVLink first and last: the machine's own drift shows
            link = None
            if peers[name]:
                size = (
                    32 if name.startswith("absent") else 256
                )  # a small backlog shows the drops within 60 frames
                link = MavlinkLink(
                    loop, params, MavlinkOptions(peers[name], sysid=1, queue_size=size, reconnect_s=0.2)
                ).start()
            times = []
            for index, frame in enumerate(frames):
                started = time.perf_counter()
                result = loop.process(Frame(index, frame, index / 25))
                times.append(time.perf_counter() - started)
                assert result.event
            if link:
                counters[name] = link.counters()
                link.close()
            medians.setdefault(name, []).append(1e3 * float(np.median(times)))
    finally:
        slow_server.close()
        for connection, _ in held:
            connection.close()
        loop.close()
    baseline = max(medians["none"])
    for name in peers:
        if peers[name]:
            assert medians[name][0] <= 1.3 * baseline + 2.0, (name, medians)
    assert counters["absent tcp"]["open_failures"] >= 1 and counters["absent tcp"]["dropped"] > 0
    assert counters["absent serial"]["open_failures"] >= 1 and counters["absent serial"]["dropped"] > 0
    assert counters["dead udp"]["sent"] > len(frames) and counters["dead udp"]["dropped"] == 0
    print("per-frame median ms:", {name: [round(v, 2) for v in values] for name, values in medians.items()})


def test_link_loss_never_pauses_scoring_and_stale_positions_are_not_used(
    small_bundle: Path, tmp_path: Path, clip_frames
) -> None:
    """The autopilot disappears for several seconds and returns (a fresh process): scoring goes on at
    the same per-frame latency, events in the gap are not geotagged, streams are requested again
    and the positions after it are the new autopilot's."""
    port = _udp_port()
    events_dir = tmp_path / "events"
    loop = OnlineLoop(
        small_bundle,
        options=LoopOptions(threshold=0.0, min_gap_s=0.25, signal="score", rearm=None, events_dir=events_dir),
        vehicle=VehicleState(),
    )
    params = LiveParameters(loop, stream_hz=2.0, geotag_max_age_s=0.5)
    assert loop.vehicle.max_age_s == 0.5
    unlinked = Recorder()  # the same paced frames without any MAVLink: the latency to compare with
    loop.listeners.append(unlinked)
    loop.run(PacedSource(clip_frames, fps=20, seconds=2.0))
    loop.listeners.remove(unlinked)
    link = MavlinkLink(loop, params, MavlinkOptions(f"udpout:127.0.0.1:{port}", heartbeat_gap_s=1.5)).start()
    recorder = Recorder()
    loop.listeners.append(recorder)
    first, second = tmp_path / "autopilot1.jsonl", tmp_path / "autopilot2.jsonl"
    autopilot = start_autopilot(f"udpin:127.0.0.1:{port}", [], first, lifetime=30)
    runner = None
    try:
        deadline = time.monotonic() + 10
        while (
            loop.vehicle.fix() is None and time.monotonic() < deadline
        ):  # the autopilot heard, its position streaming
            time.sleep(0.05)
        assert loop.vehicle.fix() is not None, "no position from the autopilot stand-in"
        assert loop.vehicle.system_id == 1
        runner = _run_in_thread(loop, PacedSource(clip_frames, fps=20, seconds=12.0))
        time.sleep(3.0)
        autopilot.kill()  # gone without a word
        autopilot.wait(5)
        killed = time.time()
        time.sleep(3.5)
        autopilot = start_autopilot(f"udpin:127.0.0.1:{port}", [], second, lifetime=30, offset=100_000)
        restarted = time.time()
        runner.join(20)
        assert not runner.is_alive()
    finally:
        loop.stop_requested = True
        if runner is not None:
            runner.join(5)
        link.close()
        stop_process(autopilot)
        loop.close()
    rows = recorder.rows
    assert len(rows) == 240
    gaps = np.diff([row["clock"] for row in rows])
    # Frames come every 0.05 s; a loop that waited on the dead link would pause for at least the
    # 1.5 s heartbeat gap. 0.5 s (the flood test's bound) leaves room for a loaded 2-core machine.
    assert gaps.max() < 0.5, f"scoring paused for {gaps.max():.3f} s"
    # An idle machine may clock down between frames, so compare with the latency of the same paced
    # frames without MAVLink as well as with the link's healthy phase, whichever is higher.
    reference = max(
        np.median([r["total_ms"] for r in unlinked.rows[5:]]),
        np.median([r["total_ms"] for r in rows if r["wall"] < killed]),
    )
    during = [r["total_ms"] for r in rows if killed + 0.5 < r["wall"] < restarted]
    assert len(during) > 40 and np.median(during) <= 1.3 * reference + 2.0, (reference, np.median(during))
    events = [r for r in rows if r["event"]]
    old = {(p["lat"], p["lon"]) for p in read_record(first) if p["event"] == "position"}
    new = {(p["lat"], p["lon"]) for p in read_record(second) if p["event"] == "position"}
    assert old and new and not old & new

    sent = _sent_for(read_records(events_dir / "events.jsonl"))

    def positions(rows_):
        return [
            (m["lat"], m["lon"]) for r in rows_ for m in _of_type(sent[r["frame"]], "CAMERA_IMAGE_CAPTURED")
        ]

    healthy = [r for r in events if r["wall"] < killed]
    stale = [r for r in events if killed + 0.5 + 0.1 < r["wall"] < restarted]
    back = [r for r in events if r["wall"] > restarted + 2.5]
    assert healthy and all(r["geotagged"] for r in healthy) and set(positions(healthy)) <= old
    assert len(stale) >= 8 and not any(r["geotagged"] for r in stale) and set(positions(stale)) == {(0, 0)}
    assert back and all(r["geotagged"] for r in back) and set(positions(back)) <= new
    for row in stale:  # the STATUSTEXT says why: the position the vehicle state has is too old
        (text,) = _reassemble(_of_type(sent[row["frame"]], "STATUSTEXT"))
        age = float(text.split("not geotagged (position ")[1].split("s old)")[0])
        assert age >= 0.5, text
    requests = [r for r in read_record(second) if r["event"] == "interval"]
    assert {r["message_id"] for r in requests} == {
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    }
    assert all(r["source"] == [1, COMPONENT_ID] for r in requests)
    counters = link.counters()
    assert (
        counters["autopilot_lost"] >= 1 and counters["stream_requests"] >= 2 and counters["stream_acks"] >= 4
    )


# -------------------------------------------------------------------------------------- vismem run + MAVProxy


def _wait_output(process: subprocess.Popen, seconds: float) -> tuple[str, str]:
    try:
        return process.communicate(timeout=seconds)
    except subprocess.TimeoutExpired:
        stop_process(process)
        out, err = process.communicate(timeout=10)
        pytest.fail(f"vismem run did not end in {seconds} s:\n{out}\n{err}")


def test_vismem_run_tags_events_to_mavproxy_through_the_autopilot(
    small_bundle: Path, tmp_path: Path, mavproxy_installed
) -> None:
    """`vismem run` on the sample clip, beside an autopilot that routes to a headless MAVProxy:
    the tlog holds our heartbeats, one geotagged capture per event at exactly the position the
    autopilot sent, the STATUSTEXTs and INT_SCORE values of the logs; MAVProxy lists, reads and
    sets the parameters and its commands are acknowledged; the new writing rate is the one the
    loop used from the frame the events log names, and it is persisted with the state."""
    companion, ground = _udp_port(), _udp_port()
    record = tmp_path / "autopilot.jsonl"
    gcs = MavProxy(tmp_path, f"udpin:127.0.0.1:{ground}").start()
    autopilot = start_autopilot(
        f"udpin:127.0.0.1:{companion}", [f"udpout:127.0.0.1:{ground}"], record, lifetime=60
    )
    bikes = sample_video("bikes.mp4")
    state = tmp_path / "state.npz"
    run = None
    try:
        assert gcs.wait_for("Detected vehicle 1:1 ", 30), gcs.output()  # the ground station is up and logging
    except BaseException:
        gcs.stop()
        stop_process(autopilot)
        raise
    run = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(bikes),
        "--realtime",
        "--state",
        str(state),
        "--events",
        str(tmp_path / "events"),
        "--log",
        str(tmp_path / "frames.jsonl"),
        "--score-rate",
        "4",
        "--event-signal",
        "score",  # raw scores: the small memory recalls a cut's scene one frame later (test_run)
        "--threshold",
        "0.4",
        "--mavlink",
        f"udpout:127.0.0.1:{companion}",
    )
    try:
        assert gcs.wait_for("Detected vehicle 1:191", 30), gcs.output()
        gcs.send("vehicle 1:191", "param fetch")
        assert gcs.wait_for(f"Received {len(PARAMS)} parameters", 10), gcs.output()
        gcs.send(
            "param set INT_WRITE_RATE 2.5",
            "param set INT_THRESHOLD 1500",
            "param fetch INT_MIN_GAP",
            "long MAV_CMD_USER_2 10",
            "long MAV_CMD_DO_SET_SERVO 1 1500",
            "long REQUEST_MESSAGE CAMERA_IMAGE_CAPTURED 0",
        )
        assert gcs.wait_for("INT_MIN_GAP = 1.0", 5), gcs.output()
        out, err = _wait_output(run, 40)
        assert run.returncode == 0, err
        time.sleep(0.5)
    finally:
        stop_process(run)
        gcs.stop()
        stop_process(autopilot)
    rows = read_tlog(gcs.tlog)
    ours = _from_us(rows)
    heartbeats = [r["data"] for r in ours if r["meta"]["type"] == "HEARTBEAT"]
    assert len(heartbeats) >= 8 and {(h["type"], h["autopilot"]) for h in heartbeats} == {(18, 8)}

    log = read_records(tmp_path / "events" / "events.jsonl")
    events, sent_for = log.events, _sent_for(log)
    frames = read_records(tmp_path / "frames.jsonl").frames
    assert len(frames) == 250 and len(events) >= 4 and log.skipped == 0
    captures = [r["data"] for r in ours if r["meta"]["type"] == "CAMERA_IMAGE_CAPTURED"]
    by_index = {}
    for capture in captures:
        by_index.setdefault(capture["image_index"], []).append(capture)
    assert sorted(by_index) == list(range(len(events)))  # one per event, counted from 0 ...
    assert len(by_index[0]) == 2 and all(
        len(v) == 1 for k, v in by_index.items() if k
    )  # ... and the re-sent one
    sent = [p for p in read_record(record) if p["event"] == "position"]
    geotagged = 0
    for event in events:
        (logged,) = _of_type(sent_for[event.frame], "CAMERA_IMAGE_CAPTURED")
        capture = by_index[sent_for[event.frame].image_index][0]
        for field in (
            "lat",
            "lon",
            "alt",
            "relative_alt",
            "time_utc",
            "time_boot_ms",
            "image_index",
            "capture_result",
            "file_url",
        ):
            assert capture[field] == logged[field], field
        assert capture["file_url"] == (tmp_path / "events" / event.image).resolve().as_uri()
        if event.geotag is not None:
            geotagged += 1
            fix = (capture["lat"], capture["lon"], capture["alt"], capture["relative_alt"])
            earlier = [
                (p["lat"], p["lon"], p["alt"], p["relative_alt"])
                for p in sent
                if p["wall"] <= event.wall_time_s
            ]
            assert (
                fix in earlier[-2:]
            )  # the latest the autopilot had sent (or one sent while the frame was logged)
            assert abs(capture["time_utc"] / 1e6 - event.wall_time_s) < 0.5
            assert event.utc_s is not None and abs(event.utc_s - capture["time_utc"] / 1e6) < 0.05
            geotag = event.geotag  # the loop's record and the capture carry the same position
            assert (
                round(geotag.lat_deg * 1e7),
                round(geotag.lon_deg * 1e7),
                round(geotag.alt_m * 1e3),
            ) == fix[:3]
            assert geotag.system_id == 1 and 0 <= geotag.age_s <= 1.0
        else:
            assert (capture["lat"], capture["lon"], capture["alt"]) == (0, 0, 0)
    assert geotagged >= len(events) - 1  # only a frame before the autopilot's first position may lack a fix
    assert LAT0 <= min(c["lat"] for c in captures if c["lat"])

    texts = _reassemble([r["data"] for r in ours if r["meta"]["type"] == "STATUSTEXT"])
    assert texts == [text for e in events for text in _reassemble(_of_type(sent_for[e.frame], "STATUSTEXT"))]
    assert len(texts) == len(events)
    assert all(
        r["data"]["severity"] == mavlink.MAV_SEVERITY_INFO for r in ours if r["meta"]["type"] == "STATUSTEXT"
    )
    ints = [r["data"] for r in ours if r["meta"]["type"] == "NAMED_VALUE_INT"]
    assert [(i["name"], i["value"]) for i in ints] == [("INT_FRAME", e.frame) for e in events]
    streamed = [
        r["data"]["value"]
        for r in ours
        if r["meta"]["type"] == "NAMED_VALUE_FLOAT" and r["data"]["name"] == "INT_SCORE"
    ]
    logged = [
        m["value"]
        for f in frames
        if f.frame in sent_for
        for m in _of_type(sent_for[f.frame], "NAMED_VALUE_FLOAT")
    ]
    assert 30 <= len(logged) <= 45 and streamed == pytest.approx(logged, rel=1e-6)  # 4 Hz over 10 s

    values = [r["data"] for r in ours if r["meta"]["type"] == "PARAM_VALUE"]
    assert {v["param_id"] for v in values} == set(PARAMS) and {v["param_type"] for v in values} == {9}
    writes = [v["param_value"] for v in values if v["param_id"] == "INT_WRITE_RATE"]
    assert writes[-1] == 2.5
    assert [v["param_value"] for v in values if v["param_id"] == "INT_THRESHOLD"][-1] == pytest.approx(
        0.4
    )  # 1500 refused
    acks = {(a["data"]["command"], a["data"]["result"]) for a in ours if a["meta"]["type"] == "COMMAND_ACK"}
    assert acks >= {
        (CMD_MARK_UNINTERESTING, 0),
        (mavlink.MAV_CMD_DO_SET_SERVO, 3),
        (mavlink.MAV_CMD_REQUEST_MESSAGE, 0),
    }

    # The loop used the new writing rate from the frame the events log names: replaying the clip
    # with the same changes at the same frames gives the same scores, and without them others.
    changes = [
        {**r.details, "after_frame": r.after_frame}
        for r in log.audits
        if r.what in ("param", "command")
        and r.details.get("result", "MAV_RESULT_ACCEPTED") == "MAV_RESULT_ACCEPTED"
        and not r.details.get("refused")
        and r.details.get("name") != "request message"
    ]
    assert [r.get("name") for r in changes] in (
        ["INT_WRITE_RATE", "mark the current scene uninteresting"],
        ["mark the current scene uninteresting", "INT_WRITE_RATE"],
    )
    assert any(
        r.what == "link" and r.details["note"] == "streams requested (autopilot heard)" for r in log.audits
    )
    bundle = load_bundle(small_bundle)
    extractor = FeatureExtractor(bundle)
    tuned, untouched = (
        MemoryEngine(bundle, bundle.initial_state()),
        MemoryEngine(bundle, bundle.initial_state()),
    )
    features, scores, plain = [], [], []
    with open_source(bikes) as source:
        for frame in source:
            features.append(extractor(frame.image))
            scores.append(tuned.observe(features[-1]).score)
            plain.append(untouched.observe(features[-1]).score)
            for change in changes:
                if change["after_frame"] == frame.index:
                    if change["name"] == "INT_WRITE_RATE":
                        tuned.writing_rate = change["value"]
                    else:
                        for feature in features[-10:]:
                            tuned.write(feature)
    logged_scores = np.array([f.score for f in frames])
    np.testing.assert_allclose(scores, logged_scores, atol=1e-4)
    first_change = min(r["after_frame"] for r in changes)
    assert first_change < 240 and np.abs(np.array(plain) - logged_scores)[first_change + 1 :].max() > 1e-3

    saved = load_state(state).extra
    assert saved["frames"] == 250 and saved["params"]["INT_WRITE_RATE"] == 2.5
    assert "mavlink   udpout" in out and "dropped 0" in out
    resumed = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(bikes),
        "--state",
        str(state),
        "--max-frames",
        "2",
    )
    out, err = _wait_output(resumed, 60)
    restored = next(
        line for line in out.splitlines() if line.startswith("parameters: restored from the state")
    )
    assert resumed.returncode == 0 and "INT_WRITE_RATE=2.5" in restored and "INT_STREAM_HZ=4" in restored, (
        out + err
    )


def test_signed_link_accepts_the_right_key_end_to_end_and_rejects_others(
    small_bundle: Path, tmp_path: Path, mavproxy_installed
) -> None:
    """Everything signed: vismem (key file), the autopilot and MAVProxy share one passphrase; MAVProxy's
    PARAM_SET is applied. A peer with the wrong key and an unsigned one, routed in by the same
    autopilot, are rejected: their PARAM_SETs and commands change nothing and get no answer."""
    companion, ground, extra = _udp_port(), _udp_port(), _udp_port()
    record = tmp_path / "autopilot.jsonl"
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY + "\n")
    gcs = MavProxy(tmp_path, f"udpin:127.0.0.1:{ground}").start(f"signing key {KEY}")
    autopilot = start_autopilot(
        f"udpin:127.0.0.1:{companion}",
        [f"udpout:127.0.0.1:{ground}", f"udpin:127.0.0.1:{extra}"],
        record,
        key=KEY,
        lifetime=60,
    )
    state = tmp_path / "state.npz"
    try:
        assert gcs.wait_for("Detected vehicle 1:1 ", 30), gcs.output()  # the ground station is up and logging
    except BaseException:
        gcs.stop()
        stop_process(autopilot)
        raise
    run = _vismem(
        "run",
        "--bundle",
        str(small_bundle),
        "--source",
        str(sample_video("bikes.mp4")),
        "--realtime",
        "--max-frames",
        "150",
        "--state",
        str(state),
        "--events",
        str(tmp_path / "events"),
        "--mavlink",
        f"udpout:127.0.0.1:{companion}",
        "--mavlink-key",
        str(key_file),
    )
    rogue = Peer(f"udpout:127.0.0.1:{extra}", sysid=254, key=load_key("not the key"))
    stranger = Peer(f"udpout:127.0.0.1:{extra}", sysid=253)
    try:
        assert gcs.wait_for("Detected vehicle 1:191", 30), gcs.output()
        gcs.send("vehicle 1:191", "param fetch")
        assert gcs.wait_for(f"Received {len(PARAMS)} parameters", 10), gcs.output()
        for peer, value in ((rogue, 5.0), (stranger, 7.0)):
            peer.heartbeat()
            peer.mav.param_set_send(1, COMPONENT_ID, b"INT_MIN_GAP", value, mavlink.MAV_PARAM_TYPE_REAL32)
            peer.mav.command_long_send(1, COMPONENT_ID, CMD_RESET_MEMORY, 0, 0, 0, 0, 0, 0, 0, 0)
        heard = rogue.pump(0.5) + stranger.pump(0.5)
        gcs.send("param set INT_MIN_GAP 2")
        for peer in (rogue, stranger):
            peer.heartbeat()
            peer.mav.param_request_read_send(1, COMPONENT_ID, b"INT_MIN_GAP", -1)
        heard += rogue.pump(1.0) + stranger.pump(0.5)
        out, err = _wait_output(run, 40)
        assert run.returncode == 0, err
    finally:
        stop_process(run)
        gcs.stop()
        stop_process(autopilot)
        rogue.close()
        stranger.close()
    rows = read_tlog(gcs.tlog)
    ours = _from_us(rows)
    assert len(ours) > 20 and len([r for r in ours if r["meta"]["type"] == "HEARTBEAT"]) >= 4
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(gcs.tlog))
    flags = []
    while (message := log.recv_match()) is not None:
        if (message.get_srcSystem(), message.get_srcComponent()) == (1, COMPONENT_ID):
            flags.append(message._header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
    assert flags and all(flags), "every message vismem sent is signed"
    values = [
        r["data"]["param_value"]
        for r in ours
        if r["meta"]["type"] == "PARAM_VALUE" and r["data"]["param_id"] == "INT_MIN_GAP"
    ]
    assert values[-1] == 2.0 and 5.0 not in values and 7.0 not in values
    changes = [
        r.details
        for r in read_records(tmp_path / "events" / "events.jsonl").audits
        if r.what in ("param", "command")
    ]
    assert [(r["name"], r["value"], r["source"]) for r in changes] == [("INT_MIN_GAP", 2.0, [255, 230])]
    assert load_state(state).extra["params"]["INT_MIN_GAP"] == 2.0
    assert not any(
        m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")
        and m.get_srcComponent() == COMPONENT_ID
        and getattr(m, "target_system", 0) in (253, 254)
        for m in heard
    )
    assert not any(m.get_type() == "PARAM_VALUE" and m.param_value in (5.0, 7.0) for m in heard)
    rejected = int(out.split("rejected ")[1].split()[0])
    assert rejected >= 6, (
        out
    )  # 2 PARAM_SET, 2 COMMAND_LONG, 2 PARAM_REQUEST_READ; their HEARTBEATs are let through
    assert "signed" in out


def test_a_threshold_and_k_tuned_on_another_event_signal_are_not_restored(small_bundle: Path) -> None:
    """INT_THRESHOLD and INT_THR_K are on the event signal's scale: tuned on another signal (states from
    before the signal was recorded were tuned on the rise, the default then) they are left out, said
    in one line, and the run derives its threshold at its own k; the other tuned parameters stay."""
    from vismem.tools.run import build_parser, checkpoint_extra, live_parameters, loop_options

    args = build_parser().parse_args(["--bundle", str(small_bundle), "--source", "x.mp4"])
    bundle = load_bundle(small_bundle)
    tuned = {"INT_THRESHOLD": 0.3, "INT_THR_K": 7.0, "INT_WRITE_RATE": 2.5}
    for saved, restored in (
        ({"score": bundle.score_key, "params": tuned}, False),
        ({"score": bundle.score_key, "signal": "rise", "params": tuned}, False),
        ({"score": bundle.score_key, "signal": "cell_rise3", "params": tuned}, False),
        ({"score": bundle.score_key, "signal": EventSignal().name, "params": tuned}, True),
    ):
        printed: list[str] = []
        loop = OnlineLoop(bundle, options=loop_options(args))
        assert loop.detector.signal.name == EventSignal().name
        params = live_parameters(loop, args, saved, out=printed.append)
        assert loop.memory.writing_rate == 2.5, saved
        if restored:
            assert loop.detector.threshold == pytest.approx(0.3) and loop.detector.k == 7.0
        else:
            assert loop.detector.threshold_source == "adaptive" and loop.detector.k == DEFAULT_K
            tuned_on = saved.get("signal", "rise")  # a state from before the record: the rise
            line = (
                f"parameters: the state's INT_THRESHOLD and INT_THR_K were tuned on the {tuned_on} signal, "
            )
            assert f"{line}this run's is {EventSignal().name}: not restored" in printed, printed
        # what the run saves records the signal its parameters are tuned on
        assert checkpoint_extra(loop, params)["signal"] == EventSignal().name


def test_a_threshold_tuned_for_another_score_mode_is_not_restored(small_bundle: Path) -> None:
    """States from before score modes (scored the paper's way), from before the score key (the mode
    alone) or from another score keep their other tuned parameters, but their INT_THRESHOLD is on
    another scale: the threshold is derived instead."""
    from vismem.tools.run import build_parser, live_parameters, loop_options

    args = build_parser().parse_args(["--bundle", str(small_bundle), "--source", "x.mp4"])
    bundle = load_bundle(small_bundle)
    assert bundle.memory.score == "top_k_density"
    tuned = {"INT_THRESHOLD": 0.3, "INT_WRITE_RATE": 2.5}
    signal = EventSignal().name  # tuned on this run's signal (the next test: another signal)
    for saved, threshold in (
        ({"signal": signal, "params": tuned}, None),
        ({"score": "global", "signal": signal, "params": tuned}, None),
        ({"score": "top_k_density", "signal": signal, "params": tuned}, None),
        ({"score": "top_k_density top-3 border 0", "signal": signal, "params": tuned}, None),
        ({"score": bundle.score_key, "signal": signal, "params": tuned}, 0.3),
    ):
        printed: list[str] = []
        loop = OnlineLoop(bundle, options=loop_options(args))
        live_parameters(loop, args, saved, out=printed.append)
        assert loop.detector.threshold == pytest.approx(threshold) and loop.memory.writing_rate == 2.5, saved
        assert loop.detector.threshold_source == ("explicit" if threshold else "adaptive")
        assert any(
            f"INT_THRESHOLD was tuned for the {saved.get('score', 'global')} score" in line
            for line in printed
        ) == (threshold != 0.3)
