"""What the MAVLink link does with what it receives (on the receiver thread).

- **The autopilot** (:class:`Autopilot`): the first HEARTBEAT from component 1 of a real
  autopilot type names it (and, without ``--mavlink-sysid``, this component's system id); with
  a signing key only a validly signed one does (MAVLink lets unsigned HEARTBEATs through, so an
  unsigned one must not name the vehicle: it is counted as ``untrusted_heartbeats``). Its
  system id, GLOBAL_POSITION_INT and SYSTEM_TIME go into the loop's
  :class:`~vismem.runtime.vehicle.VehicleState`, which geotags the frames. GLOBAL_POSITION_INT
  (5 Hz) and SYSTEM_TIME (1 Hz) are requested with MAV_CMD_SET_MESSAGE_INTERVAL when it is first
  heard, again when its heartbeat returns after a gap (``heartbeat_gap_s``), and every 5 s while
  its heartbeat comes but no position does.
- **The ground** (:class:`Protocol`; messages addressed to this system and component 191,
  PARAM_REQUEST_* also to component 0): the PARAM protocol over
  :class:`~vismem.runtime.mavlink_params.LiveParameters` (an out-of-range PARAM_SET is refused and
  the current value re-sent); COMMAND_LONG / COMMAND_INT answered with COMMAND_ACK:
  MAV_CMD_USER_1 resets the memory, MAV_CMD_USER_2 marks the current scene uninteresting (writes
  the last ``param1`` frames, 0 = all kept, into the memory), MAV_CMD_REQUEST_MESSAGE for
  CAMERA_IMAGE_CAPTURED (``param2`` = image index, -1 = the latest) re-sends that capture, for
  HEARTBEAT sends one; anything else is MAV_RESULT_UNSUPPORTED.

Whatever changes the loop (a parameter, a command) is posted to the loop and runs there between
frames. A flood cannot pile up work there: each loop command runs at most once per its interval
in LOOP_COMMANDS, one still waiting absorbs identical ones (each still acknowledged), and when
the loop's bounded queue is full the command is refused; both refusals are answered
MAV_RESULT_TEMPORARILY_REJECTED, as ArduPilot answers for a busy component (a refused PARAM_SET
gets the current value back). Every change, refusal and link event becomes an AuditRecord
("param", "command", "link"), identical ones aggregated (``audit``). Malformed packets, rejected
(signing) packets and packets addressed to us that we do not understand are counted, never fatal.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

from vismem.runtime.loop import Posted
from vismem.runtime.mavlink.messages import command_ack, describe, heartbeat, message_interval, param_value
from vismem.runtime.mavlink.transport import COMPONENT_ID, MavlinkOptions, Transport, mavlink
from vismem.runtime.mavlink_params import LiveParameters
from vismem.runtime.vehicle import VehicleState

__all__ = [
    "CMD_RESET_MEMORY",
    "CMD_MARK_UNINTERESTING",
    "LoopCommand",
    "LOOP_COMMANDS",
    "Captures",
    "Autopilot",
    "Protocol",
]

_LOG = logging.getLogger("vismem.mavlink")

CMD_RESET_MEMORY = mavlink.MAV_CMD_USER_1  # 31010
CMD_MARK_UNINTERESTING = mavlink.MAV_CMD_USER_2  # 31011


@dataclass(frozen=True)
class LoopCommand:
    """A command that runs on the loop thread: its name in the audit log, and the least time between
    two that are accepted (one sooner is answered MAV_RESULT_TEMPORARILY_REJECTED)."""

    name: str
    min_interval_s: float


#: The loop's commands and their rate limits: a reset costs a copy of the memory and writing the
#: recent frames costs up to ``recent_frames`` writes, so neither is needed more than once a second.
LOOP_COMMANDS = {
    CMD_RESET_MEMORY: LoopCommand("reset memory", 1.0),
    CMD_MARK_UNINTERESTING: LoopCommand("mark the current scene uninteresting", 1.0),
}

STREAM_RETRY_S = 5.0
KEPT_IMAGES = 1000  # captures kept for MAV_CMD_REQUEST_MESSAGE re-sends
_NOT_AUTOPILOTS = frozenset(
    {
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_CAMERA,
    }
)
_UNKNOWN = getattr(mavlink, "MAVLink_unknown", ())  # a message id this dialect does not know
_RESULT_NAMES = {
    value: name
    for name, value in vars(mavlink).items()
    if name.startswith("MAV_RESULT_") and isinstance(value, int) and name != "MAV_RESULT_ENUM_END"
}

#: ``audit(what, **details)``: an AuditRecord, written at once on the calling thread
#: (the events log is thread-safe).
Audit = Callable[..., None]


def addressed(message: Any, sysid: int, broadcast: bool) -> bool:
    """Whether a message's target is this component (or, if ``broadcast``, any component of ours)."""
    system = getattr(message, "target_system", None)
    component = getattr(message, "target_component", None)
    if system is None or component is None:
        return False
    if broadcast:
        return system in (0, sysid) and component in (0, COMPONENT_ID)
    return system == sysid and component == COMPONENT_ID


def _source(message: Any) -> list[int]:
    return [message.get_srcSystem(), message.get_srcComponent()]


class Captures:
    """The CAMERA_IMAGE_CAPTURED messages sent (the last ``KEPT_IMAGES``), for re-sends on request.
    Added on the loop thread, looked up on the receiver thread."""

    def __init__(self) -> None:
        self._kept: OrderedDict[int, Any] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, index: int, capture: Any) -> None:
        with self._lock:
            self._kept[index] = capture
            while len(self._kept) > KEPT_IMAGES:
                self._kept.popitem(last=False)

    def get(self, index: int) -> tuple[int, Any | None]:
        """(index, capture or None); index -1 is the latest capture."""
        with self._lock:
            if index == -1 and self._kept:
                index = next(reversed(self._kept))
            return index, self._kept.get(index)


class Autopilot:
    """The autopilot this component serves: heard by its HEARTBEAT, its streams requested, its
    system id, position and clock fed into the vehicle state (``vehicle.system_id`` is its id)."""

    def __init__(
        self,
        transport: Transport,
        vehicle: VehicleState,
        options: MavlinkOptions,
        stats: Counter[str],
        audit: Audit,
        clock: Callable[[], float],
    ) -> None:
        self.transport = transport
        self.vehicle = vehicle
        self.options = options
        self.stats = stats
        self.audit = audit
        self.clock = clock
        self.sysid_source = "given" if options.sysid is not None else "default"
        self.lost = False
        self._seen: float | None = None
        self._last_stream_request: float | None = None

    @property
    def heard(self) -> bool:
        """Whether this link has heard the autopilot at all."""
        return self._seen is not None

    def trusted(self, message: Any) -> bool:
        """Whether ``message`` may speak for the autopilot: always without a key; with one, only if
        it carried a valid signature (an unsigned or badly signed HEARTBEAT gets this far)."""
        return self.options.key is None or message.get_signed()

    def on_heartbeat(self, message: Any) -> None:
        system, component = message.get_srcSystem(), message.get_srcComponent()
        if (
            component != mavlink.MAV_COMP_ID_AUTOPILOT1
            or message.autopilot == mavlink.MAV_AUTOPILOT_INVALID
            or message.type in _NOT_AUTOPILOTS
        ):
            return
        if not self.trusted(message):  # a spoof, or an autopilot without the key: it names nothing
            self.stats["untrusted_heartbeats"] += 1
            return
        if self.options.sysid is not None and system != self.options.sysid:
            return
        first = self._seen is None
        if first:  # the first autopilot this link hears is the one it serves
            self.vehicle.system_id = system
            if self.options.sysid is None:
                self.transport.sysid, self.sysid_source = system, "learned"
            _LOG.info(
                "MAVLink: autopilot %s heard; this component is %s:%s",
                system,
                self.transport.sysid,
                COMPONENT_ID,
            )
        elif system != self.vehicle.system_id:
            return
        now = self.clock()
        returned = self.lost
        self._seen = now
        if first or returned:
            self.lost = False
            if returned:
                _LOG.warning("MAVLink: autopilot %s heard again", system)
                self.audit("link", note="autopilot heartbeat back")
            self.request_streams(now, "autopilot heard" if first else "autopilot heard again after a gap")

    def on_position(self, message: Any) -> None:
        if self.sent_it(message):
            self.vehicle.update_position(message.lat, message.lon, message.alt, message.relative_alt)

    def on_system_time(self, message: Any) -> None:
        if self.sent_it(message):
            self.vehicle.update_time(message.time_unix_usec)

    def on_command_ack(self, message: Any) -> None:
        """The autopilot's answer to a stream request."""
        if (
            addressed(message, self.transport.sysid, broadcast=True)
            and message.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        ):
            accepted = message.result == mavlink.MAV_RESULT_ACCEPTED
            self.stats["stream_acks" if accepted else "stream_refusals"] += 1

    def sent_it(self, message: Any) -> bool:
        """Whether the autopilot (component 1 of its system) sent ``message``, signed if there is a key."""
        return (
            self.vehicle.system_id is not None
            and message.get_srcSystem() == self.vehicle.system_id
            and message.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            and self.trusted(message)
        )

    def periodic(self, now: float) -> None:
        """Notice a lost heartbeat; request the streams again while no position comes."""
        seen = self._seen
        if seen is None:
            return
        if not self.lost and now - seen > self.options.heartbeat_gap_s:
            self.lost = True
            self.stats["autopilot_lost"] += 1
            _LOG.warning(
                "MAVLink: no heartbeat from autopilot %s for %.1f s", self.vehicle.system_id, now - seen
            )
            self.audit("link", note="autopilot heartbeat lost", silent_s=round(now - seen, 2))
            return
        if self.lost or self._last_stream_request is None:
            return
        since_request = now - self._last_stream_request
        fix = self.vehicle.fix()
        waiting = fix is None or fix[1] >= since_request  # the latest position came before the request
        if waiting and since_request >= STREAM_RETRY_S:
            self.request_streams(now, "no position since the last request")

    def request_streams(self, now: float, why: str) -> None:
        self._last_stream_request = now
        self.stats["stream_requests"] += 1
        target = self.vehicle.system_id or self.transport.sysid
        sent = []
        streams = (
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self.options.position_interval_s),
            (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, self.options.time_interval_s),
        )
        for message_id, interval in streams:
            command = message_interval(target, message_id, interval)
            self.transport.send(command)
            sent.append(describe(command))
        self.audit("link", note=f"streams requested ({why})", mavlink=sent)


class Protocol:
    """Everything received: counted, filtered (our own echoes, other targets) and dispatched to the
    autopilot tracking, the PARAM protocol and the commands."""

    def __init__(
        self,
        transport: Transport,
        loop: Any,
        params: LiveParameters,
        autopilot: Autopilot,
        captures: Captures,
        stats: Counter[str],
        audit: Audit,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.transport = transport
        self.loop = loop
        self.params = params
        self.autopilot = autopilot
        self.captures = captures
        self.stats = stats
        self.audit = audit
        self.clock = clock
        self._last_accepted: dict[int, float] = {}  # LOOP_COMMANDS command -> when one was last accepted
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": autopilot.on_heartbeat,
            "GLOBAL_POSITION_INT": autopilot.on_position,
            "SYSTEM_TIME": autopilot.on_system_time,
            "COMMAND_ACK": autopilot.on_command_ack,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
        }

    def handle(self, message: Any) -> None:
        """One received message (receiver thread)."""
        kind = message.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(message, "reason", ""))
            self.stats["rejected" if "signature" in reason.lower() else "malformed"] += 1
            return
        if isinstance(message, _UNKNOWN):
            self.stats["unexpected"] += 1
            return
        if (message.get_srcSystem(), message.get_srcComponent()) == (self.transport.sysid, COMPONENT_ID):
            return  # our own messages, echoed back by a router
        self.stats["received"] += 1
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(message)
        elif self._for_us(message, broadcast=False):
            self.stats["unexpected"] += 1

    def _for_us(self, message: Any, broadcast: bool) -> bool:
        return addressed(message, self.transport.sysid, broadcast)

    # ------------------------------------------------------------------ parameters

    def _send_value(self, name: str) -> dict[str, Any]:
        reply = param_value(self.params, name)
        self.transport.send(reply)
        return describe(reply)

    def _on_param_request_list(self, message: Any) -> None:
        if self._for_us(message, broadcast=True):
            for name in self.params.names():
                self._send_value(name)

    def _on_param_request_read(self, message: Any) -> None:
        if not self._for_us(message, broadcast=True):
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
        self._send_value(name)

    def _on_param_set(self, message: Any) -> None:
        if not self._for_us(message, broadcast=False):
            return
        name, value, source = message.param_id, float(message.param_value), _source(message)
        if name not in self.params:
            self.stats["unexpected"] += 1
            return
        problem = self.params.check(name, value)
        if problem:
            self._refuse(name, value, problem, source)
            return

        def apply() -> tuple[float, float] | str:  # on the loop thread, between frames
            previous = self.params.get(name)
            try:
                return previous, self.params.set(name, value)
            except ValueError as error:
                return str(error)

        def done(outcome: tuple[float, float] | str | None, _error: Exception | None) -> None:
            if not isinstance(outcome, tuple):  # refused by the loop's objects (or failed: logged there)
                self._refuse(name, value, str(outcome), source)
                return
            self.stats["param_sets"] += 1
            previous, now = outcome
            reply = self._send_value(name)
            self.audit("param", name=name, value=now, previous=previous, source=source, mavlink=[reply])

        posted = self.loop.post(apply, merge_key=("param", name, value), done=done)
        if posted is Posted.MERGED:  # the same value for the same parameter is waiting: set once, both echoed
            self.stats["merged"] += 1
        elif posted is Posted.REFUSED:
            self.stats["busy"] += 1
            self._refuse(name, value, "the loop is busy (its request queue is full)", source)

    def _refuse(self, name: str, value: float, problem: str, source: list[int]) -> None:
        self.stats["param_refused"] += 1
        _LOG.warning("MAVLink PARAM_SET refused: %s", problem)
        reply = self._send_value(name)
        self.audit(
            "param",
            name=name,
            requested=value,
            refused=problem,
            value=self.params.get(name),
            source=source,
            mavlink=[reply],
        )

    # ------------------------------------------------------------------ commands

    def _ack(self, message: Any, result: int) -> dict[str, Any]:
        ack = command_ack(message, result)
        self.transport.send(ack)
        return describe(ack)

    def _on_command(self, message: Any) -> None:
        if not self._for_us(message, broadcast=False):
            return
        command = message.command
        known = mavlink.enums.get("MAV_CMD", {}).get(command)
        details: dict[str, Any] = {
            "command": command,
            "name": known.name if known else str(command),
            "source": _source(message),
        }
        if command == CMD_RESET_MEMORY:
            self._on_loop(message, lambda: self.loop.reset_memory(), (command,), details)
        elif command == CMD_MARK_UNINTERESTING:
            count = message.param1
            frames = int(count) if math.isfinite(count) and count >= 1 else None
            self._on_loop(message, lambda: self.loop.mark_uninteresting(frames), (command, frames), details)
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self._on_request_message(message, {**details, "name": "request message"})
        else:
            self.stats["unsupported_commands"] += 1
            ack = self._ack(message, mavlink.MAV_RESULT_UNSUPPORTED)
            self.audit("command", **details, result="MAV_RESULT_UNSUPPORTED", mavlink=[ack])

    def _on_loop(
        self, message: Any, action: Callable[[], Any], merge_key: Hashable, details: dict[str, Any]
    ) -> None:
        """Run a LOOP_COMMANDS command's action on the loop thread, then acknowledge it with the
        outcome; too soon after the last one, or with the loop's queue full, TEMPORARILY_REJECTED."""
        spec = LOOP_COMMANDS[message.command]
        details = {**details, "name": spec.name}
        now = self.clock()
        last = self._last_accepted.get(message.command)
        if last is not None and now - last < spec.min_interval_s:
            self._busy(message, details, f"at most one every {spec.min_interval_s:g} s")
            return

        def done(outcome: Any, error: Exception | None) -> None:  # loop thread, once per command
            if error is not None:
                result, extra = mavlink.MAV_RESULT_FAILED, {"error": str(error)}
            else:
                result = mavlink.MAV_RESULT_ACCEPTED
                extra = {"frames_written": outcome} if outcome is not None else {}
            self.stats["commands"] += 1
            ack = self._ack(message, result)
            self.audit("command", **details, **extra, result=_RESULT_NAMES.get(result, result), mavlink=[ack])

        posted = self.loop.post(action, merge_key=("command", *merge_key), done=done)
        if posted is Posted.REFUSED:
            self._busy(message, details, "the loop's request queue is full")
            return
        if posted is Posted.MERGED:  # an identical command still waits: it runs once for both
            self.stats["merged"] += 1
        self._last_accepted[message.command] = now

    def _busy(self, message: Any, details: dict[str, Any], why: str) -> None:
        """Answer a loop command MAV_RESULT_TEMPORARILY_REJECTED (receiver thread)."""
        self.stats["busy"] += 1
        ack = self._ack(message, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        self.audit("command", **details, result="MAV_RESULT_TEMPORARILY_REJECTED", refused=why, mavlink=[ack])

    def _on_request_message(self, message: Any, details: dict[str, Any]) -> None:
        wanted = message.param1
        if wanted == mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED:
            index, capture = self.captures.get(int(message.param2) if math.isfinite(message.param2) else -2)
            if capture is None:
                ack = self._ack(message, mavlink.MAV_RESULT_DENIED)
                self.audit("command", **details, image_index=index, result="MAV_RESULT_DENIED", mavlink=[ack])
                return
            ack = self._ack(message, mavlink.MAV_RESULT_ACCEPTED)
            self.transport.send(capture)
            self.stats["resends"] += 1
            self.audit(
                "command",
                **details,
                image_index=index,
                result="MAV_RESULT_ACCEPTED",
                mavlink=[ack, describe(capture)],
            )
        elif wanted == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            ack = self._ack(message, mavlink.MAV_RESULT_ACCEPTED)
            self.transport.send(heartbeat())
            self.audit("command", **details, message_id=0, result="MAV_RESULT_ACCEPTED", mavlink=[ack])
        else:
            self.stats["unsupported_commands"] += 1
            ack = self._ack(message, mavlink.MAV_RESULT_UNSUPPORTED)
            self.audit(
                "command", **details, message_id=wanted, result="MAV_RESULT_UNSUPPORTED", mavlink=[ack]
            )
