"""The MAVLink component beside the online loop: wires the transport, the protocol and the
messages together, and is the loop's frame listener."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from vismem.runtime.mavlink.audit import AuditAggregator
from vismem.runtime.mavlink.messages import describe, event_messages, heartbeat, score_value
from vismem.runtime.mavlink.protocol import Autopilot, Captures, Protocol
from vismem.runtime.mavlink.transport import COMPONENT_ID, MavlinkOptions, Transport
from vismem.runtime.mavlink_params import LiveParameters
from vismem.runtime.records import MessageRecord
from vismem.runtime.vehicle import VehicleState

if TYPE_CHECKING:
    from vismem.runtime.loop import FrameResult

__all__ = ["MavlinkLink"]


class MavlinkLink:
    """One MAVLink 2 component (191) on one link, a frame listener of an
    :class:`~vismem.runtime.loop.OnlineLoop`.

    ``loop`` needs ``post``, ``audit``, ``publish``, ``prepare_reset``, ``reset_memory``,
    ``mark_uninteresting``, ``listeners`` and ``vehicle`` (a loop built without a VehicleState
    gets one here: the link is its position source), and may have ``first_image_index`` (where
    this run's CAMERA_IMAGE_CAPTURED image_index starts: indices only grow, across restarts too);
    ``params`` is the loop's :class:`LiveParameters`. ``on_frame`` only queues (loop thread,
    microseconds) and publishes one MessageRecord per frame it sent something for: an event's
    messages, an INT_SCORE value. Audits go through an :class:`AuditAggregator`. ``start()``
    readies the loop's reset, adds the link to the loop's listeners and starts its two threads;
    ``close()`` stops them (bounded) and writes the audits still counted.
    """

    COUNTERS = (
        "sent",
        "dropped",
        "send_errors",
        "received",
        "rejected",
        "malformed",
        "unexpected",
        "errors",
        "open_failures",
        "link_errors",
        "autopilot_lost",
        "stream_requests",
        "stream_acks",
        "stream_refusals",
        "param_sets",
        "param_refused",
        "commands",
        "busy",
        "merged",
        "unsupported_commands",
        "resends",
        "untrusted_heartbeats",
        "signing_save_errors",
    )

    def __init__(
        self,
        loop: Any,
        params: LiveParameters,
        options: MavlinkOptions,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.loop = loop
        self.params = params
        self.options = options
        self.clock = clock
        if loop.vehicle is None:
            loop.vehicle = VehicleState(max_age_s=params.get("INT_GEO_AGE"))
        self.vehicle: VehicleState = loop.vehicle
        self.stats: Counter[str] = Counter()
        self.transport = Transport(options, self.stats, heartbeat, clock)
        self.captures = Captures()
        self.audits = AuditAggregator(loop.audit, clock=clock)
        audit = self.audits.audit
        self.autopilot = Autopilot(self.transport, self.vehicle, options, self.stats, audit, clock)
        self.protocol = Protocol(
            self.transport, loop, params, self.autopilot, self.captures, self.stats, audit, clock
        )
        self._boot = clock()
        self._image_index = int(getattr(loop, "first_image_index", 0))
        self._statustext_id = 0
        self._last_score = -math.inf

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> MavlinkLink:
        self.loop.prepare_reset()  # the initial memory into RAM now: MAV_CMD_USER_1 then costs a copy
        if self not in self.loop.listeners:
            self.loop.listeners.append(self)
        self.transport.start(self.protocol.handle, self._periodic)
        return self

    def close(self, timeout: float = 3.0) -> None:
        """Stop listening, let the sender empty its queue for up to ``flush_s``, end both threads,
        write the audits still being counted."""
        if self in self.loop.listeners:
            self.loop.listeners.remove(self)
        self.transport.close(timeout)
        self.audits.close()

    def _periodic(self, now: float) -> None:
        """The receiver thread's periodic work: the autopilot's heartbeat and streams, the audits."""
        self.autopilot.periodic(now)
        self.audits.flush(now)

    def summary(self) -> str:
        """One line for the end of a run."""
        s = self.stats
        autopilot = (
            f"autopilot {self.vehicle.system_id} ({'lost' if self.autopilot.lost else 'heard'}, "
            f"{s['autopilot_lost']} heartbeat gaps, streams requested {s['stream_requests']}x)"
            if self.autopilot.heard
            else "no autopilot heard"
        )
        return (
            f"mavlink   {self.options.url} as {self.transport.sysid}:{COMPONENT_ID} "
            f"({self.autopilot.sysid_source} system id{', signed' if self.options.key else ''}): "
            f"sent {s['sent']}, dropped {self.transport.queue.dropped} (queue full), "
            f"received {s['received']}, rejected {s['rejected']} (signing), malformed {s['malformed']}, "
            f"unexpected {s['unexpected']}, busy {s['busy']} (rate-limited or queue full), "
            f"untrusted heartbeats {s['untrusted_heartbeats']}; {autopilot}"
        )

    def counters(self) -> dict[str, int]:
        """All counters (those of ``COUNTERS`` always present), the queue's drops included: a snapshot."""
        return {**dict.fromkeys(self.COUNTERS, 0), **self.stats, "dropped": self.transport.queue.dropped}

    # ------------------------------------------------------------------ loop thread

    def on_frame(self, result: FrameResult) -> None:
        """Queue what this frame sends and publish it as one MessageRecord (loop thread; never blocks).

        The result is only read: an event's geotag is ``result.geotag``, the one the loop records."""
        now = self.clock()
        outgoing = []
        hz = self.params.stream_hz
        if hz > 0 and now - self._last_score >= 1.0 / hz:
            self._last_score = now
            outgoing.append(score_value(self._boot_ms(now), result.score))
        image_index = None
        if result.event:
            image_index = self._image_index
            self._image_index += 1
            self._statustext_id = self._statustext_id % 65535 + 1
            sent = event_messages(
                result,
                image_index,
                self.vehicle.fix(),
                self._boot_ms(now),
                self.vehicle.utc_us(),
                self._statustext_id,
            )
            self.captures.add(image_index, sent[0])
            outgoing += sent
        if not outgoing:
            return
        described = [describe(message) for message in outgoing]  # before the sender thread has them
        for message in outgoing:
            self.transport.send(message)
        self.loop.publish(
            MessageRecord(time.time(), described, frame=int(result.frame.index), image_index=image_index)
        )

    def _boot_ms(self, now: float) -> int:
        return int((now - self._boot) * 1e3) & 0xFFFFFFFF
