"""Seeded fuzz of the MAVLink input (docs/design.md section 6): a few hundred random and mutated
datagrams - random bytes, valid frames of every message type with random fields, wrong CRCs,
truncated frames, flipped bits, frames signed with the right key, with a wrong key, replayed or
stale - sent on loopback UDP to a signed link beside a loop scoring a paced source.

The link keeps running and answering, the loop keeps scoring, no handler fails, the counters
count what came, and nothing unsigned or badly signed claimed the autopilot's identity.
"""

from __future__ import annotations

import math
import os
import random
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from mavlink_peers import Peer, mavlink  # noqa: E402
from media import free_port, sample_video  # noqa: E402
from paced import PacedSource, Recorder  # noqa: E402

from vismem.core.sources import open_source  # noqa: E402
from vismem.runtime.loop import LoopOptions, OnlineLoop  # noqa: E402
from vismem.runtime.mavlink import COMPONENT_ID, MavlinkLink, MavlinkOptions, load_key  # noqa: E402
from vismem.runtime.mavlink.transport import DEFAULT_SYSID  # noqa: E402
from vismem.runtime.mavlink_params import LiveParameters  # noqa: E402

SEED = 20240614
DATAGRAMS = 400
KEY = load_key("vismem-fuzz-key")
WRONG_KEY = load_key("not the fuzz key")
#: The messages the link handles, drawn more often than the other ~350 of the dialect.
HANDLED = (
    "HEARTBEAT",
    "GLOBAL_POSITION_INT",
    "SYSTEM_TIME",
    "COMMAND_ACK",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "COMMAND_LONG",
    "COMMAND_INT",
    "RADIO_STATUS",
)
_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}


@pytest.fixture(scope="module")
def clip_frames() -> list[np.ndarray]:
    with open_source(sample_video("bikes.mp4"), frame_range=(0, 30)) as source:
        return [frame.image for frame in source]


def _value(rng: random.Random, kind: str, length: int):
    """A random value of a MAVLink field: edge cases often, anything in the type's range otherwise."""
    if kind == "char":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(length + 1)))
    if length:
        return [_value(rng, kind, 0) for _ in range(length)]
    if kind in ("float", "double"):
        return rng.choice([0.0, -1.0, 1.0, math.nan, math.inf, -math.inf, rng.uniform(-1e6, 1e6), 3e38])
    low, high = _RANGES[kind]
    return rng.choice([low, high, 0, 1, rng.randint(low, high)])


def _random_message(rng: random.Random, sysid: int):
    """A message of a random type (the handled ones most often) with random fields, often addressed
    to this component (or all components of the system)."""
    name = rng.choice(HANDLED) if rng.random() < 0.7 else None
    classes = list(mavlink.mavlink_map.values())
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message") if name else rng.choice(classes)
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    values = {field: _value(rng, kind, lengths[field]) for field, kind in zip(cls.fieldnames, cls.fieldtypes)}
    if "target_system" in values and rng.random() < 0.7:
        values["target_system"] = rng.choice([sysid, sysid, 0])
    if "target_component" in values and rng.random() < 0.7:
        values["target_component"] = rng.choice([COMPONENT_ID, COMPONENT_ID, 0])
    if cls is mavlink.MAVLink_param_set_message and rng.random() < 0.5:
        values["param_id"] = rng.choice([b"INT_MIN_GAP", b"INT_WRITE_RATE", b"INT_BUDGET"])
    return cls(*values.values())


class _Encoders:
    """Packers: unsigned, signed with the link's key, with a wrong key, and with a stale timestamp."""

    def __init__(self) -> None:
        now = int((time.time() - 1420070400) * 1e5)
        self.plain = mavlink.MAVLink(None)
        self.right = self._signed(KEY, 2, now)
        self.wrong = self._signed(WRONG_KEY, 0, 2**48 - 1000)  # a wrong key claiming a far-future time
        self.stale = self._signed(KEY, 3, now - 200 * 100_000)  # a new stream more than a minute old

    @staticmethod
    def _signed(key: bytes, link_id: int, timestamp: int):
        encoder = mavlink.MAVLink(None)
        encoder.signing.secret_key = key
        encoder.signing.sign_outgoing = True
        encoder.signing.link_id = link_id
        encoder.signing.timestamp = timestamp
        return encoder

    def pack(self, encoder, message, system: int, component: int) -> bytes:
        encoder.srcSystem, encoder.srcComponent = system, component
        try:
            buffer = bytes(message.pack(encoder, force_mavlink1=False))
        except Exception:  # a value the field cannot hold (struct.error, an encoding): packed as zeros
            buffer = b""
        encoder.seq = (encoder.seq + 1) % 256
        return buffer


def _datagrams(rng: random.Random, sysid: int) -> tuple[list[bytes], Counter[str]]:
    """The fuzz input, and how many datagrams of each kind it holds."""
    encoders, kinds, out = _Encoders(), Counter(), []
    right_sent: list[bytes] = []
    while len(out) < DATAGRAMS:
        kind = rng.choice(
            ["random", "right", "plain", "wrong", "crc", "truncated", "bits", "replay", "stale", "joined"]
        )
        message = _random_message(rng, sysid)
        system, component = rng.randrange(1, 256), rng.randrange(256)
        if message.get_type() == "HEARTBEAT":
            if kind == "right":
                component = 190  # a signed HEARTBEAT from component 1 would rightly name the autopilot
            elif rng.random() < 0.5:  # an autopilot's HEARTBEAT, unsigned or badly signed: a spoof
                component, message.type, message.autopilot = 1, mavlink.MAV_TYPE_QUADROTOR, 3
        if kind == "wrong" and rng.random() < 0.3:
            system, component = 255, 190  # the ground station's own stream (link 0), far in the future
        if kind == "random":
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind in ("right", "plain", "wrong", "stale"):
            data = encoders.pack(getattr(encoders, kind), message, system, component)
            if kind == "right":
                right_sent.append(data)
        elif kind == "replay":
            data = rng.choice(right_sent) if right_sent else b""
        else:
            data = encoders.pack(encoders.plain, message, system, component)
            if kind == "crc" and len(data) > 12:
                data = data[:-2] + bytes([data[-2] ^ 0x5A, data[-1]])
            elif kind == "truncated" and len(data) > 2:
                data = data[: rng.randrange(1, len(data))]
            elif kind == "bits" and data:
                mutable = bytearray(data)
                for _ in range(rng.randint(1, 3)):
                    mutable[rng.randrange(len(mutable))] ^= 1 << rng.randrange(8)
                data = bytes(mutable)
            elif kind == "joined":
                other = encoders.pack(encoders.right, _random_message(rng, sysid), system, 190)
                data = data + other
        if data:
            out.append(data)
            kinds[kind] += 1
    return out, kinds


def test_random_and_mutated_frames_never_stop_the_link_or_the_loop(
    small_bundle: Path, tmp_path: Path, clip_frames
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    loop = OnlineLoop(small_bundle, options=LoopOptions(events_dir=tmp_path / "events"))
    params = LiveParameters(loop, stream_hz=2.0)
    link = MavlinkLink(loop, params, MavlinkOptions(f"udpin:127.0.0.1:{port}", key=KEY)).start()
    recorder = Recorder()
    loop.listeners.append(recorder)
    gcs = Peer(f"udpout:127.0.0.1:{port}", key=KEY)
    gcs.mav.signing.link_id = 0  # the stream the far-future wrong-key packets claim
    runner = threading.Thread(target=loop.run, args=(PacedSource(clip_frames, 10, 60),), daemon=True)
    datagrams, kinds = _datagrams(random.Random(SEED), DEFAULT_SYSID)
    runner.start()
    try:
        heard = gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == COMPONENT_ID, 10)
        assert heard is not None and heard.get_signed(), "no signed heartbeat from the link"
        started = time.perf_counter()
        for index, data in enumerate(datagrams):  # ~200 per second
            gcs.conn.write(data)
            if index % 20 == 19:
                gcs.pump(0.1)
        gcs.pump(0.5)
        ended = time.perf_counter()
        before = link.counters()["sent_PARAM_VALUE"] if "sent_PARAM_VALUE" in link.counters() else 0
        gcs.mav.param_request_read_send(DEFAULT_SYSID, COMPONENT_ID, b"INT_STREAM_HZ", -1)
        answer = gcs.wait(
            lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "INT_STREAM_HZ" and m.get_signed(), 5
        )
        assert answer is not None, "the link stopped answering after the fuzz"
        assert runner.is_alive() and all(thread.is_alive() for thread in link.transport._threads)
    finally:
        loop.stop_requested = True
        runner.join(10)
        link.close()
        gcs.close()
        loop.close()
    counters = link.counters()
    scored = [row["clock"] for row in recorder.rows if started <= row["clock"] <= ended]
    gaps = np.diff([started, *scored, ended])
    assert gaps.max() <= 0.5, f"the loop paused {gaps.max():.2f} s under the fuzz"
    assert counters["errors"] == 0, "a handler failed on fuzzed input (see the log)"
    assert counters["link_errors"] == 0, "reading fuzzed input raised"
    counted = counters["received"] + counters["malformed"] + counters["rejected"] + counters["unexpected"]
    assert counted >= 0.9 * len(datagrams), (counted, kinds, counters)
    # everything signed with a wrong key, stale or replayed, and everything unsigned but a HEARTBEAT
    # or RADIO_STATUS, is rejected; bit flips and joined frames add some more
    assert counters["rejected"] >= 0.8 * (kinds["wrong"] + kinds["stale"] + kinds["replay"]), (
        kinds,
        counters,
    )
    assert counters["malformed"] >= 0.5 * (kinds["crc"] + kinds["random"]), (kinds, counters)
    assert link.vehicle.system_id is None and link.transport.sysid == DEFAULT_SYSID
    assert link.autopilot.sysid_source == "default"
    assert counters["sent_PARAM_VALUE"] > before
    print(
        "fuzz input:",
        dict(kinds),
        "counted:",
        {k: counters[k] for k in ("received", "malformed", "rejected")},
    )
