"""What the MAVLink link sends, built as pymavlink message objects (packing and signing happen on
the sender thread), and :func:`describe`, the decoded fields the link records of each.

Per interesting frame: CAMERA_IMAGE_CAPTURED (image_index from 0 in each run, capture_result 1,
``file_url`` the ``file://`` URL of the saved JPEG, q unknown = NaN, lat/lon/alt of the frame's
geotag or 0 when it has none, ``time_utc`` the autopilot's clock or 0), STATUSTEXT at INFO
(longer than 50 characters: MAVLink 2 chunks) and NAMED_VALUE_INT ``INT_FRAME`` = the frame
index. NAMED_VALUE_FLOAT ``INT_SCORE`` streams the raw score. The replies of the protocol
(PARAM_VALUE, COMMAND_ACK) and the stream requests to the autopilot are built here too.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vismem.runtime.mavlink.transport import mavlink
from vismem.runtime.vehicle import Geotag, PositionFix

if TYPE_CHECKING:
    from vismem.runtime.loop import FrameResult
    from vismem.runtime.mavlink_params import LiveParameters

__all__ = [
    "statustext_chunks",
    "describe",
    "heartbeat",
    "score_value",
    "event_text",
    "event_messages",
    "camera_image_captured",
    "param_value",
    "command_ack",
    "message_interval",
]

STATUSTEXT_LENGTH = 50
FILE_URL_LENGTH = 205


def statustext_chunks(text: str, severity: int = mavlink.MAV_SEVERITY_INFO, chunk_id: int = 1) -> list:
    """STATUSTEXT messages for ``text``: one (id 0) if it fits 50 characters, else MAVLink 2 chunks
    sharing ``chunk_id`` with ``chunk_seq`` 0, 1, ...; a text filling its last chunk exactly is
    followed by an empty chunk, since a chunk without a NUL is read as "more follows"."""
    data = text.encode("ascii", errors="replace")
    if len(data) <= STATUSTEXT_LENGTH:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    pieces = [data[i : i + STATUSTEXT_LENGTH] for i in range(0, len(data), STATUSTEXT_LENGTH)]
    if len(pieces[-1]) == STATUSTEXT_LENGTH:
        pieces.append(b"")
    return [
        mavlink.MAVLink_statustext_message(severity, piece, chunk_id, seq) for seq, piece in enumerate(pieces)
    ]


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


def heartbeat() -> Any:
    """This component's HEARTBEAT: an onboard controller, no autopilot, active."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def score_value(boot_ms: int, score: float) -> Any:
    """One value of the INT_SCORE stream: a frame's raw score."""
    return mavlink.MAVLink_named_value_float_message(boot_ms, b"INT_SCORE", float(score))


# ----------------------------------------------------------------------------------------------
# an interesting frame


def event_text(
    frame: int, score: float, image_index: int, geotag: Geotag | None, fix: tuple[PositionFix, float] | None
) -> str:
    """The STATUSTEXT of an event: where it was taken, or why it is not geotagged."""
    if geotag is not None:
        where = f"at {geotag.lat_deg:.7f},{geotag.lon_deg:.7f} {geotag.relative_alt_m:.1f}m"
    elif fix is None:
        where = "not geotagged (no position)"
    else:
        where = f"not geotagged (position {fix[1]:.1f}s old)"
    return f"vismem: interesting frame {frame} (score {score:.2f}) image {image_index} {where}"


def camera_image_captured(
    boot_ms: int, utc_us: int, geotag: Geotag | None, image_index: int, image_path: Any
) -> Any:
    """The CAMERA_IMAGE_CAPTURED of an event; lat/lon/alt 0 when the frame has no geotag."""
    if geotag is None:
        lat = lon = alt = relative_alt = 0
    else:  # back to MAVLink's integer units: degE7 and mm, exactly what the autopilot sent
        lat, lon = round(geotag.lat_deg * 1e7), round(geotag.lon_deg * 1e7)
        alt, relative_alt = round(geotag.alt_m * 1e3), round(geotag.relative_alt_m * 1e3)
    url = _file_url(image_path)
    return mavlink.MAVLink_camera_image_captured_message(
        boot_ms, utc_us, 0, lat, lon, alt, relative_alt, [math.nan] * 4, image_index, 1, url.encode("ascii")
    )


def event_messages(
    result: FrameResult,
    image_index: int,
    fix: tuple[PositionFix, float] | None,
    boot_ms: int,
    utc_us: int,
    chunk_id: int,
) -> list:
    """CAMERA_IMAGE_CAPTURED, the STATUSTEXT chunk(s) and NAMED_VALUE_INT ``INT_FRAME`` of an event,
    in that order. ``fix`` is the vehicle's latest position and its age (for the text)."""
    frame = int(result.frame.index)
    capture = camera_image_captured(boot_ms, utc_us, result.geotag, image_index, result.image_path)
    text = event_text(frame, result.score, image_index, result.geotag, fix)
    return [
        capture,
        *statustext_chunks(text, chunk_id=chunk_id),
        mavlink.MAVLink_named_value_int_message(boot_ms, b"INT_FRAME", frame),
    ]


def _file_url(path: Any) -> str:
    """file:// URL of the saved JPEG ('' if none); a path too long for the field falls back to the name."""
    if not path:
        return ""
    url = Path(path).resolve().as_uri()
    if len(url.encode("ascii", errors="replace")) > FILE_URL_LENGTH:
        url = Path(path).name
    return url[:FILE_URL_LENGTH]


# ----------------------------------------------------------------------------------------------
# replies and requests


def param_value(params: LiveParameters, name: str) -> Any:
    """PARAM_VALUE of one live parameter (every one REAL32)."""
    return mavlink.MAVLink_param_value_message(
        name.encode("ascii"), params.get(name), mavlink.MAV_PARAM_TYPE_REAL32, len(params), params.index(name)
    )


def command_ack(command: Any, result: int) -> Any:
    """COMMAND_ACK of a COMMAND_LONG/COMMAND_INT, addressed to its sender."""
    return mavlink.MAVLink_command_ack_message(
        command.command, result, 0, 0, command.get_srcSystem(), command.get_srcComponent()
    )


def message_interval(target_system: int, message_id: int, interval_s: float) -> Any:
    """MAV_CMD_SET_MESSAGE_INTERVAL to the autopilot: stream ``message_id`` every ``interval_s``."""
    return mavlink.MAVLink_command_long_message(
        target_system,
        mavlink.MAV_COMP_ID_AUTOPILOT1,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        0,
        float(message_id),
        float(int(interval_s * 1e6)),
        0,
        0,
        0,
        0,
        0,
    )
