"""A command flood on the MAVLink link never blinds the loop (docs/design.md section 6).

A ground station (or anyone on an unsigned link) sends MAV_CMD_USER_1 (reset the memory) 100
times a second for 4 s to a loop scoring a paced 10 FPS source with the default bundle, whose
reset once cost more than a frame: frames keep being scored (never more than 0.5 s apart),
every command gets its COMMAND_ACK (the excess MAV_RESULT_TEMPORARILY_REJECTED), the events log
holds a handful of counted audit records instead of one per command, and a stop request in the
middle of a flood is honoured within 2 s. Loopback only, every wait bounded.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from mavlink_peers import Peer, mavlink  # noqa: E402
from media import free_port, sample_video  # noqa: E402
from paced import PacedSource, Recorder  # noqa: E402

from vismem.core.sources import Frame, open_source  # noqa: E402
from vismem.runtime.loop import LoopOptions, OnlineLoop, Posted  # noqa: E402
from vismem.runtime.mavlink import (  # noqa: E402
    CMD_MARK_UNINTERESTING,
    CMD_RESET_MEMORY,
    COMPONENT_ID,
    MavlinkLink,
    MavlinkOptions,
)
from vismem.runtime.mavlink.protocol import LOOP_COMMANDS  # noqa: E402
from vismem.runtime.mavlink_params import LiveParameters  # noqa: E402
from vismem.runtime.records import read_records  # noqa: E402

SYSID = 7
FLOOD = 400  # resets ...
FLOOD_S = 4.0  # ... in this many seconds


@pytest.fixture(scope="module")
def clip_frames() -> list[np.ndarray]:
    with open_source(sample_video("bikes.mp4"), frame_range=(0, 50)) as source:
        return [frame.image for frame in source]


class Flooded:
    """A loop on the default bundle scoring a paced 10 FPS source on its own thread, a link on
    loopback UDP, and a ground station peer that floods it."""

    def __init__(self, bundle: Path, events: Path, frames: list[np.ndarray], seconds: float) -> None:
        self.port = free_port(socket.SOCK_DGRAM)
        self.loop = OnlineLoop(bundle, options=LoopOptions(events_dir=events))
        self.params = LiveParameters(self.loop, stream_hz=0.0)
        options = MavlinkOptions(f"udpin:127.0.0.1:{self.port}", sysid=SYSID)
        self.link = MavlinkLink(self.loop, self.params, options).start()
        self.recorder = Recorder()
        self.loop.listeners.append(self.recorder)
        self.gcs = Peer(f"udpout:127.0.0.1:{self.port}")
        self.returned_at: float | None = None
        self.runner = threading.Thread(
            target=self._run, args=(PacedSource(frames, 10, seconds),), daemon=True
        )
        self.acks: list = []

    def _run(self, source: PacedSource) -> None:
        self.loop.run(source)
        self.returned_at = time.perf_counter()

    def start(self) -> None:
        self.runner.start()
        heard = self.gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == SYSID, 10)
        assert heard is not None, "the link never answered"
        deadline = time.monotonic() + 10
        while len(self.recorder.rows) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)

    def flood(self, count: int, seconds: float, stop_after: float | None = None) -> float | None:
        """Send ``count`` resets evenly over ``seconds`` while collecting the ACKs; with ``stop_after``,
        request the loop's stop that many seconds in (as SIGTERM does) and return when."""
        started = time.perf_counter()
        stopped_at = None
        for index in range(count):
            due = started + index * seconds / count
            while time.perf_counter() < due:
                self._collect(min(0.005, max(0.0, due - time.perf_counter())))
            self.gcs.mav.command_long_send(SYSID, COMPONENT_ID, CMD_RESET_MEMORY, 0, 0, 0, 0, 0, 0, 0, 0)
            if stop_after is not None and stopped_at is None and time.perf_counter() - started >= stop_after:
                stopped_at = time.perf_counter()
                self.loop.stop_requested = True
        return stopped_at

    def _collect(self, seconds: float) -> None:
        for message in self.gcs.pump(seconds):
            if message.get_type() == "COMMAND_ACK" and message.get_srcSystem() == SYSID:
                self.acks.append(message)

    def collect_acks(self, expected: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while len(self.acks) < expected and time.monotonic() < deadline:
            self._collect(0.1)

    def close(self) -> None:
        self.loop.stop_requested = True
        self.runner.join(10)
        self.link.close()
        self.gcs.close()
        self.loop.close()


def test_a_reset_flood_never_blinds_the_loop(default_bundle: Path, tmp_path: Path, clip_frames) -> None:
    """400 resets in 4 s: frames keep coming at 10 FPS, every reset is acknowledged (the excess
    TEMPORARILY_REJECTED), a reset that runs is merged or rate-limited, the log aggregates."""
    flooded = Flooded(default_bundle, tmp_path / "events", clip_frames, seconds=30)
    try:
        flooded.start()
        started = time.perf_counter()
        flooded.flood(FLOOD, FLOOD_S)
        flooded.collect_acks(FLOOD, timeout=5)
        ended = time.perf_counter()
        assert flooded.runner.is_alive()
    finally:
        flooded.close()
    scored = [row["clock"] for row in flooded.recorder.rows if started <= row["clock"] <= ended]
    gaps = np.diff([started, *scored, ended])
    assert len(scored) >= 10 * (ended - started) * 0.8 and gaps.max() <= 0.5, (
        f"{len(scored)} frames scored in {ended - started:.1f} s, the longest gap {gaps.max():.2f} s"
    )
    results = [ack.result for ack in flooded.acks if ack.command == CMD_RESET_MEMORY]
    accepted = results.count(mavlink.MAV_RESULT_ACCEPTED)
    rejected = results.count(mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
    interval = LOOP_COMMANDS[CMD_RESET_MEMORY].min_interval_s
    assert len(results) == FLOOD and accepted + rejected == FLOOD, (len(results), accepted, rejected)
    assert 1 <= accepted <= FLOOD_S / interval + 2
    audits = [
        record
        for record in read_records(tmp_path / "events" / "events.jsonl").audits
        if record.what == "command" and record.details["command"] == CMD_RESET_MEMORY
    ]
    assert sum(record.details.get("count", 1) for record in audits) == FLOOD
    assert len(audits) <= 4 * (FLOOD_S + 2), f"{len(audits)} audit records for {FLOOD} commands"
    assert {record.details["result"] for record in audits} == {
        "MAV_RESULT_ACCEPTED",
        "MAV_RESULT_TEMPORARILY_REJECTED",
    }
    counters = flooded.link.counters()
    assert counters["commands"] == accepted and counters["busy"] == rejected
    print(
        f"{FLOOD} resets in {FLOOD_S:g} s: {len(scored)} frames scored in {ended - started:.1f} s, "
        f"longest gap {gaps.max():.3f} s; {accepted} accepted, {rejected} TEMPORARILY_REJECTED; "
        f"{len(audits)} audit records"
    )


def test_a_stop_request_is_honoured_within_2_s_mid_flood(
    default_bundle: Path, tmp_path: Path, clip_frames
) -> None:
    """SIGTERM sets ``stop_requested``: in the middle of a reset flood the loop returns within 2 s."""
    flooded = Flooded(default_bundle, tmp_path / "events", clip_frames, seconds=30)
    try:
        flooded.start()
        stopped_at = flooded.flood(FLOOD, FLOOD_S, stop_after=FLOOD_S / 2)
        flooded.runner.join(5)
        assert stopped_at is not None and flooded.returned_at is not None, "the loop did not stop"
        assert flooded.returned_at - stopped_at <= 2.0, (
            f"stopped {flooded.returned_at - stopped_at:.2f} s late"
        )
        print(f"stop honoured {flooded.returned_at - stopped_at:.3f} s after it was requested mid-flood")
    finally:
        flooded.close()


# ---------------------------------------------------------------------------------------------- the seams


class _Counting:
    def __init__(self) -> None:
        self.runs = 0

    def __call__(self) -> int:
        self.runs += 1
        return self.runs


def test_identical_pending_requests_run_once_and_every_caller_hears(small_bundle: Path) -> None:
    """Ten resets waiting are one reset: the first is queued, the nine others merged into it, and
    each of the ten gets the outcome of the one run."""
    loop = OnlineLoop(small_bundle)
    action, heard = _Counting(), []
    posted = [
        loop.post(action, merge_key="reset", done=lambda outcome, error: heard.append((outcome, error)))
        for _ in range(10)
    ]
    other = _Counting()
    assert loop.post(other) is Posted.QUEUED
    assert posted == [Posted.QUEUED] + [Posted.MERGED] * 9
    assert loop.drain_requests() == 2 and action.runs == 1 and other.runs == 1
    assert heard == [(1, None)] * 10
    assert loop.post(action, merge_key="reset") is Posted.QUEUED  # nothing waits any more: a new request
    loop.close()


def test_the_request_queue_is_bounded_and_a_drain_is_short(small_bundle: Path) -> None:
    """A full queue refuses; one drain runs at most DRAIN_MAX_REQUESTS (the rest the next time), and
    none once a stop is requested; a failing request is reported to its caller, the rest still run."""
    from vismem.runtime.loop import DRAIN_MAX_REQUESTS, MAX_PENDING_REQUESTS

    loop = OnlineLoop(small_bundle)
    action = _Counting()
    assert all(loop.post(action) is Posted.QUEUED for _ in range(MAX_PENDING_REQUESTS))
    assert loop.post(action) is Posted.REFUSED and loop.post(action, merge_key="x") is Posted.REFUSED
    assert loop.drain_requests() == DRAIN_MAX_REQUESTS and action.runs == DRAIN_MAX_REQUESTS
    assert loop.post(action) is Posted.QUEUED  # room again
    slow = lambda: time.sleep(0.03)  # noqa: E731
    loop.drain_requests(max_requests=1000, max_s=10)  # empty it
    for _ in range(10):
        loop.post(slow)
    assert loop.drain_requests(max_requests=1000, max_s=0.05) <= 3  # bounded in time as well
    loop.stop_requested = True
    assert loop.drain_requests() == 0
    loop.stop_requested = False
    loop.drain_requests(max_requests=1000, max_s=10)
    failures = []

    def fail() -> None:
        raise RuntimeError("boom")

    loop.post(fail, done=lambda outcome, error: failures.append(str(error)))
    loop.post(action)
    runs = action.runs
    assert loop.drain_requests() == 2 and failures == ["boom"] and action.runs == runs + 1
    loop.close()


def test_a_reset_refills_the_memory_in_ram_without_the_disk(
    small_bundle: Path, clip_frames, monkeypatch
) -> None:
    """After frames were learned, a reset gives exactly the bundle's initial memory and the same scores
    as a fresh engine, without reading the bundle again and without rebinding the graphs' inputs."""
    from vismem.runtime.engine import MemoryEngine

    loop = OnlineLoop(small_bundle)
    loop.prepare_reset()
    bound = dict(loop.memory._bound)
    fresh = MemoryEngine(loop.bundle, loop.bundle.initial_state())
    initial = loop.bundle.initial_state()
    monkeypatch.setattr(
        type(loop.bundle), "initial_state", lambda self: pytest.fail("the bundle was read again")
    )
    for index, image in enumerate(clip_frames[:8]):
        loop.process(Frame(index, image, index / 10))
    assert not np.array_equal(loop.memory.state().memory, initial.memory)
    loop.reset_memory()
    assert all(loop.memory._bound[name] is value for name, value in bound.items())
    state = loop.memory.state()
    np.testing.assert_array_equal(state.usage_complement, fresh.state().usage_complement)
    np.testing.assert_allclose(state.memory, fresh.state().memory, atol=1e-6)
    np.testing.assert_array_equal(
        loop.memory._memory.resident.spectrum, fresh._memory.resident.spectrum
    )  # bit for bit
    feature = loop.extractor(clip_frames[20])
    assert loop.memory.observe(feature).score == pytest.approx(fresh.observe(feature).score, abs=1e-6)
    loop.close()


def test_rate_limit_and_merge_over_the_link(small_bundle: Path, tmp_path: Path) -> None:
    """Against a loop that is busy (not draining): a second MARK_UNINTERESTING within its interval is
    TEMPORARILY_REJECTED at once; one after the interval is merged into the one still waiting; when the
    loop drains, the command runs once and both waiting commands are ACCEPTED."""
    port = free_port(socket.SOCK_DGRAM)
    loop = OnlineLoop(small_bundle, options=LoopOptions(events_dir=tmp_path / "events"))
    link = MavlinkLink(
        loop, LiveParameters(loop, stream_hz=0.0), MavlinkOptions(f"udpin:127.0.0.1:{port}", sysid=SYSID)
    )
    link.start()
    gcs = Peer(f"udpout:127.0.0.1:{port}")
    calls = []
    loop.mark_uninteresting = lambda frames=None: calls.append(frames) or 0
    interval = LOOP_COMMANDS[CMD_MARK_UNINTERESTING].min_interval_s

    def ack(timeout: float = 3.0):
        return gcs.wait(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == CMD_MARK_UNINTERESTING, timeout
        )

    def send() -> None:
        gcs.mav.command_long_send(SYSID, COMPONENT_ID, CMD_MARK_UNINTERESTING, 0, 5, 0, 0, 0, 0, 0, 0)

    try:
        assert gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 5) is not None
        send()
        send()
        refused = ack()
        assert refused is not None and refused.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        time.sleep(interval + 0.1)
        send()
        assert ack(0.5) is None  # waiting for the loop
        assert loop.drain_requests() >= 1 and calls == [5]
        results = [ack(), ack()]
        assert [a.result if a else None for a in results] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    finally:
        link.close()
        gcs.close()
        loop.close()
    counters = link.counters()
    assert counters["busy"] == 1 and counters["merged"] == 1 and counters["commands"] == 2


def test_identical_audits_within_a_second_are_one_counted_record() -> None:
    """The first audit of a kind is written at once, identical ones within the next second are one
    record with their count when that second is over; a different audit is its own record."""
    from vismem.runtime.mavlink.audit import AuditAggregator

    now = [100.0]
    written: list[tuple[str, dict]] = []
    audits = AuditAggregator(lambda what, **details: written.append((what, details)), clock=lambda: now[0])
    for step in range(10):
        now[0] = 100.0 + step * 0.05
        audits.audit("command", name="reset memory", result="MAV_RESULT_TEMPORARILY_REJECTED")
    audits.audit("param", name="INT_MIN_GAP", value=2.0)
    assert written == [
        ("command", {"name": "reset memory", "result": "MAV_RESULT_TEMPORARILY_REJECTED"}),
        ("param", {"name": "INT_MIN_GAP", "value": 2.0}),
    ]
    audits.flush(100.9)
    assert len(written) == 2  # the second is not over yet
    audits.flush(101.0)
    assert written[2] == (
        "command",
        {"name": "reset memory", "result": "MAV_RESULT_TEMPORARILY_REJECTED", "count": 9, "over_s": 0.4},
    )
    audits.flush(102.0)
    assert len(written) == 3  # the param audit had no repeats: nothing more
    now[0] = 102.0
    audits.audit("command", name="reset memory", result="MAV_RESULT_TEMPORARILY_REJECTED")
    audits.audit("command", name="reset memory", result="MAV_RESULT_TEMPORARILY_REJECTED")
    audits.close()  # the counted one is written; afterwards every audit is written as it comes
    audits.audit("link", note="x")
    audits.audit("link", note="x")
    assert [entry[1].get("count") for entry in written[3:]] == [None, 1, None, None]
